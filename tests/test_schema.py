"""The one schema system: YAML floats, Section's walk and the declarative build on top of it."""

from __future__ import annotations

from dataclasses import dataclass

import pytest

from rtrate.config.schema import Section, build, integer, load_yaml, number, section, to_plain
from rtrate.errors import ConfigError, ScenarioError
from rtrate.sim.params import scenario_error


@dataclass(frozen=True)
class Inner:
    size_m: float = number(1.0, 0.0, 10.0, unit="m")
    count: int = integer(3, 1, 9)


@dataclass(frozen=True)
class Outer:
    inner: Inner = section(Inner, count=4)
    gain: float | None = number(None, optional=True)


def test_yaml_exponents_without_a_dot_are_numbers() -> None:
    assert load_yaml("a: 2e-5\nb: 8.0e5\nc: 1_000\nd: '3e-5'\n") == {
        "a": 2e-5, "b": 8.0e5, "c": 1000, "d": "3e-5"}


def test_build_fills_defaults_and_round_trips() -> None:
    built = build(Outer, load_yaml("inner: {size_m: 2e-1}"))
    assert built == Outer(Inner(0.2, 4), None)
    assert build(Outer, to_plain(built)) == built


def test_build_names_the_key_path_and_raises_the_callers_error() -> None:
    with pytest.raises(ConfigError, match=r"^inner\.size_m: expected a number in \[0, 10\] m"):
        build(Outer, {"inner": {"size_m": 11}})
    with pytest.raises(ScenarioError, match=r"^inner\.count: expected an integer in \[1, 9\]"):
        build(Outer, {"inner": {"count": 2.5}}, error=scenario_error)
    # null is not a number (it does not mean "the default")
    with pytest.raises(ConfigError, match=r"inner\.size_m: expected a number in m, got nothing \(null\)"):
        build(Outer, {"inner": {"size_m": None}})


def test_an_unknown_key_is_reported_before_a_bad_value() -> None:
    with pytest.raises(ConfigError, match=r"^inner\.sise_m: unknown key \(expected one of: count, size_m\)"):
        build(Outer, {"inner": {"count": 0, "sise_m": 1.0}})
    with pytest.raises(ConfigError, match=r"^inner: expected a mapping, got int 3"):
        build(Outer, {"inner": 3})


def test_section_subsections_keep_the_error_factory() -> None:
    root = Section({"a": {"b": "x"}}, "", scenario_error)
    with pytest.raises(ScenarioError, match=r"^a\.b: expected a number"):
        root.section("a").number("b")
