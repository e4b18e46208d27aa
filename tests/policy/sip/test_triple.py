"""The inference triple (policy/triple.py): parsing, NFE rule, presets."""

from __future__ import annotations

import itertools

import pytest

from policy.triple import (
    LAST_STEPS,
    MAPPING_PRESETS,
    MIN_TRIPLE,
    MODES,
    SOLVERS,
    Triple,
    TripleError,
    format_mapping,
    most_expensive,
    parse_mapping,
)


def test_parse_and_str_round_trip() -> None:
    t = Triple.parse("100:heun:sde:tweedie")
    assert t == Triple(100, "heun", "sde", "tweedie")
    assert str(t) == "100:heun:sde:tweedie"
    assert Triple.parse(" 10:HEUN:ode ") == Triple(10, "heun", "ode", "none")
    assert Triple.parse(t) is t
    for steps, solver, mode, last in itertools.product((1, 7), SOLVERS, MODES, LAST_STEPS):
        triple = Triple(steps, solver, mode, last)  # type: ignore[arg-type]
        assert Triple.parse(str(triple)) == triple


def test_nfe_rule() -> None:
    per_step = {"euler": 1, "heun": 2, "rk4": 4}
    for steps, solver, mode, last in itertools.product((1, 5, 100), SOLVERS, MODES, LAST_STEPS):
        triple = Triple(steps, solver, mode, last)  # type: ignore[arg-type]
        assert triple.nfe == steps * per_step[solver] + (last != "none")
    assert MIN_TRIPLE.nfe == 1


@pytest.mark.parametrize(
    "text,match",
    [
        ("0:euler:ode", "steps must be an integer >= 1"),
        ("x:euler:ode", "steps 'x' is not an integer"),
        ("5:dopri5:ode", "unknown solver"),
        ("5:euler:pde", "unknown mode"),
        ("5:euler:ode:mean", "unknown last step"),
        ("5:euler", "expected steps:solver"),
        ("5:euler:ode:none:x", "expected steps:solver"),
    ],
)
def test_bad_triples(text: str, match: str) -> None:
    with pytest.raises(TripleError, match=match):
        Triple.parse(text)


def test_non_string_and_bool_steps() -> None:
    with pytest.raises(TripleError):
        Triple.parse(5)  # type: ignore[arg-type]
    with pytest.raises(TripleError):
        Triple(True, "euler")  # type: ignore[arg-type]


def test_presets_and_mappings() -> None:
    for preset in MAPPING_PRESETS.values():
        parsed = parse_mapping(preset)
        assert set(parsed) == set(preset)
        assert format_mapping(parsed) == {k: str(Triple.parse(v)) for k, v in preset.items()}
    paper = parse_mapping(MAPPING_PRESETS["paper"])
    assert most_expensive(paper) == Triple(100, "heun", "sde", "tweedie")
    assert paper["I"].nfe == 1
    with pytest.raises(TripleError, match="mapping entry 'G'"):
        parse_mapping({"I": "1:euler:ode", "G": "ten:euler:ode"})
    with pytest.raises(TripleError, match="non-empty"):
        parse_mapping({})
