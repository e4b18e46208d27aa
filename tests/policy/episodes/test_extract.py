"""Frame extraction: stride + last, adaptive picks and their reasons, near-duplicates, determinism, no oracle."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from policy.episodes import EpisodeStore, EpisodeWriter
from policy.episodes.extract import Pick, extract_frames, image_changes
from tests.support.episodes import frames


def _scene_cut_episode(n: int = 30, cut: int = 13, size: int = 32) -> dict[str, np.ndarray]:
    """Slowly moving frames with one sudden change of the whole scene at step `cut`."""
    imgs = frames(n, size, seed=1)
    imgs[cut:] = 255 - imgs[cut:]
    return {"img": imgs, "action": np.tile(np.linspace(0, 1, n)[:, None], (1, 2)).astype(np.float32)}


def _reasons(picks: list[Pick]) -> dict[int, str]:
    return {p.index: p.reason for p in picks}


def test_stride_and_last_without_adaptive() -> None:
    ep = _scene_cut_episode(23)
    picks = extract_frames(ep, every=5, adaptive=False)
    assert _reasons(picks) == {0: "every-5", 5: "every-5", 10: "every-5", 15: "every-5", 20: "every-5", 22: "last"}
    assert all(p.episode == 0 for p in picks)
    # the last step is not added twice when the stride already lands on it
    assert _reasons(extract_frames(_scene_cut_episode(21), every=5, adaptive=False))[20] == "every-5"


def test_image_change_is_picked_with_its_reason() -> None:
    ep = _scene_cut_episode(30, cut=13)
    d = image_changes(ep["img"])
    assert int(np.argmax(d)) + 1 == 13
    reasons = _reasons(extract_frames(ep, every=5))
    assert reasons[13] == "image-change"
    assert [t for t, r in reasons.items() if r == "image-change"] == [13]


def test_gripper_flip_from_the_action() -> None:
    n = 40
    action = np.zeros((n, 7), np.float32)
    action[:, :6] = np.linspace(0, 1, n)[:, None]
    action[:, 6] = np.where(np.arange(n) >= 23, 1.0, -1.0)  # close the gripper at step 23
    ep = {"img": frames(n, 16), "action": action}
    # without a named gripper signal the flip is still caught, as a jump of the action
    assert _reasons(extract_frames(ep, every=5))[23] == "action-change"
    reasons = _reasons(extract_frames(ep, every=5, gripper=("action", -1)))
    assert reasons[23] == "gripper"


def test_gripper_from_store_attrs_and_lift_default(tmp_path: Path) -> None:
    n = 40
    state = np.zeros((n, 4), np.float32)
    state[:, 3] = np.where(np.arange(n) >= 17, 0.01, 0.04)  # finger opening shrinks: grasp at step 17
    action = np.tile(np.linspace(0, 1, n)[:, None], (1, 7)).astype(np.float32)
    action[:, 6] = np.where(np.arange(n) >= 28, -1.0, 1.0)  # opened again at 28
    with EpisodeWriter(tmp_path / "a", attrs={"env": "lift", "gripper": {"key": "state", "dim": 3}}) as w:
        w.add_episode({"img": frames(n, 16), "state": state, "action": action})
    assert _reasons(extract_frames(EpisodeStore.open(tmp_path / "a")))[17] == "gripper"
    with EpisodeWriter(tmp_path / "b", attrs={"env": "lift"}) as w:
        w.add_episode({"img": frames(n, 16), "state": state, "action": action})
    reasons = _reasons(extract_frames(EpisodeStore.open(tmp_path / "b")))
    assert reasons[28] == "gripper" and reasons.get(17) != "gripper"
    assert _reasons(extract_frames(EpisodeStore.open(tmp_path / "b"), gripper=False))[28] == "action-change"


def test_action_discontinuity() -> None:
    n = 40
    action = np.cumsum(np.full((n, 2), 0.01, np.float32), axis=0)
    action[27:] += 3.0  # the expert switches to another contact point
    ep = {"img": frames(n, 16), "action": action}
    assert _reasons(extract_frames(ep, every=5))[27] == "action-change"


def test_near_duplicates_are_dropped() -> None:
    ep = _scene_cut_episode(30, cut=11)  # one step after the stride pick at 10
    reasons = _reasons(extract_frames(ep, every=5))
    assert 11 not in reasons
    assert 11 in _reasons(extract_frames(ep, every=5, min_gap=1))
    # two changes two steps apart: only the stronger one is kept
    n = 40
    imgs = frames(n, 32, seed=2)
    imgs[14:] = 255 - imgs[14:]
    imgs[16:] = imgs[16:] // 2
    picks = extract_frames({"img": imgs}, every=10, min_gap=3)
    adaptive = [p.index for p in picks if p.reason == "image-change"]
    assert adaptive == [14]
    assert [p.index for p in extract_frames({"img": imgs}, every=10, min_gap=2) if p.reason == "image-change"] == [14, 16]


def test_deterministic_and_store_equals_arrays(tmp_path: Path) -> None:
    eps = [_scene_cut_episode(30, cut=c) for c in (8, 13, 21)]
    with EpisodeWriter(tmp_path / "ds") as w:
        for ep in eps:
            w.add_episode(ep)
    store = EpisodeStore.open(tmp_path / "ds")
    first = extract_frames(store, every=5)
    assert first == extract_frames(EpisodeStore.open(tmp_path / "ds"), every=5)
    for i, ep in enumerate(eps):
        mine = [Pick(i, p.index, p.reason) for p in extract_frames(ep, every=5)]
        assert [p for p in first if p.episode == i] == mine
    assert extract_frames(store, every=5, episodes=[1]) == [p for p in first if p.episode == 1]
    assert first == sorted(first)


def test_the_oracle_phase_is_never_used(tmp_path: Path) -> None:
    ep = _scene_cut_episode(30, cut=13)
    rng = np.random.default_rng(0)
    with EpisodeWriter(tmp_path / "flat") as w:
        w.add_episode(ep | {"phase": np.zeros(30, np.uint8)})
    with EpisodeWriter(tmp_path / "busy") as w:
        w.add_episode(ep | {"phase": rng.integers(0, 6, 30).astype(np.uint8)})
    assert extract_frames(EpisodeStore.open(tmp_path / "flat")) == extract_frames(EpisodeStore.open(tmp_path / "busy"))
    assert extract_frames(ep) == extract_frames(ep | {"phase": rng.integers(0, 6, 30)})


def test_static_episode_gets_only_the_stride() -> None:
    imgs = np.repeat(frames(1, 16), 12, axis=0)
    picks = extract_frames({"img": imgs, "action": np.zeros((12, 2))}, every=5)
    assert _reasons(picks) == {0: "every-5", 5: "every-5", 10: "every-5", 11: "last"}


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="every"):
        extract_frames(_scene_cut_episode(10), every=0)
    with pytest.raises(ValueError, match="differ in length"):
        extract_frames({"img": frames(5, 16), "action": np.zeros((4, 2))})
    assert extract_frames({"img": np.zeros((0, 8, 8, 3), np.uint8)}) == []


def test_image_key_defaults_to_the_only_camera(tmp_path: Path) -> None:
    ep = _scene_cut_episode(30, cut=13)
    with EpisodeWriter(tmp_path / "ds") as w:
        w.add_episode({"img_top": ep["img"], "action": ep["action"]})
    assert _reasons(extract_frames(EpisodeStore.open(tmp_path / "ds")))[13] == "image-change"
    assert _reasons(extract_frames({"img_top": ep["img"]}))[13] == "image-change"


def test_state_change_when_an_object_starts_and_stops_moving() -> None:
    n = 50
    t = np.arange(n, dtype=np.float32)
    state = np.zeros((n, 4), np.float32)
    state[:, 0], state[:, 1] = np.sin(t / 3), np.cos(t / 4)  # the robot: always moving
    obj = np.clip(t - 17, 0, 10)  # the object: at rest, pushed during steps 18..27, at rest again
    state[:, 2], state[:, 3] = obj, 0.5 * obj
    picks = extract_frames({"state": state, "action": state[:, :2].copy()}, every=25, min_gap=2)
    changes = [p.index for p in picks if p.reason == "state-change"]
    assert len(changes) == 2
    assert abs(changes[0] - 18) <= 1 and abs(changes[1] - 28) <= 1
    # a robot that never rests gives no state-change picks
    assert not [p for p in extract_frames({"state": state[:, :2]}, every=25, min_gap=2) if p.reason == "state-change"]
