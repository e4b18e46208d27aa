"""The Rollouts page in Chromium: what the form starts from (the Push-T v2 checkpoint, 10 episodes, the calibrated
mapping, never a classifier below its majority baseline), the run-time estimate before Start, a busy Start that
submits once, the one video setting; the running page's progress from its first second and Cancel; the flag on
an artifact's page."""

from __future__ import annotations

import re

import pytest

from app.core.config import Settings
from app.core.db import Database
from tests.support.app import client_for, make_user
from tests.support.browser import PASSWORD, rollout_page
from tests.support.jobs import MAX_STEPS, wait_finished, worse_artifact
from tests.support.paths import OUTPUT_DIR, ROOT

pytestmark = [pytest.mark.browser]


def test_rollout_form_defaults_estimate_and_busy_start(app, db: Database, settings: Settings, worker,
                                                       policy_id: str, server: str, chromium) -> None:  # type: ignore[no-untyped-def]  # noqa: F811
    from app.services.artifacts import import_artifact

    client = client_for(app, make_user(db, "rosa", "researcher", PASSWORD))
    good = import_artifact(db, settings, ROOT / "checkpoints" / "pusht_cnn")["id"]
    worse = worse_artifact(db, settings, ROOT / "checkpoints" / "pusht_cnn")
    with rollout_page(chromium, server, "rosa") as (page, errors, _open):
        posts: list[str] = []
        page.on("request", lambda r: posts.append(r.url) if r.method == "POST" and r.url.endswith("/api/jobs") else None)
        page.goto("/rollouts")
        page.wait_for_selector("#rollout-form[data-defaults-for='repo-pusht_lowdim_v2']", state="attached",
                               timeout=30000)
        page.wait_for_selector("[data-testid=estimate-text]", timeout=30000)
        assert page.input_value("#r-policy") == "repo-pusht_lowdim_v2"
        assert page.input_value("#r-episodes") == "10" and page.input_value("#r-video-episodes") == "0"
        assert page.locator(f"#r-classifiers input[value='{good}']").is_checked()
        bad = page.locator(f"#r-classifiers input[value='{worse}']")
        assert not bad.is_checked() and bad.is_visible()  # offered (it fits the task), flagged, not ticked
        assert page.locator(f"#r-classifiers label:has(input[value='{worse}']) [data-testid=below-baseline]").count() == 1
        assert page.input_value("#r-mapping") == "calibrated"
        note = page.inner_text("[data-testid=rollout-mapping-note]")
        assert "300000..300149" in note and "C → 25:euler:ode:euler" in note and "worse cnn" in note
        assert page.locator("#r-video").count() == 0  # one video setting
        page.select_option("#c-policy", "repo-pusht_lowdim_v2")
        assert page.input_value("#c-classifier") == good  # the calibration form never pre-selects it either
        ticked = page.locator("#r-modes input:checked").evaluate_all("xs => xs.map(x => x.value)")
        assert ticked == ["max", "min", "adaptive", "matched"]
        # the estimate: one row per planned mode, and it follows the form
        assert re.match(r"about \d", page.inner_text("[data-testid=estimate-text]"))
        page.click("[data-testid=estimate-details] summary")
        OUTPUT_DIR.mkdir(exist_ok=True)
        page.locator("#rollout-form").screenshot(path=str(OUTPUT_DIR / "rollouts_form.png"))
        rows = page.locator("#r-estimate-table tbody tr").evaluate_all("rs => rs.map(r => r.dataset.mode)")
        assert rows[:2] == [rows[0], "max"] and rows[0].startswith("adaptive:") and len(rows) == 4
        first = float(page.get_attribute("#r-estimate", "data-seconds"))

        def seconds_change(old: float) -> float:
            page.wait_for_function("old => { const b = document.getElementById('r-estimate'); return b.dataset.seconds && "
                                   "!b.classList.contains('stale') && Number(b.dataset.seconds) !== old; }", arg=old,
                                   timeout=20000)
            return float(page.get_attribute("#r-estimate", "data-seconds"))

        page.fill("#r-episodes", "20")
        assert seconds_change(first) > first
        page.fill("#r-episodes", "0")  # the server's 422, shown before anything starts
        page.wait_for_selector("[data-testid=estimate-error]", timeout=20000)
        assert "params.episodes" in page.inner_text("[data-testid=estimate-error]")
        # the calibrated mapping belongs to its artifact: unticked, each artifact's own mapping is used
        page.locator(f"#r-classifiers input[value='{good}']").uncheck()
        assert page.input_value("#r-mapping") == ""

        # the tiny checkpoint: its own defaults (the tiny CNN is not in the registry here: no classifier)
        page.select_option("#r-policy", policy_id)
        page.wait_for_selector(f"#rollout-form[data-defaults-for='{policy_id}']", state="attached", timeout=20000)
        assert page.input_value("#r-mapping") == ""
        for mode in ("min", "adaptive", "matched"):
            page.locator(f"#r-modes input[value={mode}]").uncheck()
        page.fill("#r-episodes", "1")
        page.fill("#r-max-steps", str(MAX_STEPS))
        page.fill("#r-video-episodes", "1")
        page.wait_for_selector("[data-testid=estimate-text]", timeout=20000)
        # two submits in a row (a double click, Enter + click): the button is busy at once and one job starts
        state = page.evaluate("""() => { const f = document.getElementById('rollout-form');
            f.requestSubmit(); f.requestSubmit();
            const b = f.querySelector('[type=submit]');
            return { disabled: b.disabled, busy: b.getAttribute('aria-busy'), spinner: !!b.querySelector('.spinner'),
                     text: b.textContent }; }""")
        assert state == {"disabled": True, "busy": "true", "spinner": True, "text": "Starting…"}
        page.wait_for_url("**/rollouts/*", timeout=20000)
        job_id = int(page.url.rsplit("/", 1)[1])
        assert len(posts) == 1
        params = client.get(f"/api/jobs/{job_id}").json()["params"]
        assert params["video"] is True and params["video_episodes"] == 1 and params["episodes"] == 1
        assert params["modes"] == "max" and params["policy"] == policy_id
        worker()
        assert wait_finished(db, job_id)["status"] == "succeeded"
        page.wait_for_selector("#rollout-app[data-state=ready]", timeout=60000)
        assert page.locator("#ro-videos video").count() == 1
        assert not errors


def test_running_page_progress_and_cancel(app, db: Database, settings: Settings, worker,
                                         policy_id: str, server: str, chromium) -> None:  # type: ignore[no-untyped-def]  # noqa: F811
    client = client_for(app, make_user(db, "remy", "researcher", PASSWORD))
    # one env at a time over full-length episodes (300 steps): the first episode takes many control steps
    job = client.post("/api/jobs", json={"kind": "rollout", "params": {
        "policy": policy_id, "modes": "min", "episodes": 200, "vector": 1}}).json()
    with rollout_page(chromium, server, "remy") as (page, errors, _open):
        page.goto(f"/rollouts/{job['id']}")
        page.wait_for_selector("[data-testid=rollout-status][data-status=queued]", timeout=20000)
        assert "waiting for a worker" in page.inner_text("[data-testid=rollout-message]")
        assert page.is_visible("[data-testid=rollout-cancel]")
        worker()
        # a phase at once, then the bar moves while the first episode still runs (episodes 1-1 of 200 running)
        page.wait_for_function("() => /loading|starting|running|done/.test(document.querySelector("
                               "'[data-testid=rollout-message]').textContent)", timeout=30000)
        # (above the 2 % of the loading phase while the message still says no episode has ended)
        page.wait_for_function("() => { const t = document.querySelector('[data-testid=rollout-message]').textContent; "
                               "const p = Number(document.getElementById('ro-bar').dataset.progress); "
                               "return /episodes 1-1 of 200 running/.test(t) && p > 0.02; }", timeout=120000)
        assert "running for" in page.inner_text("[data-testid=rollout-elapsed]")
        page.click("[data-testid=rollout-cancel]")
        page.wait_for_selector("[data-testid=rollout-status][data-status=cancelled]", timeout=60000)
        assert page.inner_text("[data-testid=rollout-message]") == "cancelled: no results were kept"
        assert not page.is_visible("[data-testid=rollout-cancel]")
        assert page.get_attribute("#rollout-app", "data-state") == "cancelled"
        done = wait_finished(db, job["id"])
        assert done["status"] == "cancelled"
        assert not (settings.data_dir / "rollouts" / str(job["id"])).exists()
        assert not errors


def test_artifact_pages_flag_a_classifier_below_its_baseline(app, db: Database, settings: Settings,
                                                            server: str, chromium) -> None:  # type: ignore[no-untyped-def]  # noqa: F811
    from app.services.artifacts import import_artifact

    make_user(db, "rhea", "researcher", PASSWORD)
    good = import_artifact(db, settings, ROOT / "checkpoints" / "pusht_cnn")["id"]
    worse = worse_artifact(db, settings, ROOT / "checkpoints" / "pusht_cnn")
    with rollout_page(chromium, server, "rhea") as (page, errors, _open):
        page.goto(f"/artifacts/{worse}")
        page.wait_for_selector("#artifact-app[data-state=ready]", timeout=20000)
        warning = page.locator("[data-testid=artifact-baseline]")
        assert warning.is_visible()
        assert "50.0" in warning.inner_text() and "61.5" in warning.inner_text() and "always answering C" in warning.inner_text()
        page.goto(f"/artifacts/{good}")
        page.wait_for_selector("#artifact-app[data-state=ready]", timeout=20000)
        assert not page.locator("[data-testid=artifact-baseline]").is_visible()
        page.goto("/artifacts")
        page.wait_for_selector(f"tr[data-artifact='{worse}']", timeout=20000)
        assert page.locator(f"tr[data-artifact='{worse}'] [data-testid=below-baseline]").count() == 1
        assert page.locator(f"tr[data-artifact='{good}'] [data-testid=below-baseline]").count() == 0
        assert not errors
