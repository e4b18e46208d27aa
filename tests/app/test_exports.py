"""Snapshots and exports: every format through the API and the CLI, the split, hashes, load_snapshot."""

from __future__ import annotations

import csv
import io
import json
import zipfile

import numpy as np
import pyarrow.parquet as pq
from typer.testing import CliRunner

from app.services import snapshots, votes
from app.services.users import user_for_token
from tests.support.app import client_for


def _label_all(db, tokens) -> None:  # type: ignore[no-untyped-def]
    from sqlmodel import select

    from app.models import Frame

    ids = [user_for_token(db, tokens[n]).id for n in ("a1", "a2", "a3")]
    with db.read() as s:
        frames = s.exec(select(Frame).order_by(Frame.seq)).all()
    for f in frames:
        for j, uid in enumerate(ids):
            # the last frame of each episode ends in a tie (review), the rest resolve by (near-)unanimity
            label = f.phase if not (f.index == 39 and j) else "IN"[j - 1]
            votes.cast_vote(db, uid, f.id, label)


def test_exports_every_format_share_one_snapshot(app, db, toy_project, tokens) -> None:
    _label_all(db, tokens)
    res = client_for(app, tokens["researcher"])
    assert client_for(app, tokens["a1"]).get("/api/projects/toy/export?format=csv").status_code == 403
    assert res.get("/api/projects/toy/export?format=xml").status_code == 422
    got = {}
    for fmt in ("jsonl", "csv", "parquet", "imagefolder"):
        r = res.get(f"/api/projects/toy/export?format={fmt}")
        assert r.status_code == 200, r.text
        got[fmt] = r
    snap_ids = {r.headers["x-dasip-snapshot"] for r in got.values()}
    assert len(snap_ids) == 1  # unchanged labels: one snapshot
    rows = [json.loads(line) for line in got["jsonl"].text.splitlines()]
    assert len(rows) == 16  # 18 frames, the two ties are in review and not exported
    r0 = rows[0]
    assert r0["snapshot_id"] in snap_ids and len(r0["snapshot_hash"]) == 64
    assert {"frame_id", "episode", "index", "split", "label", "method", "n_votes", "agreement", "votes",
            "image_hash", "oracle_phase", "soft_I", "soft_E"} <= set(r0)
    assert r0["votes"][0]["user"] in {"a1", "a2", "a3"} and r0["votes"][0]["simulated"] is False
    assert abs(sum(r0[f"soft_{x}"] for x in "INGSCE") - 1) < 1e-9
    # One split per episode, and the splits are named train/val/test.
    by_episode: dict[str, set] = {}
    for row in rows:
        by_episode.setdefault(row["episode"], set()).add(row["split"])
    assert all(len(s) == 1 for s in by_episode.values()) and set().union(*by_episode.values()) <= {"train", "val", "test"}
    table = list(csv.DictReader(io.StringIO(got["csv"].text)))
    assert [int(t["frame_id"]) for t in table] == [r["frame_id"] for r in rows]
    assert json.loads(table[0]["votes"]) == r0["votes"]
    pt = pq.read_table(io.BytesIO(got["parquet"].content)).to_pylist()
    assert [p["frame_id"] for p in pt] == [r["frame_id"] for r in rows] and pt[0]["votes"] == r0["votes"]
    zf = zipfile.ZipFile(io.BytesIO(got["imagefolder"].content))
    meta = [json.loads(x) for x in zf.read("metadata.jsonl").decode().splitlines()]
    assert len(meta) == 16
    name = meta[0]["file_name"]
    assert name.startswith(f"{meta[0]['split']}/{meta[0]['label']}/") and name in zf.namelist()
    # A changed label makes a new snapshot with another hash.
    votes.undo_vote(db, user_for_token(db, tokens["a1"]).id, rows[0]["frame_id"])
    votes.cast_vote(db, user_for_token(db, tokens["a1"]).id, rows[0]["frame_id"], "E")
    r = res.get("/api/projects/toy/export?format=jsonl")
    assert r.headers["x-dasip-snapshot"] not in snap_ids
    assert r.headers["x-dasip-snapshot-hash"] != r0["snapshot_hash"]


def test_snapshot_service_and_api(app, db, settings, toy_project, tokens) -> None:
    res = client_for(app, tokens["researcher"])
    assert res.post("/api/projects/toy/snapshots").status_code == 422  # nothing resolved yet
    _label_all(db, tokens)
    created = res.post("/api/projects/toy/snapshots")
    assert created.status_code == 201
    info = created.json()
    again = snapshots.create_snapshot("toy", db)
    assert again.id == info["id"] and again.content_hash == info["content_hash"]
    assert info["n_frames"] == 16 and sum(info["counts"].values()) == 16 and sum(info["splits"].values()) == 16
    assert info["classes"] == list("INGSCE")
    assert info["env"] == "toy"  # every episode of the snapshot is of one task
    assert [s["id"] for s in res.get("/api/projects/toy/snapshots").json()] == [info["id"]]
    assert res.get(f"/api/projects/toy/snapshots/{info['id']}").json()["content_hash"] == info["content_hash"]
    assert res.get("/api/projects/toy/snapshots/snap-0123456789abcdef").status_code == 404
    data = snapshots.load_snapshot(info["id"], db, settings)
    assert len(data.rows) == len(data.images) == 16
    x = data.images.as_array()
    assert x.shape == (16, 32, 32, 3) and x.dtype == np.uint8
    assert data.soft_matrix().shape == (16, 6)
    assert sorted(data.split_indices("train") + data.split_indices("val") + data.split_indices("test")) == list(range(16))
    # The hash covers content, not ids or time: recomputing it from the rows gives the same value.
    assert snapshots.content_hash(data.rows, data.info.classes) == info["content_hash"]
    # Later votes do not change a snapshot.
    votes.undo_vote(db, user_for_token(db, tokens["a1"]).id, data.rows[0].frame_id)
    assert snapshots.load_snapshot(info["id"], db, settings).rows == data.rows


def test_split_is_episode_level_and_deterministic() -> None:
    names = [f"d/ep{i:04d}" for i in range(50)]
    a = snapshots.assign_splits("p", names)
    assert a == snapshots.assign_splits("p", list(reversed(names)))
    counts = {s: sum(1 for v in a.values() if v == s) for s in ("train", "val", "test")}
    assert counts == {"train": 40, "val": 5, "test": 5}
    assert snapshots.assign_splits("p", names[:2]) == {n: "train" for n in names[:2]}
    assert set(snapshots.assign_splits("p", names[:3]).values()) == {"train", "val", "test"}


def test_cli_import_and_export(settings, db, tokens, toy_store, tmp_path, monkeypatch) -> None:
    from app.cli import commands_labels  # noqa: F401
    from app.cli.groups import root
    from app.core.config import reset_settings_cache

    monkeypatch.setenv("DASIP_DATA_DIR", str(settings.data_dir))
    monkeypatch.setenv("DASIP_DATABASE_URL", settings.database_url)
    reset_settings_cache()
    try:
        runner = CliRunner()
        r = runner.invoke(root, ["import", str(toy_store), "--project", "cli-proj", "--every", "10", "--no-adaptive"])
        assert r.exit_code == 0, r.output
        assert "2 episodes, 10 frames" in r.output  # steps 0, 10, 20, 30 and the last
        r = runner.invoke(root, ["import", str(tmp_path / "missing"), "--project", "cli-proj"])
        assert r.exit_code != 0
        r = runner.invoke(root, ["import", str(toy_store), "--project", "Bad Name"])
        assert r.exit_code != 0
        from app.services.simulate import simulate_annotators

        simulate_annotators(db, "cli-proj", users=3, accuracy=1.0, seed=1)
        out = tmp_path / "labels.parquet"
        r = runner.invoke(root, ["export", "labels", "--project", "cli-proj", "--format", "parquet", "--out", str(out)])
        assert r.exit_code == 0, r.output
        assert pq.read_table(out).num_rows == 10 and "snapshot snap-" in r.output
        folder = tmp_path / "imgs"
        r = runner.invoke(root, ["export", "labels", "--project", "cli-proj", "--format", "imagefolder", "--out", str(folder)])
        assert r.exit_code == 0, r.output
        assert (folder / "metadata.jsonl").is_file() and len(list(folder.rglob("*.png"))) == 10
        r = runner.invoke(root, ["export", "labels", "--project", "cli-proj", "--format", "imagefolder", "--out", str(folder)])
        assert r.exit_code != 0  # never over an existing folder
        assert not [p for p in tmp_path.iterdir() if ".tmp-" in p.name]  # no half-written output left
        r = runner.invoke(root, ["export", "labels", "--project", "cli-proj", "--format", "xls", "--out", str(out)])
        assert r.exit_code != 0
    finally:
        reset_settings_cache()
