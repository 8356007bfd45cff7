"""Strict reading of YAML documents: every value names its key path, unknown keys fail.

One schema system for the config loader, the Kalman parameters and the simulator's
scenarios, so that a typo is an error that names the key, the value and what was expected:

* :func:`load_yaml` reads YAML with 1.2-style floats (``4e-5`` is a number, not a string);
* :class:`Section` walks one mapping: typed getters take keys, :meth:`Section.done`
  rejects the keys nobody took;
* :func:`build` constructs a frozen dataclass tree whose fields declare their kind and
  range (:func:`number`, :func:`integer`, :func:`choice`, :func:`text`, :func:`flag`,
  :func:`custom`, :func:`section`), walking each mapping with a Section;
  :func:`to_plain` turns a built tree back into plain data.

Errors are made by an :data:`ErrorFactory` ``(key path, message)``: ConfigError by default,
the simulator passes one that makes ScenarioError.
"""

from __future__ import annotations

import dataclasses
import math
import re
import typing
from collections.abc import Callable, Mapping
from typing import Any, TypeVar

import yaml

from rtrate.errors import ConfigError

T = TypeVar("T")
ErrorFactory = Callable[[str, str], Exception]
"""``(key path, message)`` → the exception to raise."""
Parser = Callable[[Any, str], Any]
"""A custom field's parser: ``(value, key path)`` → the field's value."""


class _Loader(yaml.SafeLoader):
    """SafeLoader that also reads ``4e-5``/``8.0e5`` as floats (YAML 1.2 style), not strings."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(
        r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
        |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
        |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
        |[-+]?\.(?:inf|Inf|INF)
        |\.(?:nan|NaN|NAN))$""",
        re.VERBOSE,
    ),
    list("-+0123456789."),
)


def load_yaml(text: str) -> Any:
    """The YAML document ``text`` (safe types only); raises yaml.YAMLError."""
    return yaml.load(text, Loader=_Loader)


def describe(value: Any) -> str:
    """A short description of a YAML value for error messages."""
    if value is None:
        return "nothing (null)"
    return f"{type(value).__name__} {value!r}"


_ABSENT: Any = object()  # Section.value of a key the document does not have


class Section:
    """A view on one mapping of the document; take keys with the typed getters, then ``done()``."""

    def __init__(self, data: Any, path: str, error: ErrorFactory = ConfigError) -> None:
        if data is None:
            data = {}
        if not isinstance(data, Mapping):
            raise error(path, f"expected a mapping, got {describe(data)}")
        for key in data:
            if not isinstance(key, str):
                raise error(path, f"keys must be strings, got {key!r}")
        self._data: dict[str, Any] = dict(data)
        self._path = path
        self._taken: set[str] = set()
        self._error = error

    def key_path(self, key: str) -> str:
        """Dotted path of ``key`` in this section."""
        return f"{self._path}.{key}" if self._path else key

    def has(self, key: str) -> bool:
        """Whether the document sets ``key`` (to anything but null)."""
        return self._data.get(key) is not None

    def _take(self, key: str, default: Any, required: bool) -> Any:
        self._taken.add(key)
        if key not in self._data or self._data[key] is None:
            if required:
                raise self._error(self.key_path(key), "required key is missing")
            return default
        return self._data[key]

    def section(self, key: str) -> Section:
        """The sub-mapping at ``key`` (an empty one when absent)."""
        return Section(self._take(key, None, False), self.key_path(key), self._error)

    def value(self, key: str) -> Any:
        """The value at ``key`` as written (None for null), or ``_ABSENT`` without the key."""
        self._taken.add(key)
        return self._data.get(key, _ABSENT)

    def raw(self, key: str, default: Any = None) -> Any:
        """The value at ``key`` unchecked (for callers that validate it themselves)."""
        return self._take(key, default, False)

    def number(
        self,
        key: str,
        default: float | None = None,
        *,
        min_value: float | None = None,
        max_value: float | None = None,
        exclusive_min: bool = False,
        unit: str = "",
    ) -> float:
        """A finite real number within the given range."""
        value = self._take(key, default, default is None)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self._error(self.key_path(key), f"expected a number{_u(unit)}, got {describe(value)}")
        number = float(value)
        if not math.isfinite(number):
            raise self._error(self.key_path(key), f"expected a finite number{_u(unit)}, got {value!r}")
        if min_value is not None and (number < min_value or (exclusive_min and number == min_value)):
            relation = ">" if exclusive_min else ">="
            raise self._error(
                self.key_path(key), f"expected a value {relation} {min_value:g}{_u(unit)}, got {value!r}"
            )
        if max_value is not None and number > max_value:
            raise self._error(
                self.key_path(key), f"expected a value <= {max_value:g}{_u(unit)}, got {value!r}"
            )
        return number

    def optional_number(self, key: str, **kwargs: Any) -> float | None:
        """Like :meth:`number` but None when absent or null."""
        if not self.has(key):
            self._taken.add(key)
            return None
        return self.number(key, **kwargs)

    def integer(
        self, key: str, default: int | None = None, *, min_value: int | None = None,
        max_value: int | None = None,
    ) -> int:
        """An integer within the given range (YAML hex literals such as 0xFF50 are integers)."""
        value = self._take(key, default, default is None)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self._error(self.key_path(key), f"expected an integer, got {describe(value)}")
        if min_value is not None and value < min_value:
            raise self._error(self.key_path(key), f"expected an integer >= {min_value}, got {value!r}")
        if max_value is not None and value > max_value:
            raise self._error(self.key_path(key), f"expected an integer <= {max_value}, got {value!r}")
        return value

    def boolean(self, key: str, default: bool | None = None) -> bool:
        """true or false."""
        value = self._take(key, default, default is None)
        if not isinstance(value, bool):
            raise self._error(self.key_path(key), f"expected true or false, got {describe(value)}")
        return value

    def string(self, key: str, default: str | None = None) -> str:
        """A non-empty string."""
        value = self._take(key, default, default is None)
        if not isinstance(value, str) or not value:
            raise self._error(self.key_path(key), f"expected a non-empty string, got {describe(value)}")
        return value

    def optional_string(self, key: str) -> str | None:
        """A non-empty string, or None when absent or null."""
        if not self.has(key):
            self._taken.add(key)
            return None
        return self.string(key)

    def choice(self, key: str, choices: tuple[str, ...], default: str | None = None) -> str:
        """One of ``choices``."""
        value = self.string(key, default)
        if value not in choices:
            raise self._error(
                self.key_path(key), f"expected one of {', '.join(choices)}, got {value!r}"
            )
        return value

    def done(self) -> None:
        """Reject every key that no getter took (typos must not pass silently)."""
        unknown = sorted(set(self._data) - self._taken)
        if unknown:
            known = ", ".join(sorted(self._taken)) or "(none)"
            raise self._error(
                self.key_path(unknown[0]), f"unknown key (expected one of: {known})"
            )


def _u(unit: str) -> str:
    return f" in {unit}" if unit else ""


# -- declarative: frozen dataclasses whose fields carry their schema -------------------
def fail(path: str, value: Any, expected: str, error: ErrorFactory = ConfigError) -> Exception:
    """The error for ``value`` at ``path`` that is not what was ``expected``."""
    return error(path, f"expected {expected}, got {describe(value)}")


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


def check_number(
    value: Any, path: str, meta: Mapping[str, Any], error: ErrorFactory = ConfigError
) -> float | None:
    """Validate one real number against a field's range metadata (keys of :func:`number`)."""
    unit = f" {meta['unit']}" if meta.get("unit") else ""
    if value is None and meta.get("optional"):
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise fail(path, value, f"a number{(' in' + unit) if unit else ''}", error)
    result = float(value)
    lo, hi, lo_open = meta.get("lo"), meta.get("hi"), meta.get("lo_open", False)
    if not math.isfinite(result):
        raise fail(path, value, "a finite number", error)
    too_low = lo is not None and (result < lo or (lo_open and result == lo))
    too_high = hi is not None and result > hi
    if too_low or too_high:
        left = "(" if lo_open else "["
        lo_txt = f"{lo:g}" if lo is not None else "-inf"
        hi_txt = f"{hi:g}" if hi is not None else "inf"
        raise fail(path, value, f"a number in {left}{lo_txt}, {hi_txt}]{unit}", error)
    return result


def _check_integer(value: Any, path: str, meta: Mapping[str, Any], error: ErrorFactory) -> int | None:
    if value is None and meta.get("optional"):
        return None
    lo, hi = meta.get("lo"), meta.get("hi")
    bad_type = isinstance(value, bool) or not isinstance(value, int)
    if bad_type or (lo is not None and value < lo) or (hi is not None and value > hi):
        raise fail(path, value, f"an integer in [{lo}, {hi}]", error)
    return int(value)


def _field_value(
    field: dataclasses.Field[Any], hint: Any, value: Any, path: str, error: ErrorFactory
) -> Any:
    kind = field.metadata.get("kind")
    if kind == "number":
        return check_number(value, path, field.metadata, error)
    if kind == "integer":
        return _check_integer(value, path, field.metadata, error)
    if kind == "choice":
        choices = field.metadata["choices"]
        if not isinstance(value, str) or value not in choices:
            raise fail(path, value, f"one of {', '.join(choices)}", error)
        return value
    if kind == "text":
        if not isinstance(value, str):
            raise fail(path, value, "a string", error)
        return value
    if kind == "flag":
        if not isinstance(value, bool):
            raise fail(path, value, "true or false", error)
        return value
    if kind == "custom":
        return field.metadata["parser"](value, path)
    if kind == "section":
        if value is not None and not isinstance(value, Mapping):
            raise fail(path, value, "a mapping", error)
        return build(hint, {**field.metadata["defaults"], **(value or {})}, path, error)
    raise TypeError(f"field {field.name} has no schema metadata")  # programming error


def build(cls: type[T], data: Any, path: str = "", error: ErrorFactory = ConfigError) -> T:
    """Construct the dataclass ``cls`` from ``data`` (a mapping or null), validating every key."""
    walk = Section(data, path, error)
    fields = dataclasses.fields(cls)  # type: ignore[arg-type]
    written = {field.name: walk.value(field.name) for field in fields}
    walk.done()  # an unknown key is the first error, before any value is checked
    hints = typing.get_type_hints(cls)
    kwargs: dict[str, Any] = {}
    for field in fields:
        value = written[field.name]
        if value is _ABSENT:
            if field.metadata.get("kind") == "section":
                factory: Callable[[], Any] = field.default_factory  # type: ignore[assignment]
                kwargs[field.name] = factory()
            continue
        kwargs[field.name] = _field_value(field, hints[field.name], value,
                                          walk.key_path(field.name), error)
    return cls(**kwargs)


def to_plain(obj: Any) -> Any:
    """A built parameter tree as plain dicts, lists and scalars (for YAML/JSON dumps)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple):
        return [to_plain(item) for item in obj]
    return obj
