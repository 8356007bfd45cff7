"""Reading and writing CAN logs: candump -L text (own parser) and python-can's formats.

The candump ``-L`` lines this module reads and writes (can-utils ``lib.c``)::

    (1700000000.000400) can0 0CFF5181#007D00000000004C   classic data frame, 29-bit id
    (1700000000.000400) can0 123#0102                    classic data frame, 11-bit id
    (1700000000.000400) can0 123#R8                      remote frame (DLC hint not kept)
    (1700000000.000400) can0 123##1000102                CAN FD: '#', flags nibble, data
    (1700000000.000400) can0 20000080#0000000000000000   error frame (CAN_ERR_FLAG set)
    DROPCOUNT: dropped 3 CAN frames on 'can0' socket (total drops 7)

Also accepted: a trailing `` R``/`` T`` direction (candump -x, python-can), a raw DLC
suffix ``_9``..``_F`` after 8 data bytes (candump -8), padded interface names, CRLF,
blank lines and ``#`` comment lines (canplayer skips non-frame lines too). Anything else
becomes a :class:`BadLine`; the parser never raises on log content.

Other suffixes (.asc, .blf, .csv, .trc, .mf4, .db, each optionally .gz) go to python-can's
reader for that suffix (the table behind ``can.LogReader``); its messages are converted to
CanFrame, and ASC timestamps stay python-can's default (relative to the measurement start).

Conventions: an error frame's ``arbitration_id`` is its error class (the id without
CAN_ERR_FLAG) and its ``is_extended_id`` is True; a remote frame's ``data`` is empty;
CAN FD flags (BRS, ESI) are not kept and are written as 0. ``id_filter`` compares the
bare id (standard and extended alike) and never drops error frames. A filtered line is
checked only up to its id, so a malformed line with a filtered-out id counts as skipped.
"""

from __future__ import annotations

import gzip
import io
import os
import re
import zlib
from collections.abc import Generator, Iterator
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Any, Self, TextIO, TypeAlias

import can
from can.io.generic import BinaryIOMessageReader, MessageReader, TextIOMessageReader
from can.io.player import MESSAGE_READERS

from rtrate.errors import LogFormatError, RtrateError
from rtrate.frames import CanFrame

CAN_ERR_FLAG = 0x20000000
CAN_EFF_MASK = 0x1FFFFFFF
CAN_SFF_MASK = 0x7FF
FD_LENGTHS = frozenset((0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64))
CANDUMP_SUFFIXES = frozenset(("", ".log", ".candump"))

_DIRECTIONS = frozenset(("R", "T", "r", "t"))
_HEX_ID = re.compile(r"[0-9A-Fa-f]{3}|[0-9A-Fa-f]{8}")
_HEX_DIGITS = "0123456789ABCDEFabcdef"
_RAW_DLCS = "9ABCDEFabcdef"
# A plain classic data frame, the bulk of every log; anything else takes the full parser.
# Unicode \S on purpose: it must split the channel exactly where str.split() does.
_PLAIN = re.compile(
    r"\(([0-9]+\.[0-9]+)\) +(\S+) +([0-9A-Fa-f]{8}|[0-9A-Fa-f]{3})#((?:[0-9A-Fa-f]{2}){0,8})"
    r"(?: [RT])?\r?\n?"
)
_DROPCOUNT = re.compile(
    r"DROPCOUNT: dropped (\d+) CAN frames? on '([^']*)' socket \(total drops (\d+)\)"
)
_FD_TEXT = "0-8, 12, 16, 20, 24, 32, 48 or 64"
_INF = float("inf")
_MAX_TEXT = 200  # characters of a bad line kept in BadLine.text


@dataclass(frozen=True, slots=True)
class BadLine:
    """A log line or record that is not a frame; ``reason`` says what was expected."""

    source: str
    line_number: int
    text: str
    reason: str


@dataclass(frozen=True, slots=True)
class DropCount:
    """A candump ``DROPCOUNT`` line: ``count`` frames the kernel dropped before this line."""

    line_number: int
    count: int


LogItem: TypeAlias = CanFrame | BadLine | DropCount


@dataclass(frozen=True, slots=True)
class LogStats:
    """What a reader has seen so far (python-can formats count records as lines)."""

    lines: int = 0
    frames: int = 0
    skipped_by_filter: int = 0
    bad_lines: int = 0
    dropcount_total: int = 0
    ignored_lines: int = 0  # blank and comment lines


class _Marker(Enum):
    """Parser outcomes that are not yielded."""

    IGNORED = "blank or comment line"
    SKIPPED = "id not in id_filter"


_Parsed: TypeAlias = CanFrame | BadLine | DropCount | _Marker


class _Bad(Exception):
    """Internal: why a line is not a frame (caught in :func:`_parse`, never escapes)."""


def _bad(source: str, line_number: int, text: str, reason: str) -> BadLine:
    """A BadLine with the line's text cut to a readable length."""
    text = text.rstrip("\r\n")
    return BadLine(source, line_number, text[:_MAX_TEXT] + "..." * (len(text) > _MAX_TEXT),
                   reason)


def _parse(
    text: str, line_number: int, source: str, id_filter: frozenset[int] | None
) -> _Parsed:
    """Parse one candump -L line: quick id skip, plain-frame fast path, else full parser."""
    if id_filter is not None and text[:1] == "(" and (hash_at := text.find("#")) > 0:
        id_txt = text[text.rfind(" ", 0, hash_at) + 1 : hash_at]
        if (len(id_txt) == 3 or len(id_txt) == 8) and _HEX_ID.fullmatch(id_txt):
            raw_id = int(id_txt, 16)
            if raw_id & CAN_ERR_FLAG == 0 and raw_id not in id_filter:
                return _Marker.SKIPPED
    match = _PLAIN.fullmatch(text)
    if match is not None:
        stamp, channel, id_txt, data = match.groups()
        raw_id = int(id_txt, 16)
        timestamp = float(stamp)
        if (raw_id <= CAN_SFF_MASK or len(id_txt) == 8 and raw_id <= CAN_EFF_MASK) and (
            timestamp != _INF
        ):
            if id_filter is not None and raw_id not in id_filter:
                return _Marker.SKIPPED
            return CanFrame(timestamp, raw_id, bytes.fromhex(data), len(id_txt) == 8, channel)
    try:
        item = _parse_full(text, id_filter)
    except _Bad as bad:
        return _bad(source, line_number, text, str(bad))
    return DropCount(line_number, item) if isinstance(item, int) else item


def _parse_full(text: str, id_filter: frozenset[int] | None) -> CanFrame | _Marker | int:
    """Every line form candump writes; an int is a DROPCOUNT; raises _Bad with the reason."""
    parts = text.split()
    if not parts or parts[0][0] == "#":
        return _Marker.IGNORED
    ts_tok = parts[0]
    if ts_tok == "DROPCOUNT:":
        match = _DROPCOUNT.fullmatch(text.strip())
        if match is None:
            raise _Bad("expected \"DROPCOUNT: dropped <n> CAN frames on '<interface>' "
                       "socket (total drops <m>)\"")
        return int(match.group(1))
    if ts_tok[0] != "(":
        raise _Bad("expected a frame line '(<seconds>) <interface> <id>#<data>'")
    if len(parts) != 3 and not (len(parts) == 4 and parts[3] in _DIRECTIONS):
        raise _Bad("expected '(<seconds>) <interface> <id>#<data>' and an optional R/T "
                   f"direction, got {len(parts)} fields")
    channel, frame_tok = parts[1], parts[2]
    id_txt, sep, payload = frame_tok.partition("#")
    if not sep:
        raise _Bad(f"expected '<id>#<data>', got '{frame_tok}'")
    if _HEX_ID.fullmatch(id_txt) is None:
        if len(id_txt) == 5 and ":" in payload:
            raise _Bad("CAN XL frames are not supported")
        raise _Bad(f"id '{id_txt}' is not 3 hex digits (standard) or 8 (extended)")
    raw_id, is_extended, is_error = int(id_txt, 16), len(id_txt) == 8, False
    if not is_extended and raw_id > CAN_SFF_MASK:
        raise _Bad(f"standard id 0x{raw_id:03X} is above 0x7FF")
    if raw_id > CAN_EFF_MASK:
        if raw_id & ~(CAN_ERR_FLAG | CAN_EFF_MASK):
            raise _Bad(f"id 0x{raw_id:08X} is above 0x1FFFFFFF and not an error frame")
        is_error, raw_id = True, raw_id & CAN_EFF_MASK
    if id_filter is not None and not is_error and raw_id not in id_filter:
        return _Marker.SKIPPED
    whole, dot, fraction = ts_tok[1:-1].partition(".")
    if not (ts_tok[-1] == ")" and ts_tok.isascii() and whole.isdigit()
            and (not dot or fraction.isdigit())):
        raise _Bad(f"timestamp '{ts_tok}' is not '(<seconds>.<fraction>)'")
    timestamp = float(ts_tok[1:-1])
    if timestamp == _INF:
        raise _Bad(f"timestamp '{ts_tok}' is too large")
    is_fd = payload[:1] == "#"
    is_remote = payload[:1] in ("R", "r")
    if is_error and (is_fd or is_remote):
        raise _Bad("an error frame cannot be a CAN FD or remote frame")
    if is_fd:
        if not (payload[1:2] and payload[1] in _HEX_DIGITS):
            raise _Bad("expected a hex flags digit after '##' (CAN FD)")
        payload = payload[2:]
    elif is_remote:
        dlc = payload[1:]
        if dlc and not (len(dlc) == 1 and dlc in "012345678") and not (
            len(dlc) == 3 and dlc[:2] == "8_" and dlc[2] in _RAW_DLCS
        ):
            raise _Bad(f"remote frame DLC '{dlc}' is not 0-8 (or 8_9..8_F)")
        payload = ""
    elif "_" in payload:
        payload, _, raw_dlc = payload.partition("_")
        if len(payload) != 16 or len(raw_dlc) != 1 or raw_dlc not in _RAW_DLCS:
            raise _Bad("a raw DLC suffix '_9'..'_F' must follow exactly 8 data bytes")
    if len(payload) % 2:
        raise _Bad(f"data '{payload}' has an odd number of hex digits")
    try:
        data = bytes.fromhex(payload)
    except ValueError:
        raise _Bad(f"data '{payload}' is not hex digits") from None
    if is_fd and len(data) not in FD_LENGTHS:
        raise _Bad(f"CAN FD data has {len(data)} bytes, expected {_FD_TEXT}")
    if not is_fd and len(data) > 8:
        raise _Bad(f"classic CAN data has {len(data)} bytes, expected at most 8")
    return CanFrame(timestamp, raw_id, data, is_extended, channel, is_error, is_remote, is_fd)


def parse_candump_line(
    text: str, line_number: int = 1, *, source: str = "<text>"
) -> LogItem | None:
    """Parse one candump -L line; None for a blank or comment line, BadLine if malformed."""
    item = _parse(text, line_number, source, None)
    return None if isinstance(item, _Marker) else item


def frame_problem(frame: CanFrame) -> str | None:
    """Why ``frame`` cannot stand in a log as it is (None when it can)."""
    ident, data = frame.arbitration_id, frame.data
    if frame.is_extended_id or frame.is_error_frame:
        if not 0 <= ident <= CAN_EFF_MASK:
            return f"id 0x{ident:X} is outside 0..0x1FFFFFFF"
    elif not 0 <= ident <= CAN_SFF_MASK:
        return f"standard id 0x{ident:X} is outside 0..0x7FF"
    if frame.is_error_frame and (frame.is_fd or frame.is_remote_frame):
        return "an error frame cannot be a CAN FD or remote frame"
    if frame.is_remote_frame and (frame.is_fd or data):
        return "a remote frame carries no data and cannot be CAN FD"
    if frame.is_fd and len(data) not in FD_LENGTHS:
        return f"CAN FD data has {len(data)} bytes, expected {_FD_TEXT}"
    if not frame.is_fd and len(data) > 8:
        return f"classic CAN data has {len(data)} bytes, expected at most 8"
    if frame.channel.split() != [frame.channel]:
        return f"channel {frame.channel!r} is empty or contains whitespace"
    if not 0.0 <= frame.timestamp_s < _INF:
        return f"timestamp {frame.timestamp_s!r} is not a finite number >= 0"
    return None


def format_candump_line(frame: CanFrame) -> str:
    """The candump -L line for ``frame``, without newline; ValueError if it is no frame."""
    problem = frame_problem(frame)
    if problem is not None:
        raise ValueError(f"cannot write {frame!r} as candump -L: {problem}")
    if frame.is_error_frame:
        can_id = f"{frame.arbitration_id | CAN_ERR_FLAG:08X}"
    else:
        can_id = f"{frame.arbitration_id:{'08X' if frame.is_extended_id else '03X'}}"
    if frame.is_remote_frame:
        payload = "R"
    else:
        payload = ("#0" if frame.is_fd else "") + frame.data.hex().upper()
    # candump prints "(%010lu.%06lu)": zero-padded seconds, then microseconds.
    return f"({frame.timestamp_s:017.6f}) {frame.channel} {can_id}#{payload}"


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
        reader_type = None if self.log_format == "candump" else MESSAGE_READERS.get(suffix)
        if self.log_format != "candump" and reader_type is None:
            supported = ", ".join(sorted({"(none)", ".candump"} | set(MESSAGE_READERS)))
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
        if reader_type is not None:
            self._reader = self._open_python_can(reader_type)

    def _open_python_can(self, reader_type: type[Any]) -> MessageReader:
        """Open python-can's reader on our own handle (can.LogReader's dispatch table).

        can.LogReader(path) would open the file itself and leak it when the reader's
        constructor fails (e.g. BLFReader on a non-BLF file).
        """
        file: Any = self.source  # readers that are neither text nor binary take a path
        if issubclass(reader_type, TextIOMessageReader):
            file = io.TextIOWrapper(self._stream, encoding="utf-8")
        elif issubclass(reader_type, BinaryIOMessageReader):
            file = self._stream
        try:
            return reader_type(file)
        except Exception as err:  # third-party boundary (MF4Reader without asammdf, ...)
            self.close()
            raise LogFormatError(self.source, 0, f"cannot read as '.{self.log_format}': "
                                 f"{type(err).__name__}: {err}") from err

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
                    item = _parse(raw.decode("utf-8"), line_number, source, id_filter)
                except UnicodeDecodeError:
                    item = _bad(source, line_number, raw.decode("utf-8", "replace"),
                                "line is not UTF-8 text (is this a binary file?)")
                if item.__class__ is CanFrame:
                    self._frames += 1
                elif item is _Marker.SKIPPED:
                    self._skipped += 1
                    continue
                elif item is _Marker.IGNORED:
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
                    item = _from_message(msg, self.source, self._lines)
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


def _from_message(msg: can.Message, source: str, record: int) -> CanFrame | BadLine:
    """Convert a python-can Message (int channel n -> "can<n>"); bad records -> BadLine."""
    channel = "can0" if msg.channel is None else msg.channel
    frame = CanFrame(
        float(msg.timestamp), msg.arbitration_id,
        b"" if msg.is_remote_frame else bytes(msg.data),
        bool(msg.is_extended_id or msg.is_error_frame),
        f"can{channel}" if isinstance(channel, int) else str(channel),
        bool(msg.is_error_frame), bool(msg.is_remote_frame), bool(msg.is_fd),
    )
    problem = frame_problem(frame)
    return frame if problem is None else _bad(source, record, str(msg), f"record: {problem}")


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
