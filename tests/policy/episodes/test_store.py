"""The native store: write/read round trip, window padding, validation, atomic writes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import zarr

from policy.episodes import EpisodeFormatError, EpisodeStore, EpisodeWriter


def _episode(rng: np.random.Generator, length: int, size: int = 16) -> dict[str, np.ndarray]:
    return {
        "img": rng.integers(0, 256, (length, size, size, 3), dtype=np.uint8),
        "state": rng.normal(size=(length, 5)).astype(np.float32),
        "action": rng.normal(size=(length, 2)).astype(np.float32),
        "reward": rng.random(length).astype(np.float32),
        "success": np.arange(length) == length - 1,
        "phase": rng.integers(0, 6, length).astype(np.uint8),
    }


def _write(out: Path, lengths: list[int], seed: int = 0) -> list[dict[str, np.ndarray]]:
    rng = np.random.default_rng(seed)
    eps = [_episode(rng, n) for n in lengths]
    with EpisodeWriter(out, attrs={"env": "pusht", "fps": 10}) as w:
        for i, ep in enumerate(eps):
            assert w.add_episode(ep, info={"seed": 100 + i, "expert": "scripted", "noise": 0.5}) == i
    return eps


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def test_round_trip_keeps_arrays_and_infos(tmp_path: Path) -> None:
    eps = _write(tmp_path / "ds", [7, 3, 11])
    store = EpisodeStore.open(tmp_path / "ds")
    assert store.n_episodes == 3 and store.n_steps == 21
    assert store.keys == ["action", "img", "phase", "reward", "state", "success"]
    assert store.image_keys == ["img"]
    assert store.attrs["dasip_format"] == 1 and store.attrs["image_size"] == 16 and store.attrs["fps"] == 10
    assert store.attrs["phase_letters"] == "INGSCE"
    np.testing.assert_array_equal(store.episode_ends, [7, 10, 21])
    for i, ep in enumerate(eps):
        info = store.episodes[i]
        assert (info.index, info.length, info.env, info.seed, info.expert) == (i, len(ep["img"]), "pusht", 100 + i, "scripted")
        assert info.success is True and info.extra == {"noise": 0.5}
        sl = store.episode_slice(i)
        assert (sl.start, sl.stop) == (info.start, info.stop)
        got = store.episode(i)
        for key, arr in ep.items():
            np.testing.assert_array_equal(got[key], arr)
            assert got[key].dtype == arr.dtype
            np.testing.assert_array_equal(np.asarray(store.array(key)[sl]), arr)
        np.testing.assert_array_equal(store.frame(i, len(ep["img"]) - 1), ep["img"][-1])
    loaded = store.load()
    assert sorted(loaded) == ["action", "phase", "reward", "state", "success"]
    np.testing.assert_array_equal(loaded["action"], np.concatenate([e["action"] for e in eps]))
    assert _leftovers(tmp_path) == ["ds"]


def test_layout_is_diffusion_policy_replay_buffer_in_zarr_format_2(tmp_path: Path) -> None:
    _write(tmp_path / "ds", [4, 4])
    root = zarr.open_group(str(tmp_path / "ds"), mode="r")
    assert root.metadata.zarr_format == 2
    assert (tmp_path / "ds" / "data" / "img" / ".zarray").is_file()
    assert root["data/img"].chunks == (1, 16, 16, 3)  # one frame per chunk: random frame reads
    assert root["meta/episode_ends"].dtype == np.int64


def test_window_pads_with_the_edge_steps(tmp_path: Path) -> None:
    eps = _write(tmp_path / "ds", [5, 6])
    store = EpisodeStore.open(tmp_path / "ds")
    act = eps[1]["action"]
    np.testing.assert_array_equal(store.window("action", 1, -2, 4), act[[0, 0, 0, 1]])
    np.testing.assert_array_equal(store.window("action", 1, 4, 5), act[[4, 5, 5, 5, 5]])
    np.testing.assert_array_equal(store.window("action", 1, -3, 16), act[np.clip(np.arange(-3, 13), 0, 5)])
    img = eps[0]["img"]
    np.testing.assert_array_equal(store.window("img", 0, -1, 2), img[[0, 0]])
    np.testing.assert_array_equal(store.window("img", 0, 4, 3), img[[4, 4, 4]])
    # a window never leaks into the neighbouring episode
    np.testing.assert_array_equal(store.window("state", 0, 3, 4), eps[0]["state"][[3, 4, 4, 4]])
    with pytest.raises(ValueError):
        store.window("action", 0, 0, 0)


def test_out_of_range_and_unknown_keys(tmp_path: Path) -> None:
    _write(tmp_path / "ds", [3])
    store = EpisodeStore.open(tmp_path / "ds")
    with pytest.raises(IndexError, match="episode 1"):
        store.frame(1, 0)
    with pytest.raises(IndexError, match="step 3"):
        store.frame(0, 3)
    with pytest.raises(KeyError, match="depth"):
        store.array("depth")
    with pytest.raises(KeyError, match="not an image"):
        store.frame(0, 0, key="state")


def test_dtypes_of_known_keys_are_normalised(tmp_path: Path) -> None:
    with EpisodeWriter(tmp_path / "ds") as w:
        w.add_episode({"state": np.zeros((3, 2), np.float64), "success": np.array([0, 0, 1]), "phase": [0, 1, 2]})
    store = EpisodeStore.open(tmp_path / "ds")
    assert store.array("state").dtype == np.float32
    assert store.array("success").dtype == bool
    assert store.array("phase").dtype == np.uint8
    assert store.episodes[0].success is True  # derived from the success array when info has none


@pytest.mark.parametrize(
    ("episodes", "match"),
    [
        ([{"img": np.zeros((3, 8, 8, 3), np.uint8), "state": np.zeros((4, 2))}], "differ in length"),
        ([{"img": np.zeros((3, 8, 8, 3), np.uint8)}, {"img": np.zeros((3, 8, 9, 3), np.uint8)}], "image size"),
        ([{"img": np.zeros((3, 8, 8, 3), np.float32)}], "'img' must be"),
        ([{"img": np.zeros((3, 8, 8), np.uint8)}], "'img' must be"),
        ([{"state": np.zeros((3, 2))}, {"action": np.zeros((3, 2))}], "arrays differ from episode 0"),
        ([{"state": np.zeros((0, 2))}], "no steps"),
        ([{}], "no arrays"),
        ([{"state": np.array(["a", "b"])}], "unsupported dtype"),
        ([{"phase": np.array([0, 9])}], "phase_letters"),
    ],
)
def test_bad_episodes_are_refused_and_nothing_is_left(tmp_path: Path, episodes: list, match: str) -> None:
    with pytest.raises(EpisodeFormatError, match=match) as err, EpisodeWriter(tmp_path / "ds") as w:
        for ep in episodes:
            w.add_episode(ep)
    assert err.value.path == str(tmp_path / "ds")
    assert _leftovers(tmp_path) == []


def test_error_inside_the_block_removes_the_temporary_folder(tmp_path: Path) -> None:
    with pytest.raises(RuntimeError), EpisodeWriter(tmp_path / "ds") as w:
        w.add_episode({"state": np.zeros((3, 2))})
        raise RuntimeError("recorder crashed")
    assert _leftovers(tmp_path) == []


def test_no_episodes_and_existing_output(tmp_path: Path) -> None:
    with pytest.raises(EpisodeFormatError, match="no episodes"), EpisodeWriter(tmp_path / "ds"):
        pass
    assert _leftovers(tmp_path) == []
    _write(tmp_path / "ds", [2])
    with pytest.raises(EpisodeFormatError, match="already exists"), EpisodeWriter(tmp_path / "ds"):
        pass
    with EpisodeWriter(tmp_path / "ds", overwrite=True) as w:
        w.add_episode({"state": np.ones((9, 1))})
    assert EpisodeStore.open(tmp_path / "ds").n_steps == 9
    assert _leftovers(tmp_path) == ["ds"]


def test_info_must_be_json(tmp_path: Path) -> None:
    with pytest.raises(EpisodeFormatError, match="info"), EpisodeWriter(tmp_path / "ds") as w:
        w.add_episode({"state": np.zeros((3, 2))}, info={"seed": object()})
    assert _leftovers(tmp_path) == []


def test_open_refuses_what_is_not_a_store(tmp_path: Path) -> None:
    with pytest.raises(EpisodeFormatError, match="does not exist"):
        EpisodeStore.open(tmp_path / "nope")
    (tmp_path / "plain").mkdir()
    with pytest.raises(EpisodeFormatError, match="plain"):
        EpisodeStore.open(tmp_path / "plain")
    root = zarr.open_group(str(tmp_path / "noends"), mode="w", zarr_format=2)
    root.create_array("data/state", shape=(4, 2), dtype="f4")
    with pytest.raises(EpisodeFormatError, match="episode_ends"):
        EpisodeStore.open(tmp_path / "noends")
    root.create_array("meta/episode_ends", shape=(2,), dtype="i8")[...] = [2, 3]
    with pytest.raises(EpisodeFormatError, match="3"):
        EpisodeStore.open(tmp_path / "noends")  # 4 steps in data, 3 by episode_ends
