"""Strict construction of frozen parameter dataclasses from YAML data (scenario validation).

Each parameter field declares its range or choices with :func:`number`, :func:`integer`,
:func:`choice`, :func:`flag` or :func:`custom`; :func:`build` walks a mapping into the
dataclass tree, rejects unknown keys and reports every bad value as a
:class:`~rtrate.errors.ScenarioError` that names the key path, the value and what was
expected. :func:`to_plain` turns a built tree back into plain YAML-able data.
"""

from __future__ import annotations

import dataclasses
import math
import re
import typing
from collections.abc import Callable, Mapping
from typing import Any, TypeVar

from rtrate.errors import ScenarioError

T = TypeVar("T")
_YAML11_EXPONENT = re.compile(r"[-+]?[0-9]+(\.[0-9]*)?[eE][-+]?[0-9]+")
Parser = Callable[[Any, str], Any]


def describe(value: Any) -> str:
    """A short human description of a YAML value for error messages."""
    if value is None:
        return "null"
    return f"{type(value).__name__} {value!r}"


def fail(path: str, value: Any, expected: str) -> ScenarioError:
    """The error for ``value`` at ``path`` that is not what was ``expected``."""
    return ScenarioError(f"{path}: expected {expected}, got {describe(value)}")


def number(
    default: float | None,
    lo: float | None = None,
    hi: float | None = None,
    *,
    lo_open: bool = False,
    unit: str = "",
    optional: bool = False,
) -> Any:
    """A real-valued field in [lo, hi] (``lo_open``: lo excluded); ``optional`` allows null."""
    meta = {"kind": "number", "lo": lo, "hi": hi, "lo_open": lo_open, "unit": unit,
            "optional": optional}
    return dataclasses.field(default=default, metadata=meta)


def integer(
    default: int | None, lo: int | None = None, hi: int | None = None, *, optional: bool = False
) -> Any:
    """An integer field in [lo, hi]; ``optional`` allows null."""
    meta = {"kind": "integer", "lo": lo, "hi": hi, "optional": optional}
    return dataclasses.field(default=default, metadata=meta)


def choice(default: str, choices: tuple[str, ...]) -> Any:
    """A string field that must be one of ``choices``."""
    return dataclasses.field(default=default, metadata={"kind": "choice", "choices": choices})


def text(default: str) -> Any:
    """A free string field."""
    return dataclasses.field(default=default, metadata={"kind": "text"})


def flag(default: bool) -> Any:
    """A boolean field."""
    return dataclasses.field(default=default, metadata={"kind": "flag"})


def custom(default: Any, parser: Parser) -> Any:
    """A field parsed by ``parser(value, path)`` (lists such as valve schedules)."""
    return dataclasses.field(default=default, metadata={"kind": "custom", "parser": parser})


def section(cls: type[Any], **defaults: Any) -> Any:
    """A nested parameter dataclass; ``defaults`` replace the class's own for this use."""
    return dataclasses.field(default_factory=lambda: cls(**defaults),
                             metadata={"kind": "section", "defaults": defaults})


def check_number(value: Any, path: str, meta: Mapping[str, Any]) -> float | None:
    """Validate one real number against a field's range metadata."""
    unit = f" {meta['unit']}" if meta.get("unit") else ""
    if value is None and meta.get("optional"):
        return None
    if isinstance(value, str) and _YAML11_EXPONENT.fullmatch(value.strip()):
        value = float(value)  # YAML 1.1 reads 2e-5 (no dot) as a string; mean the number
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise fail(path, value, f"a number{(' in' + unit) if unit else ''}")
    result = float(value)
    lo, hi, lo_open = meta.get("lo"), meta.get("hi"), meta.get("lo_open", False)
    if not math.isfinite(result):
        raise fail(path, value, "a finite number")
    too_low = lo is not None and (result < lo or (lo_open and result == lo))
    too_high = hi is not None and result > hi
    if too_low or too_high:
        left = "(" if lo_open else "["
        lo_txt = f"{lo:g}" if lo is not None else "-inf"
        hi_txt = f"{hi:g}" if hi is not None else "inf"
        raise fail(path, value, f"a number in {left}{lo_txt}, {hi_txt}]{unit}")
    return result


def _check_integer(value: Any, path: str, meta: Mapping[str, Any]) -> int | None:
    if value is None and meta.get("optional"):
        return None
    lo, hi = meta.get("lo"), meta.get("hi")
    bad_type = isinstance(value, bool) or not isinstance(value, int)
    if bad_type or (lo is not None and value < lo) or (hi is not None and value > hi):
        raise fail(path, value, f"an integer in [{lo}, {hi}]")
    return int(value)


def _field_value(field: dataclasses.Field[Any], hint: Any, value: Any, path: str) -> Any:
    kind = field.metadata.get("kind")
    if kind == "number":
        return check_number(value, path, field.metadata)
    if kind == "integer":
        return _check_integer(value, path, field.metadata)
    if kind == "choice":
        choices = field.metadata["choices"]
        if not isinstance(value, str) or value not in choices:
            raise fail(path, value, f"one of {', '.join(choices)}")
        return value
    if kind == "text":
        if not isinstance(value, str):
            raise fail(path, value, "a string")
        return value
    if kind == "flag":
        if not isinstance(value, bool):
            raise fail(path, value, "true or false")
        return value
    if kind == "custom":
        return field.metadata["parser"](value, path)
    if kind == "section":
        if value is not None and not isinstance(value, Mapping):
            raise fail(path, value, "a mapping")
        return build(hint, {**field.metadata["defaults"], **(value or {})}, path)
    raise TypeError(f"field {field.name} has no schema metadata")  # programming error


def build(cls: type[T], data: Any, path: str = "") -> T:
    """Construct ``cls`` from ``data`` (a mapping or null), validating every key."""
    where = path or "scenario"
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise fail(where, data, "a mapping")
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    for key in data:
        if key not in fields:
            key_path = f"{path}.{key}" if path else str(key)
            raise ScenarioError(f"{key_path}: unknown key (expected one of: "
                                f"{', '.join(sorted(fields))})")
    hints = typing.get_type_hints(cls)
    kwargs: dict[str, Any] = {}
    for name, field in fields.items():
        if name not in data:
            if field.metadata.get("kind") == "section":
                factory: Callable[[], Any] = field.default_factory  # type: ignore[assignment]
                kwargs[name] = factory()
            continue
        kwargs[name] = _field_value(field, hints[name], data[name],
                                    f"{path}.{name}" if path else name)
    return cls(**kwargs)


def to_plain(obj: Any) -> Any:
    """A built parameter tree as plain dicts, lists and scalars (for YAML/JSON dumps)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple):
        return [to_plain(item) for item in obj]
    return obj
