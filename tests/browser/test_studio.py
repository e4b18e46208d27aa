"""The labelling studio in a real browser (Debian's Chromium through Playwright) against a live server."""

from __future__ import annotations

import httpx
import pytest

from tests.support.browser import PASSWORD, Live

pytestmark = pytest.mark.browser


def api(page, path: str) -> dict:  # type: ignore[no-untyped-def]
    """GET through the page's own cookies (what the browser's session sees)."""
    response = page.request.get(path)
    assert response.ok, f"GET {path}: {response.status} {response.text()}"
    return response.json()


def current_frame(page) -> str:  # type: ignore[no-untyped-def]
    page.wait_for_selector('#label-app[data-state="frame"]')
    return page.get_attribute("#frame-img", "data-frame-id")


def press_and_wait_new_frame(page, key: str) -> str:  # type: ignore[no-untyped-def]
    old = current_frame(page)
    page.keyboard.press(key)
    page.wait_for_function(
        """old => document.getElementById('label-app').dataset.state !== 'frame'
                 || document.getElementById('frame-img').dataset.frameId !== old""",
        arg=old,
    )
    return old


PAGES = ["/projects", "/projects/pusht", "/projects/pusht/label", "/projects/pusht/timeline", "/projects/pusht/agreement",
         "/projects/pusht/review", "/review", "/agreement", "/import", "/users", "/tokens"]


@pytest.mark.parametrize("path", PAGES)
def test_every_page_redirects_to_login_without_a_session(live: Live, path: str) -> None:
    response = httpx.get(live.base_url + path, headers={"Accept": "text/html"}, follow_redirects=False)
    assert response.status_code == 303
    assert response.headers["location"] == f"/login?next={path}"


def test_logged_out_page_redirects_to_login_then_back(new_page, live: Live) -> None:
    page = new_page()
    page.goto(f"/projects/{live.project}/label")
    assert "/login?next=" in page.url
    assert page.is_visible("#login-form")
    page.fill("#username", "ann")
    page.fill("#password", "wrong password")
    page.click("#login-form button[type=submit]")
    page.wait_for_selector("#login-error:not([hidden])")
    assert "/login" in page.url
    page.fill("#password", PASSWORD)
    page.click("#login-form button[type=submit]")
    page.wait_for_url(f"**/projects/{live.project}/label")
    current_frame(page)
    assert page.js_errors == []


def test_label_five_frames_with_keys_undo_and_skip(new_page, live: Live, output_dir) -> None:
    page = new_page("ann")
    page.goto(f"/projects/{live.project}/label")
    current_frame(page)
    page.evaluate("window.__sameDocument = true")  # survives only if no vote reloads the page
    before = api(page, f"/api/projects/{live.project}/progress")

    requests: list[str] = []
    page.on("request", lambda r: requests.append(f"{r.method} {r.url}") if "/api/" in r.url else None)
    letters = ["i", "n", "n", "c", "e"]
    voted = [press_and_wait_new_frame(page, key) for key in letters]
    assert len(set(voted)) == 5, "each key press labels a different frame"
    # One round trip a vote: the vote's answer carries the next frame, so the page never asks GET next.
    votes_sent = [r for r in requests if r.startswith("PUT ")]
    assert len(votes_sent) == 5 and all(r.endswith("/vote?next=1") for r in votes_sent), requests
    assert not [r for r in requests if r.startswith("GET ") and r.endswith("/next")], requests
    for frame_id, letter in zip(voted, letters, strict=True):
        assert api(page, f"/api/frames/{frame_id}")["my_vote"] == letter.upper()
    progress = api(page, f"/api/projects/{live.project}/progress")
    assert progress["done"] == before["done"] + 5
    page.wait_for_function("() => document.getElementById('done-today').textContent.trim() === '5'")
    # The episode timeline shows this annotator's own earlier labels.
    assert page.locator("#tl-track .cell[style*='background']").count() >= 5
    page.screenshot(path=str(output_dir / "labelling.png"))

    # Backspace undoes the last vote and shows that frame again.
    page.keyboard.press("Backspace")
    page.wait_for_function("id => document.getElementById('frame-img').dataset.frameId === id", arg=voted[-1])
    assert api(page, f"/api/frames/{voted[-1]}")["my_vote"] is None
    assert api(page, f"/api/projects/{live.project}/progress")["done"] == before["done"] + 4
    press_and_wait_new_frame(page, "g")
    assert api(page, f"/api/frames/{voted[-1]}")["my_vote"] == "G"

    # Space skips: the frame is remembered as skipped and another one appears.
    skipped = press_and_wait_new_frame(page, " ")
    assert api(page, f"/api/projects/{live.project}/progress")["skipped"] == before["skipped"] + 1
    assert api(page, f"/api/frames/{skipped}")["my_vote"] is None
    assert current_frame(page) != skipped

    # "u" answers unsure (its own answer, not a label).
    unsure = press_and_wait_new_frame(page, "u")
    assert api(page, f"/api/frames/{unsure}")["my_vote"] == "unsure"
    assert page.evaluate("window.__sameDocument === true")
    assert page.js_errors == []


def test_label_buttons_work_by_click_and_done_state(new_page, live: Live) -> None:
    page = new_page("bob")
    page.goto(f"/projects/{live.tiny}/label")
    current_frame(page)
    for _ in range(20):
        if page.get_attribute("#label-app", "data-state") == "done":
            break
        old = current_frame(page)
        page.click('.label-btn[data-label="I"]')
        page.wait_for_function(
            "old => document.getElementById('label-app').dataset.state === 'done'"
            " || document.getElementById('frame-img').dataset.frameId !== old",
            arg=old,
        )
    page.wait_for_selector('[data-testid="done"]:not([hidden])')
    assert page.request.get(f"/api/projects/{live.tiny}/next").status == 204
    assert api(page, f"/api/projects/{live.tiny}/progress")["remaining"] == 0
    assert page.js_errors == []


def test_timeline_mode_votes_every_sampled_frame_of_each_segment(new_page, live: Live) -> None:
    episode = live.episodes[0]
    page = new_page("cleo")
    page.goto(f"/projects/{live.project}/timeline?episode={episode}")
    page.wait_for_selector('#tm-app[data-state="ready"]')
    frames = api(page, f"/api/episodes/{episode}")["frames"]
    n = len(frames)
    assert n >= 8
    # I from the first frame, N from the 3rd, C from the 6th, E on the last two.
    for key in ["Home", "i", "ArrowRight", "ArrowRight", "n", "ArrowRight", "ArrowRight", "ArrowRight", "c", "End",
                "ArrowLeft", "e"]:
        page.keyboard.press(key)
    assert page.locator("#segments .segment").count() == 4
    page.keyboard.press("Enter")
    page.wait_for_selector("#submit-result:not([hidden])")
    assert "Saved" in page.inner_text("#submit-result")

    after = api(page, f"/api/episodes/{episode}")["frames"]
    expected = ["I"] * 2 + ["N"] * 3 + ["C"] * (n - 7) + ["E"] * 2
    assert [f["my_vote"] for f in after] == expected
    # What timeline mode saves, for an annotator: the project's votes per minute in timeline mode, and their own.
    page.wait_for_selector('[data-testid="rate-mine"]:not([hidden])')
    rates = api(page, f"/api/projects/{live.project}")["votes_per_minute"]
    assert rates["timeline"] is not None
    assert page.inner_text("#rate-timeline") == str(round(rates["timeline"]))
    assert "timeline mode" in page.inner_text("#rate-mine")
    # Removing a boundary merges two segments (nothing is saved until Enter).
    page.keyboard.press("Home")
    page.keyboard.press("ArrowRight")
    page.keyboard.press("ArrowRight")
    page.keyboard.press("x")
    assert page.locator("#segments .segment").count() == 3
    assert page.js_errors == []


def test_agreement_page(new_page, live: Live) -> None:
    page = new_page("rita")
    page.goto(f"/projects/{live.project}/agreement")
    page.wait_for_selector('#agreement-app[data-state="ready"]')
    kappa = float(page.inner_text("#m-kappa"))
    alpha = float(page.inner_text("#m-alpha"))
    assert -1.0 <= kappa <= 1.0 and -1.0 <= alpha <= 1.0
    # The heat map shows the N vs C confusion the fixture's third simulated annotator makes.
    cell = page.locator('#confusion td[data-a="N"][data-b="C"]')
    assert int(cell.inner_text()) > 0
    assert "boundary" in (cell.get_attribute("class") or "")
    assert page.locator("#per-label tbody tr").count() == 6
    sim = page.locator('#annotators tr[data-user="sim-a"]')
    assert "simulated" in sim.inner_text()
    # Phase grammar: the third episode goes C -> N; its link opens that episode's timeline.
    flagged = page.locator(f'#grammar tr[data-episode="{live.episodes[2]}"]')
    assert flagged.count() == 1
    flagged.locator("a").click()
    page.wait_for_url(f"**/projects/{live.project}/timeline?episode={live.episodes[2]}")
    page.wait_for_selector('#tm-app[data-state="ready"]')
    assert page.js_errors == []


def test_project_page_exports_a_file(new_page, live: Live) -> None:
    page = new_page("rita")
    page.goto(f"/projects/{live.project}")
    page.wait_for_selector('#project-app[data-state="ready"]')
    counts = api(page, f"/api/projects/{live.project}")["counts"]
    complete = counts["resolved"] + counts["review"]
    assert page.inner_text("#s-complete") == f"{complete} / {counts['frames']}"
    with page.expect_download() as info:
        page.click('[data-export="csv"]')
    download = info.value
    assert download.suggested_filename.endswith(".csv")
    with open(download.path(), encoding="utf-8") as f:
        header = f.readline().strip().split(",")
        rows = sum(1 for _ in f)
    assert {"snapshot_id", "frame_id", "episode", "index", "split", "label"} <= set(header)
    assert rows == counts["resolved"]  # one row per frame with a consensus label
    assert page.js_errors == []


def test_review_adjudication(new_page, live: Live) -> None:
    page = new_page("rita")
    page.goto(f"/projects/{live.project}/review")
    page.wait_for_selector('#review-app[data-state="frame"]')
    frame_id = int(page.get_attribute("#frame-img", "data-frame-id"))
    assert frame_id in live.review_frames
    assert page.locator("#r-votes .vote").count() == 3
    page.keyboard.press("c")
    page.wait_for_function("() => document.getElementById('r-done').textContent === '1'")
    consensus = api(page, f"/api/frames/{frame_id}")["consensus"]
    assert consensus["label"] == "C"
    assert consensus["method"] == "adjudicated"
    assert page.js_errors == []


def test_annotator_gets_the_403_page_on_researcher_pages(new_page, live: Live) -> None:
    page = new_page("ann")
    for path in (f"/projects/{live.project}/agreement", f"/projects/{live.project}/review", "/import", "/users"):
        response = page.goto(path)
        assert response is not None and response.status == 403, path
        assert page.is_visible('[data-testid="error-page"]')
        assert "Not allowed" in page.inner_text("h1")
    page.goto("/projects")
    assert page.locator("nav a", has_text="Agreement").count() == 0
    for path in ("/projects/no-such-project/label", "/projects/no-such-project/timeline?episode=x", "/nope",
                 f"/projects/{live.project}/a/b/c"):
        response = page.goto(path)
        assert response is not None and response.status == 404, path
        assert page.is_visible('[data-testid="error-page"]')
        assert "Not found" in page.inner_text("h1")
    assert page.inner_text(".user-name") == "ann"  # an unmatched path still shows the studio's layout
    assert page.request.get("/api/nope", headers={"Accept": "text/html"}).json() == {"detail": "not found"}


def test_expired_session_sends_the_labeller_to_login(new_page, live: Live) -> None:
    page = new_page("bob")
    page.goto(f"/projects/{live.project}/label")
    current_frame(page)
    csrf = page.get_attribute('meta[name="csrf-token"]', "content")
    assert page.request.post("/api/auth/logout", headers={"X-CSRF-Token": csrf}).ok  # the session ends server-side
    page.keyboard.press("i")
    page.wait_for_url("**/login?next=*expired=1")
    assert page.is_visible('[data-testid="expired"]')
    # Logging in again goes back to the labelling page.
    page.fill("#username", "bob")
    page.fill("#password", PASSWORD)
    page.click("#login-form button[type=submit]")
    page.wait_for_url(f"**/projects/{live.project}/label")


def test_a_stale_csrf_token_is_refreshed_once(new_page, live: Live) -> None:
    page = new_page("dave")
    page.goto(f"/projects/{live.project}/label")
    current_frame(page)
    page.evaluate("document.querySelector('meta[name=csrf-token]').setAttribute('content', 'stale')")
    voted = press_and_wait_new_frame(page, "n")
    assert api(page, f"/api/frames/{voted}")["my_vote"] == "N"
    assert page.get_attribute('meta[name="csrf-token"]', "content") != "stale"


def test_tokens_page_shows_a_token_once_and_revokes_it(new_page, live: Live) -> None:
    page = new_page("bob")
    page.goto("/tokens")
    page.fill("#token-name", "browser test script")
    page.click("#token-form button[type=submit]")
    page.wait_for_selector('[data-testid="token-shown"]:not([hidden])')
    token = page.inner_text("#token-value").strip()
    bearer = {"Authorization": f"Bearer {token}"}
    assert httpx.get(live.base_url + "/api/projects", headers=bearer).status_code == 200
    row = page.locator("#tokens-table tbody tr", has_text="browser test script")
    page.once("dialog", lambda dialog: dialog.accept())
    row.locator("button", has_text="Revoke").click()
    page.wait_for_selector('#tokens-table tr:has-text("browser test script") .badge.bad')
    assert httpx.get(live.base_url + "/api/projects", headers=bearer).status_code == 401
    page.reload()
    assert token not in page.content()

    page.click('[data-testid="user-menu"]')
    page.click("[data-logout]")
    page.wait_for_url("**/login")
    page.goto("/tokens")
    assert "/login?next=/tokens" in page.url


def test_a_password_change_revokes_the_api_tokens_only_when_ticked(new_page, live: Live) -> None:
    from app.core.db import get_database
    from app.services import users

    db = get_database(live.settings)
    uid = users.create_user(db, "pat", "annotator", PASSWORD).id
    token = users.create_token(db, uid, "pat's script")[0]
    bearer = {"Authorization": f"Bearer {token}"}
    page = new_page("pat")
    page.goto("/tokens")
    page.wait_for_function("() => document.getElementById('active-tokens').textContent.startsWith('1 active token')")

    def change(old: str, new: str, said: str) -> None:
        page.fill("#old-password", old)
        page.fill("#new-password", new)
        page.click("#password-form button[type=submit]")
        page.wait_for_selector(f'#toasts .toast.ok:has-text("{said}")')

    change(PASSWORD, "pat-password-2", "Your 1 API token(s) still work.")
    assert httpx.get(live.base_url + "/api/auth/me", headers=bearer).status_code == 200
    page.check('[data-testid="revoke-tokens"]')
    change("pat-password-2", "pat-password-3", "1 API token(s) revoked.")
    assert httpx.get(live.base_url + "/api/auth/me", headers=bearer).status_code == 401
    page.wait_for_selector('#tokens-table tr:has-text("pat\'s script") .badge.bad')
    assert page.locator("#active-tokens").inner_text().startswith("0 active tokens")
    page.reload()
    assert page.url.endswith("/tokens")  # this session goes on


def test_admin_adds_a_user_who_can_log_in(new_page, live: Live) -> None:
    page = new_page("admin")
    page.goto("/users")
    page.fill("#new-name", "dana")
    page.select_option("#new-role", "researcher")
    page.fill("#new-password", "dana-password-1")
    page.click("#add-form button[type=submit]")
    page.wait_for_selector('#users-table tr[data-user="dana"]')
    assert page.locator('#users-table tr[data-user="sim-a"] .badge.sim').count() == 1

    other = new_page()
    other.goto("/login")
    other.fill("#username", "dana")
    other.fill("#password", "dana-password-1")
    other.click("#login-form button[type=submit]")
    other.wait_for_url("**/projects")
    assert "researcher" in (other.text_content(".user-menu .role-badge") or "")
    other.goto("/login")  # a logged-in user visiting /login goes on to the projects
    assert other.url.endswith("/projects")

    # Role change and deactivation (confirmed in a dialog) end with dana unable to log in.
    row = page.locator('#users-table tr[data-user="dana"]')
    row.locator("select").select_option("annotator")
    page.wait_for_function("() => document.querySelector('#users-table tr[data-user=\"dana\"] select').value === 'annotator'")
    page.once("dialog", lambda dialog: dialog.accept())
    row.locator("button", has_text="Deactivate").click()
    page.wait_for_selector('#users-table tr[data-user="dana"] .badge.bad')
    assert page.request.get("/api/users").json()[[u["name"] for u in page.request.get("/api/users").json()].index("dana")]["role"] == "annotator"
    other.reload()
    assert "/login" in other.url  # deactivation ended dana's session


def test_import_page_uploads_a_dataset_and_shows_api_errors(new_page, live: Live, tmp_path) -> None:
    page = new_page("rita")  # a researcher, not an admin: the import creates the project
    page.goto("/import")
    bad = tmp_path / "notes.txt"
    bad.write_text("not a dataset")
    # A bad first file for a new name: the API's error, and no empty project left behind.
    page.select_option("#project-select", "__new__")
    page.fill("#new-name", "uploaded")
    page.set_input_files("#file-input", str(bad))
    page.click("#import-submit")
    page.wait_for_selector("#import-error:not([hidden])")
    assert "notes.txt" in page.inner_text("#import-error")
    assert page.request.get("/api/projects/uploaded").status == 404
    page.locator("#file-list .file", has_text="notes.txt").locator("button", has_text="remove").click()

    page.set_input_files("#file-input", str(live.upload_zip))
    assert page.locator("#file-list .file").count() == 1
    page.click("#import-submit")
    page.wait_for_selector("#import-result:not([hidden])", timeout=30_000)
    assert "1 episodes" in page.inner_text("#import-result")
    assert len(api(page, "/api/projects/uploaded/imports")) == 1
    assert [x["letter"] for x in api(page, "/api/projects/uploaded")["labels"]] == list("INGSCE")

    page.set_input_files("#file-input", str(bad))
    page.click("#import-submit")
    page.wait_for_selector("#import-error:not([hidden])")
    assert "notes.txt" in page.inner_text("#import-error")
    assert len(api(page, "/api/projects/uploaded/imports")) == 1  # nothing stored
    assert page.js_errors == []


def test_a_background_import_is_a_job_the_page_follows(new_page, live: Live) -> None:
    from app.jobs.worker import Worker

    page = new_page("rita")
    page.goto("/import")
    page.select_option("#project-select", "__new__")
    page.fill("#new-name", "in-background")
    page.set_input_files("#file-input", str(live.upload_zip))
    assert not page.is_checked("#background")  # a small file is imported in the request unless asked
    page.check("#background")
    page.click("#import-submit")
    # No worker yet: the upload was checked and saved, and the page follows the queued job.
    page.wait_for_selector("#import-status a[href^='/jobs/']")
    assert "queued" in page.inner_text("#import-status")
    assert page.request.get("/api/projects/in-background").status == 404  # made by the import, not before
    worker = Worker(live.settings, ["cpu"]).start()
    try:
        page.wait_for_selector("#import-result:not([hidden])", timeout=60_000)
    finally:
        worker.stop()
    assert "1 episodes" in page.inner_text("#import-result") and "job #" in page.inner_text("#import-result")
    assert len(api(page, "/api/projects/in-background/imports")) == 1
    job = page.request.get(page.locator("#import-result a[href^='/jobs/']").get_attribute("href").replace(
        "/jobs/", "/api/jobs/")).json()
    assert job["kind"] == "import" and job["status"] == "succeeded" and job["result"]["episodes"] == 1
    page.goto("/jobs")  # started by the Import page, so the new-job form does not offer the kind
    page.wait_for_selector("#job-kind option", state="attached")
    assert "import" not in [o.get_attribute("value") for o in page.locator("#job-kind option").all()]
    assert page.js_errors == []
