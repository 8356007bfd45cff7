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
from binascii import Error as BinasciiError
from binascii import hexlify, unhexlify
from bisect import bisect_left
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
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
_NIBBLE = np.full(256, 255, np.uint8)  # a hex digit's value; 255 for any other byte
_NIBBLE[np.frombuffer(b"0123456789ABCDEF", np.uint8)] = np.arange(16)
_NIBBLE[np.frombuffer(b"abcdef", np.uint8)] = np.arange(10, 16)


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

    fixed: np.ndarray  # the columns that must equal the line's own bytes ...
    fixed_bytes: np.ndarray  # ... which these are
    digits: np.ndarray  # W then F
    micro_weights: np.ndarray  # µs = digits @ micro_weights
    id_digits: np.ndarray
    id_weights: np.ndarray
    lead_max: int  # the id's first digit at most this (ASCII)
    data_digits: np.ndarray
    size: int  # data bytes
    extended: bool
    channel: str


def _layout(line: bytes) -> _Layout | None:
    """The layout of ``line`` (ending in ``\\n``), or None if it has not the shape."""
    match = _SHAPE.fullmatch(line)
    if match is None:
        return None
    # the same line with '0' for every digit: the key of its layout
    spans = [match.span(group) for group in (1, 2, 4, 5)]
    key: list[bytes] = []
    at = 0
    for start, end in spans:
        key += (line[at:start], b"0" * (end - start))
        at = end
    key.append(line[at:])
    return _layout_of(b"".join(key), tuple(spans), match.group(3).decode("ascii"))


@lru_cache(maxsize=64)
def _layout_of(key: bytes, spans: tuple[tuple[int, int], ...], channel: str) -> _Layout:
    (w_at, w_end), (f_at, f_end), (id_at, id_end), (data_at, data_end) = spans
    digits = np.r_[w_at:w_end, f_at:f_end]
    variable = np.zeros(len(key), np.bool_)
    variable[digits] = variable[id_at:id_end] = variable[data_at:data_end] = True
    fixed = np.flatnonzero(~variable)
    w_len, id_len = w_end - w_at, id_end - id_at
    # float64 products and sums of integers below 2⁵³: exact (and quicker than int64)
    micro_weights = np.concatenate((10.0 ** np.arange(5 + w_len, 5, -1),
                                    10.0 ** np.arange(5, -1, -1)))
    extended = id_len == 8
    return _Layout(fixed, np.frombuffer(key, np.uint8)[fixed], digits, micro_weights,
                   np.arange(id_at, id_end), 16.0 ** np.arange(id_len - 1, -1, -1),
                   ord("1") if extended else ord("7"), np.arange(data_at, data_end),
                   (data_end - data_at) // 2, extended, channel)


def parse_block(body: bytes, first_line: int, source: str, id_filter: frozenset[int] | None,
                channel: str | None, stop_at_bad: bool = False) -> Block:
    """The items of the lines in ``body`` (whole lines, each ending in ``\\n``; the first is
    line ``first_line``), in file order, as :func:`careful_line` gives them line by line;
    with ``stop_at_bad`` only those up to the first BadLine, and the counts up to it."""
    block = Block()
    a = np.frombuffer(body, np.uint8)
    ends = _line_ends(body, a)
    n = ends.size
    block.lines_read = n
    if n == 0:
        return block
    starts = np.empty_like(ends)
    starts[0] = 0
    starts[1:] = ends[:-1] + 1
    wanted = (None if id_filter is None
              else frozenset(i for i in id_filter if 0 <= i <= CAN_EFF_MASK))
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
            match, micros, ids, data = _check(rows, layout)
            match &= left
            left &= ~match
            chosen = np.flatnonzero(match)
            kinds = _kinds(layout, ids[chosen], channel, wanted)
            kind[index[chosen]] = kinds
            kept = chosen[kinds == _KEPT]
            if kept.size:
                found.append((index[kept], _frames(layout, micros[kept], ids[kept], data[kept])))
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


def _line_ends(body: bytes, a: np.ndarray) -> np.ndarray:
    """The positions of the block's newlines (quickly when its lines are of one length)."""
    width = body.find(b"\n") + 1
    if width and len(body) % width == 0:
        ends = np.arange(width - 1, len(body), width)
        if (a[ends] == 0x0A).all() and np.count_nonzero(a == 0x0A) == ends.size:
            return ends
    return np.flatnonzero(a == 0x0A)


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


def _check(rows: np.ndarray, layout: _Layout
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Which rows have ``layout``; their µs, ids and data bytes (any value in the others)."""
    match = (rows[:, layout.fixed] == layout.fixed_bytes).all(axis=1)
    digits = rows[:, layout.digits] - 0x30  # uint8: a byte below '0' wraps above 9
    match &= digits.max(axis=1) < 10
    # (einsum, not @: a matrix product could wake BLAS's threads)
    micros = np.einsum("ij,j->i", digits, layout.micro_weights)  # < 10¹⁶ where digits
    match &= micros < _LIMIT_US
    nibbles = _NIBBLE[rows[:, layout.id_digits]]
    match &= (nibbles.max(axis=1) < 16) & (rows[:, layout.id_digits[0]] <= layout.lead_max)
    ids = np.einsum("ij,j->i", nibbles, layout.id_weights).astype(np.int64)
    text = rows[:, layout.data_digits]
    try:  # hex digits only (either case): at once
        data = np.frombuffer(unhexlify(text.tobytes()), np.uint8).reshape(len(rows), layout.size)
    except BinasciiError:  # somewhere not: which rows
        nibbles = _NIBBLE[text]
        match &= nibbles.max(axis=1, initial=0) < 16
        data = (nibbles[:, 0::2] << 4) | nibbles[:, 1::2]
    return match, micros, ids, data


def _kinds(layout: _Layout, ids: np.ndarray, channel: str | None,
           wanted: frozenset[int] | None) -> np.ndarray:
    """_KEPT, _OTHER_CHANNEL or _SKIPPED for each line of ``layout`` with these ``ids``."""
    if channel is not None and layout.channel != channel:
        return np.full(ids.size, _OTHER_CHANNEL, np.int8)
    if wanted is None:
        return np.full(ids.size, _KEPT, np.int8)
    if len(wanted) > 16:
        keep = np.isin(ids, np.array(sorted(wanted), np.int64))
    else:
        keep = np.zeros(ids.size, np.bool_)
        for ident in wanted:
            keep |= ids == ident
    return np.where(keep, _KEPT, _SKIPPED).astype(np.int8)


def _frames(layout: _Layout, micros: np.ndarray, ids: np.ndarray,
            data: np.ndarray) -> list[CanFrame]:
    """The CanFrames of kept lines of ``layout``."""
    size = layout.size
    payloads = (np.ascontiguousarray(data).view(f"V{size}").ravel().tolist() if size
                else [b""] * micros.size)
    return list(map(_new, repeat(CanFrame), zip(
        (micros / 1e6).tolist(), ids.tolist(), payloads, repeat(layout.extended),
        repeat(layout.channel), _FALSE, _FALSE, _FALSE)))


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

# "0000" to "9999" as 4 ASCII bytes each: the digits of µs 4 at a time
_FOUR_DIGITS = np.frombuffer(b"".join(b"%04d" % k for k in range(10_000)), np.uint32)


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
    if (any(error) or any(remote) or any(fd) or chans.count(channel) != n
            or extended.count(wide) != n or not isinstance(channel, str)
            or channel.split() != [channel]):
        return None
    try:
        blob = b"".join(data)
        size = len(data[0])
    except TypeError:
        return None
    # numbers only (ints format as floats do): a str or an object would not make these types
    t, ident = np.array(stamps), np.array(ids)
    if (t.dtype != np.float64 or ident.dtype != np.int64 or size > 8
            or set(map(len, data)) != {size}):
        return None
    us = np.rint(t * 1e6)
    # t is the double nearest µs/10⁶ and below 2³³ s: '%.6f' gives exactly µs's digits
    if not ((us / 1e6 == t).all() and (t >= 0.0).all() and (t < TIMESTAMP_LIMIT_S).all()
            and not np.signbit(t).any() and (ident >= 0).all()
            and (ident <= (CAN_EFF_MASK if wide else CAN_SFF_MASK)).all()):
        return None
    micros = us.astype(np.int64)
    chan = channel.encode("utf-8")
    # (WWWWWWWWWW.FFFFFF) <chan> <id>#<data>\n
    id_at = 21 + len(chan)
    hash_at = id_at + (8 if wide else 3)
    width = hash_at + 1 + 2 * size + 1
    out = np.empty((n, width), np.uint8)
    out[:, 0] = _OPEN
    quads = np.empty((n, 4), np.uint32)  # the 16 digits of µs
    high, low = np.divmod(micros, 100_000_000)
    quads[:, 0], quads[:, 1] = _FOUR_DIGITS[high // 10_000], _FOUR_DIGITS[high % 10_000]
    quads[:, 2], quads[:, 3] = _FOUR_DIGITS[low // 10_000], _FOUR_DIGITS[low % 10_000]
    digits = quads.view(np.uint8)
    out[:, 1:11] = digits[:, :10]
    out[:, 11] = _DOT
    out[:, 12:18] = digits[:, 10:]
    out[:, 18:20] = (_CLOSE, 0x20)
    out[:, 20:id_at - 1] = np.frombuffer(chan, np.uint8)
    out[:, id_at - 1] = 0x20
    id_hex = hexlify(ident.astype(">u4" if wide else ">u2").tobytes()).upper()
    out[:, id_at:hash_at] = np.frombuffer(id_hex, np.uint8).reshape(n, -1)[:, -(hash_at - id_at):]
    out[:, hash_at] = _HASH
    out[:, hash_at + 1:width - 1] = np.frombuffer(hexlify(blob).upper(),
                                                  np.uint8).reshape(n, 2 * size)
    out[:, width - 1] = 0x0A
    return out.tobytes().decode("utf-8")
