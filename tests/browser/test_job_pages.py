"""The jobs and artifact pages in Chromium: start a job with the form, watch it to the end on its page (progress,
live log, result with the confusion plot), find its artifact in the registry, cancel another one from the list.

A live stack: uvicorn (app.main:create_app) and a worker process (`python -m app.jobs worker`) on a temp data dir.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator

import httpx
import pytest

from tests.support.app import base_settings, write_toy_store
from tests.support.jobs import TIMINGS, labelled_project
from tests.support.paths import OUTPUT_DIR, ROOT

pytestmark = [pytest.mark.browser, pytest.mark.slow]
PASSWORD = "jobs-browser-pw"


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    import dataclasses

    from app.core.db import forget_databases, get_database, migrate
    from app.services import users

    root = tmp_path_factory.mktemp("jobs-browser")
    data_dir = root / "data"
    settings = dataclasses.replace(base_settings(data_dir, f"sqlite:///{data_dir / 'dasip.db'}"), extra=TIMINGS)
    migrate(settings)
    db = get_database(settings)
    users.create_user(db, "rita", "researcher", PASSWORD)
    # four episodes, as the job tests use: enough for train / val / test episodes
    labelled_project(db, settings, write_toy_store(root / "toy-store", episodes=4, steps=40, size=32))
    forget_databases()
    env = {**os.environ, "DASIP_DATA_DIR": str(data_dir), "DASIP_DEMO": "0", "DASIP_DATABASE_URL": settings.database_url,
           "DASIP_QUEUE_URL": settings.queue_url, "OMP_NUM_THREADS": "1",
           **{f"DASIP_{k.upper()}": v for k, v in TIMINGS.items()}}
    port = _port()
    log = (root / "server.log").open("wb")
    procs = [subprocess.Popen([sys.executable, "-m", "uvicorn", "app.main:create_app", "--factory", "--host",
                               "127.0.0.1", "--port", str(port), "--log-level", "warning"], cwd=ROOT, env=env,
                              stdout=log, stderr=subprocess.STDOUT),
             subprocess.Popen([sys.executable, "-m", "app.jobs", "worker", "--queues", "cpu"], cwd=ROOT, env=env,
                              stdout=log, stderr=subprocess.STDOUT)]
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 120
        while True:
            try:
                if httpx.get(base + "/login", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline or procs[0].poll() is not None:
                pytest.fail(f"the server did not start:\n{(root / 'server.log').read_text()[-3000:]}")
            time.sleep(0.3)
        yield base
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()
        log.close()


@pytest.fixture(scope="module")
def page(live: str, chromium):  # type: ignore[no-untyped-def]
    context = chromium.new_context(viewport={"width": 1280, "height": 800}, base_url=live)
    pg = context.new_page()
    pg.set_default_timeout(20_000)
    pg.js_errors = []  # type: ignore[attr-defined]
    pg.on("pageerror", lambda exc: pg.js_errors.append(str(exc)))  # type: ignore[attr-defined]
    pg.goto("/login?next=/jobs")
    pg.fill("#username", "rita")
    pg.fill("#password", PASSWORD)
    pg.click("#login-form button[type=submit]")
    # not url.endswith("/jobs"): "/login?next=/jobs" ends so too, before the login has gone through
    pg.wait_for_url(lambda url: "/login" not in url and url.endswith("/jobs"))
    yield pg
    context.close()


def _submit_cnn_job(page, fields: dict[str, str], more: dict[str, str] | None = None) -> None:  # type: ignore[no-untyped-def]
    """Fill the new-job form for a train-cnn job on the toy project (`more`: fields under "More parameters"),
    submit it and wait for its page."""
    page.wait_for_selector("#job-kind option[value=train-cnn]", state="attached")
    page.select_option("#job-kind", "train-cnn")
    page.wait_for_selector("#job-project option[value=toy]", state="attached")
    page.select_option("#job-project", "toy")
    for selector, value in fields.items():
        page.fill(selector, value)
    if more:
        assert not page.is_visible("#f-latency_runs")  # the trainer's other parameters start folded away
        page.click("#job-more summary")
        for selector, value in more.items():
            page.fill(selector, value)
    page.click("[data-testid=job-submit]")
    page.wait_for_url(lambda url: "/jobs/" in url, timeout=120_000)


def test_start_a_job_from_the_form_and_follow_it_to_its_artifact(page) -> None:  # type: ignore[no-untyped-def]
    _submit_cnn_job(page, {"#f-epochs": "3"}, more={"#f-latency_runs": "5"})
    status = page.locator("[data-testid=job-status]")
    page.wait_for_function("document.querySelector('[data-testid=job-status]').dataset.status === 'succeeded'",
                           timeout=180_000)
    assert status.inner_text() == "succeeded"
    assert page.locator("[data-testid=job-percent]").inner_text().startswith("100")
    log = page.locator("[data-testid=job-log]").inner_text()
    assert "epoch 3/3" in log and "succeeded: 1 artifact" in log
    result = page.locator("[data-testid=job-result]")
    result.locator("[data-metric=accuracy]").wait_for()
    page.wait_for_function("(() => { const i = document.querySelector('#j-result img.confusion');"
                           " return i && i.complete && i.naturalWidth > 0; })()")
    OUTPUT_DIR.mkdir(exist_ok=True)
    page.screenshot(path=str(OUTPUT_DIR / "job.png"), full_page=True)
    result.locator("a", has_text="Artifact art-").click()
    page.wait_for_url(lambda url: "/artifacts/art-" in url)
    page.wait_for_selector("#artifact-app[data-state=ready]")
    assert page.locator("#a-mapping tbody tr").count() == 6
    page.screenshot(path=str(OUTPUT_DIR / "artifact.png"), full_page=True)
    page.goto("/artifacts")
    page.wait_for_selector("[data-testid=artifact-groups] tr[data-artifact]")
    assert page.locator("[data-testid=artifact-groups] [data-snapshot]").count() == 1
    page.screenshot(path=str(OUTPUT_DIR / "artifacts.png"), full_page=True)
    assert page.js_errors == []  # type: ignore[attr-defined]


def test_cancel_a_running_job_from_its_page(page) -> None:  # type: ignore[no-untyped-def]
    page.goto("/jobs")
    _submit_cnn_job(page, {"#f-epochs": "2000", "#f-patience": "2000"})
    page.wait_for_function("document.querySelector('[data-testid=job-log]').innerText.includes('epoch 1/')",
                           timeout=120_000)
    page.click("[data-testid=job-cancel]")
    page.wait_for_function("document.querySelector('[data-testid=job-status]').dataset.status === 'cancelled'",
                           timeout=60_000)
    assert "cancel requested" in page.locator("[data-testid=job-log]").inner_text()
    page.goto("/jobs")
    page.wait_for_selector("[data-testid=job-table] tr[data-job] .status-badge")
    statuses = page.locator("[data-testid=job-table] tr[data-job] .status-badge").all_inner_texts()
    assert statuses[0] == "cancelled"  # newest first; the other test's job (if it ran first) follows
    # a worker is alive: the "how to start a worker" hint stays hidden (it showed whatever the workers were)
    page.wait_for_selector("#worker-table tbody tr .badge.ok")
    assert page.locator("#worker-hint").count() == 1 and page.locator("#worker-hint").is_hidden()
    page.screenshot(path=str(OUTPUT_DIR / "jobs.png"), full_page=True)
    assert page.js_errors == []  # type: ignore[attr-defined]


def test_the_form_is_drawn_from_the_kinds_schema(page) -> None:  # type: ignore[no-untyped-def]
    """A rollout job on the generic form: its fields, choices and defaults come from the kind's JSON schema
    (the runtime's RolloutConfig), a server-set field is not offered, and the server's 422 is shown."""
    page.goto("/jobs")
    page.wait_for_selector("#job-kind option[value=rollout]", state="attached")
    page.select_option("#job-kind", "rollout")
    assert page.input_value("#f-inference_seeds") == "0" and page.input_value("#f-episodes") == "50"
    assert page.locator("#f-smoothing option").all_inner_texts() == ["none", "grammar", "hysteresis",
                                                                    "grammar+hysteresis"]
    assert page.locator("#f-batched").is_checked()
    assert page.locator("#f-classifier_names").count() == 0 and page.locator("#job-project").is_hidden()
    page.fill("#f-policy", "pol-0000000000000000")
    page.fill("#f-episodes", "0")
    page.click("[data-testid=job-submit]")
    page.wait_for_selector("#job-error:not([hidden])")
    assert page.inner_text("#job-error").startswith("params.episodes: must be at least 1")
    page.fill("#f-episodes", "2")
    page.click("[data-testid=job-submit]")
    page.wait_for_function("document.querySelector('#job-error').innerText.startsWith('params.policy')")
    assert "no policy checkpoint" in page.inner_text("#job-error")
    # a field of the runtime's CalibrationConfig is a widget of the calibrate kind with nothing else to list it
    page.select_option("#job-kind", "calibrate")
    assert page.locator("#f-flat").get_attribute("type") == "checkbox" and page.locator("#f-flat").is_checked()
    assert page.js_errors == []  # type: ignore[attr-defined]
