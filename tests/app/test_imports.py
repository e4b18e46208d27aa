"""Import uploads in other formats than the native store (image folders, video), and how frame images are served."""

from __future__ import annotations

import io
import zipfile

import numpy as np
from PIL import Image

from app.services.projects import create_project
from tests.support.app import client_for


def _png(value: int) -> bytes:
    img = np.full((24, 24, 3), value, np.uint8)
    img[value % 24] = 255
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    return buf.getvalue()


def test_upload_image_folders_and_video(app, db, tokens, tmp_path) -> None:
    from policy.episodes.video import write_video

    create_project(db, "mixed")
    res = client_for(app, tokens["researcher"])
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:  # a folder of episode folders of images
        for ep in range(2):
            for t in range(12):
                zf.writestr(f"runs/ep{ep}/{t}.png", _png(ep * 100 + t * 5))
    r = res.post("/api/projects/mixed/imports", files={"file": ("runs.zip", buf.getvalue())},
                 data={"every": "4", "adaptive": "false"})
    assert r.status_code == 201, r.text
    assert r.json()["source_format"] == "image-folder" and r.json()["episodes"] == 2
    assert r.json()["frames"] == 8  # steps 0, 4, 8 and the last of each episode
    video = tmp_path / "clip.mp4"
    write_video(video, [np.full((32, 32, 3), 10 * t, np.uint8) for t in range(20)], fps=10)
    r = res.post("/api/projects/mixed/imports", files={"file": ("clip.mp4", video.read_bytes())},
                 data={"every": "5", "adaptive": "false"})
    assert r.status_code == 201, r.text
    assert r.json()["source_format"] == "video" and r.json()["episodes"] == 1
    episodes = res.get("/api/projects/mixed/episodes").json()
    assert [e["position"] for e in episodes] == [0, 1, 2]
    assert [e["name"] for e in episodes] == ["runs/ep0000", "runs/ep0001", "clip.mp4/ep0000"]
    # Frames without an oracle have no phase; the queue serves them all the same.
    first = client_for(app, tokens["a1"]).get("/api/projects/mixed/next").json()
    assert first["episode"]["name"] == "runs/ep0000" and first["index"] == 0


def test_images_by_id_with_caching_headers(app, db, settings, toy_project, tokens) -> None:
    a1 = client_for(app, tokens["a1"])
    frame = a1.get("/api/projects/toy/next").json()
    r = a1.get(frame["image_url"])
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    assert "immutable" in r.headers["cache-control"] and r.headers["etag"].strip('"') in {
        p.stem for p in settings.frames_dir.rglob("*.png")
    }
    assert np.asarray(Image.open(io.BytesIO(r.content))).shape == (32, 32, 3)
    again = a1.get(frame["image_url"], headers={"If-None-Match": r.headers["etag"]})
    assert again.status_code == 304 and again.content == b""
    assert a1.get("/api/frames/424242/image").status_code == 404
    # Identical pictures are stored once.
    from app.services.imports import import_path

    before = len(list(settings.frames_dir.rglob("*.png")))
    from tests.support.app import write_toy_store

    import_path(db, settings, "toy", write_toy_store(settings.data_dir / "again"), every=5, adaptive=False)
    assert len(list(settings.frames_dir.rglob("*.png"))) == before
    names = [e["name"] for e in a1.get("/api/projects/toy/episodes").json()]
    assert names == ["toy-store/ep0000", "toy-store/ep0001", "again/ep0000", "again/ep0001"]


def test_upload_with_create_makes_the_project_in_the_same_transaction(app, db, settings, tokens, toy_store) -> None:
    from tests.support.uploads import stored_state, zip_folder, zip_members

    res = client_for(app, tokens["researcher"])

    def upload(name: str, data: bytes, project: str, client=res):  # type: ignore[no-untyped-def]
        return client.post(f"/api/projects/{project}/imports", files={"file": (name, io.BytesIO(data))},
                           data={"every": "5", "adaptive": "false", "create": "true"})

    before = stored_state(db, settings)
    # Bad uploads for a new name: the error, and neither the project nor anything of the upload stays.
    for name, data, status in (("notes.txt", b"hello", 415), ("broken.zip", b"PK\x03\x04 nope", 400),
                               ("nothing.zip", zip_members({"readme.md": b"no data here"}), 422)):
        r = upload(name, data, "fresh")
        assert r.status_code == status, (name, r.text)
        assert res.get("/api/projects/fresh").status_code == 404, name
        assert stored_state(db, settings) == before, name
    # Annotators may not import, whether or not the project would be new.
    r = upload("toy.zip", zip_folder(toy_store), "fresh", client=client_for(app, tokens["a1"]))
    assert r.status_code == 403 and res.get("/api/projects/fresh").status_code == 404
    # A good upload creates the project with the paper's label set and k = 3, then imports into it.
    r = upload("toy.zip", zip_folder(toy_store), "fresh")
    assert r.status_code == 201, r.text
    assert (r.json()["project"], r.json()["episodes"], r.json()["frames"]) == ("fresh", 2, 18)
    project = res.get("/api/projects/fresh").json()
    assert [x["letter"] for x in project["labels"]] == list("INGSCE") and project["k"] == 3
    assert project["counts"]["frames"] == 18
    # create=true on an existing project imports into it; without create an unknown name stays 404.
    assert upload("toy.zip", zip_folder(toy_store), "fresh").status_code == 201
    assert len(res.get("/api/projects/fresh/imports").json()) == 2
    r = res.post("/api/projects/other/imports", files={"file": ("toy.zip", io.BytesIO(zip_folder(toy_store)))})
    assert r.status_code == 404
    assert upload("toy.zip", b"x", "Bad Name").status_code == 404  # not a project name


def test_an_import_refreshes_the_planner_statistics(db, settings, toy_project, backend) -> None:
    """PostgreSQL plans the queue's queries from statistics; without them a new project's `next` scans every
    frame per candidate (Database.refresh_statistics). SQLite needs none."""
    from sqlalchemy import text

    from app.services.imports import IMPORTED_TABLES, import_path
    from tests.support.app import write_toy_store

    if backend == "sqlite":
        return
    query = ("SELECT relname, coalesce(last_analyze, last_autoanalyze) IS NOT NULL FROM pg_stat_user_tables "
             "WHERE relname IN ('episode', 'frame', 'frame_slot', 'consensus')")
    with db.write() as session:  # forget what earlier tests' imports left in the statistics views
        session.execute(text("SELECT pg_stat_reset_single_table_counters(relid) FROM pg_stat_user_tables "
                             "WHERE relname IN ('episode', 'frame', 'frame_slot', 'consensus')"))
    with db.read() as session:
        assert not any(dict(session.execute(text(query)).all()).values())
    import_path(db, settings, "toy", write_toy_store(settings.data_dir / "again"), every=5, adaptive=False)
    with db.read() as session:
        assert dict(session.execute(text(query)).all()) == {table: True for table in IMPORTED_TABLES}
