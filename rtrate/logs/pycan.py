"""python-can's log formats for LogReader: .asc, .blf, .csv, .trc, .mf4, .db (each also .gz).

The reader for a suffix comes from python-can's table behind ``can.LogReader``; it is
opened on LogReader's own file handle, and each python-can Message is converted to a
CanFrame by logio's conventions (rtrate.logs.candump): an int channel n becomes "can<n>", a
remote frame's data is empty, an error frame is extended, timestamps at 1 µs. ASC timestamps stay python-can's
default (relative to the measurement start).
"""

from __future__ import annotations

import io
from typing import Any

import can
from can.io.generic import BinaryIOMessageReader, MessageReader, TextIOMessageReader
from can.io.player import MESSAGE_READERS

from rtrate.errors import LogFormatError
from rtrate.logs.candump import BadLine, bad_line, frame_problem
from rtrate.values import CanFrame


def reader_type(suffix: str) -> type[Any] | None:
    """python-can's reader class for a (lower-case) suffix such as ".asc"; None if none."""
    return MESSAGE_READERS.get(suffix)


def reader_suffixes() -> set[str]:
    """The suffixes python-can has a reader for."""
    return set(MESSAGE_READERS)


def open_reader(
    reader_cls: type[Any], stream: io.BufferedIOBase, source: str, log_format: str
) -> MessageReader:
    """Open python-can's reader on ``stream`` (can.LogReader's dispatch table).

    can.LogReader(path) would open the file itself and leak it when the reader's
    constructor fails (e.g. BLFReader on a non-BLF file). A failure raises
    LogFormatError; closing ``stream`` is then the caller's.
    """
    file: Any = source  # readers that are neither text nor binary take a path
    if issubclass(reader_cls, TextIOMessageReader):
        file = io.TextIOWrapper(stream, encoding="utf-8")
    elif issubclass(reader_cls, BinaryIOMessageReader):
        file = stream
    try:
        return reader_cls(file)
    except Exception as err:  # third-party boundary (MF4Reader without asammdf, ...)
        raise LogFormatError(source, 0, f"cannot read as '.{log_format}': "
                             f"{type(err).__name__}: {err}") from err


def frame_from_message(msg: can.Message, channel: str | None = None) -> CanFrame:
    """python-can Message → CanFrame, the one conversion (logs and the live daemon).

    The timestamp is rounded to 1 µs, the resolution of candump -L, so a log of what the
    daemon received replays with exactly the timestamps the daemon used; ``channel``
    overrides the message's (the daemon's bus), an int channel n becomes "can<n>"; a remote
    frame's data is empty; an error frame counts as extended (candump's convention).
    """
    if channel is None:
        own = msg.channel
        channel = "can0" if own is None else f"can{own}" if isinstance(own, int) else str(own)
    return CanFrame(
        round(float(msg.timestamp), 6), msg.arbitration_id,
        b"" if msg.is_remote_frame else bytes(msg.data),
        bool(msg.is_extended_id or msg.is_error_frame), channel,
        bool(msg.is_error_frame), bool(msg.is_remote_frame), bool(msg.is_fd),
    )


def message_from_frame(frame: CanFrame) -> can.Message:
    """CanFrame → python-can Message to send or write (no channel: the bus's own)."""
    return can.Message(arbitration_id=frame.arbitration_id, data=frame.data,
                       is_extended_id=frame.is_extended_id, is_fd=frame.is_fd)


def from_message(msg: can.Message, source: str, record: int) -> CanFrame | BadLine:
    """A log record's Message as a CanFrame, or a BadLine when it breaks the frame rules."""
    frame = frame_from_message(msg)
    problem = frame_problem(frame)
    return frame if problem is None else bad_line(source, record, str(msg), f"record: {problem}")
