"""Key press to next frame on screen, in a real browser: the labelling page (static/js/label.js) against a live
`dasip serve`, measured by the page's own clock; and the two API flows it could use, timed from the same page.

    .venv/bin/python bench/label_latency.py [--votes 30] [--image-size 96] [--baseline-rev REV]

A project of synthetic episodes (noise images of --image-size px, as PNG) is imported, one annotator logs in
through the login page, and Debian's Chromium (Playwright, headless, 1280x800) presses label keys. For each key:
from the keydown event's timestamp to the first animation frame after the new frame's <img> was swapped in
(label.js swaps only after the image has decoded). Then, from the same page, `fetch` times the two flows on
further frames: "one round trip" PUT /api/frames/{id}/vote?next=1, and "two round trips" PUT vote, then GET next.
With --baseline-rev (e.g. a63fdcd, whose page used the two round trips) a second
annotator's page gets label.js as it was in that git revision (served in place of the current file by Playwright's
routing), and the two pages press keys in turn, so both are measured under the same load. Writes
bench/out/label_latency.json + .md and prints the table. One or two annotators on an otherwise idle server; the
machine's load average is reported (it is shared).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

_spec = importlib.util.spec_from_file_location("labelling_load", ROOT / "bench" / "labelling_load.py")
load = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = load
_spec.loader.exec_module(load)

PASSWORD = "latency-bench-pw"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-background-networking"]

# Installed before label.js runs: the keydown's timestamp, and the first animation frame after each frame swap.
PROBE = """
window.__lat = {keys: [], shown: []};
window.addEventListener('keydown', (ev) => { window.__lat.keys.push(ev.timeStamp); }, true);
document.addEventListener('DOMContentLoaded', () => {
  const img = document.getElementById('frame-img');
  new MutationObserver(() => requestAnimationFrame(() => window.__lat.shown.push(
    [performance.now(), img.dataset.frameId]))).observe(img, {attributes: true, attributeFilter: ['data-frame-id']});
});
"""

# The two API flows, timed from the page (same cookies, CSRF header, connection reuse as label.js's fetches).
FLOWS = """
async ([project, n]) => {
  const csrf = document.querySelector('meta[name="csrf-token"]').content;
  const put = (id, q) => fetch('/api/frames/' + id + '/vote' + q, {method: 'PUT', credentials: 'same-origin',
    headers: {'Content-Type': 'application/json', 'X-CSRF-Token': csrf}, body: JSON.stringify({label: 'I'})});
  const next = () => fetch('/api/projects/' + project + '/next', {credentials: 'same-origin'});
  let r = await next();
  let frame = await r.json();
  const out = {one: [], two: []};
  for (let i = 0; i < 2 * n && frame; i++) {
    const t0 = performance.now();
    if (i % 2 === 0) {
      r = await put(frame.id, '?next=1');
      frame = (await r.json()).next;
      out.one.push(performance.now() - t0);
    } else {
      r = await put(frame.id, '');
      await r.json();
      r = await next();
      frame = r.status === 200 ? await r.json() : null;
      out.two.push(performance.now() - t0);
    }
  }
  return out;
}
"""


def _stats(values: list[float]) -> dict[str, float]:
    if not values:
        return {"n": 0, "median_ms": float("nan"), "p90_ms": float("nan"), "min_ms": float("nan")}
    ordered = sorted(values)
    return {
        "n": len(values),
        "median_ms": round(statistics.median(values), 1),
        "p90_ms": round(ordered[min(len(ordered) - 1, int(0.9 * len(ordered)))], 1),
        "min_ms": round(ordered[0], 1),
    }


def _open_labelling(browser, base_url: str, user: str, label_js: str | None):  # type: ignore[no-untyped-def]
    context = browser.new_context(viewport={"width": 1280, "height": 800}, base_url=base_url)
    page = context.new_page()
    page.set_default_timeout(15_000)
    if label_js is not None:
        page.route("**/static/js/label.js*", lambda route: route.fulfill(
            status=200, content_type="application/javascript", body=label_js))
    page.goto("/login?next=/projects/lat/label")
    page.fill("#username", user)
    page.fill("#password", PASSWORD)
    page.click("#login-form button[type=submit]")
    page.wait_for_url(lambda u: "/login" not in u)
    page.add_init_script(PROBE)
    page.reload()
    page.wait_for_selector('#label-app[data-state="frame"]')
    return page


def _press(page, key: str) -> None:  # type: ignore[no-untyped-def]
    old = page.get_attribute("#frame-img", "data-frame-id")
    page.keyboard.press(key)
    page.wait_for_function(
        "old => document.getElementById('frame-img').dataset.frameId !== old"
        " && window.__lat.shown.length && window.__lat.shown.at(-1)[1] !== old", arg=old)
    page.wait_for_function("() => document.getElementById('label-app').dataset.state === 'frame'")


def _key_to_frame(page) -> list[float]:  # type: ignore[no-untyped-def]
    lat = page.evaluate("window.__lat")
    shown = [t for t, _ in lat["shown"]][1:]  # the first swap is the page's first frame
    return [s - k for k, s in zip(lat["keys"], shown, strict=False)][2:]  # two warm-up votes


def measure(votes: int, image_size: int, baseline_rev: str | None = None) -> dict:
    from playwright.sync_api import sync_playwright

    from app.core.config import Settings
    from app.core.db import forget_databases, get_database, migrate
    from app.services import users
    from app.services.imports import import_path
    from app.services.projects import create_project

    executable = shutil.which("chromium")
    if executable is None:
        raise SystemExit("Debian's chromium is not on the PATH (apt-get install chromium)")
    baseline_js = None
    if baseline_rev:
        baseline_js = subprocess.run(["git", "show", f"{baseline_rev}:static/js/label.js"], cwd=ROOT, check=True,
                                     capture_output=True, text=True).stdout
    tmp = Path(tempfile.mkdtemp(prefix="dasip-latency-"))
    try:
        store = load.write_store(tmp / "store", episodes=6, steps=100, size=image_size)
        data = tmp / "data"
        url = f"sqlite:///{data / 'dasip.db'}"
        settings = dataclasses.replace(Settings.from_env(), data_dir=data, database_url=url, demo=False)
        migrate(settings)
        db = get_database(settings)
        for name in ("ann", "bob"):
            users.create_user(db, name, "annotator", PASSWORD)
        create_project(db, "lat", k=3)
        import_path(db, settings, "lat", store, every=1, adaptive=False)
        forget_databases()
        env = {"DASIP_DATA_DIR": str(data), "DASIP_DATABASE_URL": url, "DASIP_DEMO": "0",
               "DASIP_ADMIN_PASSWORD": "latency-admin-pw"}
        with load.live_server(env) as server, sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=executable, args=CHROMIUM_ARGS)
            page = _open_labelling(browser, server.url, "ann", None)
            base = _open_labelling(browser, server.url, "bob", baseline_js) if baseline_js else None
            load_before = load.load_average()
            for i in range(votes + 2):
                _press(page, "incg"[i % 4])
                if base is not None:
                    _press(base, "incg"[i % 4])
            key_to_frame = _key_to_frame(page)
            baseline = _key_to_frame(base) if base is not None else []
            flows = page.evaluate(FLOWS, ["lat", votes])
            load_after = load.load_average()
            browser.close()
        return {
            "votes": votes, "image_size": image_size, "key_to_frame": _stats(key_to_frame),
            "baseline_rev": baseline_rev, "baseline_key_to_frame": _stats(baseline) if baseline_rev else None,
            "one_round_trip": _stats(flows["one"]), "two_round_trips": _stats(flows["two"]),
            "load_average_before": load_before, "load_average_after": load_after,
        }
    finally:
        forget_databases()
        shutil.rmtree(tmp, ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--votes", type=int, default=30)
    ap.add_argument("--image-size", type=int, default=96)
    ap.add_argument("--baseline-rev", default=None, help="also measure label.js as it was in this git revision")
    args = ap.parse_args()
    result = measure(args.votes, args.image_size, args.baseline_rev)
    out = ROOT / "bench" / "out"
    out.mkdir(parents=True, exist_ok=True)
    tmp_json = out / "label_latency.json.tmp"
    tmp_json.write_text(json.dumps(result, indent=2))
    tmp_json.replace(out / "label_latency.json")
    rows = [("key press -> next frame on screen (label.js)", result["key_to_frame"])]
    if result["baseline_key_to_frame"]:
        rows.append((f"the same with label.js of {args.baseline_rev}", result["baseline_key_to_frame"]))
    rows += [("PUT vote?next=1 (one round trip)", result["one_round_trip"]),
             ("PUT vote, then GET next (two round trips)", result["two_round_trips"])]
    lines = [
        f"Labelling latency: one annotator in Chromium (headless, 1280x800) against `dasip serve` on SQLite, "
        f"{args.image_size} px frames, this machine ({os.cpu_count()} cores, shared; load average "
        f"{result['load_average_before'][0]} before, {result['load_average_after'][0]} after).",
        "",
        "| what | n | median ms | p90 ms | min ms |",
        "|---|---|---|---|---|",
        *[f"| {name} | {s['n']} | {s['median_ms']} | {s['p90_ms']} | {s['min_ms']} |" for name, s in rows],
    ]
    table = "\n".join(lines) + "\n"
    tmp_md = out / "label_latency.md.tmp"
    tmp_md.write_text(table)
    tmp_md.replace(out / "label_latency.md")
    print(table)


if __name__ == "__main__":
    main()
