"""Importers read only inside the dataset they were given: each attack is a real file that points elsewhere.

Each dataset below would, without the checks of policy/episodes/confine.py, import data from a file outside its
folder (a secret the process can read); with them it is refused with an EpisodeFormatError naming the entry,
and nothing is written.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import h5py
import numpy as np
import pyarrow.parquet as pq
import pytest

from policy.episodes import EpisodeFormatError
from policy.episodes.confine import fill_template, inside
from policy.episodes.importers import import_to_store
from tests.support.episodes import (
    encode_mp4,
    frames,
    leftovers,
    write_dp_zarr,
    write_image_folder,
    write_lerobot,
    write_robomimic,
)

CAMERA = "observation.images.top"


def _refused(tmp_path: Path, source: Path, match: str) -> str:
    out = tmp_path / "out" / "ds"
    with pytest.raises(EpisodeFormatError, match=match) as err:
        import_to_store(source, out)
    assert not out.exists()
    if out.parent.exists():
        assert leftovers(out.parent) == []
    return str(err.value)


# -- robomimic HDF5 ------------------------------------------------------------------------------------------
def _secret_frames(n: int = 4, size: int = 16) -> np.ndarray:
    return frames(n, size, seed=99)


def _robomimic_pointing_out(tmp_path: Path, how: str) -> Path:
    """A robomimic file whose demo_0 camera is another file's data: external raw storage, an external link to a
    group of another HDF5 file, or a virtual dataset mapping another file."""
    secret = _secret_frames()
    raw = tmp_path / "secret.bin"
    secret.tofile(raw)
    other = tmp_path / "secret.h5"
    with h5py.File(other, "w") as f:
        f["obs/agentview_image"] = secret
        f["obs/robot0_eef_pos"] = np.zeros((len(secret), 3))
    path = tmp_path / "upload" / f"{how}.hdf5"
    path.parent.mkdir(exist_ok=True)
    with h5py.File(path, "w") as f:
        demo = f.create_group("data/demo_0")
        demo["actions"] = np.zeros((len(secret), 2))
        if how == "external-storage":
            demo.create_dataset(
                "obs/agentview_image", shape=secret.shape, dtype=secret.dtype, external=[(str(raw), 0, secret.nbytes)]
            )
        elif how == "external-link":
            demo["obs"] = h5py.ExternalLink(str(other), "/obs")
        else:
            layout = h5py.VirtualLayout(shape=secret.shape, dtype=secret.dtype)
            layout[:] = h5py.VirtualSource(str(other), "/obs/agentview_image", shape=secret.shape)
            demo.create_virtual_dataset("obs/agentview_image", layout)
    return path


@pytest.mark.parametrize(
    ("how", "entry", "says"),
    [
        ("external-storage", "data/demo_0/obs/agentview_image", "keeps its data in an external file"),
        ("external-link", "data/demo_0/obs", "is an external link"),
        ("virtual", "data/demo_0/obs/agentview_image", "is a virtual dataset"),
    ],
)
def test_hdf5_pointing_at_other_files_is_refused(tmp_path: Path, how: str, entry: str, says: str) -> None:
    path = _robomimic_pointing_out(tmp_path, how)
    # h5py itself follows each of them: the file really does read the secret
    with h5py.File(path, "r") as f:
        np.testing.assert_array_equal(f["data/demo_0/obs/agentview_image"][()], _secret_frames())
    message = _refused(tmp_path, path, "only self-contained HDF5")
    assert entry in message and says in message and f"{how}.hdf5" in message


def test_hdf5_soft_links_inside_the_file_still_import(tmp_path: Path) -> None:
    path = tmp_path / "lift.hdf5"
    demos = write_robomimic(path, {"demo_0": 5})
    with h5py.File(path, "a") as f:
        f["data/demo_1"] = h5py.SoftLink("/data/demo_0")  # a soft link resolves inside this file
    store = import_to_store(path, tmp_path / "ds")
    assert store.n_episodes == 2
    np.testing.assert_array_equal(store.episode(1)["img"], demos["demo_0"]["obs/agentview_image"])


# -- LeRobot v3.0 ----------------------------------------------------------------------------------------------
def _lerobot(tmp_path: Path) -> Path:
    """A LeRobot dataset at tmp_path/upload/lr, and a copy of it at tmp_path/outside (what an attack reads)."""
    root = tmp_path / "upload" / "lr"
    write_lerobot(root, [4, 4, 4])
    shutil.copytree(root, tmp_path / "outside")
    return root


def _set_info(root: Path, **changes: object) -> None:
    path = root / "meta/info.json"
    path.write_text(json.dumps(json.loads(path.read_text()) | changes))


def test_lerobot_absolute_video_path_is_refused(tmp_path: Path) -> None:
    root = _lerobot(tmp_path)
    template = f"{tmp_path / 'outside'}/videos/{{video_key}}/chunk-{{chunk_index:03d}}/file-{{file_index:03d}}.mp4"
    _set_info(root, video_path=template)
    shutil.rmtree(root / "videos")
    message = _refused(tmp_path, root, "points outside the dataset folder")
    assert "video_path" in message and "info.json" in message


def test_lerobot_data_path_climbing_out_is_refused(tmp_path: Path) -> None:
    root = _lerobot(tmp_path)
    _set_info(root, data_path="../../outside/data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet")
    shutil.rmtree(root / "data")
    message = _refused(tmp_path, root, "points outside the dataset folder")
    assert "data_path '../../outside/data/" in message and "episode 0" in message


def test_lerobot_video_key_climbing_out_is_refused(tmp_path: Path) -> None:
    """The feature name fills {video_key}: a name with '..' must not lead out either."""
    root = _lerobot(tmp_path)
    key = "../../outside/videos/" + CAMERA
    info = json.loads((root / "meta/info.json").read_text())
    info["features"][key] = info["features"].pop(CAMERA)
    (root / "meta/info.json").write_text(json.dumps(info))
    ep_path = root / "meta/episodes/chunk-000/file-000.parquet"
    table = pq.read_table(ep_path)
    pq.write_table(table.rename_columns([c.replace(f"videos/{CAMERA}/", f"videos/{key}/") for c in table.column_names]),
                   ep_path)
    shutil.rmtree(root / "videos")
    message = _refused(tmp_path, root, "points outside the dataset folder")
    assert "video_path" in message and "outside/videos" in message


@pytest.mark.parametrize(
    "field",
    [
        "{chunk_index.__class__.__mro__}",  # attribute access: str.format evaluates it
        "{chunk_index[0]}",  # index access
        "{chunk_index!r}",  # a conversion
        "{episode_index:03d}",  # a name the template may not use
        "{0}",  # positional fields
        "{}",
        "{chunk_index:{file_index}}",  # a nested field
        "{chunk_index:>99999999}",  # a spec other than an integer width (this one a huge padding)
    ],
)
def test_lerobot_template_fields_beyond_names_are_refused(tmp_path: Path, field: str) -> None:
    root = _lerobot(tmp_path)
    _set_info(root, data_path=f"data/chunk-{field}/file-{{file_index:03d}}.parquet")
    message = _refused(tmp_path, root, r"data_path .*field")
    assert "<class" not in message  # nothing of the field was evaluated
    assert "info.json" in message


def test_lerobot_link_out_of_the_folder_is_refused(tmp_path: Path) -> None:
    root = _lerobot(tmp_path)
    data = root / "data/chunk-000/file-001.parquet"
    data.unlink()
    data.symlink_to(tmp_path / "outside/data/chunk-000/file-001.parquet")
    message = _refused(tmp_path, root, "symbolic link to outside the dataset folder")
    assert "'data/chunk-000/file-001.parquet'" in message
    # a linked folder counts the same
    data.unlink()
    shutil.rmtree(root / "videos")
    (root / "videos").symlink_to(tmp_path / "outside/videos", target_is_directory=True)
    shutil.copy(tmp_path / "outside/data/chunk-000/file-001.parquet", data)
    assert "'videos'" in _refused(tmp_path, root, "symbolic link to outside")


def test_lerobot_playlist_listing_outside_videos_is_refused(tmp_path: Path) -> None:
    """An HLS playlist inside the folder is a "video" that FFmpeg would fill from the files it lists."""
    root = _lerobot(tmp_path)
    for f in (0, 1):
        outside = tmp_path / f"outside/videos/{CAMERA}/chunk-000/file-{f:03d}.mp4"
        playlist = root / f"videos/{CAMERA}/chunk-000/file-{f:03d}.m3u8"
        playlist.write_text(f"#EXTM3U\n#EXT-X-TARGETDURATION:10\n#EXTINF:1.0,\n{outside}\n#EXT-X-ENDLIST\n")
        (root / f"videos/{CAMERA}/chunk-000/file-{f:03d}.mp4").unlink()
    _set_info(root, video_path="videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.m3u8")
    message = _refused(tmp_path, root, "mp4/mov, mkv/webm and avi files are read")
    assert "file-000.m3u8" in message


def test_lerobot_links_that_stay_inside_still_import(tmp_path: Path) -> None:
    root = _lerobot(tmp_path)
    shutil.move(root / "videos", root / "media")
    (root / "videos").symlink_to("media", target_is_directory=True)
    store = import_to_store(root, tmp_path / "ds")
    assert store.n_episodes == 3 and "img" in store.keys


# -- Diffusion Policy zarr, image and video folders ----------------------------------------------------------
def test_zarr_folder_with_a_linked_array_is_refused(tmp_path: Path) -> None:
    write_dp_zarr(tmp_path / "upload/buf.zarr", [4, 3])
    write_dp_zarr(tmp_path / "secret.zarr", [4, 3], seed=5)
    shutil.rmtree(tmp_path / "upload/buf.zarr/data/state")
    (tmp_path / "upload/buf.zarr/data/state").symlink_to(tmp_path / "secret.zarr/data/state")
    message = _refused(tmp_path, tmp_path / "upload/buf.zarr", "symbolic link to outside")
    assert "'data/state'" in message
    # one linked chunk file is enough to read a secret
    shutil.rmtree(tmp_path / "upload/buf.zarr")
    write_dp_zarr(tmp_path / "upload/buf.zarr", [4, 3])
    chunk = tmp_path / "upload/buf.zarr/data/action/0.0"
    chunk.unlink()
    chunk.symlink_to(tmp_path / "secret.zarr/data/action/0.0")
    assert "'data/action/0.0'" in _refused(tmp_path, tmp_path / "upload/buf.zarr", "symbolic link to outside")


def test_image_folder_with_links_out_is_refused(tmp_path: Path) -> None:
    write_image_folder(tmp_path / "upload/ep", frames(3, 16))
    write_image_folder(tmp_path / "private", frames(2, 16, seed=7), ["a.png", "b.png"])
    os.symlink(tmp_path / "private/a.png", tmp_path / "upload/ep/3.png")
    assert "'3.png'" in _refused(tmp_path, tmp_path / "upload/ep", "symbolic link to outside")
    # a folder of episode folders where one episode is a link to a private folder
    write_image_folder(tmp_path / "upload/eps/run1", frames(2, 16))
    (tmp_path / "upload/eps/run2").symlink_to(tmp_path / "private", target_is_directory=True)
    assert "'run2'" in _refused(tmp_path, tmp_path / "upload/eps", "symbolic link to outside")


def test_video_folder_with_a_link_out_is_refused(tmp_path: Path) -> None:
    encode_mp4(tmp_path / "upload/clips/a.mp4", frames(4, 16))
    encode_mp4(tmp_path / "private.mp4", frames(4, 16, seed=3))
    (tmp_path / "upload/clips/b.mp4").symlink_to(tmp_path / "private.mp4")
    assert "'b.mp4'" in _refused(tmp_path, tmp_path / "upload/clips", "symbolic link to outside")


def test_image_folder_with_links_inside_still_imports(tmp_path: Path) -> None:
    write_image_folder(tmp_path / "ep", frames(3, 16))
    (tmp_path / "ep/3.png").symlink_to("0.png")
    store = import_to_store(tmp_path / "ep", tmp_path / "ds")
    assert store.episodes[0].length == 4


def test_image_folder_decodes_only_raster_formats(tmp_path: Path) -> None:
    """PIL chooses a decoder by content: a GIF (or an EPS, which runs Ghostscript) named .png is refused."""
    from PIL import Image

    write_image_folder(tmp_path / "ep", frames(2, 16))
    Image.fromarray(frames(1, 16)[0]).save(tmp_path / "ep/2.png", format="GIF")
    assert "2.png" in _refused(tmp_path, tmp_path / "ep", "cannot be read as an image")


# -- the shared checks ------------------------------------------------------------------------------------------
def test_fill_template_accepts_names_and_integer_widths() -> None:
    values = {"video_key": "observation.images.top", "chunk_index": 7, "file_index": 12}
    got = fill_template("videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index}.mp4", values, "info.json", "t")
    assert got == "videos/observation.images.top/chunk-007/file-12.mp4"
    assert fill_template("a{{b}}-{chunk_index:d}", values, "info.json", "t") == "a{b}-7"  # escaped braces stay text
    for bad in ("{video_key:03d}", "{chunk_index", 42, "", "x" * 501):
        with pytest.raises(EpisodeFormatError, match="info.json"):
            fill_template(bad, values, "info.json", "t")


def test_inside_follows_links_and_dotdot(tmp_path: Path) -> None:
    (tmp_path / "root/sub").mkdir(parents=True)
    (tmp_path / "root/out").symlink_to(tmp_path, target_is_directory=True)
    assert inside(tmp_path / "root", tmp_path / "root/sub/../x", where="m", entry="e") == tmp_path / "root/sub/../x"
    for bad in ("sub/../../x", "/etc/passwd", "out/x"):
        with pytest.raises(EpisodeFormatError, match="m: e points outside"):
            inside(tmp_path / "root", tmp_path / "root" / bad, where="m", entry="e")


def test_a_loop_of_links_is_refused(tmp_path: Path) -> None:
    write_image_folder(tmp_path / "ep", frames(2, 16))
    (tmp_path / "ep/a.png").symlink_to("b.png")
    (tmp_path / "ep/b.png").symlink_to("a.png")
    assert "'a.png'" in _refused(tmp_path, tmp_path / "ep", "symbolic link to outside")
