"""Strict reading of a YAML mapping: every access names its key path, unknown keys fail.

Used by the config loader (and the simulator's scenarios) so that a typo in a vehicle
config is an error that names the key, the value and what was expected.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from rtrate.errors import ConfigError


class Section:
    """A view on one mapping of the document; take keys with the typed getters, then ``done()``."""

    def __init__(self, data: Any, path: str) -> None:
        if data is None:
            data = {}
        if not isinstance(data, Mapping):
            raise ConfigError(path, f"expected a mapping, got {_describe(data)}")
        for key in data:
            if not isinstance(key, str):
                raise ConfigError(path, f"keys must be strings, got {key!r}")
        self._data: dict[str, Any] = dict(data)
        self._path = path
        self._taken: set[str] = set()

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
                raise ConfigError(self.key_path(key), "required key is missing")
            return default
        return self._data[key]

    def section(self, key: str) -> Section:
        """The sub-mapping at ``key`` (an empty one when absent)."""
        return Section(self._take(key, None, False), self.key_path(key))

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
            raise ConfigError(self.key_path(key), f"expected a number{_u(unit)}, got {_describe(value)}")
        number = float(value)
        if not math.isfinite(number):
            raise ConfigError(self.key_path(key), f"expected a finite number{_u(unit)}, got {value!r}")
        if min_value is not None and (number < min_value or (exclusive_min and number == min_value)):
            relation = ">" if exclusive_min else ">="
            raise ConfigError(
                self.key_path(key), f"expected a value {relation} {min_value:g}{_u(unit)}, got {value!r}"
            )
        if max_value is not None and number > max_value:
            raise ConfigError(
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
            raise ConfigError(self.key_path(key), f"expected an integer, got {_describe(value)}")
        if min_value is not None and value < min_value:
            raise ConfigError(self.key_path(key), f"expected an integer >= {min_value}, got {value!r}")
        if max_value is not None and value > max_value:
            raise ConfigError(self.key_path(key), f"expected an integer <= {max_value}, got {value!r}")
        return value

    def boolean(self, key: str, default: bool | None = None) -> bool:
        """true or false."""
        value = self._take(key, default, default is None)
        if not isinstance(value, bool):
            raise ConfigError(self.key_path(key), f"expected true or false, got {_describe(value)}")
        return value

    def string(self, key: str, default: str | None = None) -> str:
        """A non-empty string."""
        value = self._take(key, default, default is None)
        if not isinstance(value, str) or not value:
            raise ConfigError(self.key_path(key), f"expected a non-empty string, got {_describe(value)}")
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
            raise ConfigError(
                self.key_path(key), f"expected one of {', '.join(choices)}, got {value!r}"
            )
        return value

    def done(self) -> None:
        """Reject every key that no getter took (typos must not pass silently)."""
        unknown = sorted(set(self._data) - self._taken)
        if unknown:
            known = ", ".join(sorted(self._taken)) or "(none)"
            raise ConfigError(
                self.key_path(unknown[0]), f"unknown key (expected one of: {known})"
            )


def _u(unit: str) -> str:
    return f" in {unit}" if unit else ""


def _describe(value: Any) -> str:
    if value is None:
        return "nothing (null)"
    return f"{type(value).__name__} {value!r}"
