"""A rollout job through the queue, then its result page in Chromium: the two tables with a row per mode, the
plots, the videos (served by id), the downloads; and a second rollout started from the /rollouts form.

The app runs in this process (`server`: uvicorn in a thread, the same database as the in-process worker); the
browser is the session's shared Chromium (tests/conftest.py)."""

from __future__ import annotations

import json

import pytest

from app.core.config import Settings
from app.core.db import Database
from tests.support.app import client_for, make_user
from tests.support.browser import PASSWORD, rollout_page
from tests.support.jobs import MAX_STEPS, wait_finished
from tests.support.paths import OUTPUT_DIR, ROOT
from tests.support.runtime import MAPPING

pytestmark = [pytest.mark.browser]
FIXED_AT_4 = "1:euler:ode:euler@4"  # a fixed mode with its own execution horizon


def _run_job(client, db: Database, worker, kind: str, params: dict) -> int:  # type: ignore[no-untyped-def]
    """Submit a job, run the in-process worker, and return the id of the job, which must succeed."""
    r = client.post("/api/jobs", json={"kind": kind, "params": params})
    assert r.status_code == 201, r.text
    job_id = r.json()["id"]
    worker()
    done = wait_finished(db, job_id)
    assert done["status"] == "succeeded", done
    return job_id


def test_rollout_job_result_page(app, db: Database, settings: Settings, worker, policy_id: str, artifact_id: str,
                                 server: str, chromium) -> None:  # type: ignore[no-untyped-def]
    client = client_for(app, make_user(db, "rita", "researcher", PASSWORD))
    from app.services.artifacts import import_artifact

    lift_id = import_artifact(db, settings, ROOT / "checkpoints" / "lift_cnn")["id"]
    refused = client.post("/api/jobs", json={"kind": "rollout", "params": {
        "policy": policy_id, "classifiers": [lift_id], "modes": "adaptive", "episodes": 1}})
    assert refused.status_code == 422 and "learned from 'lift' frames" in refused.text, refused.text
    refused = client.post("/api/jobs", json={"kind": "calibrate", "params": {
        "policy": policy_id, "classifier": lift_id, "episodes": 2}})
    assert refused.status_code == 422 and "params.classifier: artifact" in refused.text, refused.text
    # label I and one fixed mode carry an execution horizon (4 actions a call; the tiny policy's default is 8)
    job_id = _run_job(client, db, worker, "rollout", {
        "policy": policy_id, "classifiers": [artifact_id], "mapping": {**MAPPING, "I": f"{MAPPING['I']}@4"},
        "modes": f"max,min,adaptive,oracle,random,matched,fixed:{FIXED_AT_4}", "episodes": 2, "vector": 2,
        "max_steps": MAX_STEPS, "video": True, "video_episodes": 1, "video_size": 64})
    view = client.get(f"/api/rollouts/{job_id}").json()
    modes = view["order"]
    assert modes[0].startswith("adaptive:cnn-") and {"max", "min", "oracle"} <= set(modes)
    assert any(m.startswith("random:") for m in modes) and any(m.startswith("matched:") for m in modes)
    assert len(view["videos"]) == len(modes)  # one video per mode (video_episodes=1)
    assert len(view["plots"]) == 1 + len(modes)
    # the stored result names things by id and holds no server path
    raw = client.get(f"/api/rollouts/{job_id}/files/result.json")
    assert raw.status_code == 200 and str(settings.data_dir) not in raw.text
    result = json.loads(raw.text)
    assert result["checkpoint"]["policy"] == policy_id and result["classifiers"][0]["source"] == artifact_id
    csv = client.get(f"/api/rollouts/{job_id}/files/result.csv").text.splitlines()
    assert len(csv) == 1 + len(modes)
    assert client.get(f"/api/rollouts/{job_id}/videos/0.mp4").headers["content-type"] == "video/mp4"
    assert client.get(f"/api/rollouts/{job_id}/videos/{len(modes)}.mp4").status_code == 404
    assert client.get(f"/api/rollouts/{job_id}/files/view.json").status_code == 404

    with rollout_page(chromium, server, "rita") as (page, errors, open_result):
        open_result(job_id)
        for table in ("time-table", "success-table"):
            rows = page.locator(f"[data-testid={table}] tbody tr")
            assert rows.count() == len(modes)
            assert sorted(rows.evaluate_all("rs => rs.map(r => r.dataset.mode)")) == sorted(modes)
        # adaptive against the fixed-budget frontier (here max, min and matched are the uniform budgets)
        front = view["summary"]["frontier"]
        assert page.locator("#ro-frontier").get_attribute("data-mode") == front["mode"]
        front_rows = page.locator("[data-testid=frontier-table] tbody tr").evaluate_all(
            "rs => rs.map(r => r.dataset.mode)")
        assert front_rows[0] == "max" and front["mode"] in front_rows
        assert {m for m in modes if m.startswith(("adaptive:", "random:"))} | {"oracle"} <= set(front_rows)
        assert page.locator("#ro-frontier-candidates tbody tr").count() == len(front["candidates"]) == 4
        _check_horizons(page, view)
        max_row = page.locator("[data-testid=time-table] tbody tr[data-mode=max] td")
        assert max_row.nth(4).inner_text() == "1×"
        # the paired comparison: none for max itself; "lo to hi" and "won / lost (p ...)" for the others
        succ_max = page.locator("[data-testid=success-table] tbody tr[data-mode=max] td")
        assert succ_max.nth(4).inner_text() == "–"
        succ_min = page.locator("[data-testid=success-table] tbody tr[data-mode=min] td")
        paired = view["summary"]["modes"]["min"]["success_vs_max_paired"]
        assert " to " in succ_min.nth(4).inner_text()
        assert succ_min.nth(5).inner_text().startswith(f"{paired['only_this']} / {paired['only_reference']} (p ")
        page.locator("#ro-plots").scroll_into_view_if_needed()  # the plots load lazily, below the tables
        page.wait_for_function("() => [...document.querySelectorAll('#ro-plots img')].every(i => i.complete && "
                               "i.naturalWidth > 0)", timeout=30000)
        assert page.locator("#ro-plots img").count() == 1 + len(modes)
        assert page.locator("#ro-videos video").count() == len(modes)
        src = page.locator("#ro-videos video").first.get_attribute("src")
        assert src == f"/api/rollouts/{job_id}/videos/0.mp4"
        # the browser decodes the H.264 file (its first frame has the video's size)
        page.wait_for_function("() => { const v = document.querySelector('#ro-videos video'); "
                               "return v.readyState >= 1 && v.videoWidth > 0; }", timeout=15000)
        assert page.locator("[data-download]").count() == 3
        assert view["code_version"] in page.locator("#ro-result").inner_text()
        OUTPUT_DIR.mkdir(exist_ok=True)
        page.screenshot(path=str(OUTPUT_DIR / "rollout.png"), full_page=True)

        # the job's own page leads to the result page (not only raw JSON)
        page.goto(f"/jobs/{job_id}")
        link = page.locator("[data-testid=result-page]")
        link.wait_for(timeout=15000)
        assert link.get_attribute("href") == f"/rollouts/{job_id}"

        # the Rollouts nav link, the run in the list, and a second run started from the form
        page.goto("/jobs")
        page.get_by_role("link", name="Rollouts").click()
        page.wait_for_selector(f"#ro-runs tr[data-job='{job_id}']", timeout=15000)
        page.wait_for_selector(f"#r-policy option[value='{policy_id}']", state="attached", timeout=15000)
        page.select_option("#r-policy", policy_id)  # the page starts from repo-pusht_lowdim_v2
        page.wait_for_selector(f"#rollout-form[data-defaults-for='{policy_id}']", state="attached", timeout=15000)
        # the Lift artifact is not offered for the Push-T checkpoint (the server would refuse it), in either form
        lift = page.locator(f"#r-classifiers input[value='{lift_id}']")
        assert lift.is_disabled() and not lift.is_checked() and not lift.is_visible()
        # the tiny CNN (2 epochs) is ticked only when it beats its majority baseline (tests/rollouts/
        # test_rollout_form.py has the rule); here it is ticked by hand
        tiny = page.locator(f"#r-classifiers input[value='{artifact_id}']")
        beats = client.get(f"/api/artifacts/{artifact_id}").json()["beats_baseline"]
        assert tiny.is_checked() == (beats is True)
        tiny.check()
        assert page.locator(f"#c-classifier option[value='{lift_id}']").is_disabled()
        # the modes come from the rollout kind's schema: the frontier (a slow grid of runs) offered, not ticked
        frontier = page.locator("#r-modes input[value=frontier]")
        assert frontier.count() == 1 and not frontier.is_checked()
        for mode in ("min", "adaptive", "oracle", "random", "matched"):
            page.locator(f"#r-modes input[value={mode}]").uncheck()
        page.fill("#r-episodes", "1")
        page.fill("#r-max-steps", str(MAX_STEPS))
        assert page.input_value("#r-shards") == "1"  # the kind's default, from its schema
        page.fill("#r-shards", "2")  # one episode: one shard job, run under its parent
        page.fill("#r-escalate", "Q:2")  # not a class of the artifact: the server's 422, shown on the form
        page.click("[data-testid=rollout-submit]")
        page.wait_for_selector("[data-testid=rollout-error]:not([hidden])", timeout=15000)
        assert "params.escalate" in page.inner_text("[data-testid=rollout-error]")
        page.fill("#r-escalate", "E:2")
        page.click("[data-testid=rollout-submit]")
        page.wait_for_url("**/rollouts/*", timeout=15000)
        second = int(page.url.rsplit("/", 1)[1])
        assert second != job_id
        page.wait_for_selector("#rollout-app[data-state=ready]", timeout=60000)
        assert page.locator("[data-testid=time-table] tbody tr").count() == 1
        params = client.get(f"/api/jobs/{second}").json()["params"]
        assert params["classifiers"] == [artifact_id] and params["escalate"] == {"E": 2}
        assert params["shards"] == 2 and client.get(f"/api/jobs?parent={second}").json()[0]["kind"] == "rollout-shard"


def _check_horizons(page, view: dict) -> None:  # type: ignore[no-untyped-def]
    """Wherever the result page shows a mode's triple or the mapping, it shows the actions per call too."""
    summary = view["summary"]["modes"]
    cells = {name: page.locator(f"[data-testid=nfe-table] tbody tr[data-mode='{name}'] td").all_inner_texts()
             for name in ("max", f"fixed:{FIXED_AT_4}", view["order"][0])}
    fixed = cells[f"fixed:{FIXED_AT_4}"]
    assert fixed[1:4] == ["1:euler:ode:euler", "4", f"{summary[f'fixed:{FIXED_AT_4}']['actions_per_call']:.2f}"]
    assert cells["max"][2] == "8 (default)" and cells[view["order"][0]][1:3] == ["by label", "by label"]
    candidate = page.locator(f"#ro-frontier-candidates tbody tr[data-mode='fixed:{FIXED_AT_4}'] td").all_inner_texts()
    assert candidate[3] == fixed[3]
    mapping = {row[0]: row[1:] for row in page.locator("[data-testid=ro-mapping] tbody tr").evaluate_all(
        "rs => rs.map(r => [...r.cells].map(c => c.innerText))")}
    assert mapping["I"] == [MAPPING["I"], "4"] and mapping["C"] == [MAPPING["C"], "8 (default)"]


def test_calibration_page_shows_evidence_and_back_off(app, db: Database, settings: Settings, worker, policy_id: str,
                                                      artifact_id: str, server: str, chromium) -> None:  # type: ignore[no-untyped-def]
    client = client_for(app, make_user(db, "cara", "researcher", PASSWORD))
    job_id = _run_job(client, db, worker, "calibrate", {
        "policy": policy_id, "classifier": artifact_id, "episodes": 2, "vector": 2, "max_steps": MAX_STEPS,
        "grid": ["1:euler:ode:none"], "tolerance": 0.5, "margin_se": 1.0, "dry_run": True})
    evidence = client.get(f"/api/rollouts/{job_id}").json()["evidence"]
    assert evidence["margin_se"] == 1.0 and evidence["floor"] <= evidence["baseline"]["success_rate"]

    with rollout_page(chromium, server, "cara") as (page, errors, open_result):
        open_result(job_id)
        assert page.locator("#ro-evidence tbody tr").count() == len(evidence["labels"])
        mapping = page.locator("[data-testid=ro-mapping] tbody tr")  # label, triple, actions per call
        assert mapping.count() == len(evidence["mapping"]) and mapping.first.locator("td").nth(2).inner_text() == (
            f"{evidence['options']['action_steps']} (default)")
        assert f"margin 1 SE (floor {100 * evidence['floor']:.1f}%)" in page.locator("#ro-sub").inner_text()
        assert page.locator("#ro-backoff tbody tr").count() == len(evidence["backoff"] or [])
        if not evidence["backoff"]:  # the tiny policy rarely needs one: the card says why there is none
            assert page.locator("#ro-backoff-none").inner_text() in (
                "not needed: the whole mapping passed", "not verified")

        # the table a back-off writes, from evidence shaped as calibrate() returns it
        folder = settings.data_dir / "rollouts" / str(job_id)
        view = json.loads((folder / "view.json").read_text())
        view["evidence"]["backoff"] = [
            {"round": 1, "label": "E", "from": "1:euler:ode:none", "to": "5:euler:ode:none", "n_success": 15,
             "episodes": 50, "success_rate": 0.3, "passed": False, "kept": False},
            {"round": 1, "label": "N", "from": "1:euler:ode:none", "to": "5:euler:ode:none", "n_success": 22,
             "episodes": 50, "success_rate": 0.44, "passed": False, "kept": True},
            {"round": 2, "label": "E", "from": "1:euler:ode:none", "to": "5:euler:ode:none", "n_success": 23,
             "episodes": 50, "success_rate": 0.46, "passed": True, "kept": True}]
        (folder / "view.json").write_text(json.dumps(view))
        open_result(job_id)
        rows = page.locator("#ro-backoff tbody tr")
        assert rows.count() == 3
        assert rows.evaluate_all("rs => rs.map(r => r.dataset.kept)") == ["false", "true", "true"]
        assert rows.nth(1).locator("td").nth(2).inner_text() == "22/50"
        assert rows.nth(2).locator("td").nth(3).inner_text() == "pass"

        # a calibration started from the form carries its options, the confidence margin among them
        page.goto("/rollouts")
        page.wait_for_selector(f"#c-classifier option[value='{artifact_id}']", state="attached", timeout=15000)
        page.select_option("#c-policy", policy_id)
        page.select_option("#c-classifier", artifact_id)
        page.fill("#c-episodes", "1")
        page.fill("#c-max-steps", str(MAX_STEPS))
        page.fill("#c-grid", "1:euler:ode:none")
        page.fill("#c-margin-se", "1.5")
        page.fill("#c-backoff-slack", "2")
        page.fill("#c-shards", "2")
        page.check("#c-dry-run")
        page.locator("#calibrate-form [type=submit]").click()
        page.wait_for_url("**/rollouts/*", timeout=15000)
        second = int(page.url.rsplit("/", 1)[1])
        params = client.get(f"/api/jobs/{second}").json()["params"]
        assert second != job_id and params["margin_se"] == 1.5 and params["dry_run"] is True
        assert params["backoff_slack"] == 2 and params["shards"] == 2
        page.wait_for_selector("#rollout-app[data-state=ready]", timeout=60000)
        assert "margin 1.5 SE" in page.locator("#ro-sub").inner_text()
        assert "back-off slack 2" in page.locator("#ro-sub").inner_text()
        assert not errors
