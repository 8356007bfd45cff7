"""Scenarios by name (bundled YAML) or from a YAML file, with ``key.path=value`` overrides.

A scenario file is a partial :class:`~rtrate.sim.params.Scenario` tree; absent keys take
the defaults (the paper's device and chamber). ``base: NAME`` (a bundled name or a path
relative to the file) inherits another scenario, which this file then overrides key by
key (lists are replaced whole). Everything is validated once into frozen dataclasses;
errors are :class:`~rtrate.errors.ScenarioError` naming the key path, value and expectation.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from rtrate.config.schema import build, describe, load_yaml
from rtrate.errors import ScenarioError
from rtrate.sim.params import Scenario, scenario_error
from rtrate.textfiles import SCENARIO_MAX_BYTES, decode_utf8, read_bounded

BUNDLED_DIR = Path(__file__).resolve().parent / "scenarios"
SENSOR_IDS = frozenset((0x0CFF5080, 0x0CFF5181, 0x18FF5282, 0x0CFF6090, 0x18FF6190))
_MAX_BASE_DEPTH = 8


def bundled_names() -> list[str]:
    """Names of the bundled scenarios, sorted."""
    return sorted(path.stem for path in BUNDLED_DIR.glob("*.yaml"))


def list_scenarios() -> list[tuple[str, str]]:
    """(name, description) of every bundled scenario."""
    return [(name, load_scenario(name).description) for name in bundled_names()]


def _read_yaml(path: Path) -> dict[str, Any]:
    """The top-level mapping of a scenario file (bounded read, UTF-8, the strict loader)."""
    try:
        text = decode_utf8(read_bounded(path, SCENARIO_MAX_BYTES, "a scenario file"))
    except OSError as err:
        raise ScenarioError(f"{path}: cannot read scenario file: {err.strerror or err}") from err
    except ValueError as err:
        raise ScenarioError(f"{path}: cannot read scenario file: {err}") from None
    try:
        data = load_yaml(text, error=scenario_error)
    except ScenarioError as err:
        raise ScenarioError(f"{path}: {err}") from None
    if data is None:
        raise ScenarioError(f"{path}: the scenario file is empty (expected a mapping; "
                            "'base: paper' for the paper's case)")
    if not isinstance(data, dict):
        raise ScenarioError(f"{path}: expected a mapping at the top level, got {describe(data)}")
    return data


def _resolve(ref: str, relative_to: Path | None) -> Path:
    """The file of scenario ``ref``: a bundled name, or a path (relative to a base file)."""
    if ref.endswith((".yaml", ".yml")) or "/" in ref:
        path = Path(ref)
        if not path.is_absolute() and relative_to is not None:
            path = relative_to.parent / path
        return path
    path = BUNDLED_DIR / f"{ref}.yaml"
    if not path.is_file():
        raise ScenarioError(f"scenario {ref!r}: no such bundled scenario (expected one of: "
                            f"{', '.join(bundled_names())}, or a .yaml file)")
    return path


def deep_merge(base: Mapping[str, Any], top: Mapping[str, Any]) -> dict[str, Any]:
    """``top`` over ``base``: mappings merge key by key, anything else is replaced."""
    out = dict(base)
    for key, value in top.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = value
    return out


def scenario_tree(ref: str | Path, relative_to: Path | None = None, depth: int = 0) -> dict:
    """The merged raw tree of scenario ``ref`` (its ``base`` chain resolved)."""
    if depth > _MAX_BASE_DEPTH:
        raise ScenarioError(f"{ref}: base: chain deeper than {_MAX_BASE_DEPTH} (a cycle?)")
    path = ref if isinstance(ref, Path) else _resolve(ref, relative_to)
    data = _read_yaml(path)
    data.setdefault("name", path.stem)
    base = data.pop("base", None)
    if base is None:
        return data
    if not isinstance(base, str) or not base:
        raise ScenarioError(f"{path}: base: expected a scenario name or file, got "
                            f"{describe(base)}")
    parent = scenario_tree(base, path, depth + 1)
    return deep_merge(parent, data)


def parse_override(text: str) -> tuple[list[str], Any]:
    """``key.path=value`` → (path parts, YAML-parsed value)."""
    key, sep, raw = text.partition("=")
    parts = key.strip().split(".")
    if not sep or not all(parts):
        raise ScenarioError(f"--set {text!r}: expected key.path=value")
    try:
        value = load_yaml(raw, error=scenario_error) if raw.strip() else None
    except ScenarioError as err:
        raise ScenarioError(f"--set {text!r}: value: {err}") from None
    return parts, value


def apply_overrides(tree: Mapping[str, Any], overrides: Sequence[str]) -> dict[str, Any]:
    """A copy of ``tree`` with each ``key.path=value`` override set."""
    out = deep_merge({}, tree)
    for text in overrides:
        parts, value = parse_override(text)
        node: dict[str, Any] = out
        for depth, part in enumerate(parts[:-1]):
            child = node.get(part)
            if child is None:
                child = node[part] = {}
            elif isinstance(child, Mapping):
                child = node[part] = dict(child)
            else:
                where = ".".join(parts[: depth + 1])
                raise ScenarioError(f"--set {text!r}: {where} is a value, not a section")
            node = child
        node[parts[-1]] = value
    return out


def load_scenario(ref: str | Path, overrides: Sequence[str] = ()) -> Scenario:
    """Scenario ``ref`` (bundled name or YAML file) with ``overrides``, validated."""
    tree = scenario_tree(Path(ref) if isinstance(ref, Path) else ref)
    return scenario_from_tree(apply_overrides(tree, overrides))


def scenario_from_tree(tree: Mapping[str, Any]) -> Scenario:
    """Validate a raw scenario tree into a :class:`Scenario` (including cross-field rules)."""
    scenario = build(Scenario, tree, error=scenario_error)
    check_consistency(scenario)
    return scenario


def check_consistency(s: Scenario) -> None:
    """Rules between keys that a single field's range cannot express."""
    if s.supply.pressure_pa <= s.ambient.pressure_pa:
        raise ScenarioError(f"supply.pressure_pa: expected more than ambient.pressure_pa = "
                            f"{s.ambient.pressure_pa:g} Pa (absolute), got {s.supply.pressure_pa!r}")
    h, out = s.integration.step_s, s.integration.truth_step_s
    ratio = out / h
    if ratio < 1.0 - 1e-9 or abs(ratio - round(ratio)) > 1e-6:
        raise ScenarioError(f"integration.truth_step_s: expected a whole multiple of "
                            f"integration.step_s = {h:g} s, got {out!r}")
    if s.chamber.x0_m + s.chamber.stroke_m <= 0.0 or s.chamber.slack_m > s.chamber.stroke_m:
        raise ScenarioError(f"chamber.slack_m: expected at most chamber.stroke_m = "
                            f"{s.chamber.stroke_m:g} m, got {s.chamber.slack_m!r}")
    for name in ("pi", "pd", "ti"):
        sensor = getattr(s.sensors, name)
        if sensor.jitter_s >= sensor.period_s:
            raise ScenarioError(f"sensors.{name}.jitter_s: expected less than sensors.{name}."
                                f"period_s = {sensor.period_s:g} s, got {sensor.jitter_s!r}")
        if sensor.phase_s is not None and sensor.phase_s >= sensor.period_s:
            raise ScenarioError(f"sensors.{name}.phase_s: expected less than sensors.{name}."
                                f"period_s = {sensor.period_s:g} s, got {sensor.phase_s!r}")
    for name in ("pi", "pd"):
        sensor = getattr(s.sensors, name)
        if not sensor.adc_max_pa > sensor.adc_min_pa:
            raise ScenarioError(f"sensors.{name}.adc_max_pa: expected more than sensors.{name}."
                                f"adc_min_pa = {sensor.adc_min_pa:g} Pa, got {sensor.adc_max_pa!r}")
    for index, (can_id, _) in enumerate(s.background.messages):
        if can_id in SENSOR_IDS:
            raise ScenarioError(f"background.messages[{index}][0]: expected an identifier not "
                                f"used by the CAN matrix, got 0x{can_id:08X}")
    if not math.isfinite(s.duration_s / h) or s.duration_s / h > 5e7:
        raise ScenarioError(f"duration_s: expected at most {5e7 * h:g} s at integration.step_s "
                            f"= {h:g} s, got {s.duration_s!r}")
