"""candump text: one line ↔ one CanFrame, BadLine or DropCount (own parser, no I/O).

The candump ``-L`` lines this module reads and writes (can-utils ``lib.c``)::

    (1700000000.000400) can0 0CFF5181#007D00000000004C   classic data frame, 29-bit id
    (1700000000.000400) can0 123#0102                    classic data frame, 11-bit id
    (1700000000.000400) can0 123#R8                      remote frame (DLC hint not kept)
    (1700000000.000400) can0 123##1000102                CAN FD: '#', flags nibble, data
    (1700000000.000400) can0 20000080#0000000000000000   error frame (CAN_ERR_FLAG set)
    DROPCOUNT: dropped 3 CAN frames on 'can0' socket (total drops 7)

Also accepted: a trailing `` R``/`` T`` direction (candump -x, python-can), a raw DLC
suffix ``_9``..``_F`` after 8 data bytes (candump -8), padded interface names, CRLF,
blank lines and ``#`` comment lines (canplayer skips non-frame lines too), and candump's
own screen format with absolute time (``candump -ta``, optionally ``-x``, ``-a``, ``-e``)::

    (1700000000.000400)  can0  0CFF5181   [8]  00 7D 00 00 00 00 00 4C
    (1700000000.000400)  can0  RX - -  123   [2]  01 02
    (1700000000.000400)  can0  123   [8]  remote request
    (1700000000.000400)  can0  123  [12]  00 01 02 03 04 05 06 07 08 09 0A 0B   (CAN FD)

The screen format without absolute time (no ``-t``, ``-td``/``-tz`` with 3-digit
seconds, the local date of ``-tA``) is a BadLine whose reason names ``candump -L``.
Anything else becomes a :class:`BadLine` too; the parser never raises on log content.

Timestamps must lie in ``0 <= t < TIMESTAMP_LIMIT_S`` (1970 to 2200): beyond it a float
cannot hold the microseconds that the output clock counts in.

Conventions: an error frame's ``arbitration_id`` is its error class (the id without
CAN_ERR_FLAG) and its ``is_extended_id`` is True; a remote frame's ``data`` is empty;
CAN FD flags (BRS, ESI) are not kept and are written as 0. Every line is checked in
full whatever its id or interface; then ``channel`` (when given) keeps only the frames of
that interface, error frames included, and ``id_filter`` the frames whose bare id is in it
(standard and extended alike; error frames always pass).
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
TIMESTAMP_LIMIT_S = 7258118400.0  # 2200-01-01T00:00:00Z: timestamps must be below it
TIMESTAMP_RANGE_TEXT = "0 to 7258118400 s (1970 to 2200)"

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
_LONG_LEN = re.compile(r"\[([0-9]{1,2})\]|\{([0-9A-Fa-f])\}")
_HEX_BYTE = re.compile(r"[0-9A-Fa-f]{2}")
_DATE_STAMP = re.compile(r"\(\d{4}-\d{2}-\d{2}")
_EXTRA_INFO = frozenset(("RX", "TX"))
_FD_TEXT = "0-8, 12, 16, 20, 24, 32, 48 or 64"
_LIMIT = TIMESTAMP_LIMIT_S
_MAX_TEXT = 200  # characters of a bad line kept in BadLine.text
_RECORD_WITH_L = "record with 'candump -L' (or 'candump -ta')"


@dataclass(frozen=True, slots=True)
class BadLine:
    """A log line or record that is not a frame; ``reason`` says what was expected.

    ``line_number`` counts file lines (``unit == "line"``) or, in a binary log, the
    reader's records (``unit == "record"``)."""

    source: str
    line_number: int
    text: str
    reason: str
    unit: str = "line"

    def where(self) -> str:
        """``file:12`` for a line, ``file: record 12`` for a record."""
        if self.unit == "line":
            return f"{self.source}:{self.line_number}"
        return f"{self.source}: {self.unit} {self.line_number}"


@dataclass(frozen=True, slots=True)
class DropCount:
    """A candump ``DROPCOUNT`` line: ``count`` frames the kernel dropped before this line
    on the socket of ``interface``."""

    line_number: int
    count: int
    interface: str = ""


LogItem: TypeAlias = CanFrame | BadLine | DropCount


class Marker(Enum):
    """Parser outcomes that are not yielded."""

    IGNORED = "blank or comment line"
    SKIPPED = "id not in id_filter"
    OTHER_CHANNEL = "frame of another interface"


_Parsed: TypeAlias = CanFrame | BadLine | DropCount | Marker


class _Bad(Exception):
    """Internal: why a line is not a frame (caught in :func:`parse_line`, never escapes)."""


def bad_line(source: str, line_number: int, text: str, reason: str, unit: str = "line") -> BadLine:
    """A BadLine with the line's text cut to a readable length."""
    text = text.rstrip("\r\n")
    return BadLine(source, line_number, text[:_MAX_TEXT] + "..." * (len(text) > _MAX_TEXT),
                   reason, unit)


def parse_line(
    text: str, line_number: int, source: str, id_filter: frozenset[int] | None,
    channel: str | None = None,
) -> _Parsed:
    """Parse one candump line: plain-frame fast path, else the full parser.

    Every line is checked in full; then a frame of another interface than ``channel``
    is Marker.OTHER_CHANNEL and one whose id is not in ``id_filter`` Marker.SKIPPED."""
    match = _PLAIN.fullmatch(text)
    if match is not None:
        stamp, chan, id_txt, data = match.groups()
        raw_id = int(id_txt, 16)
        timestamp = float(stamp)
        if (raw_id <= CAN_SFF_MASK or len(id_txt) == 8 and raw_id <= CAN_EFF_MASK) and (
            timestamp < _LIMIT
        ):
            if channel is not None and chan != channel:
                return Marker.OTHER_CHANNEL
            if id_filter is not None and raw_id not in id_filter:
                return Marker.SKIPPED
            return CanFrame(timestamp, raw_id, bytes.fromhex(data), len(id_txt) == 8, chan)
    try:
        item = _parse_full(text, id_filter, channel)
    except _Bad as bad:
        return bad_line(source, line_number, text, str(bad))
    if isinstance(item, DropCount):
        return DropCount(line_number, item.count, item.interface)
    return item


def _parse_full(
    text: str, id_filter: frozenset[int] | None, channel: str | None = None
) -> CanFrame | Marker | DropCount:
    """Every line form candump writes (a DropCount with line number 0); raises _Bad with
    the reason."""
    parts = text.split()
    if not parts or parts[0][0] == "#":
        return Marker.IGNORED
    ts_tok = parts[0]
    if ts_tok == "DROPCOUNT:":
        match = _DROPCOUNT.fullmatch(text.strip())
        if match is None:
            raise _Bad("expected \"DROPCOUNT: dropped <n> CAN frames on '<interface>' "
                       "socket (total drops <m>)\"")
        return DropCount(0, int(match.group(1)), match.group(2))
    if _DATE_STAMP.match(ts_tok):
        raise _Bad("a local date and time (candump -tA) has no time zone; " + _RECORD_WITH_L)
    if ts_tok[0] != "(":
        if _long_form_at(parts, 0):
            raise _Bad("a candump line without a timestamp has no absolute time; "
                       + _RECORD_WITH_L)
        raise _Bad("expected a candump -L frame line '(<seconds>) <interface> <id>#<data>'")
    if _long_form_at(parts, 1):
        return _parse_long(parts, id_filter, channel)
    if len(parts) != 3 and not (len(parts) == 4 and parts[3] in _DIRECTIONS):
        raise _Bad("expected a candump -L line '(<seconds>) <interface> <id>#<data>' and an "
                   f"optional R/T direction, got {len(parts)} fields")
    chan, frame_tok = parts[1], parts[2]
    id_txt, sep, payload = frame_tok.partition("#")
    if not sep:
        raise _Bad(f"expected '<id>#<data>', got '{frame_tok}'")
    if _HEX_ID.fullmatch(id_txt) is None and len(id_txt) == 5 and ":" in payload:
        raise _Bad("CAN XL frames are not supported")
    raw_id, is_extended, is_error = _frame_id(id_txt)
    timestamp = _timestamp(ts_tok)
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
    return _kept(timestamp, raw_id, data, is_extended, chan, is_error, is_remote, is_fd,
                 channel, id_filter)



def _kept(timestamp: float, raw_id: int, data: bytes, is_extended: bool, chan: str,
          is_error: bool, is_remote: bool, is_fd: bool, channel: str | None,
          id_filter: frozenset[int] | None) -> CanFrame | Marker:
    """A parsed line's frame, or why it is not replayed (both line formats end here)."""
    _check_length(data, is_fd)
    if channel is not None and chan != channel:
        return Marker.OTHER_CHANNEL
    if id_filter is not None and not is_error and raw_id not in id_filter:
        return Marker.SKIPPED
    return CanFrame(timestamp, raw_id, data, is_extended, chan, is_error, is_remote, is_fd)

def _frame_id(id_txt: str) -> tuple[int, bool, bool]:
    """(bare id, extended, error frame) of a 3- or 8-digit hex id; raises _Bad."""
    if _HEX_ID.fullmatch(id_txt) is None:
        raise _Bad(f"id '{id_txt}' is not 3 hex digits (standard) or 8 (extended)")
    raw_id, is_extended = int(id_txt, 16), len(id_txt) == 8
    if not is_extended and raw_id > CAN_SFF_MASK:
        raise _Bad(f"standard id 0x{raw_id:03X} is above 0x7FF")
    if raw_id > CAN_EFF_MASK:
        if raw_id & ~(CAN_ERR_FLAG | CAN_EFF_MASK):
            raise _Bad(f"id 0x{raw_id:08X} is above 0x1FFFFFFF and not an error frame")
        return raw_id & CAN_EFF_MASK, True, True
    return raw_id, is_extended, False


def _timestamp(ts_tok: str) -> float:
    """Seconds of a '(<seconds>.<fraction>)' token within the sane range; raises _Bad."""
    whole, dot, fraction = ts_tok[1:-1].partition(".")
    if not (ts_tok[-1] == ")" and ts_tok.isascii() and whole.isdigit()
            and (not dot or fraction.isdigit())):
        raise _Bad(f"timestamp '{ts_tok}' is not '(<seconds>.<fraction>)'")
    timestamp = float(ts_tok[1:-1])
    if not timestamp < _LIMIT:
        raise _Bad(f"timestamp '{ts_tok}' is too large: expected {TIMESTAMP_RANGE_TEXT}")
    return timestamp


def _check_length(data: bytes, is_fd: bool) -> None:
    if is_fd and len(data) not in FD_LENGTHS:
        raise _Bad(f"CAN FD data has {len(data)} bytes, expected {_FD_TEXT}")
    if not is_fd and len(data) > 8:
        raise _Bad(f"classic CAN data has {len(data)} bytes, expected at most 8")


def _long_form_at(parts: list[str], at: int) -> bool:
    """Whether ``parts`` read '<if> [RX|TX f f] <id> [<len>] ...' from the interface at
    index ``at``: the length token is where the screen format puts it."""
    length_at = at + 2 + 3 * (parts[at + 1: at + 2] == ["RX"] or parts[at + 1: at + 2] == ["TX"])
    return len(parts) > length_at and parts[length_at][:1] in ("[", "{")


def _parse_long(
    parts: list[str], id_filter: frozenset[int] | None, channel: str | None
) -> CanFrame | Marker:
    """candump's screen format with absolute time (``-ta``; see the module docstring)."""
    ts_tok = parts[0]
    whole = ts_tok[1:].partition(".")[0]
    if whole.isdigit() and len(whole) < 10:
        raise _Bad(f"timestamp '{ts_tok}' is relative (candump -td or -tz), not absolute; "
                   + _RECORD_WITH_L)
    timestamp = _timestamp(ts_tok)
    chan, at = parts[1], 2
    if parts[2] in _EXTRA_INFO:  # candump -x: 'RX - -', 'TX B E'
        if parts[3] not in ("-", "B") or parts[4] not in ("-", "E"):
            raise _Bad(f"expected the -x flags '- -' to 'B E' after {parts[2]}")
        at = 5
    raw_id, is_extended, is_error = _frame_id(parts[at])
    match = _LONG_LEN.fullmatch(parts[at + 1])
    if match is None:
        raise _Bad(f"length '{parts[at + 1]}' is not '[<n>]' or '{{<dlc>}}'")
    rest = parts[at + 2:]
    is_fd = match.group(1) is not None and len(match.group(1)) == 2
    length = int(match.group(1)) if match.group(1) is not None else min(int(match.group(2), 16), 8)
    is_remote = rest[:2] == ["remote", "request"] and not is_fd
    if is_remote:
        if is_error or len(rest) > 2:
            raise _Bad("an error frame cannot be a remote frame" if is_error
                       else "unexpected text after 'remote request'")
        data, rest = b"", []
    else:
        hex_bytes = rest[:length]
        if len(hex_bytes) != length or any(_HEX_BYTE.fullmatch(b) is None for b in hex_bytes):
            raise _Bad(f"expected {length} data bytes as two hex digits each after "
                       f"'{parts[at + 1]}'")
        data, rest = bytes.fromhex("".join(hex_bytes)), rest[length:]
    if is_error and is_fd:
        raise _Bad("an error frame cannot be a CAN FD frame")
    # candump -a adds "'<ascii>'", candump -e "ERRORFRAME" behind the data
    if rest and not (rest[0][:1] == "'" and rest[-1][-1:] == "'") and rest != ["ERRORFRAME"]:
        raise _Bad(f"unexpected text after the data: '{' '.join(rest)}'")
    return _kept(timestamp, raw_id, data, is_extended, chan, is_error, is_remote, is_fd,
                 channel, id_filter)


def parse_candump_line(
    text: str, line_number: int = 1, *, source: str = "<text>"
) -> LogItem | None:
    """Parse one candump line; None for a blank or comment line, BadLine if malformed."""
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
    if not 0.0 <= frame.timestamp_s < _LIMIT:
        return f"timestamp {frame.timestamp_s!r} is outside {TIMESTAMP_RANGE_TEXT}"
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
