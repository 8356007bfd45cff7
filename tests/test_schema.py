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


# -- the loader refuses what PyYAML would take silently or fail on ----------------------

def test_small_aliases_and_merge_keys_still_load() -> None:
    doc = load_yaml("base: &b {size_m: 2.0, count: 4}\none: *b\ntwo: {<<: *b, count: 5}\n")
    assert doc["one"] == {"size_m": 2.0, "count": 4}
    assert doc["two"] == {"size_m": 2.0, "count": 5}  # an explicit key over a merged one


def test_the_alias_budget_counts_every_node_an_alias_stands_for() -> None:
    # a 100-item list (101 nodes) used through aliases 99 times: 9999 nodes, within budget
    items = ", ".join(["1"] * 100)
    uses = ", ".join(["*a"] * 99)
    assert len(load_yaml(f"a: &a [{items}]\nb: [{uses}]\n")["b"]) == 99
    with pytest.raises(ConfigError, match=r"^b\[99\]: aliases stand for more than 10000 nodes"):
        load_yaml(f"a: &a [{items}]\nb: [{uses}, *a]\n")


def test_nesting_is_limited_before_the_composer_recurses() -> None:
    assert load_yaml("a: " + "[" * 31 + "]" * 31)  # the root mapping, a and 31 lists: 32 levels
    with pytest.raises(ConfigError, match=r"nested deeper than 32 levels at line 1"):
        load_yaml("a: " + "[" * 32 + "]" * 32)
    with pytest.raises(ConfigError, match=r"nested deeper than 32 levels"):
        load_yaml("[" * 100_000)  # no RecursionError, whatever the depth


@pytest.mark.parametrize(("text", "key_path", "fragment"), [
    ("a:\n  - {x: 1, x: 2}\n", "a[0].x", "duplicate key: written at line 2 and again at line 2"),
    ("1: a\n0x1: b\n", "1", "duplicate key"),  # the same key however it is written
    ("a: !!float abc\n", "a", "cannot read 'abc' as !!float at line 1"),
    ("a: !!bool maybe\n", "a", "cannot read 'maybe' as !!bool"),
    ("a: !!timestamp 2001-13-45\n", "a", "as !!timestamp"),
    ("a: !custom 1\n", "a", "tag !custom at line 1 is not supported"),
    ("a: !!str {b: 1}\n", "a", "tag !!str on a mapping at line 1 is not supported"),
])
def test_loader_errors_name_the_key_path(text: str, key_path: str, fragment: str) -> None:
    with pytest.raises(ConfigError) as info:
        load_yaml(text)
    assert info.value.key_path == key_path and fragment in str(info.value)


def test_syntax_errors_go_through_the_callers_error_factory() -> None:
    with pytest.raises(ScenarioError, match=r"^not valid YAML at line 1, column 7: expected the node content"):
        load_yaml("a: [1,", error=scenario_error)


def test_an_integer_beyond_the_float_range_is_not_finite() -> None:
    # built from Python data (no loader limit): float() would raise OverflowError
    with pytest.raises(ConfigError, match=r"^inner\.size_m: expected a finite number, got "
                       r"int <an integer of 401 digits>"):
        build(Outer, {"inner": {"size_m": 10**400}})
    with pytest.raises(ConfigError, match=r"^n: expected a finite number, got <an integer of 401"):
        Section({"n": -(10**400)}, "").number("n")
