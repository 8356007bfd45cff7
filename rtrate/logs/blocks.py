"""candump -L a block at a time: numpy over the well-formed lines, the careful parser for the rest.

A block is whole lines of a file, each ending in ``\\n``. Lines of the one shape that fills
real logs (candump -L's and python-can's data frames) are checked and converted together::

    (<W>.<F>) <channel> <id>#<data>[ R| T][\\r]\\n        the regular expression _SHAPE
    W   1 to 10 digits (ASCII)          F   6 digits; W.F below the year 2200
    channel  printable ASCII, no space  id  3 hex digits 000-7FF, or 8 hex digits 00000000-1FFFFFFF
    data     0 to 16 hex digits, even

Every other line (blank, comment, DROPCOUNT, error, remote and CAN FD frames, the screen
format, other spacing, anything malformed) goes to the careful parser,
:func:`rtrate.logs.candump.parse_line`, with its line number, which keeps every diagnostic.

How a block is checked: its lines are grouped by length; the first line of a group that
matches _SHAPE gives a *layout*, the columns that must equal that line's bytes (punctuation,
channel, direction, CR) and those that must be digits (W, F) or hex digits (id, data);
every line of the group is checked against it column by column, at once; the lines that
fail get the next layout (up to ``_MAX_LAYOUTS``), the rest go to the careful parser. A line
that passes has the layout's structure with digits where digits are, so it matches _SHAPE
too. _SHAPE is a subset of what the careful parser accepts, and gives the CanFrame it gives:
the timestamp is µs / 10⁶ with µs = W·10⁶ + F < 2⁵³, the correctly rounded quotient, which is
float() of the decimal text (also correctly rounded, of the same number). tests/test_blocks.py
pins both the equality and the line numbers.

:func:`format_block` renders a list of output frames of one shape (classic data frames of
one channel, one id width and one length, microsecond timestamps) as
:func:`rtrate.logs.candump.format_candump_line` does, byte for byte; it returns None for any
other list, and the writer then formats frame by frame.
"""

from __future__ import annotations

import re
from bisect import bisect_left
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from itertools import repeat
from operator import itemgetter

import numpy as np

from rtrate.logs.candump import (
    CAN_EFF_MASK,
    CAN_SFF_MASK,
    TIMESTAMP_LIMIT_S,
    BadLine,
    DropCount,
    LogItem,
    Marker,
    bad_line,
    parse_line,
)
from rtrate.values import CanFrame

_SHAPE = re.compile(
    rb"\(([0-9]{1,10})\.([0-9]{6})\) ([\x21-\x7e]+) ([0-7][0-9A-Fa-f]{2}|[01][0-9A-Fa-f]{7})"
    rb"#((?:[0-9A-Fa-f]{2}){0,8})(?: [RT])?\r?\n"
)
_LIMIT_US = int(TIMESTAMP_LIMIT_S) * 1_000_000  # an integer number of seconds: exact
_MAX_LAYOUTS = 8  # per group of lines of one length; lines of more go to the careful parser
_MIN_GROUP = 8  # fewer lines of one length: the careful parser is the cheaper
_CAREFUL, _KEPT, _OTHER_CHANNEL, _SKIPPED = -1, 0, 1, 2
_OPEN, _CLOSE, _DOT, _HASH = 0x28, 0x29, 0x2E, 0x23
_new = tuple.__new__
_FALSE = repeat(False)


@dataclass(slots=True)
class Block:
    """What one block of lines gave: the items to yield, each with its line number, and the
    counts of the lines that yield nothing (or a frame) for :class:`~rtrate.logs.files.LogStats`."""

    items: list[LogItem] = field(default_factory=list)
    lines: list[int] = field(default_factory=list)
    lines_read: int = 0  # the block's lines, or with stop_at_bad up to the first bad one
    stopped: bool = False  # stop_at_bad: a bad line ended the block
    frames: int = 0
    skipped: int = 0
    other: int = 0
    ignored: int = 0
    bad: int = 0
    drops: int = 0


@dataclass(frozen=True, slots=True)
class _Layout:
    """The columns of one well-formed line (see the module docstring)."""

    template: np.ndarray  # the line's bytes
    variable: np.ndarray  # columns that need not equal the template: the digits
    digits: np.ndarray  # W then F
    micro_weights: np.ndarray  # µs = digits @ micro_weights
    hex_digits: np.ndarray  # the id, then the data
    id_digits: int
    lead_max: int  # the id's first digit at most this (ASCII)
    size: int  # data bytes
    extended: bool
    channel: str


def _layout(line: bytes) -> _Layout | None:
    """The layout of ``line`` (ending in ``\\n``), or None if it has not the shape."""
    match = _SHAPE.fullmatch(line)
    if match is None:
        return None
    (w_at, w_end), (f_at, f_end) = match.span(1), match.span(2)
    (id_at, id_end), (data_at, data_end) = match.span(4), match.span(5)
    digits = np.r_[w_at:w_end, f_at:f_end]
    hex_digits = np.r_[id_at:id_end, data_at:data_end]
    variable = np.zeros(len(line), np.bool_)
    variable[digits] = variable[hex_digits] = True
    w_len = w_end - w_at
    micro_weights = np.concatenate((10 ** np.arange(5 + w_len, 5, -1, dtype=np.int64),
                                    10 ** np.arange(5, -1, -1, dtype=np.int64)))
    extended = id_end - id_at == 8
    return _Layout(np.frombuffer(line, np.uint8), variable, digits, micro_weights, hex_digits,
                   id_end - id_at, ord("1") if extended else ord("7"), (data_end - data_at) // 2,
                   extended, match.group(3).decode("ascii"))


def parse_block(body: bytes, first_line: int, source: str, id_filter: frozenset[int] | None,
                channel: str | None, stop_at_bad: bool = False) -> Block:
    """The items of the lines in ``body`` (whole lines, each ending in ``\\n``; the first is
    line ``first_line``), in file order, as :func:`careful_line` gives them line by line;
    with ``stop_at_bad`` only those up to the first BadLine, and the counts up to it."""
    block = Block()
    a = np.frombuffer(body, np.uint8)
    ends = np.flatnonzero(a == 0x0A)
    n = ends.size
    block.lines_read = n
    if n == 0:
        return block
    starts = np.empty_like(ends)
    starts[0] = 0
    starts[1:] = ends[:-1] + 1
    wanted = (None if id_filter is None
              else np.array([i for i in id_filter if 0 <= i <= CAN_EFF_MASK], np.int64))
    # per line: _CAREFUL, or what the well-formed line is (_KEPT, _OTHER_CHANNEL, _SKIPPED)
    kind = np.full(n, _CAREFUL, np.int8)
    found: list[tuple[np.ndarray, list[CanFrame]]] = []  # (line indices, their frames)
    for index, rows in _groups(a, starts, ends):
        left = np.ones(index.size, np.bool_)
        for _ in range(_MAX_LAYOUTS):
            if not left.any():
                break
            first = int(np.argmax(left))
            layout = _layout(rows[first].tobytes())
            if layout is None:
                left[first] = False  # for the careful parser
                continue
            match, micros, values = _check(rows, layout)
            match &= left
            left &= ~match
            values = values[match]
            kinds = _kinds(layout, values, channel, wanted)
            kind[index[match]] = kinds
            kept = kinds == _KEPT
            if kept.any():
                found.append((index[match][kept],
                              _frames(layout, micros[match][kept], values[kept])))
    # the other lines one by one (they count in the block as they go)
    slow: list[tuple[int, LogItem]] = []
    rest = np.flatnonzero(kind == _CAREFUL)
    for index_, start, end in zip(rest.tolist(), starts[rest].tolist(), ends[rest].tolist()):
        item = careful_line(body[start:end], first_line + index_, source, id_filter, channel,
                            block)
        if item is not None:
            slow.append((index_, item))
            if stop_at_bad and item.__class__ is BadLine:
                block.lines_read, block.stopped = index_ + 1, True
                break
    kept_lines, frames = _merge(found)
    read = kind[:block.lines_read]  # with stop_at_bad: only what came before the bad line
    block.other += int(np.count_nonzero(read == _OTHER_CHANNEL))
    block.skipped += int(np.count_nonzero(read == _SKIPPED))
    if block.stopped:
        cut = int(np.searchsorted(kept_lines, block.lines_read))
        kept_lines, frames = kept_lines[:cut], frames[:cut]
    block.frames += len(frames)
    if not slow:
        block.items = frames  # type: ignore[assignment]  # a list of frames only: not extended
        block.lines = (kept_lines + first_line).tolist()
        return block
    kept_list = kept_lines.tolist()
    items, lines_out, done = block.items, block.lines, 0
    for index_, item in slow:
        upto = bisect_left(kept_list, index_, done)
        items += frames[done:upto]
        lines_out += [first_line + k for k in kept_list[done:upto]]
        items.append(item)
        lines_out.append(first_line + index_)
        done = upto
    items += frames[done:]
    lines_out += [first_line + k for k in kept_list[done:]]
    return block


def _groups(a: np.ndarray, starts: np.ndarray, ends: np.ndarray
            ) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """(line indices, their bytes as rows) per line length of at least ``_MIN_GROUP`` lines."""
    length = ends - starts + 1
    if (length == length[0]).all():
        if length.size >= _MIN_GROUP:
            yield np.arange(length.size), a.reshape(length.size, int(length[0]))
        return
    sizes, counts = np.unique(length, return_counts=True)
    for size, count in zip(sizes.tolist(), counts.tolist()):
        if count >= _MIN_GROUP:
            index = np.flatnonzero(length == size)
            yield index, a[starts[index][:, None] + np.arange(size)]


def _check(rows: np.ndarray, layout: _Layout) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Which rows have ``layout`` (as numbers: their µs and hex digit values)."""
    match = ((rows == layout.template) | layout.variable).all(axis=1)
    digits = rows[:, layout.digits] - 0x30
    match &= (digits < 10).all(axis=1)
    micros = digits.astype(np.int64) @ layout.micro_weights
    match &= micros < _LIMIT_US
    hex_text = rows[:, layout.hex_digits]
    number = hex_text - 0x30
    letter = (hex_text | 0x20) - 0x61  # a-f and A-F: 0-5
    is_number = number < 10
    match &= (is_number | (letter < 6)).all(axis=1)
    match &= rows[:, layout.hex_digits[0]] <= layout.lead_max
    values = np.where(is_number, number, letter + 10)
    return match, micros, values


def _kinds(layout: _Layout, values: np.ndarray, channel: str | None,
           wanted: np.ndarray | None) -> np.ndarray:
    """_KEPT, _OTHER_CHANNEL or _SKIPPED for each line of ``layout`` (hex digit ``values``)."""
    if channel is not None and layout.channel != channel:
        return np.full(len(values), _OTHER_CHANNEL, np.int8)
    if wanted is None:
        return np.full(len(values), _KEPT, np.int8)
    return np.where(np.isin(_ids(layout, values), wanted), _KEPT, _SKIPPED).astype(np.int8)


def _ids(layout: _Layout, values: np.ndarray) -> np.ndarray:
    digits = layout.id_digits
    return values[:, :digits].astype(np.int64) @ (16 ** np.arange(digits - 1, -1, -1,
                                                                 dtype=np.int64))


def _frames(layout: _Layout, micros: np.ndarray, values: np.ndarray) -> list[CanFrame]:
    """The CanFrames of kept lines of ``layout``."""
    n = micros.size
    stamps = (micros / 1e6).tolist()
    ids = _ids(layout, values).tolist()
    size = layout.size
    if size:
        nibbles = values[:, layout.id_digits:].astype(np.uint8)
        payload = (nibbles[:, 0::2] << 4) | nibbles[:, 1::2]
        data = np.ascontiguousarray(payload).view(f"V{size}").ravel().tolist()
    else:
        data = [b""] * n
    return list(map(_new, repeat(CanFrame), zip(
        stamps, ids, data, repeat(layout.extended), repeat(layout.channel),
        _FALSE, _FALSE, _FALSE)))


def _merge(found: list[tuple[np.ndarray, list[CanFrame]]]) -> tuple[np.ndarray, list[CanFrame]]:
    """The frames of every layout in line order, and their line indices."""
    if not found:
        return np.zeros(0, np.int64), []
    if len(found) == 1:
        return found[0]
    lines = np.concatenate([index for index, _ in found])
    frames = [frame for _, part in found for frame in part]
    order = np.argsort(lines, kind="stable")
    return lines[order], list(itemgetter(*order.tolist())(frames)) if len(frames) > 1 else frames


def careful_line(raw: bytes, line_number: int, source: str, id_filter: frozenset[int] | None,
                 channel: str | None, counts: Block) -> LogItem | None:
    """One line through the careful parser, counted in ``counts``; None when it yields nothing
    (blank or comment, another id or interface, another interface's DROPCOUNT)."""
    try:
        item = parse_line(raw.decode("utf-8"), line_number, source, id_filter, channel)
    except UnicodeDecodeError:
        item = bad_line(source, line_number, raw.decode("utf-8", "replace"),
                        "line is not UTF-8 text (is this a binary file?)")
    if item.__class__ is CanFrame:
        counts.frames += 1
    elif item is Marker.SKIPPED:
        counts.skipped += 1
        return None
    elif item is Marker.OTHER_CHANNEL:
        counts.other += 1
        return None
    elif item is Marker.IGNORED:
        counts.ignored += 1
        return None
    elif isinstance(item, BadLine):
        counts.bad += 1
    elif isinstance(item, DropCount):
        if channel is not None and item.interface not in (channel, "any"):
            return None  # the kernel drops of another interface's socket
        counts.drops += item.count
    return item

# --- the writer's side ----------------------------------------------------------------------

_HEX_UPPER = np.frombuffer(b"0123456789ABCDEF", np.uint8)
_TEN_DIGITS = 10 ** np.arange(9, -1, -1, dtype=np.int64)
_SIX_DIGITS = 10 ** np.arange(5, -1, -1, dtype=np.int64)
_ID8_SHIFTS = np.arange(28, -1, -4, dtype=np.int64)
_ID3_SHIFTS = np.arange(8, -1, -4, dtype=np.int64)


def format_block(frames: Sequence[CanFrame]) -> str | None:
    """``"".join(format_candump_line(f) + "\\n" for f in frames)``, when ``frames`` are all
    valid classic data frames of one channel, id width and data length whose timestamps are
    whole microseconds (each ``t == µs / 10⁶``); None otherwise."""
    if not frames:
        return ""
    try:
        stamps, ids, data, extended, chans, error, remote, fd = zip(*frames)
    except (TypeError, ValueError):
        return None
    n = len(frames)
    channel, wide = chans[0], extended[0]
    # only the types a CanFrame holds: np.array would take a str for a float
    if (set(map(type, stamps)) != {float} or set(map(type, ids)) != {int}
            or set(map(type, data)) != {bytes} or not isinstance(channel, str)):
        return None
    size = len(data[0])
    if (any(error) or any(remote) or any(fd) or chans.count(channel) != n
            or extended.count(wide) != n or channel.split() != [channel] or size > 8
            or set(map(len, data)) != {size}):
        return None
    blob = b"".join(data)
    t = np.array(stamps, np.float64)
    try:
        ident = np.array(ids, np.int64)
    except OverflowError:
        return None
    us = np.rint(t * 1e6)
    # t is the double nearest µs/10⁶ and below 2³³ s: '%.6f' gives exactly µs's digits
    if not ((us / 1e6 == t).all() and (t >= 0.0).all() and (t < TIMESTAMP_LIMIT_S).all()
            and not np.signbit(t).any() and (ident >= 0).all()
            and (ident <= (CAN_EFF_MASK if wide else CAN_SFF_MASK)).all()):
        return None
    micros = us.astype(np.int64)
    chan = channel.encode("utf-8")
    id_digits = 8 if wide else 3
    # (WWWWWWWWWW.FFFFFF) <chan> <id>#<data>\n
    id_at = 21 + len(chan)
    hash_at = id_at + id_digits
    width = hash_at + 1 + 2 * size + 1
    out = np.empty((n, width), np.uint8)
    out[:, 0] = _OPEN
    out[:, 1:11] = (micros[:, None] // 1_000_000 // _TEN_DIGITS) % 10 + 0x30
    out[:, 11] = _DOT
    out[:, 12:18] = (micros[:, None] % 1_000_000 // _SIX_DIGITS) % 10 + 0x30
    out[:, 18] = _CLOSE
    out[:, 19] = 0x20
    out[:, 20:id_at - 1] = np.frombuffer(chan, np.uint8)
    out[:, id_at - 1] = 0x20
    out[:, id_at:hash_at] = _HEX_UPPER[(ident[:, None] >> (_ID8_SHIFTS if wide else _ID3_SHIFTS)) & 15]
    out[:, hash_at] = _HASH
    payload = np.frombuffer(blob, np.uint8).reshape(n, size)
    out[:, hash_at + 1:width - 1:2] = _HEX_UPPER[payload >> 4]
    out[:, hash_at + 2:width - 1:2] = _HEX_UPPER[payload & 15]
    out[:, width - 1] = 0x0A
    return out.tobytes().decode("utf-8")
