"""Oracle phases: raw letters from privileged state, smoothing, order on recorded expert episodes."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from policy.envs import PRIVILEGED_LAYOUT, TaskError, oracle, pack_privileged
from policy.experts import make_expert
from policy.record import run_episode


def _zeros(task: str) -> dict[str, np.ndarray]:
    return {k: np.zeros(n) for k, n in PRIVILEGED_LAYOUT[task]}


def _pusht(gap: float, coverage: float) -> dict[str, np.ndarray]:
    p = _zeros("pusht")
    p["gap"][:] = gap
    p["coverage"][:] = coverage
    return p


@pytest.mark.parametrize(
    "gap, coverage, letter",
    [
        (200.0, 0.1, "I"),
        (40.5, 0.0, "I"),
        (39.0, 0.3, "N"),
        (5.5, 0.9, "N"),  # a gap of 5.5 px is a pixel of a 96 px frame: visible, not touching
        (5.0, 0.9, "C"),  # within the visible contact tolerance
        (0.9, 0.5, "C"),
        (-0.3, 0.2, "C"),
        (0.0, 0.96, "E"),
        (120.0, 0.951, "E"),
    ],
)
def test_pusht_phase_from_state(gap: float, coverage: float, letter: str) -> None:
    assert oracle.phase("pusht", _pusht(gap, coverage)) == letter
    # the same from a stored sim_state vector
    assert oracle.phase("pusht", pack_privileged("pusht", _pusht(gap, coverage))) == letter


@pytest.mark.parametrize(
    "dist, grasp, cmd, success, letter",
    [
        (0.3, 0, -1, 0, "I"),
        (0.11, 0, 1, 0, "I"),
        (0.09, 0, -1, 0, "N"),
        (0.025, 0, -1, 0, "N"),  # just above the cube, open
        (0.015, 0, -1, 0, "G"),  # the cube between the open fingers: what a frame shows as grasping
        (0.02, 0, 1, 0, "G"),
        (0.05, 1, 1, 0, "G"),
        (0.0, 1, 1, 1, "E"),
        (0.5, 0, -1, 1, "E"),
    ],
)
def test_lift_phase_from_state(dist: float, grasp: int, cmd: float, success: int, letter: str) -> None:
    p = _zeros("lift")
    p["eef_pos"][:] = (0.0, 0.0, 0.8 + dist)
    p["obj_pos"][:] = (0.0, 0.0, 0.8)
    p["grasp"][:] = grasp
    p["gripper_cmd"][:] = cmd
    p["success"][:] = success
    assert oracle.phase("lift", p) == letter
    assert oracle.phase("can", p) == letter


def _runs(s: str) -> list[int]:
    return [b - a for _, a, b in oracle.segments(s)]


def _runs_of(s: str) -> list[tuple[str, int]]:
    return [(ch, b - a) for ch, a, b in oracle.segments(s)]


@pytest.mark.parametrize(
    "raw, min_len, want",
    [
        ("IIIINNNNCNNNNCCCCCCEEEE", 4, "IIIINNNNNNNNNCCCCCCEEEE"),  # one-step contact flicker inside N
        ("NNNNNCCNCCCCCC", 3, "NNNNNCCCCCCCCC"),  # a short N inside C goes to C, then CC joins C
        ("IIIIIINNNNNN", 4, "IIIIIINNNNNN"),  # nothing short: unchanged
        ("IIN", 4, "III"),  # shorter than min_len overall: the longer side wins
        ("", 4, ""),
        ("NNNNCCCCCNNNNNNNNNCCCCCEEEE", 4, "NNNNCCCCCCCCCCCCCCCCCCCEEEE"),  # a 9-step pause between pushes
        ("NNNNCCCCCNNNNNNNNNNCCCCCEEEE", 4, "NNNNCCCCCNNNNNNNNNNCCCCCEEEE"),  # 10 steps: a real repositioning
        ("IIIIGGGGGNNNGGGGGEEEE", 4, "IIIIGGGGGGGGGGGGGEEEE"),  # the gripper opening for a moment
        ("IIIICCCCNNNNNGGGG", 4, "IIIICCCCNNNNNGGGG"),  # only between two equal interaction letters
    ],
)
def test_smooth_examples(raw: str, min_len: int, want: str) -> None:
    assert oracle.smooth(raw, min_len) == want


def test_bridge_zero_turns_bridging_off() -> None:
    raw = "NNNNCCCCCNNNNNNCCCCC"
    assert oracle.smooth(raw, 4, bridge=0) == raw
    assert oracle.smooth(raw, 4, bridge=7) == "NNNN" + "C" * 16


@settings(max_examples=200, deadline=None)
@given(st.text(alphabet="INGSCE", max_size=80), st.integers(1, 8))
def test_smooth_leaves_no_short_segment(raw: str, min_len: int) -> None:
    out = oracle.smooth(raw, min_len)
    assert len(out) == len(raw)
    if len(raw) >= min_len:
        assert min(_runs(out)) >= min_len
    segs = oracle.segments(out)
    for (a, _, _), (b, start, stop), (c, _, _) in zip(segs, segs[1:], segs[2:], strict=False):
        # nothing left to bridge: no short I/N run between two equal interaction runs
        assert not (b in "IN" and a == c and a in "GSC" and stop - start < oracle.BRIDGE)
    assert oracle.smooth(raw, min_len) == out  # deterministic
    assert oracle.smooth(out, min_len) == out  # and idempotent
    assert set(out) <= set(raw)


def test_smooth_rejects_bad_letters_and_lengths() -> None:
    with pytest.raises(TaskError, match="letters"):
        oracle.smooth("INX", 2)
    with pytest.raises(TaskError, match="min_len"):
        oracle.smooth("IN", 0)
    with pytest.raises(TaskError, match="bridge"):
        oracle.smooth("IN", 2, bridge=-1)
    with pytest.raises(TaskError, match="unknown task"):
        oracle.phase("cartpole", {})


def test_tracker_holds_contact_through_a_short_pause_causally() -> None:
    gaps = [60, 30, 3, 0, 0, 8, 9, 8, 0, 0] + [8] * 12 + [50]
    tracker = oracle.PhaseTracker("pusht", bridge=5)
    online = "".join(tracker.update(_pusht(g, 0.5)) for g in gaps)
    # the 3-step pause reads as contact; a long one turns to N after bridge - 1 = 4 held steps
    assert online == "INCCCCCCCC" + "CCCC" + "N" * 8 + "I"
    tracker.reset()
    assert tracker.update(_pusht(8, 0.5)) == "N"  # nothing is held across episodes
    assert oracle.PhaseTracker("pusht", bridge=0).update(_pusht(8, 0.5)) == "N"


def test_indices_round_trip() -> None:
    idx = oracle.to_indices("INGSCE")
    assert idx.dtype == np.uint8 and idx.tolist() == [0, 1, 2, 3, 4, 5]


def test_pusht_expert_episode_phases(pusht) -> None:
    data, info = run_episode(pusht, make_expert("pusht", 0), 0, image_size=None)
    letters = "".join(oracle.PHASE_LETTERS[i] for i in data["phase"])
    assert info["success"] and letters.endswith("E" * oracle.MIN_SEGMENT)
    assert min(_runs(letters)) >= oracle.MIN_SEGMENT
    order = [s[0] for s in oracle.segments(letters)]
    assert order[0] in "IN" and order[-1] == "E" and "C" in order
    assert "E" not in order[:-1]  # success ends the episode
    # contact comes after the disk first came near the T
    assert order.index("N") < order.index("C")
    # the stored phases are the oracle's, recomputed from the stored privileged vectors
    assert oracle.label("pusht", data["sim_state"]) == letters
    # smoothing changes only the short pauses between pushes and the edges of segments
    raw = "".join(oracle.phase("pusht", s) for s in data["sim_state"])
    raw_run = np.repeat([n for _, n in _runs_of(raw)], [n for _, n in _runs_of(raw)])
    for i, (r, s) in enumerate(zip(raw, letters, strict=True)):
        # a changed step was a pause between pushes (bridged into C) or part of a raw flicker shorter than min_len
        assert r == s or (r in "IN" and s == "C") or raw_run[i] < oracle.MIN_SEGMENT, (i, r, s)
    assert np.mean([a == b for a, b in zip(raw, letters, strict=True)]) > 0.7
