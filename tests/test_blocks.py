"""The block paths of candump text equal the careful ones they stand in for.

Reading: LogReader (numpy over the well-formed lines of a block, rtrate.logs.blocks) against
the careful parser alone (``_parse_full``) line by line, as the reader worked before blocks:
the same items, line numbers and counts, with any id filter, channel, block size and
``stop_at_bad``. Writing: CandumpWriter.write_all (one formatting per list) against
``format_candump_line`` frame by frame, errors included.
"""

from __future__ import annotations

import io
import math
import tempfile
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rtrate.errors import LogFormatError
from rtrate.logs.blocks import _SHAPE, format_block
from rtrate.logs.candump import Marker, _Bad, _parse_full, bad_line
from rtrate.logs.files import (
    BadLine,
    CandumpWriter,
    DropCount,
    LogReader,
    LogStats,
    format_candump_line,
)
from rtrate.values import CanFrame
from tests.test_logio import NEAR_VALID, SCREEN

PROPERTY = settings(derandomize=True, database=None, max_examples=300, deadline=None)
PI, PD = 0x0CFF5080, 0x0CFF5181


# --- the reference: the careful parser, line by line ---------------------------------------

def careful(data: bytes, id_filter: frozenset[int] | None, channel: str | None,
            stop_at_bad: bool) -> tuple[list[tuple[int, object]], LogStats]:
    """(line number, item) of every yielded item and the stats, by ``_parse_full`` alone."""
    data = data.removeprefix(b"\xef\xbb\xbf")
    raw_lines = data.split(b"\n")
    if raw_lines[-1] == b"":
        raw_lines.pop()
    out: list[tuple[int, object]] = []
    counts = dict.fromkeys(("frames", "skipped", "bad", "drops", "ignored", "other"), 0)
    number = 0
    for number, raw in enumerate(raw_lines, 1):
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError:
            item: object = bad_line("f", number, raw.decode("utf-8", "replace"),
                                    "line is not UTF-8 text (is this a binary file?)")
        else:
            try:
                item = _parse_full(text, id_filter, channel)
            except _Bad as bad:
                item = bad_line("f", number, text, str(bad))
        if item is Marker.IGNORED:
            counts["ignored"] += 1
            continue
        if item is Marker.SKIPPED:
            counts["skipped"] += 1
            continue
        if item is Marker.OTHER_CHANNEL:
            counts["other"] += 1
            continue
        if isinstance(item, DropCount):
            if channel is not None and item.interface not in (channel, "any"):
                continue
            item = DropCount(number, item.count, item.interface)
            counts["drops"] += item.count
        elif isinstance(item, BadLine):
            counts["bad"] += 1
        else:
            counts["frames"] += 1
        out.append((number, item))
        if stop_at_bad and isinstance(item, BadLine):
            break
    stats = LogStats(number, counts["frames"], counts["skipped"], counts["bad"],
                     counts["drops"], counts["ignored"], counts["other"])
    return out, stats


def read_blocks(data: bytes, id_filter: frozenset[int] | None, channel: str | None,
                stop_at_bad: bool, cap: int) -> tuple[list[tuple[int, object]], LogStats]:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "f"
        path.write_bytes(data)
        reader = LogReader(path, id_filter=id_filter, channel=channel, max_line_bytes=cap,
                           stop_at_bad=stop_at_bad)
        reader.source = "f"
        got = [(number, item) for batch in reader.batches()
               for number, item in zip(batch.lines, batch.items)]
        return got, reader.stats


# --- lines: mostly well-formed, in a few shapes, with near misses of every part -------------

HEX = "0123456789ABCDEFabcdef"
stamps = st.one_of(
    st.builds(lambda w, f: f"{w}.{f:06d}", st.integers(0, 7_258_118_399), st.integers(0, 999_999)),
    st.builds(lambda w, f: f"{w:010d}.{f:06d}", st.integers(0, 9_999_999_999),
              st.integers(0, 999_999)),
    st.sampled_from(["7258118399.999999", "7258118400.000000", "9999999999.999999",
                     "00000000001.000000", "1.00000", "1.0000000", "1.", ".5", "15", "1e3",
                     "\u0661.000000", "-1.000000", "1_0.000000"]),
)
channels = st.one_of(
    st.sampled_from(["can0", "can0", "can0", "can1", "vcan10", "any", "#", "R", "(1.0)",
                     "ca\x1cn0", "c\u00e4n0", "can\u00a00", "x" * 40]),
    st.text("abcdefghijklmnopqrstuvwxyz0123456789#()_-.:", min_size=1, max_size=12),
)
ids = st.one_of(
    st.sampled_from([f"{PI:08X}", f"{PD:08X}", f"{PD:08x}", "0cFF5181", "123", "7FF", "7ff",
                     "800", "000", "1FFFFFFF", "20000000", "20000080", "E0000000", "00000123",
                     "1234", "12", "0x1", "12G", ""]),
    st.text(HEX, min_size=3, max_size=3), st.text(HEX, min_size=8, max_size=8),
)
payloads = st.one_of(
    st.binary(max_size=9).map(lambda b: b.hex()),
    st.binary(max_size=9).map(lambda b: b.hex().upper()),
    st.sampled_from(["", "0", "001", "ZZ", "R", "R8", "#1AABB", "#100", "1122334455667788_C",
                     "00 11", "0011#22"]),
)
suffixes = st.sampled_from(["", "", "", " R", " T", " r", "  R", " X", "\r", " R\r", " ", "\t",
                            "\r\r", " RR"])
frame_lines = st.builds(lambda t, c, i, sep, d, s: f"({t}) {c} {i}{sep}{d}{s}",
                        stamps, channels, ids, st.sampled_from(["#", "#", "#", "##"]),
                        payloads, suffixes)
other_lines = st.one_of(
    st.sampled_from(["", "# comment", "   ", "\r",
                     "DROPCOUNT: dropped 3 CAN frames on 'can0' socket (total drops 3)",
                     "DROPCOUNT: dropped 1 CAN frame on 'can1' socket (total drops 1)",
                     "DROPCOUNT: bad", "(1.000000) can0 20000080#0000000000000000",
                     "(1.000000)  can0 123#00", " (1.000000) can0 123#00",
                     "(1.000000)\tcan0\t123#00", "(1.000000) can0 123#R",
                     "(1.000000) can0 123##1AABB"]),
    NEAR_VALID, SCREEN, st.text(max_size=60),
)


@st.composite
def logs(draw: st.DrawFn) -> bytes:
    """A file of lines: a few shapes repeated (with their digits varied), odd lines between."""
    shapes = draw(st.lists(frame_lines, min_size=1, max_size=4))
    lines: list[str] = []
    for _ in range(draw(st.integers(0, 60))):
        pick = draw(st.integers(0, 9))
        if pick < 7:  # a variant of a shape: same layout, other digits (when it has digits)
            shape = shapes[pick % len(shapes)]
            lines.append("".join(draw(st.sampled_from("0123456789")) if ch.isdigit() else ch
                                 for ch in shape) if draw(st.booleans()) else shape)
        elif pick < 9:
            lines.append(draw(other_lines))
        else:
            lines.append(draw(frame_lines))
    text = "\n".join(lines)
    data = text.encode("utf-8")
    if draw(st.booleans()):
        data += b"\n"
    if draw(st.integers(0, 9)) == 0:
        data = b"\xef\xbb\xbf" + data
    if draw(st.integers(0, 9)) == 0:  # a line that is not UTF-8
        data = data.replace(b"\n", b"\n\xff\xfe(1.000000) can0 123#00\n", 1)
    return data


FILTERS = st.one_of(st.none(), st.frozensets(st.sampled_from([PI, PD, 0x123, 0x7FF, 0x80, 0]),
                                              max_size=3))
CHANNELS = st.sampled_from([None, "can0", "can1", "#", "c\u00e4n0", ""])


@PROPERTY
@given(logs(), FILTERS, CHANNELS, st.booleans(), st.sampled_from([0, 300, 1000, 2000, 65536]))
def test_blocks_equal_the_careful_parser(data: bytes, id_filter: frozenset[int] | None,
                                         channel: str | None, stop_at_bad: bool,
                                         extra: int) -> None:
    longest = max(len(line) for line in data.split(b"\n"))
    # small caps: many blocks (of fewer lines than the fast path takes), lines split across reads
    cap = max(16, longest + 1 + extra)
    expected = careful(data, id_filter, channel, stop_at_bad)
    assert read_blocks(data, id_filter, channel, stop_at_bad, cap) == expected


@PROPERTY
@given(logs(), FILTERS, CHANNELS)
def test_iterating_equals_the_batches(data: bytes, id_filter: frozenset[int] | None,
                                      channel: str | None) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "f.log"
        path.write_bytes(data)
        with LogReader(path, id_filter=id_filter, channel=channel) as reader:
            items = []
            for item in reader:
                items.append((reader.position, item))
        stats = reader.stats
        batches = LogReader(path, id_filter=id_filter, channel=channel)
        expected = [(n, i) for b in batches.batches() for n, i in zip(b.lines, b.items)]
    assert items == expected and stats == batches.stats


def test_the_fast_shape_is_taken(tmp_path: Path) -> None:
    """Else the properties above compare the careful parser with itself."""
    line = b"(1700000000.000562) can0 0CFF5080#CB13000000000098\n"
    assert _SHAPE.fullmatch(line) is not None
    path = tmp_path / "a.log"
    path.write_bytes(line * 100)
    from rtrate.logs import blocks

    calls: list[int] = []
    careful_line = blocks.careful_line

    def counting(*args: object) -> object:
        calls.append(1)
        return careful_line(*args)  # type: ignore[arg-type]

    blocks.careful_line = counting  # type: ignore[assignment]
    try:
        frames = list(LogReader(path))
    finally:
        blocks.careful_line = careful_line
    assert len(frames) == 100 and not calls


def test_line_numbers_across_blocks_and_odd_lines(tmp_path: Path) -> None:
    good = "(1700000000.{:06d}) can0 0CFF5080#CB13000000000098"
    lines = [good.format(i) for i in range(3000)]
    lines[1234] = "garbage"
    lines[2500] = "(1700000000.002500) can1 0CFF5080#CB13000000000098"
    path = tmp_path / "a.log"
    path.write_text("\n".join(lines) + "\n")
    with LogReader(path, channel="can0", max_line_bytes=1000) as reader:
        items = list(reader)
    bad = [i for i in items if isinstance(i, BadLine)]
    assert [b.line_number for b in bad] == [1235]
    assert reader.stats == LogStats(lines=3000, frames=2998, bad_lines=1, other_channel=1)
    frames = [i for i in items if isinstance(i, CanFrame)]
    assert frames[1234].timestamp_s == float("1700000000.001235")


# --- writing ------------------------------------------------------------------------------

@st.composite
def output_frames(draw: st.DrawFn) -> list[CanFrame]:
    """Lists mostly of one shape (what replay writes), sometimes mixed or not writable."""
    extended = draw(st.booleans())
    size = draw(st.integers(0, 8))
    channel = draw(st.sampled_from(["can0", "vcan10", "c\u00e4n0"]))
    frames = []
    for _ in range(draw(st.integers(0, 30))):
        micros = draw(st.one_of(st.integers(0, 7_258_118_399_999_999),
                                st.integers(1_700_000_000_000_000, 1_700_000_100_000_000)))
        t = micros / 1e6
        if draw(st.integers(0, 19)) == 0:
            t = draw(st.sampled_from([t + 1e-7, -0.0, math.nan, math.inf, 7258118400.0, -1.0,
                                      2.0**33, 1e-300, 0.5e-6]))
        ident = draw(st.integers(0, 0x1FFFFFFF if extended else 0x7FF))
        if draw(st.integers(0, 19)) == 0:
            ident = draw(st.sampled_from([0x800, 0x20000000, -1, 2**70]))
        frame = CanFrame(t, ident, draw(st.binary(min_size=size, max_size=size)), extended,
                         channel)
        if draw(st.integers(0, 19)) == 0:
            frame = frame._replace(**draw(st.sampled_from([
                {"is_fd": True}, {"is_remote_frame": True, "data": b""}, {"is_error_frame": True},
                {"channel": "can 1"}, {"channel": "can1"}, {"data": bytes(9)}, {"data": b"\1"},
                {"is_extended_id": not extended}])))
        frames.append(frame)
    return frames


def write_each(frames: list[CanFrame]) -> tuple[str, str | None]:
    stream = io.StringIO()
    writer = CandumpWriter(stream)
    try:
        for frame in frames:
            writer.write(frame)
    except ValueError as err:
        return stream.getvalue(), str(err)
    return stream.getvalue(), None


@PROPERTY
@given(output_frames())
def test_write_all_equals_writing_each(frames: list[CanFrame]) -> None:
    stream = io.StringIO()
    writer = CandumpWriter(stream)
    try:
        writer.write_all(frames)
        got: tuple[str, str | None] = (stream.getvalue(), None)
    except ValueError as err:
        got = (stream.getvalue(), str(err))
    assert got == write_each(frames)
    text = format_block(frames)
    if text is not None:
        assert text == "".join(format_candump_line(f) + "\n" for f in frames)


def test_replay_shaped_outputs_take_the_block_formatter() -> None:
    frames = [CanFrame(1700000000.0 + k * 0.0005, 0x0CFF6090, bytes(range(k % 8, k % 8 + 8)))
              for k in range(100)]
    frames = [f._replace(timestamp_s=round(f.timestamp_s, 6)) for f in frames]
    assert format_block(frames) == "".join(format_candump_line(f) + "\n" for f in frames)


@pytest.mark.parametrize("t", [-0.0, 1e-7, 1700000000.0000005])
def test_timestamps_off_the_microsecond_grid_are_formatted_one_by_one(t: float) -> None:
    assert format_block([CanFrame(t, 0x123, b"", False)]) is None


@pytest.mark.parametrize("bad_at", [0, 1, 57, 99])
def test_stop_at_bad_ends_with_the_first_bad_line(tmp_path: Path, bad_at: int) -> None:
    lines = [f"(1700000000.{i:06d}) can{i % 2} 0CFF508{i % 3}#CB13000000000098"
             for i in range(100)]
    lines[bad_at] = "(1700000000.000000) can0 0CFF5080#CB1300000000009"
    lines[bad_at + 1:bad_at + 1] = ["# after it", "(1.000000) can0 800#00"]
    data = ("\n".join(lines) + "\n").encode()
    for channel in (None, "can0"):
        expected = careful(data, frozenset({PI, PD}), channel, True)
        assert read_blocks(data, frozenset({PI, PD}), channel, True, 65536) == expected
        assert expected[0][-1][0] == bad_at + 1 and expected[1].lines == bad_at + 1


@pytest.mark.parametrize("at", [0, 1, 150, 299])
def test_a_line_over_the_cap_stops_reading_there(tmp_path: Path, at: int) -> None:
    lines = [f"(1700000000.{i:06d}) can0 0CFF5080#CB13000000000098" for i in range(300)]
    lines.insert(at, "x" * 5000)
    path = tmp_path / "a.log"
    path.write_text("\n".join(lines) + "\n")
    items: list[object] = []
    with pytest.raises(LogFormatError, match=f"a.log:{at + 1}: line {at + 1} is longer than 4096"):
        items.extend(LogReader(path, max_line_bytes=4096))
    assert len(items) <= at and all(isinstance(i, CanFrame) for i in items)
