"""Strict reading of YAML documents: every value names its key path, unknown keys fail.

One schema system for the config loader, the Kalman parameters and the simulator's
scenarios, so that a typo is an error that names the key, the value and what was expected:

* :func:`load_yaml` reads YAML with 1.2-style floats (``4e-5`` is a number, not a string)
  and refuses, naming the key path, what PyYAML would take silently or fail on with a
  traceback: duplicate keys, aliases expanding beyond a small budget, nesting deeper than
  :data:`MAX_DEPTH`, unknown tags, scalars their tag cannot be built from;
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
from rtrate.textfiles import line_column

T = TypeVar("T")
ErrorFactory = Callable[[str, str], Exception]
"""``(key path, message)`` → the exception to raise."""
Parser = Callable[[Any, str], Any]
"""A custom field's parser: ``(value, key path)`` → the field's value."""


MAX_DEPTH = 32
"""Deepest nesting of mappings and sequences a document may have (rtrate's files use 5)."""
MAX_ALIAS_NODES = 10_000
"""Most nodes a document's aliases may stand for, each use counting its whole subtree."""
MAX_INT_CHARS = 100
"""Longest integer literal (far beyond any value a key accepts; Python's own limit is 4300)."""

_TAG = "tag:yaml.org,2002:"
_SCALAR_TAGS = frozenset(_TAG + t for t in ("str", "int", "float", "bool", "null", "binary",
                                            "timestamp"))
_MAPPING_TAGS = frozenset(_TAG + t for t in ("map", "set"))
_SEQUENCE_TAGS = frozenset(_TAG + t for t in ("seq", "omap", "pairs"))
_MERGE_TAG = _TAG + "merge"
_CONSTRUCT_ERRORS = (ValueError, TypeError, KeyError, AttributeError, OverflowError,
                     yaml.YAMLError)


class _DocumentError(Exception):
    """A document rtrate refuses to read: ``key_path`` and ``message`` for the ErrorFactory."""

    def __init__(self, key_path: str, message: str) -> None:
        super().__init__(key_path, message)
        self.key_path = key_path
        self.message = message


def _join(path: str, key: Any) -> str:
    """``path.key`` (``key`` alone at the top), or ``path[index]`` for a sequence item."""
    if isinstance(key, int) and not isinstance(key, bool):
        return f"{path}[{key}]"
    return f"{path}.{key}" if path else str(key)


def _line(node: yaml.Node) -> int:
    return node.start_mark.line + 1


def _tag(tag: str) -> str:
    """``!!int`` for YAML's own tags, others as written."""
    return "!!" + tag.removeprefix(_TAG) if tag.startswith(_TAG) else tag


class _Loader(yaml.SafeLoader):
    """SafeLoader that reads ``4e-5``/``8.0e5`` as floats (YAML 1.2 style), not strings, and
    refuses to compose a document nested deeper than :data:`MAX_DEPTH` (PyYAML's composer
    recurses: 3000 levels would be a RecursionError)."""

    def __init__(self, stream: str) -> None:
        super().__init__(stream)
        self._segments: list[Any] = []  # where the node being composed sits (depth check)

    def compose_node(self, parent: yaml.Node | None, index: Any) -> yaml.Node | None:
        """Compose one node, refusing to go deeper than MAX_DEPTH."""
        if isinstance(index, yaml.ScalarNode):
            segment: Any = index.value
        elif isinstance(index, int) and not isinstance(index, bool):
            segment = index
        else:
            segment = "?" if parent is not None else None  # a mapping's key, or the root
        self._segments.append(segment)
        try:
            if len(self._segments) > MAX_DEPTH:
                path = ""
                for part in self._segments[1:]:
                    path = _join(path, part)
                mark = self.peek_event().start_mark
                raise _DocumentError(path, f"nested deeper than {MAX_DEPTH} levels at line "
                                     f"{mark.line + 1} (expected at most {MAX_DEPTH})")
            return super().compose_node(parent, index)
        finally:
            self._segments.pop()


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


class _Check:
    """One walk over a composed document before anything is constructed from it.

    Refuses what PyYAML would accept silently or fail on with a traceback: a key written
    twice in one mapping (PyYAML keeps the later one), aliases standing for more than
    :data:`MAX_ALIAS_NODES` nodes (a "billion laughs" document is a few hundred bytes),
    an alias inside its own anchor, tags other than YAML's standard ones, and scalars their
    tag cannot be built from (``!!int 1.5``, an integer of thousands of digits).
    """

    def __init__(self, loader: _Loader) -> None:
        self._loader = loader
        self._seen: set[int] = set()
        self._alias_nodes = 0

    def node(self, node: yaml.Node, path: str, ancestors: frozenset[int] = frozenset()) -> None:
        """Check ``node`` (at key path ``path``) and everything under it."""
        if id(node) in self._seen:
            self._alias(node, path, ancestors)
            return
        self._seen.add(id(node))
        if isinstance(node, yaml.ScalarNode):
            self._scalar(node, path)
            return
        allowed = _MAPPING_TAGS if isinstance(node, yaml.MappingNode) else _SEQUENCE_TAGS
        if node.tag not in allowed:
            kind = "mapping" if isinstance(node, yaml.MappingNode) else "sequence"
            raise _DocumentError(path, f"tag {_tag(node.tag)} on a {kind} at line {_line(node)} "
                                 "is not supported")
        inner = ancestors | {id(node)}
        if isinstance(node, yaml.MappingNode):
            self._mapping(node, path, inner)
        else:
            for index, item in enumerate(node.value):
                self.node(item, _join(path, index), inner)

    def _mapping(self, node: yaml.MappingNode, path: str, inner: frozenset[int]) -> None:
        first_line: dict[Any, int] = {}
        for key_node, value_node in node.value:
            if isinstance(key_node, yaml.ScalarNode) and key_node.tag == _MERGE_TAG:
                self.node(value_node, _join(path, "<<"), inner)
                continue
            self.node(key_node, _join(path, "?"), inner)
            key = self._loader.construct_object(key_node) if isinstance(
                key_node, yaml.ScalarNode) else None
            where = f"{path}.{key}" if path else str(key)
            try:
                duplicate = key is not None and key in first_line
            except TypeError:  # unhashable: construction reports it
                duplicate = False
            if duplicate:
                raise _DocumentError(where, f"duplicate key: written at line {first_line[key]} "
                                     f"and again at line {_line(key_node)} (a key may be "
                                     "written once per mapping)")
            if key is not None:
                first_line[key] = _line(key_node)
            self.node(value_node, where, inner)

    def _scalar(self, node: yaml.ScalarNode, path: str) -> None:
        if node.tag not in _SCALAR_TAGS:
            raise _DocumentError(path, f"tag {_tag(node.tag)} at line {_line(node)} is not supported")
        if node.tag == _TAG + "int" and len(node.value) > MAX_INT_CHARS:
            raise _DocumentError(path, f"expected a number, got an integer of {len(node.value)} "
                                 f"characters at line {_line(node)} (at most {MAX_INT_CHARS})")
        try:
            self._loader.construct_object(node)
        except _CONSTRUCT_ERRORS as err:
            value = node.value if len(node.value) <= 40 else node.value[:40] + "..."
            raise _DocumentError(path, f"cannot read {value!r} as {_tag(node.tag)} at line "
                                 f"{_line(node)}: "
                                 f"{getattr(err, 'problem', None) or err}") from None

    def _alias(self, node: yaml.Node, path: str, ancestors: frozenset[int]) -> None:
        if id(node) in ancestors:
            raise _DocumentError(path, f"alias at line {_line(node)} refers to a node that "
                                 "contains it (a recursive structure)")
        stack = [node]
        while stack:  # every node the alias stands for, with repetitions
            current = stack.pop()
            self._alias_nodes += 1
            if self._alias_nodes > MAX_ALIAS_NODES:
                raise _DocumentError(path, f"aliases stand for more than {MAX_ALIAS_NODES} "
                                     "nodes in this document (expected a document without "
                                     "exponential alias expansion)")
            if isinstance(current, yaml.SequenceNode):
                stack.extend(current.value)
            elif isinstance(current, yaml.MappingNode):
                for key_node, value_node in current.value:
                    stack.extend((key_node, value_node))


def load_yaml(text: str, error: ErrorFactory = ConfigError) -> Any:
    """The YAML document ``text`` (safe types only; None for an empty document).

    Everything wrong is raised through ``error(key path, message)``: syntax (with line and
    column), nesting deeper than :data:`MAX_DEPTH`, duplicate keys, aliases beyond
    :data:`MAX_ALIAS_NODES`, tags other than YAML's standard ones and scalars their tag
    cannot be built from; a mapping's keys are written once each.
    """
    loader: _Loader | None = None
    try:
        loader = _Loader(text)
        root = loader.get_single_node()
        if root is None:
            return None
        _Check(loader).node(root, "")
        return loader.construct_document(root)
    except _DocumentError as err:
        raise error(err.key_path, err.message) from None
    except yaml.reader.ReaderError as err:
        line, column = line_column(text, err.position)
        raise error("", f"not valid YAML at line {line}, column {column}: character "
                    f"#x{err.character:04x} is not allowed (control characters and NUL are "
                    "not YAML text)") from None
    except yaml.MarkedYAMLError as err:
        mark = err.problem_mark or err.context_mark
        at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        raise error("", f"not valid YAML{at}: {err.problem or err.context}") from None
    except yaml.YAMLError as err:
        raise error("", f"not valid YAML: {err}") from None
    finally:
        if loader is not None:
            loader.dispose()


def describe(value: Any) -> str:
    """A short description of a YAML value for error messages (long values cut short)."""
    if value is None:
        return "nothing (null)"
    return f"{type(value).__name__} {shown(value)}"


def shown(value: Any, limit: int = 60) -> str:
    """``repr(value)``, cut to about ``limit`` characters (a value may be a long list)."""
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) >= 10**limit:
        return f"<an integer of {len(str(abs(value)))} digits>"
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + "..."


def _real(value: Any) -> float | None:
    """``value`` as a float if it is a YAML number (not a bool), else None; ±inf for an
    integer beyond the float range, which the finiteness check then refuses."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    try:
        return float(value)
    except OverflowError:
        return math.inf if value > 0 else -math.inf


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
        number = _real(value)
        if number is None:
            raise self._error(self.key_path(key), f"expected a number{_u(unit)}, got {describe(value)}")
        if not math.isfinite(number):
            raise self._error(self.key_path(key), f"expected a finite number{_u(unit)}, got {shown(value)}")
        if min_value is not None and (number < min_value or (exclusive_min and number == min_value)):
            relation = ">" if exclusive_min else ">="
            raise self._error(
                self.key_path(key), f"expected a value {relation} {min_value:g}{_u(unit)}, got {shown(value)}"
            )
        if max_value is not None and number > max_value:
            raise self._error(
                self.key_path(key), f"expected a value <= {max_value:g}{_u(unit)}, got {shown(value)}"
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
            raise self._error(self.key_path(key), f"expected an integer >= {min_value}, got {shown(value)}")
        if max_value is not None and value > max_value:
            raise self._error(self.key_path(key), f"expected an integer <= {max_value}, got {shown(value)}")
        return value

    def boolean(self, key: str, default: bool | None = None) -> bool:
        """true or false."""
        value = self._take(key, default, default is None)
        if not isinstance(value, bool):
            raise self._error(self.key_path(key), f"expected true or false, got {describe(value)}")
        return value

    def string(self, key: str, default: str | None = None) -> str:
        """A non-empty string without control characters (names, paths: NUL is no part of one)."""
        value = self._take(key, default, default is None)
        if not isinstance(value, str) or not value or _has_control(value):
            raise self._error(self.key_path(key), "expected a non-empty string without control "
                              f"characters, got {describe(value)}")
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
                self.key_path(key), f"expected one of {', '.join(choices)}, got {shown(value)}"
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


def _has_control(text: str, allowed: str = "") -> bool:
    """Whether ``text`` holds a control character (C0, DEL, C1) not in ``allowed``."""
    return any((ch < " " or "\x7f" <= ch <= "\x9f") and ch not in allowed for ch in text)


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
    result = _real(value)
    if result is None:
        raise fail(path, value, f"a number{(' in' + unit) if unit else ''}", error)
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
        if not isinstance(value, str) or _has_control(value, "\t\n"):
            raise fail(path, value, "a string (no control characters but tab and newline)", error)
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
