"""Tests for rtrate.logs.files and rtrate.logs.candump: candump -L text, python-can formats, id filter."""

from __future__ import annotations

import gzip
import io
from pathlib import Path

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rtrate.errors import LogFormatError, RtrateError
from rtrate.logs.candump import Marker, _Bad, _parse_full, parse_line
from rtrate.logs.files import (
    BadLine,
    CandumpWriter,
    DropCount,
    LogReader,
    LogStats,
    format_candump_line,
    frame_problem,
    iter_log,
    parse_candump_line,
)
from rtrate.values import CanFrame

DATA = Path(__file__).parent / "data"
GOLDEN = DATA / "golden.log"
PI, PD, TI, RATE = 0x0CFF5080, 0x0CFF5181, 0x18FF5282, 0x0CFF6090
HYPOTHESIS = settings(derandomize=True, database=None, max_examples=400, deadline=None)


def write_log(tmp_path: Path, text: str, name: str = "t.log") -> Path:
    """Write ``text`` verbatim (bytes, no newline translation) and return the path."""
    path = tmp_path / name
    path.write_bytes(text.encode("utf-8"))
    return path


def frame(**fields: object) -> CanFrame:
    """A CanFrame with test defaults."""
    values: dict[str, object] = {"timestamp_s": 1.5, "arbitration_id": 0x123, "data": b"",
                                 "is_extended_id": False}
    values.update(fields)
    return CanFrame(**values)  # type: ignore[arg-type]


# --- golden.log ---------------------------------------------------------------------------

def test_golden_log_parses_to_14_frames() -> None:
    with LogReader(GOLDEN) as reader:
        items = list(reader)
    assert all(isinstance(item, CanFrame) for item in items)
    frames = [item for item in items if isinstance(item, CanFrame)]
    assert len(frames) == 14
    assert [f.arbitration_id for f in frames].count(PI) == 5
    assert [f.arbitration_id for f in frames].count(PD) == 6
    assert [f.arbitration_id for f in frames].count(RATE) == 2
    assert frames[-1].arbitration_id == TI
    assert frames[1] == CanFrame(1700000000.0004, PD, bytes.fromhex("007D00000000004C"))
    assert frames[0].timestamp_s == float("1700000000.000000")
    assert frames[-1].timestamp_s == float("1700000000.050000")
    assert all(f.is_extended_id and f.channel == "can0" and not f.is_fd for f in frames)
    assert reader.stats == LogStats(lines=14, frames=14)
    assert reader.bytes_read == reader.total_bytes == GOLDEN.stat().st_size


def test_golden_log_rewrites_byte_identical(tmp_path: Path) -> None:
    out = tmp_path / "copy.log"
    with CandumpWriter(out) as writer:
        for item in iter_log(GOLDEN):
            assert isinstance(item, CanFrame)
            writer.write(item)
    assert writer.frames_written == 14
    assert out.read_bytes() == GOLDEN.read_bytes()


def test_replay_is_deterministic() -> None:
    assert list(iter_log(GOLDEN)) == list(iter_log(GOLDEN))


# --- line forms real candump logs contain -------------------------------------------------

@pytest.mark.parametrize(
    ("line", "expected"),
    [
        ("(1.500000) can0 123#0102", frame(data=b"\x01\x02")),
        ("(1.500000) can0 00000123#0102", frame(data=b"\x01\x02", is_extended_id=True)),
        ("(1.500000) can0 7FF#", frame(arbitration_id=0x7FF)),
        ("(1.500000) can0 1FFFFFFF#00", frame(arbitration_id=0x1FFFFFFF, data=b"\0",
                                              is_extended_id=True)),
        ("(1.500000) can0 123#R", frame(is_remote_frame=True)),
        ("(1.500000) can0 123#R8", frame(is_remote_frame=True)),
        ("(1.500000) can0 123#R0", frame(is_remote_frame=True)),
        ("(1.500000) can0 123#r", frame(is_remote_frame=True)),
        ("(1.500000) can0 123#R8_F", frame(is_remote_frame=True)),
        ("(1.500000) can0 0CFF5181#R", frame(arbitration_id=PD, is_extended_id=True,
                                             is_remote_frame=True)),
        ("(1.500000) can0 123##1AABB", frame(data=b"\xaa\xbb", is_fd=True)),
        ("(1.500000) can0 123##0", frame(is_fd=True)),
        ("(1.500000) can0 0CFF5181##5" + "11" * 64,
         frame(arbitration_id=PD, data=b"\x11" * 64, is_extended_id=True, is_fd=True)),
        ("(1.500000) can0 20000080#0000000000000000",
         frame(arbitration_id=0x80, data=bytes(8), is_extended_id=True, is_error_frame=True)),
        ("(1.500000) can0 20000004#000C000000000000",
         frame(arbitration_id=0x4, data=bytes.fromhex("000C000000000000"),
               is_extended_id=True, is_error_frame=True)),
        ("(1.500000) can0 123#0102 R", frame(data=b"\x01\x02")),
        ("(1.500000) can0 123#0102 T", frame(data=b"\x01\x02")),
        ("(1.500000) can0 123#0102\r\n", frame(data=b"\x01\x02")),
        ("(1.500000) can0 123#0102 R\r\n", frame(data=b"\x01\x02")),
        ("(1.500000)  vcan10 123#0102", frame(data=b"\x01\x02", channel="vcan10")),
        ("(1.500000)   can0 123#0102", frame(data=b"\x01\x02")),
        ("  (1.500000) can0 123#0102  ", frame(data=b"\x01\x02")),
        ("(1.500000) can0 123#1122334455667788_C", frame(data=bytes.fromhex("1122334455667788"))),
        ("(1.500000) can0 123#aabb", frame(data=b"\xaa\xbb")),
        ("(0000000001.500000) can0 123#", frame()),
        ("(15) can0 123#", frame(timestamp_s=15.0)),
    ],
)
def test_line_forms(line: str, expected: CanFrame) -> None:
    assert parse_candump_line(line) == expected


@pytest.mark.parametrize(
    ("line", "expected"),
    [
        (" (1700000000.000400)  can0  0CFF5181   [8]  00 7D 00 00 00 00 00 4C",
         frame(timestamp_s=1700000000.0004, arbitration_id=PD, is_extended_id=True,
               data=bytes.fromhex("007D00000000004C"))),
        (" (1700000000.000400)  can0  123   [2]  01 02", frame(timestamp_s=1700000000.0004,
                                                         data=b"\x01\x02")),
        (" (1700000000.000400)  vcan1  RX - -  123   [2]  01 02",
         frame(timestamp_s=1700000000.0004, data=b"\x01\x02", channel="vcan1")),
        (" (1700000000.000400)  can0  TX B E  123   [1]  FF", frame(timestamp_s=1700000000.0004,
                                                              data=b"\xff")),
        (" (1700000000.000400)  can0  123   [8]  remote request",
         frame(timestamp_s=1700000000.0004, is_remote_frame=True)),
        (" (1700000000.000400)  can0  123  [12]  " + " ".join(["AB"] * 12),
         frame(timestamp_s=1700000000.0004, data=b"\xab" * 12, is_fd=True)),
        (" (1700000000.000400)  can0  123  [08]  " + " ".join(["AB"] * 8),
         frame(timestamp_s=1700000000.0004, data=b"\xab" * 8, is_fd=True)),
        (" (1700000000.000400)  can0  123   {F}  01 02 03 04 05 06 07 08",
         frame(timestamp_s=1700000000.0004, data=bytes(range(1, 9)))),
        (" (1700000000.000400)  can0  123   [3]  41 20 42   'A B'",
         frame(timestamp_s=1700000000.0004, data=b"A B")),
        (" (1700000000.000400)  can0  20000004   [8]  00 04 00 00 00 00 00 00   ERRORFRAME",
         frame(timestamp_s=1700000000.0004, arbitration_id=4, is_extended_id=True,
               is_error_frame=True, data=bytes.fromhex("0004000000000000"))),
    ],
)
def test_candump_screen_lines_with_absolute_time(line: str, expected: CanFrame) -> None:
    assert parse_candump_line(line) == expected


@pytest.mark.parametrize(
    ("line", "reason"),
    [
        (" (1700000000.000400)  can0  123   [3]  01 02", "expected 3 data bytes"),
        (" (1700000000.000400)  can0  123   [2]  01 02 03", "unexpected text after the data"),
        (" (1700000000.000400)  can0  123  [13]  " + " ".join(["00"] * 13), "13 bytes"),
        (" (1700000000.000400)  can0  RX x -  123   [1]  01", "-x flags"),
        (" (000.000400)  can0  123   [1]  01", "relative (candump -td or -tz)"),
        ("  can0  123   [1]  01", "without a timestamp"),
        ("  can0  RX - -  123   [1]  01", "without a timestamp"),
        (" (2023-11-14 22:13:20.000400)  can0  123   [1]  01", "candump -tA"),
    ],
)
def test_candump_screen_lines_that_are_not_frames(line: str, reason: str) -> None:
    item = parse_candump_line(line)
    assert isinstance(item, BadLine) and reason in item.reason


@pytest.mark.parametrize("line", ["(1.5) ca\x1cn0 123#00", "(1.5) ca\u00a0n0 123#00",
                                  "(\u0661.5) can0 123#00"])
def test_unicode_whitespace_and_digits_are_not_frames(line: str) -> None:
    assert isinstance(parse_line(line, 1, "x", None), BadLine)
    assert isinstance(parse_line(line, 1, "x", frozenset({0x123})), BadLine)


@pytest.mark.parametrize("line", ["", "   ", "\n", "\r\n", "# a comment", "#(1.0) can0 123#00"])
def test_blank_and_comment_lines_are_ignored(line: str) -> None:
    assert parse_candump_line(line) is None


@pytest.mark.parametrize(
    ("line", "count", "interface"),
    [
        ("DROPCOUNT: dropped 3 CAN frames on 'can0' socket (total drops 7)", 3, "can0"),
        ("DROPCOUNT: dropped 1 CAN frame on 'any' socket (total drops 1)\r\n", 1, "any"),
    ],
)
def test_dropcount_lines(line: str, count: int, interface: str) -> None:
    assert parse_candump_line(line, 9) == DropCount(9, count, interface)


MIXED = """\
(1700000000.000000) can0 0CFF5080#CA130000000000C5

# recorded on the test bench
DROPCOUNT: dropped 2 CAN frames on 'can0' socket (total drops 2)
(1700000000.000100) can0 20000080#0000000000000000
(1700000000.000200) can0 123#R
(1700000000.000300) can0 123##1AABB
not a frame
DROPCOUNT: dropped 5 CAN frames on 'can0' socket (total drops 7)
(1700000000.000400) can0 0CFF5181#007D00000000004C R
"""


def test_mixed_file_counts_every_line_type(tmp_path: Path) -> None:
    path = write_log(tmp_path, MIXED.replace("\n", "\r\n"))
    with LogReader(path) as reader:
        items = list(reader)
    kinds = [type(item).__name__ for item in items]
    assert kinds == ["CanFrame", "DropCount", "CanFrame", "CanFrame", "CanFrame", "BadLine",
                     "DropCount", "CanFrame"]
    assert items[1] == DropCount(4, 2, "can0")
    assert isinstance(items[5], BadLine) and items[5].line_number == 8
    assert reader.stats == LogStats(lines=10, frames=5, bad_lines=1, dropcount_total=7,
                                    ignored_lines=2)


# --- bad lines ------------------------------------------------------------------------------

@pytest.mark.parametrize(
    ("line", "reason"),
    [
        ("garbage", "expected a candump -L frame line"),
        ("1700000000.000400 can0 123#00", "expected a candump -L frame line"),
        ("(1700000000.000400 can0 123#00", "timestamp"),
        ("(abc) can0 123#00", "timestamp '(abc)'"),
        ("(nan) can0 123#00", "timestamp"),
        ("(1e5) can0 123#00", "timestamp"),
        ("(-1.0) can0 123#00", "timestamp"),
        ("(1_0.5) can0 123#00", "timestamp"),
        ("(\u0661.5) can0 123#00", "timestamp"),
        ("(" + "9" * 400 + ".0) can0 123#00", "too large"),
        ("(1.5) can0", "got 2 fields"),
        ("(1.5) can0 123#00 X", "got 4 fields"),
        ("(1.5) can0 12300", "expected '<id>#<data>'"),
        ("(1.5) can0 1234#00", "id '1234'"),
        ("(1.5) can0 0x1#00", "id '0x1'"),
        ("(1.5) can0 +12#00", "id '+12'"),
        ("(1.5) can0 12G#00", "id '12G'"),
        ("(1.5) can0 800#00", "standard id 0x800"),
        ("(1.5) can0 40000000#00", "not an error frame"),
        ("(1.5) can0 80000123#00", "not an error frame"),
        ("(1.5) can0 123#ZZ", "'ZZ' is not hex"),
        ("(1.5) can0 123#0 1", "got 4 fields"),
        ("(1.5) can0 123#001", "odd number"),
        ("(1.5) can0 123#" + "00" * 9, "9 bytes, expected at most 8"),
        ("(1.5) can0 123##1" + "00" * 65, "65 bytes"),
        ("(1.5) can0 123##1" + "00" * 10, "10 bytes"),
        ("(1.5) can0 123##", "flags digit"),
        ("(1.5) can0 123##G00", "flags digit"),
        ("(1.5) can0 123#R9", "remote frame DLC '9'"),
        ("(1.5) can0 123#R8_3", "remote frame DLC"),
        ("(1.5) can0 20000080#R", "error frame"),
        ("(1.5) can0 20000080##100", "error frame"),
        ("(1.5) can0 123#0011_F", "raw DLC suffix"),
        ("(1.5) can0 123#1122334455667788_5", "raw DLC suffix"),
        ("(1.5) can0 12345#80:00:11223344#00", "CAN XL"),
        ("DROPCOUNT: lots", "DROPCOUNT: dropped <n>"),
    ],
)
def test_bad_lines_name_line_and_reason(tmp_path: Path, line: str, reason: str) -> None:
    path = write_log(tmp_path, f"(1.0) can0 123#00\n\n{line}\n(2.0) can0 124#00\n")
    items = list(iter_log(path))
    assert [type(i).__name__ for i in items] == ["CanFrame", "BadLine", "CanFrame"]
    bad = items[1]
    assert isinstance(bad, BadLine)
    assert bad.line_number == 3
    assert bad.source == str(path)
    assert bad.text == line if len(line) <= 200 else bad.text == line[:200] + "..."
    assert reason in bad.reason


def test_non_utf8_line_is_a_bad_line(tmp_path: Path) -> None:
    path = tmp_path / "binary.log"
    path.write_bytes(b"(1.0) can0 123#00\n\xff\xfe\x00garbage\n(2.0) can0 124#00\n")
    with LogReader(path) as reader:
        items = list(reader)
    assert isinstance(items[1], BadLine) and items[1].line_number == 2
    assert "UTF-8" in items[1].reason
    assert reader.stats.bad_lines == 1 and reader.stats.frames == 2


def test_long_bad_line_text_is_cut() -> None:
    bad = parse_candump_line("x" * 10_000)
    assert isinstance(bad, BadLine) and len(bad.text) < 300


# --- id filter ------------------------------------------------------------------------------

def test_id_filter_skips_and_counts() -> None:
    with LogReader(GOLDEN, id_filter=frozenset({PD, TI})) as reader:
        frames = list(reader)
    assert {f.arbitration_id for f in frames if isinstance(f, CanFrame)} == {PD, TI}
    assert reader.stats == LogStats(lines=14, frames=7, skipped_by_filter=7)


FILTERED = """\
(1.0) can0 123#00
(1.1) can0 20000080#0000000000000000
(1.2) can0 124#R
(1.3) can0 124##100
(1.4) can0 00000124#01
(1.5) can0 125#ZZ
(1.6) can0 124#ZZ
DROPCOUNT: dropped 1 CAN frame on 'can0' socket (total drops 1)
(1.7)\tcan0\t123#00
"""


def test_id_filter_keeps_error_frames_and_odd_lines(tmp_path: Path) -> None:
    path = write_log(tmp_path, FILTERED)
    with LogReader(path, id_filter=frozenset({0x124})) as reader:
        items = list(reader)
    frames = [i for i in items if isinstance(i, CanFrame)]
    assert [(f.arbitration_id, f.is_error_frame) for f in frames] == [
        (0x80, True), (0x124, False), (0x124, False), (0x124, False)]
    bad = [i for i in items if isinstance(i, BadLine)]
    assert [b.line_number for b in bad] == [6, 7]  # malformed whatever the id
    assert reader.stats == LogStats(lines=9, frames=4, skipped_by_filter=2, bad_lines=2,
                                    dropcount_total=1)


def test_id_filter_empty_set_skips_all_but_error_frames() -> None:
    with LogReader(GOLDEN, id_filter=frozenset()) as reader:
        assert list(reader) == []
    assert reader.stats.skipped_by_filter == 14


# --- writing --------------------------------------------------------------------------------

@pytest.mark.parametrize(
    ("value", "line"),
    [
        (frame(data=b"\x01\xab"), "(0000000001.500000) can0 123#01AB"),
        (frame(arbitration_id=PD, is_extended_id=True, data=bytes(8), timestamp_s=1700000000.0004),
         "(1700000000.000400) can0 0CFF5181#0000000000000000"),
        (frame(arbitration_id=0x5, is_extended_id=True), "(0000000001.500000) can0 00000005#"),
        (frame(is_remote_frame=True), "(0000000001.500000) can0 123#R"),
        (frame(is_fd=True, data=bytes(range(12))),
         "(0000000001.500000) can0 123##0000102030405060708090A0B"),
        (frame(is_error_frame=True, arbitration_id=0x80, is_extended_id=True, data=bytes(8)),
         "(0000000001.500000) can0 20000080#0000000000000000"),
        (frame(channel="vcan1", timestamp_s=7258118399.25), "(7258118399.250000) vcan1 123#"),
    ],
)
def test_format_candump_line(value: CanFrame, line: str) -> None:
    assert format_candump_line(value) == line
    assert parse_candump_line(line) == value


@pytest.mark.parametrize(
    ("value", "problem"),
    [
        (frame(arbitration_id=0x800), "standard id"),
        (frame(arbitration_id=0x20000000, is_extended_id=True), "outside"),
        (frame(arbitration_id=-1), "standard id"),
        (frame(data=bytes(9)), "at most 8"),
        (frame(data=bytes(9), is_fd=True), "9 bytes"),
        (frame(data=bytes(65), is_fd=True), "65 bytes"),
        (frame(is_remote_frame=True, data=b"\0"), "remote"),
        (frame(is_remote_frame=True, is_fd=True), "remote"),
        (frame(is_error_frame=True, is_fd=True), "error frame"),
        (frame(channel="can 0"), "channel"),
        (frame(channel=""), "channel"),
        (frame(timestamp_s=-1.0), "timestamp"),
        (frame(timestamp_s=float("nan")), "timestamp"),
        (frame(timestamp_s=float("inf")), "timestamp"),
        (frame(timestamp_s=7258118400.0), "1970 to 2200"),
        (frame(timestamp_s=2.0**47), "1970 to 2200"),
    ],
)
def test_format_rejects_frames_candump_cannot_hold(value: CanFrame, problem: str) -> None:
    reason = frame_problem(value)
    assert reason is not None and problem in reason
    with pytest.raises(ValueError, match=problem):
        format_candump_line(value)


def test_writer_to_stream_flushes_and_keeps_it_open() -> None:
    stream = io.StringIO()
    writer = CandumpWriter(stream)
    writer.write(frame(data=b"\x01"))
    writer.stop()
    writer.stop()
    writer.close()
    assert not stream.closed
    assert stream.getvalue() == "(0000000001.500000) can0 123#01\n"
    with pytest.raises(ValueError, match="after stop"):
        writer.write(frame())


def test_writer_to_path_round_trips(tmp_path: Path) -> None:
    frames = [frame(data=b"\x01"), frame(is_fd=True, data=bytes(64)), frame(is_remote_frame=True),
              frame(arbitration_id=PI, is_extended_id=True, data=bytes(8), timestamp_s=2.000001)]
    path = tmp_path / "out.log"
    with CandumpWriter(str(path)) as writer:
        for value in frames:
            writer.write(value)
    writer.stop()
    assert list(iter_log(path)) == frames


def test_writer_open_failure_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(RtrateError, match="cannot open for writing"):
        CandumpWriter(tmp_path / "missing" / "out.log")


# --- files, formats, progress ---------------------------------------------------------------

def test_missing_file_is_a_log_format_error(tmp_path: Path) -> None:
    with pytest.raises(LogFormatError, match="cannot open"):
        LogReader(tmp_path / "nope.log")
    with pytest.raises(LogFormatError, match="cannot open"):
        list(iter_log(tmp_path / "nope.log"))


@pytest.mark.parametrize("name", ["capture", "capture.candump", "capture.LOG"])
def test_candump_suffixes(tmp_path: Path, name: str) -> None:
    path = write_log(tmp_path, "(1.0) can0 123#00\n", name)
    with LogReader(path) as reader:
        assert reader.log_format == "candump"
        assert len(list(reader)) == 1


def test_unsupported_suffix_names_the_supported_ones(tmp_path: Path) -> None:
    path = write_log(tmp_path, "hello", "capture.xyz")
    with pytest.raises(LogFormatError, match=r"no reader for '\.xyz'.*\.asc.*\.blf") as info:
        LogReader(path)
    assert info.value.line_number == 0


def test_mf4_without_asammdf_is_a_clear_error(tmp_path: Path) -> None:
    try:
        import asammdf  # noqa: F401
    except ImportError:
        pass
    else:
        pytest.skip("asammdf is installed, so .mf4 files are readable")
    path = write_log(tmp_path, "not mdf", "capture.mf4")
    with pytest.raises(LogFormatError, match="cannot read as '.mf4'.*asammdf"):
        list(LogReader(path))


def test_progress_counts_bytes(tmp_path: Path) -> None:
    lines = "".join(f"({i}.000000) can0 123#{i % 256:02X}\n" for i in range(20_000))
    path = write_log(tmp_path, lines)
    with LogReader(path) as reader:
        assert reader.total_bytes == path.stat().st_size
        assert reader.bytes_read == 0
        seen = []
        for index, _ in enumerate(reader):
            if index % 5000 == 0:
                seen.append(reader.bytes_read)
    assert seen == sorted(seen) and 0 < seen[1] < reader.total_bytes
    assert reader.bytes_read == reader.total_bytes
    assert reader.stats.frames == 20_000


def test_reader_iterates_once_and_closes_idempotently() -> None:
    reader = LogReader(GOLDEN)
    assert len(list(reader)) == 14
    with pytest.raises(ValueError, match="only once"):
        list(reader)
    reader.close()
    reader.close()


def test_abandoned_iteration_closes_the_file() -> None:
    items = iter_log(GOLDEN)
    assert isinstance(next(items), CanFrame)
    items.close()  # what garbage collection does; no ResourceWarning


def test_gzip_candump(tmp_path: Path) -> None:
    path = tmp_path / "capture.log.gz"
    path.write_bytes(gzip.compress(GOLDEN.read_bytes()))
    with LogReader(path) as reader:
        assert list(reader) == list(iter_log(GOLDEN))
    assert reader.bytes_read == reader.total_bytes == path.stat().st_size


def test_truncated_gzip_is_a_log_format_error(tmp_path: Path) -> None:
    path = tmp_path / "capture.log.gz"
    path.write_bytes(gzip.compress(GOLDEN.read_bytes() * 50)[:-40])
    with pytest.raises(LogFormatError, match="cannot read"):
        list(iter_log(path))


# --- python-can formats ---------------------------------------------------------------------

def messages() -> list[can.Message]:
    """Classic frames only: every python-can writer can hold them."""
    out = [can.Message(timestamp=1700000000.0 + i * 0.001, arbitration_id=PD if i % 2 else PI,
                       data=bytes([i, 1, 2, 3, 4, 5, 6, 7]), is_extended_id=True, channel=0)
           for i in range(6)]
    out.append(can.Message(timestamp=1700000000.01, arbitration_id=0x123, is_extended_id=False,
                           data=b"\x01\x02", channel=0))
    return out


def write_python_can(path: Path, msgs: list[can.Message]) -> None:
    with can.Logger(path) as writer:
        for msg in msgs:
            writer.on_message_received(msg)


@pytest.mark.parametrize("suffix", [".asc", ".blf", ".csv", ".trc", ".asc.gz", ".blf.gz"])
def test_python_can_formats_read_back(tmp_path: Path, suffix: str) -> None:
    path = tmp_path / f"capture{suffix}"
    if suffix == ".blf.gz":  # python-can cannot write it, but reads it
        write_python_can(tmp_path / "plain.blf", messages())
        path.write_bytes(gzip.compress((tmp_path / "plain.blf").read_bytes()))
    else:
        write_python_can(path, messages())
    with LogReader(path) as reader:
        items = list(reader)
    assert all(isinstance(i, CanFrame) for i in items)
    got = [(f.arbitration_id, f.is_extended_id, f.data) for f in items]  # type: ignore[union-attr]
    assert got == [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in messages()]
    stamps = [f.timestamp_s for f in items]  # type: ignore[union-attr]
    assert stamps[1] - stamps[0] == pytest.approx(0.001, abs=1e-6)
    assert reader.stats == LogStats(lines=7, frames=7)
    assert reader.bytes_read == reader.total_bytes


def test_python_can_fd_remote_error_frames(tmp_path: Path) -> None:
    t0 = 1700000000.0
    msgs = [can.Message(timestamp=t0, arbitration_id=0x124, is_extended_id=False,
                        is_remote_frame=True, dlc=8, channel=1),
            can.Message(timestamp=t0 + 1, arbitration_id=0x125, is_extended_id=False,
                        is_fd=True, data=bytes(range(12)), channel=0),
            can.Message(timestamp=t0 + 2, is_error_frame=True, channel=0)]
    path = tmp_path / "odd.blf"
    write_python_can(path, msgs)
    items = [i for i in iter_log(path) if isinstance(i, CanFrame)]
    assert [i.timestamp_s for i in items] == pytest.approx([t0, t0 + 1, t0 + 2])
    # channels as the BLF numbers them: python-can's 0 is the file's (and Vector's) 1
    assert [i._replace(timestamp_s=0.0) for i in items] == [
        CanFrame(0.0, 0x124, b"", False, "2", is_remote_frame=True),
        CanFrame(0.0, 0x125, bytes(range(12)), False, "1", is_fd=True),
        CanFrame(0.0, 0, b"", True, "1", is_error_frame=True),
    ]


def test_python_can_id_filter(tmp_path: Path) -> None:
    path = tmp_path / "capture.blf"
    write_python_can(path, messages())
    with LogReader(path, id_filter=frozenset({PD})) as reader:
        frames = list(reader)
    assert {f.arbitration_id for f in frames if isinstance(f, CanFrame)} == {PD}
    assert reader.stats == LogStats(lines=7, frames=3, skipped_by_filter=4)


def test_csv_fd_frame_becomes_bad_line(tmp_path: Path) -> None:
    # python-can's CSV format does not record CAN FD: a 12-byte frame reads back as classic.
    msgs = messages()[:1] + [can.Message(timestamp=2.0, arbitration_id=0x125, is_fd=True,
                                         is_extended_id=False, data=bytes(12))]
    path = tmp_path / "capture.csv"
    write_python_can(path, msgs)
    items = list(iter_log(path))
    assert isinstance(items[0], CanFrame)
    assert isinstance(items[1], BadLine) and items[1].line_number == 3  # the file's line
    assert "12 bytes" in items[1].reason and items[1].where().endswith("capture.csv:3")


def test_not_a_blf_file_is_a_log_format_error(tmp_path: Path) -> None:
    path = write_log(tmp_path, "this is not a BLF file" * 10, "capture.blf")
    reader = LogReader(path)  # opening reads nothing: the content fails while iterating
    with pytest.raises(LogFormatError, match="cannot read as '.blf': BLFParseError"):
        list(reader)


def test_truncated_blf_is_a_log_format_error(tmp_path: Path) -> None:
    path = tmp_path / "capture.blf"
    write_python_can(path, messages() * 20)
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(LogFormatError, match=r"record 1: python-can BLFReader stopped"):
        list(iter_log(path))


def test_asc_bad_hex_is_a_log_format_error(tmp_path: Path) -> None:
    path = tmp_path / "capture.asc"
    write_python_can(path, messages())
    text = path.read_text().replace("Rx   d 8 02 01", "Rx   d 8 0Z 01")
    path.write_text(text)
    items = []
    with pytest.raises(LogFormatError, match="capture.asc:8: python-can ASCReader stopped") as info:
        items.extend(iter_log(path))
    assert info.value.line_number == 8  # the file's line, not the record's ordinal (3)
    assert len(items) == 2  # the records before it


# --- properties -----------------------------------------------------------------------------

HEXCHARS = "0123456789ABCDEFabcdef"
HEX_BYTES = st.one_of(st.binary(max_size=9), st.sampled_from([12, 16, 64, 65]).map(bytes)).map(
    lambda b: b.hex())
NEAR_VALID = st.builds(
    lambda ts, ch, ident, sep, data, tail: f"({ts}) {ch} {ident}{sep}{data}{tail}",
    st.one_of(st.sampled_from(["1.5", "1700000000.000400", "12", "x", "", "1.", "1e3", "(1"]),
              st.from_regex(r"\A[0-9]{1,12}\.[0-9]{1,9}\Z")),
    st.sampled_from(["can0", "vcan10", "#", "R", "can0  "]),
    st.one_of(st.sampled_from(["123", "7FF", "800", "0CFF5181", "00000124", "20000080",
                               "20000004", "1FFFFFFF", "E0000000", "1234", "0x1", ""]),
              st.text(HEXCHARS + "xX_-+", max_size=9)),
    st.sampled_from(["#", "#", "##0", "##1", "##", "###", "", "#R", "#r", "#R8", "#R8_F"]),
    st.one_of(st.just(""), HEX_BYTES, st.text(HEXCHARS + "R_.: ", max_size=140)),
    st.sampled_from(["", " R", " T", " X", "\r\n", "\n", "  ", "_F", "_3"]),
)


SCREEN = st.builds(
    lambda parts: " ".join(parts),
    st.lists(st.sampled_from(["(1700000000.000400)", "(000.1)", "(2023-11-14", "can0", "RX", "TX",
                              "-", "B", "E", "123", "0CFF5181", "20000004", "[8]", "[12]", "[2]",
                              "{F}", "{x}", "[]", "01", "ZZ", "remote", "request", "'a", "b'",
                              "ERRORFRAME", "#"]), max_size=14),
)


@HYPOTHESIS
@given(st.one_of(st.text(max_size=200), NEAR_VALID, SCREEN))
def test_parser_never_raises(line: str) -> None:
    item = parse_candump_line(line, 7, source="fuzz")
    assert item is None or isinstance(item, (CanFrame, BadLine, DropCount))
    if isinstance(item, BadLine):
        assert item.line_number == 7 and item.source == "fuzz" and item.reason


def full_parser(line: str, id_filter: frozenset[int] | None, channel: str | None = None) -> object:
    """What the full parser alone makes of ``line`` (a bad line as its reason)."""
    try:
        item = _parse_full(line, id_filter, channel)
    except _Bad as bad:
        return ("bad", str(bad))
    return DropCount(1, item.count, item.interface) if isinstance(item, DropCount) else item


@HYPOTHESIS
@given(st.one_of(st.text(max_size=200), NEAR_VALID, SCREEN),
       st.frozensets(st.sampled_from([0x123, 0x124, PD, 0x80]), max_size=3),
       st.sampled_from([None, "can0", "vcan10", "#"]))
def test_fast_paths_agree_with_the_full_parser(
        line: str, id_filter: frozenset[int], channel: str | None) -> None:
    fast = parse_line(line, 1, "x", None)
    expected = full_parser(line, None)
    if isinstance(fast, BadLine):
        assert expected == ("bad", fast.reason)
    else:
        assert fast == expected
    filtered = parse_line(line, 1, "x", id_filter, channel)
    if isinstance(expected, CanFrame):
        if channel is not None and expected.channel != channel:
            want: object = Marker.OTHER_CHANNEL
        elif expected.is_error_frame or expected.arbitration_id in id_filter:
            want = expected
        else:
            want = Marker.SKIPPED
        assert filtered == want
        assert full_parser(line, id_filter, channel) == want
    elif isinstance(fast, BadLine):  # malformed whatever its id or interface
        assert isinstance(filtered, BadLine) and filtered.reason == fast.reason
    else:
        assert filtered == fast


@st.composite
def can_frames(draw: st.DrawFn) -> CanFrame:
    """Frames as candump writes them: microsecond timestamps below 2**32 s."""
    micros = draw(st.integers(0, 2**32 * 10**6))
    kind = draw(st.sampled_from(["classic", "fd", "remote", "error"]))
    extended = kind == "error" or draw(st.booleans())
    ident = draw(st.integers(0, 0x1FFFFFFF if extended else 0x7FF))
    if kind == "fd":
        data = draw(st.binary(min_size=0, max_size=64).filter(lambda b: len(b) in {
            0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64}))
    elif kind == "remote":
        data = b""
    else:
        data = draw(st.binary(max_size=8))
    channel = draw(st.sampled_from(["can0", "can1", "vcan0", "slcan0", "any"]))
    return CanFrame(float(f"{micros // 10**6}.{micros % 10**6:06d}"), ident, data, extended,
                    channel, kind == "error", kind == "remote", kind == "fd")


@HYPOTHESIS
@given(can_frames())
def test_format_parse_round_trip(value: CanFrame) -> None:
    line = format_candump_line(value)
    assert parse_candump_line(line) == value
    assert format_candump_line(parse_candump_line(line)) == line  # type: ignore[arg-type]
