"""Importers and exporters on small files written here in each format; round trips; bad input."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import zarr

from policy.episodes import EpisodeFormatError, EpisodeStore
from policy.episodes.exporters import export_lerobot, export_zarr
from policy.episodes.importers import (
    detect_format,
    import_dp_zarr,
    import_image_folder,
    import_lerobot,
    import_robomimic,
    import_to_store,
    import_video,
)
from tests.support.episodes import (
    encode_mp4,
    frames,
    leftovers,
    write_dp_zarr,
    write_image_folder,
    write_lerobot,
    write_native,
    write_robomimic,
)

# libx264 crf 18 yuv420p on these tiny (16-32 px), saturated synthetic frames measured a mean absolute error
# of 2.2-3.0 grey levels (about 1.7 of it is the RGB -> limited-range YUV -> RGB conversion itself, the rest
# chroma subsampling at colour edges); on 256 px renders it is lower (docs/episodes.md). A frame off by one
# step would add more than 1.5 on these frames, which the alignment checks below compare against.
VIDEO_MAE_BOUND = 4.0


def mae(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a.astype(np.int16) - b.astype(np.int16)).mean())


# -- importers ----------------------------------------------------------------------------------------------
def test_dp_zarr_float_images_become_uint8(tmp_path: Path) -> None:
    src = write_dp_zarr(tmp_path / "pusht.zarr", [5, 7, 4])
    assert detect_format(tmp_path / "pusht.zarr") == "dp-zarr"
    store = import_to_store(tmp_path / "pusht.zarr", tmp_path / "ds", env="pusht", fps=10)
    assert store.n_episodes == 3 and list(store.episode_ends) == [5, 12, 16]
    assert store.keys == ["action", "img", "keypoint", "n_contacts", "state"]
    assert store.array("img").dtype == np.uint8
    np.testing.assert_array_equal(store.array("img")[...], src["img"].astype(np.uint8))
    for key in ("action", "keypoint", "n_contacts", "state"):
        np.testing.assert_array_equal(store.array(key)[...], src[key])
    assert store.attrs["source"]["format"] == "dp-zarr" and store.attrs["env"] == "pusht"


def test_dp_zarr_from_a_zip(tmp_path: Path) -> None:
    import shutil

    write_dp_zarr(tmp_path / "buf.zarr", [3, 3], float_img=False)
    shutil.make_archive(str(tmp_path / "buf"), "zip", tmp_path / "buf.zarr")
    store = import_to_store(tmp_path / "buf.zip", tmp_path / "ds")
    assert store.n_steps == 6 and "img" in store.image_keys


def test_robomimic_demos_in_numeric_order(tmp_path: Path) -> None:
    demos = write_robomimic(tmp_path / "lift.hdf5", {"demo_10": 4, "demo_2": 6, "demo_1": 5})
    store = import_to_store(tmp_path / "lift.hdf5", tmp_path / "ds")
    assert [e.extra["demo"] for e in store.episodes] == ["demo_1", "demo_2", "demo_10"]
    assert [e.length for e in store.episodes] == [5, 6, 4]
    assert store.attrs["env"] == "Lift" and store.attrs["env_args"]["env_name"] == "Lift"
    assert store.image_keys == ["img", "img_robot0_eye_in_hand"]
    d = demos["demo_2"]
    ep = store.episode(1)
    np.testing.assert_array_equal(ep["img"], d["obs/agentview_image"])
    np.testing.assert_array_equal(ep["img_robot0_eye_in_hand"], d["obs/robot0_eye_in_hand_image"])
    np.testing.assert_allclose(ep["action"], d["actions"].astype(np.float32))
    np.testing.assert_allclose(ep["sim_state"], d["states"].astype(np.float32))
    want_state = np.concatenate([d["obs/object"], d["obs/robot0_eef_pos"], d["obs/robot0_gripper_qpos"]], 1)
    np.testing.assert_allclose(ep["state"], want_state.astype(np.float32))
    np.testing.assert_array_equal(ep["success"], d["dones"].astype(bool))


def test_robomimic_options(tmp_path: Path) -> None:
    demos = write_robomimic(tmp_path / "lift.hdf5", {"demo_0": 5})
    store = import_robomimic(
        tmp_path / "lift.hdf5", tmp_path / "ds", camera="robot0_eye_in_hand_image",
        state_keys=["robot0_eef_pos"], flip_vertical=True,
    )
    np.testing.assert_array_equal(store.frame(0, 2), demos["demo_0"]["obs/robot0_eye_in_hand_image"][2, ::-1])
    assert store.array("state").shape == (5, 3)
    assert "img_agentview" in store.keys


@pytest.mark.parametrize(("suffix", "codec"), [(".mp4", "libx264"), (".webm", "libvpx-vp9")])
def test_video_file_is_one_episode(tmp_path: Path, suffix: str, codec: str) -> None:
    imgs = frames(12, 32)
    encode_mp4(tmp_path / f"clip{suffix}", imgs, fps=15, codec=codec)
    store = import_to_store(tmp_path / f"clip{suffix}", tmp_path / "ds")
    assert store.n_episodes == 1 and store.keys == ["img"] and store.n_steps == 12
    assert store.attrs["fps"] == pytest.approx(15)
    assert mae(store.array("img")[...], imgs) < VIDEO_MAE_BOUND


def test_folder_of_videos(tmp_path: Path) -> None:
    for i, n in enumerate([4, 6, 5]):
        encode_mp4(tmp_path / "clips" / f"ep{[10, 2, 1][i]}.mp4", frames(n, 16, seed=i))
    store = import_to_store(tmp_path / "clips", tmp_path / "ds")
    assert [e.extra["file"] for e in store.episodes] == ["ep1.mp4", "ep2.mp4", "ep10.mp4"]
    assert [e.length for e in store.episodes] == [5, 6, 4]


def test_image_folder_natural_order(tmp_path: Path) -> None:
    imgs = frames(12, 16)
    names = [f"frame_{i}.png" for i in range(12)]  # frame_10 must come after frame_9
    write_image_folder(tmp_path / "ep", imgs, names)
    store = import_to_store(tmp_path / "ep", tmp_path / "ds", fps=5)
    np.testing.assert_array_equal(store.array("img")[...], imgs)
    assert store.episodes[0].extra["files"] == names and store.attrs["fps"] == 5


def test_folder_of_episode_folders(tmp_path: Path) -> None:
    for i, n in enumerate([3, 4, 2]):
        write_image_folder(tmp_path / "eps" / f"run{[2, 10, 1][i]}", frames(n, 16, seed=i))
    store = import_image_folder(tmp_path / "eps", tmp_path / "ds")
    assert [e.extra["folder"] for e in store.episodes] == ["run1", "run2", "run10"]
    assert [e.length for e in store.episodes] == [2, 3, 4]


def test_lerobot_written_from_the_spec(tmp_path: Path) -> None:
    src = write_lerobot(tmp_path / "lr", [6, 5, 7])
    assert detect_format(tmp_path / "lr") == "lerobot"
    store = import_to_store(tmp_path / "lr", tmp_path / "ds")
    assert store.n_episodes == 3 and [e.length for e in store.episodes] == [6, 5, 7]
    assert store.keys == ["action", "img", "reward", "state"]
    np.testing.assert_array_equal(store.array("state")[...], src["state"])
    np.testing.assert_array_equal(store.array("action")[...], src["action"])
    np.testing.assert_array_equal(store.array("reward")[...], src["reward"])
    assert mae(store.array("img")[...], src["img"]) < VIDEO_MAE_BOUND
    # frames land in the right episode: the third episode is the first frames of video file 1, and the
    # decoded frames match their own step better than the neighbouring one
    third = store.episode(2)["img"]
    assert mae(third, src["img"][11:]) < VIDEO_MAE_BOUND
    assert mae(third[1:], src["img"][11:-1]) > mae(third, src["img"][11:]) + 1.0
    assert store.episodes[1].extra == {"lerobot_episode_index": 1, "task": "push the T"}
    assert store.attrs["fps"] == 10 and store.attrs["env"] == "pusht"


def test_lerobot_image_features(tmp_path: Path) -> None:
    """Camera stored as PNG bytes in the parquet (dtype 'image') instead of video."""
    import io

    from PIL import Image

    imgs = frames(4, 16)
    cells = []
    for img in imgs:
        buf = io.BytesIO()
        Image.fromarray(img).save(buf, format="PNG")
        cells.append({"bytes": buf.getvalue(), "path": None})
    root = tmp_path / "lr"
    write_lerobot(root, [4], size=16)
    table = pq.read_table(root / "data/chunk-000/file-000.parquet")
    table = table.append_column("observation.image", pa.array(cells))
    pq.write_table(table, root / "data/chunk-000/file-000.parquet")
    info = json.loads((root / "meta/info.json").read_text())
    info["features"]["observation.image"] = {"dtype": "image", "shape": [16, 16, 3], "names": None}
    (root / "meta/info.json").write_text(json.dumps(info))
    store = import_lerobot(root, tmp_path / "ds")
    np.testing.assert_array_equal(store.array("img")[...], imgs)  # PNG is lossless
    assert "img_top" in store.keys


# -- exporters and round trips ------------------------------------------------------------------------------
def test_zarr_round_trip_keeps_everything(tmp_path: Path) -> None:
    eps = write_native(tmp_path / "ds", [6, 4, 9])
    export_zarr(tmp_path / "ds", tmp_path / "dp.zarr")
    root = zarr.open_group(str(tmp_path / "dp.zarr"), mode="r")
    assert root.metadata.zarr_format == 2 and list(root["meta/episode_ends"][...]) == [6, 10, 19]
    back = import_dp_zarr(tmp_path / "dp.zarr", tmp_path / "back")
    for i, ep in enumerate(eps):
        got = back.episode(i)
        assert sorted(got) == sorted(ep)
        for k, v in ep.items():
            np.testing.assert_array_equal(got[k], v)
        assert (back.episodes[i].seed, back.episodes[i].expert) == (i, "scripted")
    assert back.attrs["env"] == "pusht" and back.attrs["fps"] == 10


def test_zarr_export_of_some_keys(tmp_path: Path) -> None:
    write_native(tmp_path / "ds", [3])
    export_zarr(tmp_path / "ds", tmp_path / "dp.zarr", keys=["img", "action"])
    assert EpisodeStore.open(tmp_path / "dp.zarr").keys == ["action", "img"]
    with pytest.raises(EpisodeFormatError, match="depth"):
        export_zarr(tmp_path / "ds", tmp_path / "x.zarr", keys=["depth"])


def test_lerobot_round_trip(tmp_path: Path) -> None:
    eps = write_native(tmp_path / "ds", [6, 4, 9], size=32)
    store = EpisodeStore.open(tmp_path / "ds")
    export_lerobot(store, tmp_path / "lr")
    info = json.loads((tmp_path / "lr/meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_episodes"] == 3 and info["total_frames"] == 19
    assert info["features"]["observation.image"]["dtype"] == "video"
    assert info["features"]["observation.state"] == {"dtype": "float32", "shape": [5], "names": None}
    assert (tmp_path / "lr/videos/observation.image/chunk-000/file-000.mp4").is_file()
    episodes = pq.read_table(tmp_path / "lr/meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [e["dataset_from_index"] for e in episodes] == [0, 6, 10]
    assert episodes[1]["videos/observation.image/from_timestamp"] == pytest.approx(0.6)
    data = pq.read_table(tmp_path / "lr/data/chunk-000/file-000.parquet")
    assert data.column("frame_index").to_pylist()[:8] == [0, 1, 2, 3, 4, 5, 0, 1]
    stats = json.loads((tmp_path / "lr/meta/stats.json").read_text())
    assert np.allclose(stats["action"]["mean"], np.concatenate([e["action"] for e in eps]).mean(0), atol=1e-6)

    back = import_lerobot(tmp_path / "lr", tmp_path / "back")
    assert back.keys == store.keys
    errors = []
    for i, ep in enumerate(eps):
        got = back.episode(i)
        for k, v in ep.items():
            if k == "img":
                errors.append(mae(got[k], v))
            else:
                np.testing.assert_array_equal(got[k], v)
                assert got[k].dtype == v.dtype
        assert back.episodes[i] == store.episodes[i]
    assert max(errors) < VIDEO_MAE_BOUND
    assert back.attrs["env"] == "pusht" and back.attrs["fps"] == 10


# -- bad input: one clear error naming the file, nothing written ----------------------------------------------
def _refused(tmp_path: Path, source: Path, match: str, **options) -> EpisodeFormatError:
    out = tmp_path / "out" / "ds"
    with pytest.raises(EpisodeFormatError, match=match) as err:
        import_to_store(source, out, **options)
    assert not out.exists()
    if out.parent.exists():
        assert leftovers(out.parent) == []
    return err.value


def test_truncated_hdf5(tmp_path: Path) -> None:
    write_robomimic(tmp_path / "lift.hdf5", {"demo_0": 20, "demo_1": 20})
    raw = (tmp_path / "lift.hdf5").read_bytes()
    (tmp_path / "cut.hdf5").write_bytes(raw[: len(raw) // 2])
    err = _refused(tmp_path, tmp_path / "cut.hdf5", "truncated or corrupt")
    assert "cut.hdf5" in str(err)


def test_hdf5_without_demos(tmp_path: Path) -> None:
    with h5py.File(tmp_path / "empty.hdf5", "w") as f:
        f.create_group("data")
    _refused(tmp_path, tmp_path / "empty.hdf5", "no data/demo_N")
    with h5py.File(tmp_path / "other.hdf5", "w") as f:
        f.create_dataset("x", data=[1])
    _refused(tmp_path, tmp_path / "other.hdf5", "no 'data' group")


def test_corrupt_and_truncated_video(tmp_path: Path) -> None:
    (tmp_path / "noise.mp4").write_bytes(np.random.default_rng(0).integers(0, 256, 5000, dtype=np.uint8).tobytes())
    err = _refused(tmp_path, tmp_path / "noise.mp4", "video")
    assert "noise.mp4" in str(err)
    encode_mp4(tmp_path / "good.mp4", frames(30, 32))
    raw = (tmp_path / "good.mp4").read_bytes()
    (tmp_path / "cut.mp4").write_bytes(raw[: len(raw) // 3])
    _refused(tmp_path, tmp_path / "cut.mp4", "cut.mp4")


def test_zarr_without_episode_ends(tmp_path: Path) -> None:
    root = zarr.open_group(str(tmp_path / "buf.zarr"), mode="w", zarr_format=2)
    root.create_array("data/action", shape=(4, 2), dtype="f4")
    err = _refused(tmp_path, tmp_path / "buf.zarr", "episode_ends")
    assert "buf.zarr" in str(err)


def test_zarr_with_bad_arrays(tmp_path: Path) -> None:
    write_dp_zarr(tmp_path / "short.zarr", [4, 4])
    zarr.open_group(str(tmp_path / "short.zarr"), mode="a")["meta/episode_ends"][...] = [4, 99]
    _refused(tmp_path, tmp_path / "short.zarr", "needs 99")
    arrays = write_dp_zarr(tmp_path / "hot.zarr", [4])
    zarr.open_group(str(tmp_path / "hot.zarr"), mode="a")["data/img"][...] = arrays["img"] * 4
    _refused(tmp_path, tmp_path / "hot.zarr", "0..255")


def test_images_of_mixed_sizes(tmp_path: Path) -> None:
    write_image_folder(tmp_path / "ep", frames(3, 16))
    write_image_folder(tmp_path / "ep", frames(1, 20), ["3.png"])
    err = _refused(tmp_path, tmp_path / "ep", "mixed sizes")
    assert "3.png" in str(err)
    write_image_folder(tmp_path / "eps" / "a", frames(2, 16))
    write_image_folder(tmp_path / "eps" / "b", frames(2, 18))
    _refused(tmp_path, tmp_path / "eps", "mixed sizes")


def test_unreadable_image(tmp_path: Path) -> None:
    write_image_folder(tmp_path / "ep", frames(2, 16))
    (tmp_path / "ep" / "2.png").write_bytes(b"not a png")
    err = _refused(tmp_path, tmp_path / "ep", "cannot be read as an image")
    assert "2.png" in str(err)


def test_empty_folders(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    _refused(tmp_path, tmp_path / "empty", "empty folder")
    (tmp_path / "eps" / "a").mkdir(parents=True)
    _refused(tmp_path, tmp_path / "eps", "holds no images")
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "notes.txt").write_text("x")
    _refused(tmp_path, tmp_path / "junk", "holds no images, videos")


def test_unknown_and_missing_paths(tmp_path: Path) -> None:
    (tmp_path / "data.csv").write_text("a,b")
    _refused(tmp_path, tmp_path / "data.csv", "unknown file type")
    _refused(tmp_path, tmp_path / "nope", "does not exist")
    with pytest.raises(EpisodeFormatError, match="unknown format"):
        import_to_store(tmp_path / "data.csv", tmp_path / "ds", format="csv")


def test_lerobot_parquet_missing_columns(tmp_path: Path) -> None:
    write_lerobot(tmp_path / "lr", [4, 4, 4])
    path = tmp_path / "lr/data/chunk-000/file-001.parquet"
    pq.write_table(pq.read_table(path).drop_columns(["action"]), path)
    err = _refused(tmp_path, tmp_path / "lr", r"missing columns \['action'\]")
    assert "file-001.parquet" in str(err)


def test_lerobot_bad_metadata(tmp_path: Path) -> None:
    write_lerobot(tmp_path / "lr", [4, 4, 4])
    ep_path = tmp_path / "lr/meta/episodes/chunk-000/file-000.parquet"
    table = pq.read_table(ep_path)
    pq.write_table(table.drop_columns(["videos/observation.images.top/from_timestamp"]), ep_path)
    _refused(tmp_path, tmp_path / "lr", "from_timestamp")
    pq.write_table(table.set_column(2, "length", pa.array([4, 9, 4], type=pa.int64())), ep_path)
    _refused(tmp_path, tmp_path / "lr", "episode 1 has 4 rows, meta/episodes says 9")
    ep_path.unlink()
    _refused(tmp_path, tmp_path / "lr", "holds no episode parquet")
    info = json.loads((tmp_path / "lr/meta/info.json").read_text())
    (tmp_path / "lr/meta/info.json").write_text(json.dumps(info | {"codebase_version": "v2.1"}))
    _refused(tmp_path, tmp_path / "lr", "only v3.0")
    (tmp_path / "lr/meta/info.json").write_text("{not json")
    _refused(tmp_path, tmp_path / "lr", "not valid JSON")


def test_lerobot_video_too_short(tmp_path: Path) -> None:
    write_lerobot(tmp_path / "lr", [4, 4, 6])
    encode_mp4(tmp_path / "lr/videos/observation.images.top/chunk-000/file-001.mp4", frames(3, 32))
    err = _refused(tmp_path, tmp_path / "lr", "frames 0..5 were wanted")
    assert "file-001.mp4" in str(err)


def test_export_refuses_existing_output(tmp_path: Path) -> None:
    write_native(tmp_path / "ds", [3])
    (tmp_path / "lr").mkdir()
    with pytest.raises(EpisodeFormatError, match="already exists"):
        export_lerobot(tmp_path / "ds", tmp_path / "lr")
    export_lerobot(tmp_path / "ds", tmp_path / "lr", overwrite=True)
    assert (tmp_path / "lr/meta/info.json").is_file()
    assert [n for n in leftovers(tmp_path) if n.startswith(".")] == []


def test_export_of_odd_sized_frames_fails_cleanly(tmp_path: Path) -> None:
    write_native(tmp_path / "ds", [3], size=15)
    with pytest.raises(EpisodeFormatError, match="even image sizes"):
        export_lerobot(tmp_path / "ds", tmp_path / "lr")
    assert leftovers(tmp_path) == ["ds"]


def test_import_video_direct_call(tmp_path: Path) -> None:
    encode_mp4(tmp_path / "a.mp4", frames(5, 16))
    store = import_video(tmp_path / "a.mp4", tmp_path / "ds", env="lift")
    assert store.attrs["env"] == "lift" and store.episodes[0].env == "lift"
