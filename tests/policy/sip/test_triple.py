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


def test_the_execution_horizon_is_an_optional_fourth_element() -> None:
    """'T@N' and {"triple": T, "action_steps": N} name the same triple; N leaves the NFE alone, is dropped by
    `sampler`, and an old string means the policy's default (action_steps 0)."""
    t = Triple.parse("5:euler:ode:euler@15")
    assert t == Triple(5, "euler", "ode", "euler", 15) and str(t) == "5:euler:ode:euler@15"
    assert Triple.parse(str(t)) == t and Triple.parse(" 5:EULER:ode:euler @ 15 ".replace(" @ ", "@")) == t
    assert Triple.parse({"triple": "5:euler:ode:euler", "action_steps": 15}) == t
    assert Triple.parse({"triple": "5:euler:ode:euler"}) == Triple.parse("5:euler:ode:euler")
    assert t.nfe == Triple.parse("5:euler:ode:euler").nfe == 6
    assert t.sampler == Triple(5, "euler", "ode", "euler") and t.sampler.action_steps == 0
    assert t.actions_for(8) == 15 and t.sampler.actions_for(8) == 8
    assert Triple.parse("1:euler:ode").action_steps == 0 and str(Triple.parse("1:euler:ode")) == "1:euler:ode:none"
    assert most_expensive(parse_mapping({"I": "1:euler:ode@15", "C": "10:heun:ode@4"})) == Triple(10, "heun", "ode")
    mapping = parse_mapping({"I": "1:euler:ode:euler@15", "C": {"triple": "25:euler:ode:euler", "action_steps": 4},
                             "E": "5:euler:ode"})
    assert format_mapping(mapping) == {"I": "1:euler:ode:euler@15", "C": "25:euler:ode:euler@4",
                                       "E": "5:euler:ode:none"}


@pytest.mark.parametrize("value, match", [
    ("1:euler:ode@0", "actions per call '0' after '@' must be an integer >= 1"),
    ("1:euler:ode@", "actions per call '' after '@'"),
    ("1:euler:ode@x", "actions per call 'x'"),
    ("1:euler:ode@4@5", "actions per call '4@5'"),
    ("1:euler@4", "expected steps:solver:ode|sde"),
    ({"triple": "1:euler:ode", "horizon": 4}, "'horizon' is the checkpoint's chunk length"),
    ({"action_steps": 4}, "a triple object has 'triple'"),
    ({"triple": "1:euler:ode@3"}, "the horizon goes in 'action_steps'"),
    ({"triple": "1:euler:ode", "action_steps": 0}, "'action_steps' .* must be an integer >= 1"),
    ({"triple": "1:euler:ode", "action_steps": "4"}, "'action_steps' .* must be an integer >= 1"),
    ({"triple": "1:euler:ode", "action_steps": True}, "'action_steps' .* must be an integer >= 1"),
])
def test_bad_horizons(value: object, match: str) -> None:
    with pytest.raises(TripleError, match=match):
        Triple.parse(value)  # type: ignore[arg-type]
    with pytest.raises(TripleError, match="mapping entry 'C'"):
        parse_mapping({"I": "1:euler:ode", "C": value})


def test_mapping_settings_accept_the_horizon() -> None:
    """The pydantic mapping types (run settings, job params) take both forms and store strings, so an artifact
    manifest stays label -> string."""
    from pydantic import TypeAdapter, ValidationError

    from policy.triple import MappingChoice, TripleMapping, TripleText

    value = {"I": {"triple": "1:euler:ode:euler", "action_steps": 12}, "C": "25:euler:ode:euler"}
    for kind in (TripleMapping, MappingChoice):
        assert TypeAdapter(kind).validate_python(value) == {"I": "1:euler:ode:euler@12", "C": "25:euler:ode:euler"}
        with pytest.raises(ValidationError, match="after '@'"):
            TypeAdapter(kind).validate_python({"I": "1:euler:ode@-2"})
    assert TypeAdapter(TripleText).validate_python("10:heun:ode@4") == "10:heun:ode:none@4"
