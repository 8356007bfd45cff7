"""Reading and writing CAN logs: candump -L text (own parser) and python-can's formats.

    LogReader(path)      iterable of CanFrame, BadLine and DropCount, with LogStats
    iter_log(path)       the same as a generator
    CandumpWriter(path)  listener-style writer of candump -L lines, stop() to close

A ``.log``/``.candump`` file (or no suffix) is candump -L text, parsed by rtrate.logs.candump,
where the line forms and the frame conventions are described. Other suffixes (.asc, .blf,
.csv, .trc, .mf4, .db, each optionally .gz) go to python-can's reader for that suffix
(rtrate.logs.pycan), whose messages are converted to CanFrame by the same conventions.
``id_filter`` compares the bare id (standard and extended alike) and never drops error
frames. The names of rtrate.logs.candump that readers of logs use are re-exported here.
"""

from __future__ import annotations

import gzip
import io
import os
import zlib
from collections.abc import Generator, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Self, TextIO

from can.io.generic import MessageReader

from rtrate.errors import LogFormatError, RtrateError
from rtrate.logs.candump import (
    CAN_EFF_MASK,
    CAN_ERR_FLAG,
    CAN_SFF_MASK,
    FD_LENGTHS,
    BadLine,
    DropCount,
    LogItem,
    Marker,
    bad_line,
    format_candump_line,
    frame_problem,
    parse_candump_line,
    parse_line,
)
from rtrate.logs.pycan import from_message, open_reader, reader_suffixes, reader_type
from rtrate.values import CanFrame

__all__ = [
    "CANDUMP_SUFFIXES", "CAN_EFF_MASK", "CAN_ERR_FLAG", "CAN_SFF_MASK", "FD_LENGTHS", "BadLine",
    "CandumpWriter", "DropCount", "LogItem", "LogReader", "LogStats", "format_candump_line",
    "frame_problem", "iter_log", "parse_candump_line",
]

CANDUMP_SUFFIXES = frozenset(("", ".log", ".candump"))


@dataclass(frozen=True, slots=True)
class LogStats:
    """What a reader has seen so far (python-can formats count records as lines)."""

    lines: int = 0
    frames: int = 0
    skipped_by_filter: int = 0
    bad_lines: int = 0
    dropcount_total: int = 0
    ignored_lines: int = 0  # blank and comment lines


class LogReader:
    """A log file opened for one pass, with running :class:`LogStats` and byte progress.

    ``close()`` is idempotent; ``__exit__`` and the end of iteration call it. Opening and
    format errors raise LogFormatError with line 0 (the file as a whole).
    """

    def __init__(self, path: Path | str, *, id_filter: frozenset[int] | None = None) -> None:
        self.path, self.source, self.id_filter = Path(path), str(path), id_filter
        suffix = self.path.suffix.lower()
        compressed = suffix == ".gz"
        if compressed:
            suffix = Path(self.path.stem).suffix.lower()
        self.log_format = "candump" if suffix in CANDUMP_SUFFIXES else suffix.lstrip(".")
        self._lines = self._frames = self._skipped = self._bad = self._drops = self._ignored = 0
        self._started = False
        self._reader: MessageReader | None = None
        reader_cls = None if self.log_format == "candump" else reader_type(suffix)
        if self.log_format != "candump" and reader_cls is None:
            supported = ", ".join(sorted({"(none)", ".candump"} | reader_suffixes()))
            raise LogFormatError(self.source, 0, f"no reader for '{suffix}' files; "
                                 f"supported: {supported}, each optionally .gz")
        try:
            self._raw = open(self.path, "rb")  # noqa: SIM115 - closed in close()
            self.total_bytes: int = os.fstat(self._raw.fileno()).st_size
        except OSError as err:
            raise LogFormatError(self.source, 0, f"cannot open: {err.strerror}") from err
        self._stream: io.BufferedIOBase = (
            gzip.GzipFile(fileobj=self._raw, mode="rb") if compressed else self._raw
        )
        if reader_cls is not None:
            try:
                self._reader = open_reader(reader_cls, self._stream, self.source, self.log_format)
            except LogFormatError:
                self.close()
                raise

    @property
    def stats(self) -> LogStats:
        """A snapshot of the counters so far."""
        return LogStats(self._lines, self._frames, self._skipped, self._bad, self._drops,
                        self._ignored)

    @property
    def bytes_read(self) -> int:
        """File bytes consumed so far (compressed bytes for .gz, read-ahead included)."""
        if self._raw.closed:
            return self.total_bytes if self._started else 0
        return min(self._raw.tell(), self.total_bytes)

    def __iter__(self) -> Iterator[LogItem]:
        """Yield frames, bad lines and drop counts in file order, then close."""
        if self._started:
            raise ValueError(f"{self.source}: a LogReader can be iterated only once")
        self._started = True
        try:
            if self._reader is None:
                yield from self._iter_candump()
            else:
                yield from self._iter_python_can(self._reader)
        finally:
            self.close()

    def _iter_candump(self) -> Iterator[LogItem]:
        """The candump -L loop: decode, parse, count."""
        source, id_filter, line_number = self.source, self.id_filter, 0
        try:
            for raw in self._stream:
                line_number += 1
                self._lines = line_number
                try:
                    item = parse_line(raw.decode("utf-8"), line_number, source, id_filter)
                except UnicodeDecodeError:
                    item = bad_line(source, line_number, raw.decode("utf-8", "replace"),
                                    "line is not UTF-8 text (is this a binary file?)")
                if item.__class__ is CanFrame:
                    self._frames += 1
                elif item is Marker.SKIPPED:
                    self._skipped += 1
                    continue
                elif item is Marker.IGNORED:
                    self._ignored += 1
                    continue
                elif isinstance(item, BadLine):
                    self._bad += 1
                elif isinstance(item, DropCount):
                    self._drops += item.count
                yield item
        except (OSError, EOFError, zlib.error) as err:  # e.g. a truncated .gz
            raise LogFormatError(source, line_number + 1, f"cannot read: {err}") from err

    def _iter_python_can(self, reader: MessageReader) -> Iterator[LogItem]:
        """Convert python-can messages; a reader failure ends the file with LogFormatError."""
        id_filter = self.id_filter
        try:
            for msg in reader:
                self._lines += 1
                if id_filter is None or msg.is_error_frame or msg.arbitration_id in id_filter:
                    item = from_message(msg, self.source, self._lines)
                    self._frames += isinstance(item, CanFrame)
                    self._bad += isinstance(item, BadLine)
                    yield item
                else:
                    self._skipped += 1
        except Exception as err:  # third-party boundary: wrapped, never swallowed
            raise LogFormatError(self.source, self._lines + 1, f"python-can "
                                 f"{type(reader).__name__} failed after {self._lines} "
                                 f"records: {type(err).__name__}: {err}") from err

    def close(self) -> None:
        """Stop the python-can reader and close the file (idempotent)."""
        reader, self._reader = self._reader, None
        try:
            if reader is not None:
                reader.stop()
        finally:
            self._stream.close()
            self._raw.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


def iter_log(
    path: Path | str, *, id_filter: frozenset[int] | None = None
) -> Generator[LogItem, None, None]:
    """Yield a log's frames, bad lines and drop counts (opened on the first next())."""
    with LogReader(path, id_filter=id_filter) as reader:
        yield from reader


class CandumpWriter:
    """Writes candump -L lines to a path (opened and closed here) or a text stream (flushed)."""

    def __init__(self, target: Path | str | TextIO) -> None:
        self._owned = isinstance(target, (str, os.PathLike))
        if isinstance(target, (str, os.PathLike)):
            try:
                self._fh: TextIO = open(target, "w", encoding="utf-8", newline="\n")  # noqa: SIM115
            except OSError as err:
                raise RtrateError(f"{target}: cannot open for writing: {err.strerror}") from err
        else:
            self._fh = target
        self._stopped = False
        self.frames_written = 0

    def write(self, frame: CanFrame) -> None:
        """Append one frame; ValueError if it is not a valid frame or after stop()."""
        if self._stopped:
            raise ValueError("CandumpWriter.write() after stop()")
        try:
            self._fh.write(format_candump_line(frame) + "\n")
        except OSError as err:
            raise RtrateError(f"cannot write a candump line: {err}") from err
        self.frames_written += 1

    def stop(self) -> None:
        """Flush, and close the file if this writer opened it (idempotent)."""
        if self._stopped:
            return
        self._stopped = True
        if self._owned:
            self._fh.close()
        else:
            self._fh.flush()

    close = stop

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop()
