"""Which logs a corpus run reads: files, directories (recursively) and globs.

A file named on the command line is always taken. In a directory, and among a glob's
matches, a file is a log when its suffix is one replay reads (``.log``, ``.candump``,
``.asc``, ``.blf``, ``.csv``, ``.trc``, ``.mf4``, ``.db``), each optionally ``.gz``, and it
is not a simulator truth table (``*_truth.csv``, ``*.truth.csv``) or hidden (a name starting
with '.'); hidden directories and the run's own directory are not entered. A log's truth
table, when one lies beside it, is ``<name>_truth.csv`` or ``<name>.truth.csv`` where
``<name>`` is the log's file name without its log suffix and ``.gz``.
"""

from __future__ import annotations

import glob
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from rtrate.errors import UsageError
from rtrate.logs.files import CANDUMP_SUFFIXES
from rtrate.logs.pycan import reader_suffixes

_GLOB_CHARS = frozenset("*?[")
TRUTH_SUFFIXES = ("_truth.csv", ".truth.csv")


@dataclass(frozen=True, slots=True)
class LogInput:
    """One log of the corpus: its absolute path and the truth table beside it, if any."""

    path: Path
    truth: Path | None


def log_suffixes() -> frozenset[str]:
    """The (lower-case) suffixes of the formats replay reads, without ``.gz``."""
    return frozenset((CANDUMP_SUFFIXES - {""}) | reader_suffixes())


def discover(inputs: Sequence[str], *, exclude: Iterable[Path] = ()) -> list[LogInput]:
    """The logs ``inputs`` name, sorted by path, each once (UsageError for a name that is
    neither a file, a directory nor a glob with matches, or when no log is found)."""
    excluded = {os.path.realpath(p) for p in exclude}
    suffixes = log_suffixes()
    found: dict[str, Path] = {}  # real path → the absolute path as named

    def add(path: Path) -> None:
        found.setdefault(os.path.realpath(path), Path(os.path.abspath(path)))

    for name in inputs:
        path = Path(name)
        if path.is_dir():
            for p in _walk(path, excluded):
                if is_log_name(p.name, suffixes):
                    add(p)
        elif path.exists():
            add(path)
        elif _GLOB_CHARS & set(name):
            matches = sorted(glob.glob(name, recursive=True))
            if not matches:
                raise UsageError(f"{name}: the glob matches nothing")
            for match in matches:
                m = Path(match)
                if m.is_dir():
                    for p in _walk(m, excluded):
                        if is_log_name(p.name, suffixes):
                            add(p)
                elif is_log_name(m.name, suffixes) and not _inside(m, excluded):
                    add(m)
        else:
            raise UsageError(f"{name}: no such file or directory (expected a log, a directory "
                             "or a glob)")
    if not found:
        raise UsageError(f"no logs found in {' '.join(inputs)} (log suffixes: "
                         f"{', '.join(sorted(suffixes))}, each optionally .gz)")
    logs = sorted(found.values())
    return [LogInput(p, truth_for(p, suffixes)) for p in logs]


def is_log_name(name: str, suffixes: frozenset[str] | None = None) -> bool:
    """True for a file name a directory scan takes as a log."""
    lower = name.lower()
    if name.startswith(".") or lower.endswith(TRUTH_SUFFIXES):
        return False
    lower = lower.removesuffix(".gz")
    return Path(lower).suffix in (suffixes if suffixes is not None else log_suffixes())


def truth_for(log: Path, suffixes: frozenset[str] | None = None) -> Path | None:
    """The truth table beside ``log``, or None."""
    name = log.name
    if name.lower().endswith(".gz"):
        name = name[:-3]
    stem = Path(name)
    if stem.suffix.lower() in (suffixes if suffixes is not None else log_suffixes()):
        name = stem.stem
    for suffix in TRUTH_SUFFIXES:
        candidate = log.with_name(name + suffix)
        if candidate.is_file():
            return candidate
    return None


def _walk(top: Path, excluded: set[str]) -> Iterable[Path]:
    """Files under ``top`` in sorted order, not entering hidden or excluded directories."""
    if _inside(top, excluded):
        return
    for root, dirs, files in os.walk(top):
        dirs[:] = sorted(d for d in dirs if not d.startswith(".")
                         and os.path.realpath(os.path.join(root, d)) not in excluded)
        for f in sorted(files):
            yield Path(root, f)


def _inside(path: Path, excluded: set[str]) -> bool:
    real = os.path.realpath(path)
    return any(real == e or real.startswith(e + os.sep) for e in excluded)
