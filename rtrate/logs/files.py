"""Reading and writing CAN logs: candump text (own parser) and python-can's formats.

    LogReader(path)      iterable of CanFrame, BadLine and DropCount, with LogStats;
                         batches(): the same in lists, each item with its line number
    iter_log(path)       the same as a generator
    CandumpWriter(path)  listener-style writer of candump -L lines, stop() to close

A ``.log``/``.candump`` file (or no suffix) is candump text, parsed by rtrate.logs.candump,
where the line forms and the frame conventions are described, a block of lines at a time
(rtrate.logs.blocks: numpy for the well-formed lines, the careful parser for the others).
Other suffixes (.asc, .blf,
.csv, .trc, .mf4, .db, each optionally .gz) go to python-can's reader for that suffix
(rtrate.logs.pycan), whose messages are converted to CanFrame by the same conventions.
``channel`` keeps one interface's frames (error frames included; the others are counted),
``id_filter`` compares the bare id (standard and extended alike) and never drops error
frames. The names of rtrate.logs.candump that readers of logs use are re-exported here.

Reading is bounded: a line longer than ``max_line_bytes`` (a BLF object larger than
pycan.MAX_OBJECT_BYTES) ends the file with LogFormatError, so a file of NUL bytes or
/dev/zero costs a few times the cap in memory. Opening raises LogFormatError (line 0) for
a file that cannot be opened or has no reader; everything the content does wrong is
raised while iterating (line 0 for a file python-can cannot start to read), after the
frames that came before it.
"""

from __future__ import annotations

import gzip
import os
import zlib
from collections.abc import Generator, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple, Self, TextIO

from can.io.generic import MessageReader

from rtrate.errors import LogFormatError, RtrateError
from rtrate.logs import pycan
from rtrate.logs.blocks import format_block, parse_block
from rtrate.logs.candump import (
    CAN_EFF_MASK,
    CAN_ERR_FLAG,
    CAN_SFF_MASK,
    FD_LENGTHS,
    TIMESTAMP_LIMIT_S,
    BadLine,
    DropCount,
    LogItem,
    format_candump_line,
    frame_problem,
    parse_candump_line,
)
from rtrate.values import CanFrame

__all__ = [
    "CANDUMP_SUFFIXES", "CAN_EFF_MASK", "CAN_ERR_FLAG", "CAN_SFF_MASK", "FD_LENGTHS",
    "MAX_LINE_BYTES", "TIMESTAMP_LIMIT_S", "BadLine", "Batch", "CandumpWriter", "DropCount",
    "LogItem", "LogReader", "LogStats", "format_candump_line", "frame_problem", "iter_log",
    "parse_candump_line",
]

CANDUMP_SUFFIXES = frozenset(("", ".log", ".candump"))
MAX_LINE_BYTES = 64 * 1024  # a candump -L line of CAN XL's 2048 bytes is 4.2 kB
_BOM = b"\xef\xbb\xbf"
_BATCH_RECORDS = 1024  # python-can messages per batch


class Batch(NamedTuple):
    """Items of a log in file order, and the line (or record) number of each."""

    items: list[LogItem]
    lines: list[int]

    def line_of(self, item: LogItem) -> int:
        """The number of ``item`` (this very object) in this batch; ValueError if absent."""
        for index, other in enumerate(self.items):
            if other is item:
                return self.lines[index]
        raise ValueError("the item is not in this batch")


@dataclass(frozen=True, slots=True)
class LogStats:
    """What a reader has seen so far (``lines``: candump lines, python-can's records)."""

    lines: int = 0
    frames: int = 0
    skipped_by_filter: int = 0
    bad_lines: int = 0
    dropcount_total: int = 0
    ignored_lines: int = 0  # blank and comment lines
    other_channel: int = 0  # frames of other interfaces than ``channel`` (error frames too)


class _DateNotUnderstood(Exception):
    """Internal: python-can could not parse an ASC header date (read again, relative)."""

    def __init__(self, date: str) -> None:
        super().__init__(date)
        self.date = date


class LogReader:
    """A log file opened for one pass, with running :class:`LogStats` and byte progress.

    ``close()`` is idempotent; ``__exit__`` and the end of iteration call it. ``unit`` is
    "line" or (BLF, MF4, SQLite) "record"; ``position`` the current one; ``notes`` what
    the summary should say about how the file was read.
    """

    def __init__(self, path: Path | str, *, id_filter: frozenset[int] | None = None,
                 channel: str | None = None, max_line_bytes: int = MAX_LINE_BYTES,
                 stop_at_bad: bool = False) -> None:
        self.path, self.source, self.id_filter = Path(path), str(path), id_filter
        self.channel = channel
        # batches(): end with the first BadLine, its batch and the stats complete up to it
        self.stop_at_bad = stop_at_bad
        self.max_line_bytes = max(int(max_line_bytes), 16)
        suffix = self.path.suffix.lower()
        compressed = suffix == ".gz"
        if compressed:
            suffix = Path(self.path.stem).suffix.lower()
        self.log_format = "candump" if suffix in CANDUMP_SUFFIXES else suffix.lstrip(".")
        self._lines = self._frames = self._skipped = self._bad = self._drops = self._ignored = 0
        self._other = 0
        self._started = False
        self._reader: MessageReader | None = None
        self._reader_cls = None if self.log_format == "candump" else pycan.reader_type(suffix)
        if self.log_format != "candump" and self._reader_cls is None:
            supported = ", ".join(sorted({"(none)", ".candump"} | pycan.reader_suffixes()))
            raise LogFormatError(self.source, 0, f"no reader for '{suffix}' files; "
                                 f"supported: {supported}, each optionally .gz")
        binary = self._reader_cls is not None and pycan.is_binary_reader(self._reader_cls)
        self.unit = "record" if binary else "line"
        self.notes: list[str] = []
        self._position = lambda: self._lines
        try:
            self._raw = open(self.path, "rb")  # noqa: SIM115 - closed in close()
            self.total_bytes: int = os.fstat(self._raw.fileno()).st_size
        except OSError as err:
            raise LogFormatError(self.source, 0, f"cannot open: {err.strerror}") from err
        self._stream: Any = (
            gzip.GzipFile(fileobj=self._raw, mode="rb") if compressed else self._raw
        )

    @property
    def stats(self) -> LogStats:
        """A snapshot of the counters so far."""
        return LogStats(self._lines, self._frames, self._skipped, self._bad, self._drops,
                        self._ignored, self._other)

    @property
    def position(self) -> int:
        """The number of the current line (or record, see ``unit``)."""
        return self._position()

    def where(self, number: int | None = None) -> str:
        """A position as a message prefix, ``file:12`` or ``file: record 12``: line (record)
        ``number``, by default the current one."""
        n = self.position if number is None else number
        return f"{self.source}:{n}" if self.unit == "line" else f"{self.source}: record {n}"

    @property
    def bytes_read(self) -> int:
        """File bytes consumed so far (compressed bytes for .gz, read-ahead included)."""
        if self._raw.closed:
            return self.total_bytes if self._started else 0
        return min(self._raw.tell(), self.total_bytes)

    def __iter__(self) -> Iterator[LogItem]:
        """Yield frames, bad lines and drop counts in file order, then close."""
        self._start()
        try:
            if self._reader_cls is None:
                for items, lines in self._candump_batches():
                    for self._lines, item in zip(lines, items):
                        yield item
            else:
                yield from self._iter_python_can(self._reader_cls)
        finally:
            self.close()

    def batches(self) -> Iterator[Batch]:
        """What iterating yields, in lists (a block of candump lines, or up to 1024 python-can
        records each), then close. ``position`` is then the end of the last batch; each item's
        own number is in its batch. With ``stop_at_bad`` the first BadLine ends the last one."""
        self._start()
        try:
            if self._reader_cls is None:
                yield from self._candump_batches()
            else:
                yield from self._python_can_batches(self._reader_cls)
        finally:
            self.close()

    def _start(self) -> None:
        if self._started:
            raise ValueError(f"{self.source}: a LogReader can be iterated only once")
        self._started = True

    def _candump_batches(self) -> Iterator[Batch]:
        """The candump loop: read in blocks of the line cap, parse each block, count."""
        source, id_filter, channel, line_number = self.source, self.id_filter, self.channel, 0
        try:
            for body in self._blocks():
                block = parse_block(body, line_number + 1, source, id_filter, channel,
                                    self.stop_at_bad)
                line_number += block.lines_read
                self._lines = line_number
                self._frames += block.frames
                self._skipped += block.skipped
                self._other += block.other
                self._ignored += block.ignored
                self._bad += block.bad
                self._drops += block.drops
                if block.items:
                    yield Batch(block.items, block.lines)
                    self._lines = line_number  # iterating set it to each item's line
                if block.stopped:
                    return
        except (OSError, EOFError, zlib.error) as err:  # e.g. a truncated or not-gzip .gz
            raise LogFormatError(source, line_number + 1, f"cannot read: {err}") from err
        except pycan.LineTooLong as err:
            raise LogFormatError(source, line_number + 1, str(err)) from None
        finally:
            self._lines = line_number  # iterating set it to each item's line

    def _blocks(self) -> Iterator[bytes]:
        """The file's whole lines in blocks of about ``max_line_bytes``, each line ending in
        '\\n' (a last line without one gets it); LineTooLong for a line longer than the cap
        (memory: about two blocks)."""
        cap, read, tail = self.max_line_bytes, self._stream.read, b""
        first = True
        while True:
            block = read(cap)
            if not block:
                if tail:
                    yield tail + b"\n"
                return
            if first:
                block, first = block.removeprefix(_BOM), False
            chunk = tail + block if tail else block
            last = chunk.rfind(b"\n")
            # self._lines: the lines of the blocks handed out so far
            if tail and last >= 0 and chunk.find(b"\n") > cap:
                raise pycan.LineTooLong(f"line {self._lines + 1} is longer than {cap} bytes "
                                        "(is this a CAN log?)")
            tail = chunk[last + 1:]
            whole = chunk[:last + 1]
            if len(tail) > cap:
                number = self._lines + whole.count(b"\n") + 1
                raise pycan.LineTooLong(f"line {number} is longer than {cap} bytes "
                                        "(is this a CAN log?)")
            if whole:
                yield whole

    def _python_can_batches(self, reader_cls: type[Any]) -> Iterator[Batch]:
        """:meth:`_iter_python_can` in lists; the items read before a failure come first."""
        items: list[LogItem] = []
        lines: list[int] = []
        try:
            for item in self._iter_python_can(reader_cls):
                items.append(item)
                lines.append(self.position)
                if len(items) == _BATCH_RECORDS or (self.stop_at_bad and isinstance(item, BadLine)):
                    yield Batch(items, lines)
                    if self.stop_at_bad and isinstance(item, BadLine):
                        return
                    items, lines = [], []
        except LogFormatError:
            if items:
                yield Batch(items, lines)
            raise
        if items:
            yield Batch(items, lines)

    def _iter_python_can(self, reader_cls: type[Any]) -> Iterator[LogItem]:
        """Convert python-can's messages; LogFormatError when the reader fails or the file
        is cut short (after the frames before it)."""
        try:
            yield from self._iter_reader(reader_cls, relative_asc=False)
        except _DateNotUnderstood as retry:
            # python-can parses the header date only for absolute times: read the file
            # again with times relative to the measurement start
            self._stream.seek(0)
            self.notes.append(f"ASC header date {retry.date!r} not understood: times are "
                              "relative to the measurement start")
            yield from self._iter_reader(reader_cls, relative_asc=True)

    def _iter_reader(self, reader_cls: type[Any], *, relative_asc: bool) -> Iterator[LogItem]:
        source, fmt, unit = self.source, self.log_format, self.unit
        file = pycan.reader_file(reader_cls, self._stream, source, self.max_line_bytes)
        text = file if isinstance(file, pycan.TextLines) else None
        records = 0

        def where() -> tuple[int, str, str]:
            if text is not None:
                return text.line_number, "line", text.current
            return records + 1, "record", ""

        self._position = lambda: where()[0]
        reader = self._reader = pycan.open_reader(reader_cls, file, source, fmt,
                                                  relative_asc=relative_asc)
        id_filter, channel = self.id_filter, self.channel
        capture = pycan.WarningCapture(reader_cls, where, source)
        pending = capture.pending
        checked = fmt != "asc"
        with capture:
            try:
                for msg in reader:
                    records += 1
                    self._lines = records
                    number = records if text is None else text.line_number
                    if not checked:
                        checked = True
                        problem = pycan.asc_problem(reader)
                        if problem is not None:
                            raise LogFormatError(source, number, problem)
                    dropped = False
                    if pending:
                        dropped = any(b.unit == "line" and b.line_number == number
                                      for b in pending)
                        yield from self._flush(pending)
                    if dropped:
                        continue  # its line drew a warning: that line is the bad line
                    item = pycan.from_message(msg, source, number, fmt, unit)
                    if isinstance(item, BadLine):
                        self._bad += 1
                        yield item
                    elif channel is not None and item.channel != channel:
                        self._other += 1
                    elif id_filter is None or item.is_error_frame or item.arbitration_id in id_filter:
                        self._frames += 1
                        yield item
                    else:
                        self._skipped += 1
                yield from self._flush(pending)
            except LogFormatError:
                raise
            except pycan.LineTooLong as err:
                yield from self._flush(pending)
                raise LogFormatError(source, 0, f"{err}; reading stopped") from None
            except Exception as err:  # third-party boundary: wrapped, never swallowed
                date = pycan.asc_date_failure(err) if fmt == "asc" else None
                if date is not None and records == 0 and not relative_asc and not pending:
                    self._reader = None
                    reader.stop()
                    raise _DateNotUnderstood(date) from err
                yield from self._flush(pending)
                raise LogFormatError(
                    source, where()[0], f"python-can {reader_cls.__name__} stopped: "
                    f"{type(err).__name__}: {err}{pycan.format_hint(fmt)}", unit=unit) from err
        problem = pycan.end_problem(reader, file, fmt)
        if problem is not None:
            raise LogFormatError(source, 0, problem)

    def _flush(self, pending: list[BadLine]) -> Iterator[BadLine]:
        self._bad += len(pending)
        yield from pending
        pending.clear()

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
    path: Path | str, *, id_filter: frozenset[int] | None = None, channel: str | None = None
) -> Generator[LogItem, None, None]:
    """Yield a log's frames, bad lines and drop counts (opened on the first next())."""
    with LogReader(path, id_filter=id_filter, channel=channel) as reader:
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

    def write_all(self, frames: Iterable[CanFrame]) -> None:
        """Append the frames in order, as write() one after the other would (a ValueError
        after the valid frames before the first invalid one)."""
        if self._stopped:
            raise ValueError("CandumpWriter.write_all() after stop()")
        frames = frames if isinstance(frames, list) else list(frames)
        text = format_block(frames)  # one shape of frame (replay's outputs): at once
        if text is None:
            for frame in frames:
                self.write(frame)
            return
        try:
            self._fh.write(text)
        except OSError as err:
            raise RtrateError(f"cannot write a candump line: {err}") from err
        self.frames_written += len(frames)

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
