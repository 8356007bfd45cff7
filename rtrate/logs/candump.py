"""candump -L text: one line ↔ one CanFrame, BadLine or DropCount (own parser, no I/O).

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

Conventions: an error frame's ``arbitration_id`` is its error class (the id without
CAN_ERR_FLAG) and its ``is_extended_id`` is True; a remote frame's ``data`` is empty;
CAN FD flags (BRS, ESI) are not kept and are written as 0. ``id_filter`` compares the
bare id (standard and extended alike) and never drops error frames. A filtered line is
checked only up to its id, so a malformed line with a filtered-out id counts as skipped.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from enum import Enum
from typing import TypeAlias

from rtrate.values import CanFrame

CAN_ERR_FLAG = 0x20000000
CAN_EFF_MASK = 0x1FFFFFFF
CAN_SFF_MASK = 0x7FF
FD_LENGTHS = frozenset((0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64))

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


class Marker(Enum):
    """Parser outcomes that are not yielded."""

    IGNORED = "blank or comment line"
    SKIPPED = "id not in id_filter"


_Parsed: TypeAlias = CanFrame | BadLine | DropCount | Marker


class _Bad(Exception):
    """Internal: why a line is not a frame (caught in :func:`parse_line`, never escapes)."""


def bad_line(source: str, line_number: int, text: str, reason: str) -> BadLine:
    """A BadLine with the line's text cut to a readable length."""
    text = text.rstrip("\r\n")
    return BadLine(source, line_number, text[:_MAX_TEXT] + "..." * (len(text) > _MAX_TEXT),
                   reason)


def parse_line(
    text: str, line_number: int, source: str, id_filter: frozenset[int] | None
) -> _Parsed:
    """Parse one candump -L line: quick id skip, plain-frame fast path, else full parser."""
    if id_filter is not None and text[:1] == "(" and (hash_at := text.find("#")) > 0:
        id_txt = text[text.rfind(" ", 0, hash_at) + 1 : hash_at]
        if (len(id_txt) == 3 or len(id_txt) == 8) and _HEX_ID.fullmatch(id_txt):
            raw_id = int(id_txt, 16)
            if raw_id & CAN_ERR_FLAG == 0 and raw_id not in id_filter:
                return Marker.SKIPPED
    match = _PLAIN.fullmatch(text)
    if match is not None:
        stamp, channel, id_txt, data = match.groups()
        raw_id = int(id_txt, 16)
        timestamp = float(stamp)
        if (raw_id <= CAN_SFF_MASK or len(id_txt) == 8 and raw_id <= CAN_EFF_MASK) and (
            timestamp != _INF
        ):
            if id_filter is not None and raw_id not in id_filter:
                return Marker.SKIPPED
            return CanFrame(timestamp, raw_id, bytes.fromhex(data), len(id_txt) == 8, channel)
    try:
        item = _parse_full(text, id_filter)
    except _Bad as bad:
        return bad_line(source, line_number, text, str(bad))
    return DropCount(line_number, item) if isinstance(item, int) else item


def _parse_full(text: str, id_filter: frozenset[int] | None) -> CanFrame | Marker | int:
    """Every line form candump writes; an int is a DROPCOUNT; raises _Bad with the reason."""
    parts = text.split()
    if not parts or parts[0][0] == "#":
        return Marker.IGNORED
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
        return Marker.SKIPPED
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
    item = parse_line(text, line_number, source, None)
    return None if isinstance(item, Marker) else item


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
