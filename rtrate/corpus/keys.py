"""What identifies a corpus result: the input's sha256, the config hash, the rtrate version.

A result computed once for a (input sha256, config hash, rtrate version) is valid for every
later run with the same three, so a re-run skips it. The config hash covers what changes
the output: every validated config value, the DBC by its content (not its path), the
estimator chosen with ``--estimator``; it leaves out the config file's own path, its
comments and layout, and ``log_level``.
"""

from __future__ import annotations

import dataclasses
import enum
import hashlib
import json
import os
import socket
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from rtrate.config.model import Config

CONFIG_HASH_CHARS = 16  # 64 bits: names files, never collides within a corpus
_CHUNK_BYTES = 1 << 20
_NOT_HASHED = frozenset({"source", "log_level"})  # Config fields that never change output


def sha256_file(path: Path) -> str:
    """Hex sha256 of a file's bytes (OSError when unreadable)."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(_CHUNK_BYTES):
            digest.update(chunk)
    return digest.hexdigest()


def config_hash(config: Config) -> str:
    """The first 16 hex digits of sha256 over the canonical JSON of ``config``."""
    text = json.dumps(canonical_config(config), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:CONFIG_HASH_CHARS]


def canonical_config(config: Config) -> dict[str, Any]:
    """``config`` as plain JSON values; files it names are replaced by their sha256."""
    return {f.name: _plain(getattr(config, f.name)) for f in dataclasses.fields(config)
            if f.name not in _NOT_HASHED}


def _plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, Path):
        # a file by its content: the same DBC under another path gives the same hash
        try:
            return {"sha256": sha256_file(value)}
        except OSError:
            return {"path": str(value)}
    if isinstance(value, enum.Enum):
        return _plain(value.value)
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, frozenset, set)):
        items = [_plain(v) for v in value]
        return sorted(items, key=repr) if isinstance(value, (set, frozenset)) else items
    if isinstance(value, float):
        return repr(value)  # exact, and the same on every platform
    if value is None or isinstance(value, (bool, int, str)):
        return value
    raise TypeError(f"config value {value!r} of type {type(value).__name__} cannot be hashed")


def result_key(input_sha256: str, cfg_hash: str, version: str) -> str:
    """The file stem of one result: ``<input sha256>-<config hash>-v<version>``."""
    return f"{input_sha256}-{cfg_hash}-v{version}"


def partial_name(final: Path) -> Path:
    """The temporary name a file is written under until complete (host and pid in it, so
    two workers never share one, and a dead worker's leftover says whose it was)."""
    return final.with_name(f".{final.name}.partial-{socket.gethostname()}-{os.getpid()}")


PARTIAL_MARK = ".partial-"
