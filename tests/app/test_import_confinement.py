"""Uploads cannot make the server import other files it can read (policy/episodes/confine.py through the API).

Each upload below points at a file outside itself (here a copy of good data beside the data dir, standing in for
any file the server may read). It is refused with a 4xx that names the offending entry, and nothing stays: no
dataset, episode or frame, no project although create=true, no file under the data dir.
"""

from __future__ import annotations

import io
import json
import shutil
import zipfile
from pathlib import Path

import h5py
import numpy as np
import pytest

from app.core.config import Settings
from tests.support.app import client_for
from tests.support.episodes import frames, write_lerobot, write_robomimic
from tests.support.uploads import stored_state, zip_folder

# An upload's zip is unpacked to DATA/uploads/up-<token>/unpacked/<folder>: five levels below the data dir's parent.
UP_TO_TMP = "../../../../../"


def _files(settings: Settings) -> list[str]:
    """Every file under the data dir but the databases (whose journal files come and go)."""
    return sorted(
        str(p.relative_to(settings.data_dir)) for p in settings.data_dir.rglob("*")
        if p.is_file() and ".db" not in p.name
    )


def _upload(client, name: str, data: bytes, project: str = "fresh"):  # type: ignore[no-untyped-def]
    return client.post(f"/api/projects/{project}/imports", files={"file": (name, io.BytesIO(data))},
                       data={"every": "2", "adaptive": "false", "create": "true"})


def _refused(client, db, settings: Settings, name: str, data: bytes, status: int, *needles: str) -> str:  # type: ignore[no-untyped-def]
    before, files = stored_state(db, settings), _files(settings)
    r = _upload(client, name, data)
    assert r.status_code == status, (name, r.status_code, r.text)
    detail = r.json()["detail"]
    for needle in needles:
        assert needle in detail, (needle, detail)
    assert str(settings.data_dir) not in detail and "up-" not in detail  # the server's paths stay hidden
    assert client.get("/api/projects/fresh").status_code == 404  # create=true made no project
    assert stored_state(db, settings) == before and _files(settings) == files
    return detail


def _secret_h5(tmp_path: Path) -> tuple[Path, Path]:
    secret = frames(6, 16, seed=42)
    raw = tmp_path / "secret.bin"
    secret.tofile(raw)
    other = tmp_path / "secret.h5"
    with h5py.File(other, "w") as f:
        f["obs/agentview_image"] = secret
    return raw, other


def _hdf5_bytes(path: Path, how: str, raw: Path, other: Path) -> bytes:
    with h5py.File(path, "w") as f:
        demo = f.create_group("data/demo_0")
        demo["actions"] = np.zeros((6, 2))
        if how == "external-storage":
            demo.create_dataset("obs/agentview_image", shape=(6, 16, 16, 3), dtype=np.uint8,
                                external=[(str(raw), 0, raw.stat().st_size)])
        else:
            demo["obs"] = h5py.ExternalLink(str(other), "/obs")
    return path.read_bytes()


@pytest.mark.parametrize(("how", "entry"), [("external-storage", "data/demo_0/obs/agentview_image"),
                                            ("external-link", "data/demo_0/obs")])
def test_hdf5_upload_reading_other_files_is_refused(app, db, settings, tokens, tmp_path, how, entry) -> None:
    res = client_for(app, tokens["researcher"])
    raw, other = _secret_h5(tmp_path)
    data = _hdf5_bytes(tmp_path / "evil.hdf5", how, raw, other)
    detail = _refused(res, db, settings, "lift.hdf5", data, 422, "lift.hdf5", entry, "only self-contained HDF5")
    assert detail.startswith("lift.hdf5: ")
    # a self-contained robomimic file still imports
    write_robomimic(tmp_path / "good.hdf5", {"demo_0": 6})
    r = _upload(res, "lift.hdf5", (tmp_path / "good.hdf5").read_bytes())
    assert r.status_code == 201 and r.json()["episodes"] == 1, r.text


def _lerobot_zip(tmp_path: Path, **info_changes: str) -> bytes:
    """A LeRobot folder zipped as lr/..., its meta/info.json changed; the data also lies at tmp_path/outside."""
    root = tmp_path / "lr"
    if not root.exists():
        write_lerobot(root, [4, 4, 4])
        shutil.copytree(root, tmp_path / "outside")
    work = tmp_path / "work" / "lr"
    shutil.rmtree(work.parent, ignore_errors=True)
    shutil.copytree(root, work)
    info = json.loads((work / "meta/info.json").read_text()) | info_changes
    (work / "meta/info.json").write_text(json.dumps(info))
    if "video_path" in info_changes:
        shutil.rmtree(work / "videos")
    if "data_path" in info_changes:
        shutil.rmtree(work / "data")
    return zip_folder(work)


def test_lerobot_upload_pointing_out_is_refused(app, db, settings, tokens, tmp_path) -> None:
    res = client_for(app, tokens["researcher"])
    absolute = f"{tmp_path}/outside/videos/{{video_key}}/chunk-{{chunk_index:03d}}/file-{{file_index:03d}}.mp4"
    _refused(res, db, settings, "lr.zip", _lerobot_zip(tmp_path, video_path=absolute), 422,
             "lr.zip/lr/meta/info.json", "video_path", "points outside the dataset folder")
    climbing = UP_TO_TMP + "outside/data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    _refused(res, db, settings, "lr.zip", _lerobot_zip(tmp_path, data_path=climbing), 422,
             "data_path", "../outside/data", "points outside the dataset folder")
    # a format field from the upload is never evaluated
    detail = _refused(res, db, settings, "lr.zip", _lerobot_zip(tmp_path, data_path="data/{chunk_index.__class__.__mro__}"),
                      422, "data_path", "field {chunk_index.__class__.__mro__}")
    assert "<class" not in detail
    # the same dataset without the changes imports
    r = _upload(res, "lr.zip", _lerobot_zip(tmp_path))
    assert r.status_code == 201 and r.json()["episodes"] == 3, r.text


def test_zip_with_a_link_member_is_refused(app, db, settings, tokens, tmp_path) -> None:
    res = client_for(app, tokens["researcher"])
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr("ep/0.png", b"x")
        link = zipfile.ZipInfo("ep/1.png")
        link.create_system = 3  # unix, so the mode bits below count
        link.external_attr = (0o120777 << 16)
        zf.writestr(link, str(tmp_path / "secret.png"))
    _refused(res, db, settings, "ep.zip", buf.getvalue(), 400, "symbolic link 'ep/1.png'")
    for name in ("../../x.png", "/abs/x.png", "ep/../../x.png"):
        _refused(res, db, settings, "ep.zip", _zip_of({name: b"x"}), 400, "unsafe path")


def _zip_of(members: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return buf.getvalue()


def test_error_messages_name_the_uploaded_file_once(app, db, settings, tokens) -> None:
    res = client_for(app, tokens["researcher"])
    noise = np.random.default_rng(0).integers(0, 256, 4000, dtype=np.uint8).tobytes()
    detail = _refused(res, db, settings, "corrupt.mp4", noise, 422, "corrupt.mp4: ")
    assert "corrupt.mp4.mp4" not in detail and "upload.mp4" not in detail
    detail = _refused(res, db, settings, "cut.hdf5", b"\x89HDF\r\n\x1a\n but truncated", 422, "cut.hdf5: ")
    assert "cut.hdf5.hdf5" not in detail


def test_cli_import_of_a_folder_with_a_link_out_is_refused(settings, db, tmp_path, monkeypatch, capsys) -> None:
    """`dasip import FOLDER` reads only inside FOLDER: a link to a file beside it is one error line, exit 2."""
    from tests.support.cli import run_main
    from tests.support.episodes import write_image_folder

    write_image_folder(tmp_path / "ep", frames(3, 16))
    write_image_folder(tmp_path / "private", frames(1, 16, seed=9), ["x.png"])
    (tmp_path / "ep/3.png").symlink_to(tmp_path / "private/x.png")
    monkeypatch.setenv("DASIP_DATA_DIR", str(settings.data_dir))
    monkeypatch.setenv("DASIP_DATABASE_URL", settings.database_url)
    before, files = stored_state(db, settings), _files(settings)
    code, err = run_main(monkeypatch, capsys, "import", str(tmp_path / "ep"), "--project", "cli-proj")
    errors = [line for line in err.splitlines() if line.startswith("error: ")]  # the others are progress lines
    assert code == 2 and len(errors) == 1 and "Traceback" not in err, err
    assert "'3.png' is a symbolic link to outside the dataset folder" in errors[0]
    assert stored_state(db, settings) == before and _files(settings) == files
