"""Label smoothing: the phase grammar is never skipped, hysteresis ignores one odd frame."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from policy.runtime import GRAMMAR_LEVEL, LabelSmoother, RuntimeConfigError, grammar_allows

COST = {"I": 1, "N": 5, "G": 10, "S": 101, "C": 201, "E": 1}
letters = st.sampled_from(list("INGSCE"))


@settings(max_examples=300, deadline=None)
@given(st.lists(letters, min_size=1, max_size=60), st.sampled_from(["grammar", "grammar+hysteresis"]),
       st.integers(1, 4))
def test_smoothing_never_skips_a_grammar_step(raw: list[str], kind: str, hold: int) -> None:
    sm = LabelSmoother(kind, hold=hold, cost=COST)
    out = [sm(x) for x in raw]
    assert out[0] == raw[0]
    for a, b in zip(out, out[1:], strict=False):
        assert abs(GRAMMAR_LEVEL[a] - GRAMMAR_LEVEL[b]) <= 1, (raw, out)


@settings(max_examples=200, deadline=None)
@given(st.lists(letters, min_size=1, max_size=40))
def test_grammar_follows_a_grammatical_sequence_unchanged(raw: list[str]) -> None:
    # keep only the moves the grammar allows: the smoother must then be the identity
    seq = [raw[0]]
    for x in raw[1:]:
        if grammar_allows(seq[-1], x):
            seq.append(x)
    sm = LabelSmoother("grammar", cost=COST)
    assert [sm(x) for x in seq] == seq


def test_skips_go_through_the_missing_step() -> None:
    sm = LabelSmoother("grammar", cost=COST)
    assert [sm(x) for x in "ICCCEII"] == list("INCCEC" + "N")
    sm.reset()
    # before any contact the interaction level's costliest label stands in for the skipped one
    assert [sm(x) for x in "NE"] == ["N", "C"]
    sm.reset()
    assert [sm(x) for x in "NGNE"] == ["N", "G", "N", "G"]


def test_hysteresis_ignores_one_odd_frame() -> None:
    sm = LabelSmoother("hysteresis", hold=2, cost=COST)
    assert [sm(x) for x in "IIICIIIICCCC"] == list("IIIIIIIIICCC")
    sm = LabelSmoother("hysteresis", hold=3, hold_up=1, cost=COST)
    # escalation at once, de-escalation after three frames in a row
    assert [sm(x) for x in "ICICIIII"] == list("ICCCCCII")


def test_none_passes_labels_through_and_letters_outside_the_grammar() -> None:
    sm = LabelSmoother("none")
    assert [sm(x) for x in "ICEI"] == list("ICEI")
    sm = LabelSmoother("grammar")
    assert [sm(x) for x in ["I", "X", "C", "I"]] == ["I", "X", "C", "N"]


def test_bad_options() -> None:
    with pytest.raises(RuntimeConfigError, match="smoothing"):
        LabelSmoother("median")
    with pytest.raises(RuntimeConfigError, match="hold"):
        LabelSmoother("hysteresis", hold=0)
