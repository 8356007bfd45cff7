"""The rtrate exception tree.

    RtrateError
    ├── ConfigError        a config key has a wrong type, range or unit (names the key path)
    ├── DbcError           the DBC lacks a message or signal the config names, or its layout is unusable
    ├── LogFormatError     a log line cannot be parsed or a log not read (names the file and line)
    ├── ScenarioError      a simulator scenario or override is invalid (names the key)
    ├── CalibrationError   a calibration fit is impossible or ill-conditioned
    ├── BusError           the CAN bus cannot be opened or used (wraps the OS / python-can error)
    └── UsageError         the command line asks for something unsafe (exit 2), e.g. to overwrite an input

Third-party errors are wrapped with ``raise ... from err``; every message says what was
wrong, where, and what was expected.
"""

from __future__ import annotations


class RtrateError(Exception):
    """Root of every error rtrate raises on purpose."""


class ConfigError(RtrateError):
    """Invalid configuration; ``key_path`` is the dotted path of the offending key."""

    def __init__(self, key_path: str, message: str) -> None:
        super().__init__(f"{key_path}: {message}" if key_path else message)
        self.key_path = key_path
        self.detail = message


class DbcError(RtrateError):
    """The DBC file does not provide what the configuration needs."""


class LogFormatError(RtrateError):
    """A log line could not be parsed or a log not read; ``line_number`` is 1-based (0: the
    file as a whole), counting lines or, with ``unit="record"``, a binary log's records."""

    def __init__(self, source: str, line_number: int, message: str, *, unit: str = "line") -> None:
        if line_number == 0:
            where = source
        elif unit == "line":
            where = f"{source}:{line_number}"
        else:
            where = f"{source}: {unit} {line_number}"
        super().__init__(f"{where}: {message}")
        self.source = source
        self.line_number = line_number
        self.unit = unit
        self.detail = message


class ScenarioError(RtrateError):
    """Invalid simulator scenario or override."""


class CalibrationError(RtrateError):
    """A calibration fit cannot be made or is ill-conditioned."""


class BusError(RtrateError):
    """The CAN bus could not be opened or used."""


class UsageError(RtrateError):
    """The command's arguments ask for something it refuses, such as writing over an input."""
