"""Bounded reading of the small text files rtrate is configured with: config, DBC, scenario.

A path in a config or on the command line can name anything: ``/dev/zero``, ``/dev/urandom``,
a FIFO, a large log given by mistake. Each of these files is read with at most its limit
plus one byte in memory, and one longer than its limit is refused before it is parsed
(an ``OSError`` with ``errno.EFBIG`` whose ``strerror`` states the limit), so neither memory
nor parsing time depends on what the path names. The limits are far above any real file
of the kind (the bundled config is 7 KB, the bundled DBC 9 KB; a whole vehicle's DBC is a
few MB) and small enough that the pure-Python YAML parser reads a file at the limit in a
few seconds.
"""

from __future__ import annotations

import errno
import fcntl
import os
from pathlib import Path

CONFIG_MAX_BYTES = 256 * 1024
SCENARIO_MAX_BYTES = 256 * 1024
DBC_MAX_BYTES = 4 * 1024 * 1024

_CHUNK = 64 * 1024


def size_text(n_bytes: int) -> str:
    """``256 KiB``, ``4 MiB``: a limit as the messages state it."""
    if n_bytes % (1024 * 1024) == 0:
        return f"{n_bytes // (1024 * 1024)} MiB"
    if n_bytes % 1024 == 0:
        return f"{n_bytes // 1024} KiB"
    return f"{n_bytes} bytes"


def read_bounded(path: Path | str, max_bytes: int, what: str) -> bytes:
    """The bytes of the file at ``path``, refusing one longer than ``max_bytes``.

    ``what`` names the kind of file in the message ("a config file"). Opening does not block
    on a FIFO without a writer. Raises OSError as the system reports it, or with
    ``errno.EFBIG`` for a file over the limit (after reading at most ``max_bytes + 1``).
    """
    flags = os.O_RDONLY | os.O_CLOEXEC | os.O_NONBLOCK | getattr(os, "O_NOCTTY", 0)
    fd = os.open(path, flags)
    try:
        # O_NONBLOCK only so that opening a FIFO cannot hang; reads block as usual
        fcntl.fcntl(fd, fcntl.F_SETFL, fcntl.fcntl(fd, fcntl.F_GETFL) & ~os.O_NONBLOCK)
        chunks: list[bytes] = []
        total = 0
        while True:
            chunk = os.read(fd, min(_CHUNK, max_bytes + 1 - total))
            if not chunk:
                break
            chunks.append(chunk)
            total += len(chunk)
            if total > max_bytes:
                raise OSError(errno.EFBIG, f"larger than {size_text(max_bytes)}, the limit "
                              f"for {what}", str(path))
    finally:
        os.close(fd)
    return b"".join(chunks)


def decode_utf8(data: bytes) -> str:
    """``data`` as UTF-8 text; ValueError naming the first bad byte's line and column."""
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as err:
        line, column = line_column(data, err.start)
        raise ValueError(f"not UTF-8 text: byte 0x{data[err.start]:02x} at line {line}, "
                         f"column {column} (expected UTF-8)") from None


def line_column(data: bytes | str, offset: int) -> tuple[int, int]:
    """1-based (line, column) of ``offset`` in ``data`` (columns count bytes or characters)."""
    newline = b"\n" if isinstance(data, bytes) else "\n"
    line_start = data.rfind(newline, 0, offset) + 1  # type: ignore[arg-type]
    return data.count(newline, 0, offset) + 1, offset - line_start + 1  # type: ignore[arg-type]
