"""python-can's log formats for LogReader: .asc, .blf, .csv, .trc, .mf4, .db (each also .gz).

The reader for a suffix comes from python-can's table behind ``can.LogReader``; it is
opened on LogReader's own file handle, and each python-can Message is converted to a
CanFrame by logio's conventions (rtrate.logs.candump): a remote frame's data is empty, an
error frame is extended and neither FD nor remote, timestamps at 1 µs.

What python-can's readers do not do on their own, done here around them:

- **File line numbers.** A text format's reader reads through :class:`TextLines`, which
  counts lines, so a record is reported as ``file.asc:36`` (its line), not by its
  ordinal; a binary format's records are numbered (``file.blf: record 20``).
- **Bounded memory.** TextLines caps a line's length; :class:`BinaryGuard` caps each read
  and checks that a BLF container does not inflate beyond the size it declares.
- **Channels as the file numbers them.** ASC and BLF store channel n as n (python-can
  hands out n − 1), TRC as n (handed out as n): an int channel is named by the file's
  number, "1" for Vector's and PEAK's first channel.
- **Absolute ASC times.** ASC times are read against the measurement start in the header
  (to the millisecond, as Vector writes it); a header date python-can cannot parse falls
  back to times relative to the start, and says so.
- **Warnings are malformed records.** A warning that a python-can reader logs while it
  reads (a TRC line it cannot parse and skips, an ASC DLC that disagrees with the data)
  becomes a BadLine at the current line or record instead of a line on stderr.
- **Cut files.** An ASC without its closing ``End TriggerBlock``, a BLF shorter than its
  header says or ending inside an object: reading ends with LogFormatError after the
  frames that were complete.
"""

from __future__ import annotations

import io
import logging
import struct
import zlib
from collections.abc import Callable
from typing import Any, Self

import can
from can.io.generic import BinaryIOMessageReader, MessageReader, TextIOMessageReader
from can.io.player import MESSAGE_READERS

from rtrate.errors import LogFormatError
from rtrate.logs.candump import BadLine, bad_line, frame_problem
from rtrate.values import CanFrame

#: how python-can numbers a format's channels against the file: file number − offset
_CHANNEL_OFFSET = {"asc": 1, "blf": 1}
#: what a format's lines hold, for a reader that fails on a line it does not expect
_FORMAT_HINT = {
    "csv": " (python-can's CSV: timestamp,arbitration_id,extended,remote,error,dlc,data; "
           "other tools' CSV, such as SavvyCAN's, is not this format)",
}
MAX_OBJECT_BYTES = 16 * 1024 * 1024  # largest BLF object (container) read or inflated
_LOBJ_HEADER = struct.Struct("<4sHHLL")
_CONTAINER_HEADER = struct.Struct("<H6xL4x")
_LOG_CONTAINER, _ZLIB_DEFLATE = 10, 2


def reader_type(suffix: str) -> type[Any] | None:
    """python-can's reader class for a (lower-case) suffix such as ".asc"; None if none."""
    return MESSAGE_READERS.get(suffix)


def reader_suffixes() -> set[str]:
    """The suffixes python-can has a reader for."""
    return set(MESSAGE_READERS)


def is_binary_reader(reader_cls: type[Any]) -> bool:
    """Whether the format's records are not lines (BLF, MF4, SQLite)."""
    return not issubclass(reader_cls, TextIOMessageReader)


class LineTooLong(Exception):
    """A text line or a binary object beyond its cap (raised through python-can's reader)."""


class TextLines:
    """The text stream a python-can text reader reads: counts lines, caps their length,
    remembers the current and the last non-blank line; closing it leaves the file open."""

    def __init__(self, stream: io.BufferedIOBase, max_line_chars: int) -> None:
        self._text: io.TextIOWrapper | None = io.TextIOWrapper(
            stream, encoding="utf-8-sig", errors="replace")  # type: ignore[arg-type]
        self._readline = self._text.readline
        self._cap = max_line_chars
        self.line_number = 0
        self.current = ""
        self.last_nonblank = ""

    def __iter__(self) -> TextLines:
        return self

    def __next__(self) -> str:
        line = self._readline(self._cap)
        if not line:
            raise StopIteration
        self.line_number += 1
        if len(line) >= self._cap and line[-1] != "\n":
            raise LineTooLong(f"line {self.line_number} is longer than {self._cap} characters "
                              "(is this a CAN log?)")
        self.current = line
        if not line.isspace():
            self.last_nonblank = line
        return line

    def readline(self, size: int = -1) -> str:
        try:
            return next(self)
        except StopIteration:
            return ""

    def close(self) -> None:
        """Let go of the file without closing it (LogReader closes it)."""
        text, self._text = self._text, None
        if text is not None:
            text.detach()

    @property
    def closed(self) -> bool:
        return self._text is None


class BinaryGuard:
    """The binary stream python-can's BLF reader reads: each read at most ``max_bytes``, a
    log container checked to inflate to no more than it declares; counts the bytes read."""

    def __init__(self, stream: io.BufferedIOBase, max_bytes: int = MAX_OBJECT_BYTES) -> None:
        self._stream = stream
        self._max = max_bytes
        self.consumed = 0
        self._object: tuple[int, int] | None = None  # (size, type) of the header just read

    def read(self, size: int | None = -1) -> bytes:
        if size is None or size < 0 or size > self._max:
            raise LineTooLong(f"a read of {size} bytes (more than {self._max}): the header "
                              "sizes are garbage or the file is not this format")
        data = self._stream.read(size)
        self.consumed += len(data)
        expected, self._object = self._object, None
        if size == _LOBJ_HEADER.size and data[:4] == b"LOBJ" and len(data) == size:
            _, _, _, obj_size, obj_type = _LOBJ_HEADER.unpack(data)
            self._object = (obj_size - _LOBJ_HEADER.size, obj_type)
        elif expected is not None and expected == (size, _LOG_CONTAINER):
            self._check_container(data)
        return data

    def _check_container(self, data: bytes) -> None:
        if len(data) < _CONTAINER_HEADER.size:
            return  # cut: python-can and the end check report it
        method, declared = _CONTAINER_HEADER.unpack_from(data)
        if declared > self._max:
            raise LineTooLong(f"a log container declares {declared} bytes (more than {self._max})")
        if method == _ZLIB_DEFLATE:
            inflater = zlib.decompressobj()
            try:
                out = inflater.decompress(data[_CONTAINER_HEADER.size:], declared + 1)
            except zlib.error:
                return  # python-can meets the same error and reports it
            if len(out) > declared:
                raise LineTooLong(f"a log container inflates beyond the {declared} bytes "
                                  "it declares")

    def close(self) -> None:
        """Let go of the file without closing it (LogReader closes it)."""

    @property
    def closed(self) -> bool:
        return False


def open_reader(
    reader_cls: type[Any], file: Any, source: str, log_format: str, *,
    relative_asc: bool = False,
) -> MessageReader:
    """Open python-can's reader on ``file`` (a TextLines, a BinaryGuard, or ``source``'s
    path for readers that are neither text nor binary); LogFormatError if it fails.

    can.LogReader(path) would open the file itself and leak it when the reader's
    constructor fails (e.g. BLFReader on a non-BLF file).
    """
    kwargs: dict[str, Any] = {}
    if log_format == "asc":
        kwargs["relative_timestamp"] = relative_asc
    try:
        return reader_cls(file, **kwargs)
    except Exception as err:  # third-party boundary (MF4Reader without asammdf, ...)
        raise LogFormatError(source, 0, f"cannot read as '.{log_format}': "
                             f"{type(err).__name__}: {err}") from err


def reader_file(reader_cls: type[Any], stream: io.BufferedIOBase, source: str,
                max_line_chars: int) -> TextLines | BinaryGuard | str:
    """What ``reader_cls`` reads from: a TextLines, a BinaryGuard or the path."""
    if issubclass(reader_cls, TextIOMessageReader):
        return TextLines(stream, max_line_chars)
    if issubclass(reader_cls, BinaryIOMessageReader):
        return BinaryGuard(stream)
    return source


class WarningCapture(logging.Filter):
    """While attached, a python-can reader's warnings become BadLines in ``pending``."""

    def __init__(self, reader_cls: type[Any], where: Callable[[], tuple[int, str, str]],
                 source: str) -> None:
        super().__init__()
        self._logger = logging.getLogger(reader_cls.__module__)
        self._name = reader_cls.__name__
        self._where = where
        self._source = source
        self.pending: list[BadLine] = []

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno < logging.WARNING:
            return True
        number, unit, text = self._where()
        message = record.getMessage().removeprefix(f"{self._name}: ")
        self.pending.append(bad_line(self._source, number, text or message,
                                     f"python-can {self._name}: {message[:200]}", unit))
        return False

    def __enter__(self) -> Self:
        self._logger.addFilter(self)
        return self

    def __exit__(self, *exc_info: object) -> None:
        self._logger.removeFilter(self)


def channel_name(channel: object, log_format: str) -> str:
    """A message's channel as the file names it: "1" for ASC/BLF/TRC's first channel."""
    if channel is None:
        return "can0"
    if isinstance(channel, int):
        return str(channel + _CHANNEL_OFFSET.get(log_format, 0))
    return str(channel)


def end_problem(reader: MessageReader, file: TextLines | BinaryGuard | str,
                log_format: str) -> str | None:
    """Why a file python-can read to its end was cut short (None when it looks whole)."""
    if (log_format == "asc" and isinstance(file, TextLines) and file.line_number
            and file.last_nonblank.strip().lower() != "end triggerblock"):
        return ("the file ends without 'End TriggerBlock' (cut short?) after line "
                    f"{file.line_number}")
    if log_format == "blf" and isinstance(file, BinaryGuard):
        declared = getattr(reader, "file_size", 0)
        if isinstance(declared, int) and declared > file.consumed:
            return (f"the file has {file.consumed} bytes where its header says {declared} "
                    "(cut short?)")
        tail = getattr(reader, "_tail", b"")
        if isinstance(tail, bytes) and tail:
            return f"the file ends inside an object ({len(tail)} bytes left over; cut short?)"
    return None


def format_hint(log_format: str) -> str:
    """A hint on what the format's lines hold, for a reader's failure message."""
    return _FORMAT_HINT.get(log_format, "")


def asc_problem(reader: MessageReader) -> str | None:
    """Why an ASC reader's times cannot be used as they are (None when they can)."""
    if getattr(reader, "timestamps_format", None) == "relative":
        return ("the header says 'timestamps relative' (each time since the previous event), "
                "which python-can reads as times since the start; export with absolute "
                "timestamps")
    return None


def asc_date_failure(err: Exception) -> str | None:
    """The date python-can's ASC reader could not parse, if that is what ``err`` says."""
    text = str(err)
    prefix = "Incompatible datetime string "
    return text[len(prefix):] if isinstance(err, ValueError) and text.startswith(prefix) else None


def frame_from_message(msg: can.Message, channel: str | None = None) -> CanFrame:
    """python-can Message → CanFrame, the one conversion (logs and the live daemon).

    The timestamp is rounded to 1 µs, the resolution of candump -L, so a log of what the
    daemon received replays with exactly the timestamps the daemon used; ``channel``
    overrides the message's (the daemon's bus), an int channel n becomes "can<n>"; a remote
    frame's data is empty; an error frame counts as extended (candump's convention) and is
    neither FD nor remote (a Vector CAN FD error frame is an error frame), its data at most
    the 8 bytes of SocketCAN's error frames.
    """
    if channel is None:
        own = msg.channel
        channel = "can0" if own is None else f"can{own}" if isinstance(own, int) else str(own)
    if msg.is_error_frame:
        return CanFrame(round(float(msg.timestamp), 6), msg.arbitration_id,
                        bytes(msg.data)[:8], True, channel, True, False, False)
    return CanFrame(
        round(float(msg.timestamp), 6), msg.arbitration_id,
        b"" if msg.is_remote_frame else bytes(msg.data),
        bool(msg.is_extended_id), channel,
        False, bool(msg.is_remote_frame), bool(msg.is_fd),
    )


def message_from_frame(frame: CanFrame) -> can.Message:
    """CanFrame → python-can Message to send or write (no channel: the bus's own)."""
    return can.Message(arbitration_id=frame.arbitration_id, data=frame.data,
                       is_extended_id=frame.is_extended_id, is_fd=frame.is_fd)


def from_message(msg: can.Message, source: str, number: int, log_format: str = "",
                 unit: str = "line") -> CanFrame | BadLine:
    """A log record's Message as a CanFrame, or a BadLine when it breaks the frame rules;
    ``number`` is its file line (``unit`` "line") or record number ("record")."""
    try:
        frame = frame_from_message(msg, channel_name(msg.channel, log_format))
    except (TypeError, ValueError, OverflowError) as err:  # a NaN or None field
        return bad_line(source, number, str(msg), f"record: {err}", unit)
    problem = frame_problem(frame)
    return frame if problem is None else bad_line(source, number, str(msg),
                                                  f"record: {problem}", unit)
