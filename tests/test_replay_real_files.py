"""`rtrate replay` on logs as other tools write them (issue 12): malformed lines whatever
their id, inputs that end early, file line numbers, vendor files, one channel at a time,
candump's other forms, timestamps and --start out of range, bounded lines and memory.

Foreign formats are written here with python-can's writers from a simulated recording, or
are small hand-made snippets in tests/data/vendor in the style of the vendors' files."""

from __future__ import annotations

import gzip
import math
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import can
import pytest

from rtrate.cli import EXIT_ERROR, EXIT_STRICT, EXIT_USAGE, main
from rtrate.config.model import BUNDLED_CONFIG_PATH, load_config
from rtrate.logs.files import BadLine, LogReader, format_candump_line, iter_log
from rtrate.logs.pycan import message_from_frame
from rtrate.replay import replay
from rtrate.values import CanFrame
from tests.synth import T0, stream, write_candump

VENDOR = Path(__file__).parent / "data" / "vendor"
ROOT = Path(__file__).resolve().parent.parent
CONFIG = load_config(BUNDLED_CONFIG_PATH)
PI_ID, PD_ID = 0x0CFF5080, 0x0CFF5181


def ramp(duration_s: float = 0.05) -> list[CanFrame]:
    return stream(duration_s, lambda t: 101.3 + 400.0 * t, lambda t: 1.0)


def write_python_can(path: Path, frames: list[CanFrame], channel: int | None = 0) -> Path:
    """``frames`` through python-can's writer for ``path``'s suffix (channel int as python-can
    numbers them: 0 is the file's first channel)."""
    with can.Logger(path) as writer:
        for frame in frames:
            msg = message_from_frame(frame)
            msg.timestamp, msg.channel = frame.timestamp_s, channel
            msg.is_error_frame = frame.is_error_frame
            writer.on_message_received(msg)
    return path


def run(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = main(args)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


# --- 2. every malformed line counted and reported, whatever its id; --strict ----------------

def test_malformed_lines_of_other_ids_are_counted_and_reported(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    lines = [format_candump_line(f) for f in ramp()]
    lines[3:3] = ["(1700000000.000500) can0 18FEF100#ZZ", "(1700000000.000600) can0 123#0"]
    log = tmp_path / "in.log"
    log.write_text("\n".join(lines) + "\n")
    code, out, _ = run(["replay", str(log)], capsys)
    assert code == 0
    assert "malformed lines    2" in out
    assert "in.log:4: data 'ZZ' is not hex digits" in out and "in.log:5:" in out


def test_strict_exits_4_on_a_file_of_nothing_but_malformed_lines(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    log = tmp_path / "in.log"
    log.write_text("(1700000000.000500) can0 18FEF100#ZZ\n(1700000000.000600) can0 123#0\n")
    code, out, err = run(["replay", str(log), "--strict"], capsys)
    assert code == EXIT_STRICT
    assert "in.log:1: data 'ZZ'" in err and "reading stopped    by --strict" in out


# --- 3. inputs that cannot be read to their end: summary, reason, outputs, exit 1 (4) -------

def _stopped_run(tmp_path: Path, log: Path, capsys: pytest.CaptureFixture[str],
                 *extra: str) -> tuple[int, str, str, Path]:
    out = tmp_path / f"out{''.join(extra)}.log"
    code, stdout, err = run(["replay", str(log), "--output", str(out), *extra], capsys)
    return code, stdout, err, out


@pytest.mark.parametrize("case", ["savvycan.csv", "bad hex .asc", "bad hex .trc", "not gzip",
                                  "cut .log.gz"])
def test_an_input_python_can_or_gzip_cannot_read_to_its_end_exits_1_with_a_summary(
        tmp_path: Path, capsys, case: str) -> None:  # type: ignore[no-untyped-def]
    frames = ramp(0.2)
    if case == "savvycan.csv":
        log = tmp_path / "savvycan.csv"
        log.write_bytes((VENDOR / "savvycan.csv").read_bytes())
        why = "savvycan.csv:2: python-can CSVReader stopped"
    elif case == "bad hex .asc":
        log = write_python_can(tmp_path / "in.asc", frames)
        text = log.read_text().splitlines()
        text[100] = text[100][:-2] + "ZZ"
        log.write_text("\n".join(text) + "\n")
        why = "in.asc:101: python-can ASCReader stopped: ValueError"
    elif case == "bad hex .trc":
        log = write_python_can(tmp_path / "in.trc", frames)
        text = log.read_text().splitlines()
        text[100] = text[100][:-2] + "ZZ"
        log.write_text("\n".join(text) + "\n")
        why = "in.trc:101: python-can TRCReader stopped: ValueError"
    elif case == "not gzip":
        log = tmp_path / "in.log.gz"
        log.write_bytes(b"this is not gzip data\n")
        why = "in.log.gz:1: cannot read: Not a gzipped file"
    else:
        log = tmp_path / "in.log.gz"
        log.write_bytes(gzip.compress(write_candump(frames, tmp_path / "in.log").read_bytes())[:-50])
        why = "cannot read: Compressed file ended before the end-of-stream marker"
    code, stdout, err, out = _stopped_run(tmp_path, log, capsys)
    assert code == EXIT_ERROR, err
    assert why in stdout and why in err and "Traceback" not in err
    assert "reading stopped" in stdout and "frames read" in stdout  # the summary of what was read
    assert out.exists()  # complete for what was read
    code, stdout, err, out = _stopped_run(tmp_path, log, capsys, "--strict")
    assert code == EXIT_STRICT and why in err and not out.exists()


def _cut_at_container(tmp_path: Path) -> Path:
    """A BLF of several containers cut exactly after the first: python-can reads it silently."""
    frames = ramp(0.5)
    whole = tmp_path / "whole.blf"
    with can.BLFWriter(whole, max_container_size=4096) as writer:
        for frame in frames:
            msg = message_from_frame(frame)
            msg.timestamp, msg.channel = frame.timestamp_s, 0
            writer.on_message_received(msg)
    data = whole.read_bytes()
    second = data.index(b"LOBJ", data.index(b"LOBJ") + 16)
    cut = tmp_path / "cut.blf"
    cut.write_bytes(data[:second])
    return cut


@pytest.mark.parametrize("case", ["blf at a container", "blf mid-object", "asc", "blf.gz"])
def test_a_half_blf_or_asc_is_reported_not_accepted(tmp_path: Path, capsys, case: str) -> None:  # type: ignore[no-untyped-def]
    frames = ramp(0.5)
    if case == "blf at a container":
        log = _cut_at_container(tmp_path)
    elif case == "blf.gz":
        plain = _cut_at_container(tmp_path)
        log = tmp_path / "cut.blf.gz"
        log.write_bytes(gzip.compress(plain.read_bytes()))
    elif case == "blf mid-object":
        log = tmp_path / "cut.blf"
        with can.BLFWriter(log, compression_level=0) as writer:  # no zlib: a cut inside an object
            for frame in frames:
                msg = message_from_frame(frame)
                msg.timestamp, msg.channel = frame.timestamp_s, 0
                writer.on_message_received(msg)
        log.write_bytes(log.read_bytes()[:5000])
    else:  # the first half of its lines
        lines = write_python_can(tmp_path / "whole.asc", frames).read_text().splitlines(True)
        log = tmp_path / "cut.asc"
        log.write_text("".join(lines[: len(lines) // 2]))
    items = list(can.LogReader(log)) if not case.endswith(".gz") else [1]
    assert items  # python-can itself reads the cut file without complaint
    code, stdout, err, out = _stopped_run(tmp_path, log, capsys)
    assert code == EXIT_ERROR
    assert "cut short?" in err and "reading stopped" in stdout
    assert "VALID" in stdout and out.stat().st_size > 0  # what was read, replayed and kept
    code, _, err, out = _stopped_run(tmp_path, log, capsys, "--strict")
    assert code == EXIT_STRICT and "cut short?" in err and not out.exists()


def test_a_whole_blf_and_asc_are_not_reported_as_cut(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    for suffix in (".blf", ".asc", ".blf.gz"):
        log = tmp_path / f"whole{suffix}"
        if suffix == ".blf.gz":
            log.write_bytes(gzip.compress(write_python_can(tmp_path / "w.blf", ramp()).read_bytes()))
        else:
            write_python_can(log, ramp())
        code, stdout, err = run(["replay", str(log), "--strict"], capsys)
        assert code == 0, err
        assert "reading            to the end of the input" in stdout


def test_python_cans_info_messages_stay_off_stderr() -> None:
    # PCAN's "Warng" bus-state line makes python-can log at INFO ("Unsupported type")
    proc = subprocess.run(
        [sys.executable, "-m", "rtrate.cli", "replay", str(VENDOR / "pcan_v11.trc"), "--quiet"],
        capture_output=True, text=True, cwd=ROOT, timeout=120, check=False)
    assert proc.returncode == 0 and proc.stderr == ""
    debug = subprocess.run(
        [sys.executable, "-m", "rtrate.cli", "--log-level", "debug", "replay",
         str(VENDOR / "pcan_v11.trc"), "--quiet"],
        capture_output=True, text=True, cwd=ROOT, timeout=120, check=False)
    assert "Unsupported type 'Warng'" in debug.stderr


def test_a_broken_pipe_ends_quietly(tmp_path: Path) -> None:
    log = write_candump(ramp(), tmp_path / "in.log")
    with subprocess.Popen([sys.executable, "-m", "rtrate.cli", "replay", str(log)],
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=ROOT) as proc:
        assert proc.stdout is not None and proc.stderr is not None
        proc.stdout.close()  # like `| head` that has had enough
        err = proc.stderr.read().decode()
        assert proc.wait(timeout=120) == 0
    assert err == ""  # no 'Broken pipe', no 'Exception ignored'


def test_python_can_reader_warnings_are_malformed_lines(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    log = write_python_can(tmp_path / "in.trc", ramp())
    text = log.read_text().splitlines()
    text[40] = "     99 garbage"  # python-can: warning "Failed to parse message", line skipped
    log.write_text("\r\n".join(text) + "\r\n")
    code, out, err = run(["replay", str(log)], capsys)
    assert code == 0 and err == ""
    assert "malformed lines    1" in out and "in.trc:41: python-can TRCReader: Failed to parse" in out
    assert run(["replay", str(log), "--strict", "--quiet"], capsys)[0] == EXIT_STRICT


# --- 4. line numbers are the file's; binary records are spelled out --------------------------

def test_python_can_text_formats_report_file_lines_and_binary_ones_records(tmp_path: Path) -> None:
    frames = ramp(0.02)
    frames[5] = frames[5]._replace(timestamp_s=8e9)  # beyond the year 2200: malformed
    asc = write_python_can(tmp_path / "in.asc", frames)
    blf = write_python_can(tmp_path / "in.blf", frames)
    bad_asc = [i for i in iter_log(asc) if isinstance(i, BadLine)]
    bad_blf = [i for i in iter_log(blf) if isinstance(i, BadLine)]
    lines = asc.read_text().splitlines()
    asc_line = lines.index(next(line for line in lines if line.lstrip().startswith("630000000")))
    assert [b.line_number for b in bad_asc] == [asc_line + 1]  # the file's line, not record 6
    assert bad_asc[0].where() == f"{asc}:{asc_line + 1}"
    assert [b.where() for b in bad_blf] == [f"{blf}: record 6"]
    assert "1970 to 2200" in bad_blf[0].reason


# --- 5. a real Vector CAN FD error frame ----------------------------------------------------

def test_a_vector_can_fd_error_frame_is_an_error_frame_and_strict_passes(capsys) -> None:  # type: ignore[no-untyped-def]
    path = VENDOR / "vector_canfd.asc"
    items = list(iter_log(path))
    assert not [i for i in items if isinstance(i, BadLine)]
    errors = [i for i in items if isinstance(i, CanFrame) and i.is_error_frame]
    assert [(e.channel, e.is_fd, e.is_remote_frame) for e in errors] == [("2", False, False)] * 2
    fd = [i for i in items if isinstance(i, CanFrame) and i.is_fd]
    assert [(f.arbitration_id, len(f.data), f.channel) for f in fd] == [(0x4EE, 12, "2")]
    code, out, _ = run(["replay", str(path), "--strict"], capsys)
    assert code == 0 and "malformed lines    0" in out
    assert "channel            1 (the only channel with sensor frames)" in out
    assert "other channels     3" in out


def test_asc_times_are_absolute_from_the_header(capsys) -> None:  # type: ignore[no-untyped-def]
    frames = [i for i in iter_log(VENDOR / "vector_canfd.asc") if isinstance(i, CanFrame)]
    local = time.mktime((2023, 11, 14, 22, 13, 20, 0, 0, -1))  # the header's local time
    assert frames[0].timestamp_s == pytest.approx(local + 0.001, abs=1e-6)


def test_an_asc_date_python_can_cannot_parse_gives_times_since_the_start(tmp_path: Path) -> None:
    text = (VENDOR / "vector_canfd.asc").read_text()
    log = tmp_path / "fr.asc"
    log.write_text(text.replace("Tue Nov 14 10:13:20.000 pm 2023", "Tue 14 novembre 2023 22:13:20"))
    with LogReader(log) as reader:
        frames = [i for i in reader if isinstance(i, CanFrame)]
    assert frames[0].timestamp_s == 0.001
    assert reader.notes and "not understood" in reader.notes[0]


# --- 5. every reader at 1 µs: one recording, four formats, byte-identical outputs -----------

@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> list[CanFrame]:
    """A simulated recording (rtrate simulate), starting on a whole second: an ASC header
    holds the start to the millisecond only (and python-can's writer drops its leading
    zeros), so a start between milliseconds moves every ASC time by the remainder."""
    work = tmp_path_factory.mktemp("sim")
    assert main(["simulate", "--scenario", "paper", "--set", "duration_s=0.4",
                 "--output", str(work / "sim.log"), "--truth", str(work / "truth.csv")]) == 0
    frames = [i for i in iter_log(work / "sim.log") if isinstance(i, CanFrame)]
    shift = math.ceil(frames[0].timestamp_s) - frames[0].timestamp_s
    return [f._replace(timestamp_s=round(f.timestamp_s + shift, 6)) for f in frames]


@pytest.mark.parametrize("estimator", ["isothermal", "kalman"])
def test_one_recording_in_four_formats_replays_byte_identical(
        tmp_path: Path, recording: list[CanFrame], estimator: str) -> None:
    outputs = {}
    for suffix in (".log", ".asc", ".blf", ".trc"):
        log = write_python_can(tmp_path / f"rec{suffix}", recording)
        out, csv = tmp_path / f"out{suffix}.log", tmp_path / f"out{suffix}.csv"
        assert main(["replay", str(log), "--estimator", estimator, "--output", str(out),
                     "--csv", str(csv), "--quiet", "--strict"]) == 0
        outputs[suffix] = (out.read_bytes(), csv.read_bytes())
    assert outputs[".log"][1].count(b"VALID") > 300
    for suffix in (".asc", ".blf", ".trc"):
        assert outputs[suffix] == outputs[".log"], suffix


# --- 6. one channel at a time ---------------------------------------------------------------

def _on(frames: list[CanFrame], channel: str) -> list[CanFrame]:
    return [f._replace(channel=channel) for f in frames]


def test_error_frames_on_another_bus_do_not_change_the_output(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    frames = ramp()
    errors = [CanFrame(T0 - 0.5 + k * 0.001, 0x4, bytes(8), True, "can1", is_error_frame=True)
              for k in range(20)]
    plain, noisy = tmp_path / "plain.log", tmp_path / "noisy.log"
    write_candump(frames, plain)
    write_candump(sorted(errors + frames, key=lambda f: f.timestamp_s), noisy)
    a, b = tmp_path / "a.log", tmp_path / "b.log"
    assert main(["replay", str(plain), "--output", str(a), "--quiet"]) == 0
    code, out, _ = run(["replay", str(noisy), "--output", str(b)], capsys)
    assert code == 0 and a.read_bytes() == b.read_bytes()
    assert "other channels     20 (not replayed)" in out


def test_the_same_sensor_frames_on_a_second_bus_are_not_repeats(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    frames = ramp()
    both = [g for f in frames for g in (f, f._replace(channel="can1"))]
    plain, twice = tmp_path / "plain.log", tmp_path / "twice.log"
    write_candump(frames, plain)
    write_candump(both, twice)
    a, b = tmp_path / "a.log", tmp_path / "b.log"
    assert main(["replay", str(plain), "--output", str(a), "--quiet"]) == 0
    code, out, _ = run(["replay", str(twice), "--output", str(b)], capsys)
    assert code == 0 and a.read_bytes() == b.read_bytes()
    assert "counter_repeated" not in out and f"other channels     {len(frames)}" in out
    # the other bus, chosen by name
    code, out, _ = run(["replay", str(twice), "--channel", "can1", "--output", str(b)], capsys)
    assert code == 0 and a.read_bytes() == b.read_bytes()
    assert "channel            can1 (--channel)" in out


def test_a_log_without_sensor_traffic_on_several_channels_is_a_usage_error(
        tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    frames = [CanFrame(T0 + k * 0.5, 0, bytes(8), True, str(ch), is_error_frame=True)
              for k, ch in enumerate([0, 0, 1, 4])]
    log = write_python_can(tmp_path / "errors.asc", frames[:2], channel=0)
    text = log.read_text().splitlines()
    # the same error frames on ASC channels 2 and 5, as in python-can's test_CanErrorFrames.asc
    text[-1:-1] = ["   1.000000 2  ErrorFrame", "   1.500000 5  ErrorFrame"]
    log.write_text("\n".join(text) + "\n")
    out_path = tmp_path / "out.log"
    code, _, err = run(["replay", str(log), "--output", str(out_path)], capsys)
    assert code == EXIT_USAGE and not out_path.exists()
    assert "no frame with a sensor id" in err
    assert "1 (0 sensor frames), 2 (0 sensor frames), 5 (0 sensor frames)" in err


def test_sensor_frames_on_two_channels_without_the_configured_one_is_a_usage_error(
        tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    frames = ramp()
    log = write_candump(_on(frames, "can1") + _on(frames[:10], "can2"), tmp_path / "in.log")
    code, _, err = run(["replay", str(log)], capsys)
    assert code == EXIT_USAGE
    assert "--channel: can1 (100 sensor frames), can2 (10 sensor frames)" in err
    code, out, _ = run(["replay", str(log), "--channel", "can2"], capsys)
    assert code == 0 and "sensor frames      10" in out


def test_numeric_channels_follow_the_same_rule(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    frames = ramp()
    asc = tmp_path / "two.asc"
    one = write_python_can(tmp_path / "one.asc", frames, channel=0).read_text().splitlines()
    # the file's channel 1 (python-can's 0) and a copy on channel 3 (python-can's 2)
    body = [line for line in one if " 1  " in line]
    copy = [line.replace(" 1  ", " 3  ", 1) for line in body]
    asc.write_text("\n".join(one[:5] + [x for pair in zip(body, copy) for x in pair]
                             + ["End TriggerBlock"]) + "\n")
    code, _, err = run(["replay", str(asc)], capsys)
    assert code == EXIT_USAGE and "1 (100 sensor frames), 3 (100 sensor frames)" in err
    a, b = tmp_path / "a.log", tmp_path / "b.log"
    assert main(["replay", str(tmp_path / "one.asc"), "--output", str(a), "--quiet"]) == 0
    assert main(["replay", str(asc), "--channel", "3", "--output", str(b), "--quiet"]) == 0
    assert a.read_bytes() == b.read_bytes()


# --- 7. candump's other forms, a BOM, clock resets ------------------------------------------

def _screen_line(frame: CanFrame) -> str:
    """candump -ta's line for a classic data frame (can-utils lib.c's long format)."""
    ident = f"{frame.arbitration_id:08X}" if frame.is_extended_id else f"{frame.arbitration_id:03X}  "
    data = "  ".join([f"[{len(frame.data)}]", " ".join(f"{b:02X}" for b in frame.data)])
    return f" ({frame.timestamp_s:017.6f})  {frame.channel}  {ident}   {data}"


def test_candump_screen_format_with_absolute_time_replays_like_dash_l(tmp_path: Path) -> None:
    frames = ramp()
    dash_l = write_candump(frames, tmp_path / "l.log")
    screen = tmp_path / "ta.log"
    screen.write_text("\n".join(_screen_line(f) for f in frames) + "\n")
    a, b = tmp_path / "a.log", tmp_path / "b.log"
    assert main(["replay", str(dash_l), "--output", str(a), "--quiet", "--strict"]) == 0
    assert main(["replay", str(screen), "--output", str(b), "--quiet", "--strict"]) == 0
    assert a.read_bytes() == b.read_bytes()


@pytest.mark.parametrize(
    ("line", "form"),
    [("  can0  0CFF5080   [8]  CB 13 00 00 00 00 00 98", "without a timestamp"),
     (" (000.000400)  can0  0CFF5080   [8]  CB 13 00 00 00 00 00 98", "relative (candump -td or -tz)"),
     (" (2023-11-14 22:13:20.000400)  can0  0CFF5080   [8]  CB 13 00 00 00 00 00 98", "-tA")])
def test_candump_forms_without_absolute_time_name_dash_l(tmp_path: Path, capsys, line: str,
                                                          form: str) -> None:  # type: ignore[no-untyped-def]
    log = tmp_path / "in.log"
    log.write_text(line + "\n")
    code, out, _ = run(["replay", str(log)], capsys)
    assert code == 0 and "malformed lines    1" in out
    assert form in out and "record with 'candump -L'" in out


def test_a_utf8_bom_does_not_make_line_1_malformed(tmp_path: Path) -> None:
    frames = ramp()
    log = tmp_path / "bom.log"
    log.write_bytes(b"\xef\xbb\xbf" + write_candump(frames, tmp_path / "in.log").read_bytes())
    summary = replay(log, CONFIG, strict=True)
    assert summary.stopped is None and summary.bad_lines == 0
    assert summary.sensor_frames == len(frames)
    asc = write_python_can(tmp_path / "in.asc", frames)
    asc.write_bytes(b"\xef\xbb\xbf" + asc.read_bytes())
    assert replay(asc, CONFIG, strict=True).sensor_frames == len(frames)


def test_the_summary_names_clock_resets(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    frames = ramp(0.03)
    later = [f._replace(timestamp_s=round(f.timestamp_s + 5.0, 6)) for f in ramp(0.03)]
    log = write_candump(frames + later, tmp_path / "in.log")
    code, out, _ = run(["replay", str(log)], capsys)
    assert code == 0
    assert (f"clock resets       1 (the first at {log}:61: 1700000005.000000 s after "
            "1700000000.029400 s)") in out
    assert "clock resets       0" in run(["replay", str(write_candump(frames, tmp_path / "b.log"))],
                                         capsys)[1]


# --- 8. timestamps and --start out of range: malformed / usage error, never a loop ------------

@pytest.mark.parametrize("stamp", ["140737488355328.000000", "7258118400.000000",
                                   "99999999999999999999.000000"])
def test_a_timestamp_beyond_2200_is_a_malformed_line_not_a_loop(tmp_path: Path, stamp: str) -> None:
    lines = [format_candump_line(f) for f in ramp(0.02)]
    lines.insert(10, f"({stamp}) can0 0CFF5080#CB13000000000098")
    log = tmp_path / "in.log"
    log.write_text("\n".join(lines) + "\n")
    started = time.monotonic()
    summary = replay(log, CONFIG)
    assert time.monotonic() - started < 30
    assert summary.bad_lines == 1 and "1970 to 2200" in summary.bad_line_reports[0]
    assert summary.clock_resets == 0


@pytest.mark.parametrize("start", ["nan", "inf", "-inf", "1e15", "-5", "7258118400"])
def test_an_out_of_range_start_is_a_usage_error(tmp_path: Path, capsys, start: str) -> None:  # type: ignore[no-untyped-def]
    log = write_candump(ramp(0.01), tmp_path / "in.log")
    out = tmp_path / "o.log"
    code, _, err = run(["replay", str(log), f"--start={start}", "--output", str(out)], capsys)
    assert code == EXIT_USAGE and "--start" in err and "Traceback" not in err
    assert not out.exists()


# --- 9. line length capped, memory bounded ----------------------------------------------------

def test_dev_zero_stops_at_the_line_cap(capsys) -> None:  # type: ignore[no-untyped-def]
    started = time.monotonic()
    tracemalloc.start()
    try:
        code, out, err = run(["replay", "/dev/zero"], capsys)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert code == EXIT_ERROR and "line 1 is longer than 65536 bytes" in err
    assert "reading stopped" in out
    assert peak < 4 * 1024 * 1024 and time.monotonic() - started < 30


@pytest.mark.parametrize("suffix", [".log.gz", ".asc.gz", ".trc.gz"])
def test_a_gzip_of_nul_bytes_stays_within_a_small_cap(tmp_path: Path, suffix: str) -> None:
    path = tmp_path / f"nul{suffix}"
    path.write_bytes(gzip.compress(bytes(64 * 1024 * 1024), 9))  # 64 MiB of NULs, no newline
    assert path.stat().st_size < 200_000
    started = time.monotonic()
    tracemalloc.start()
    try:
        summary = replay(path, CONFIG, max_line_bytes=4096)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert summary.stopped is not None and "longer than 4096" in summary.stopped
    assert peak < 2 * 1024 * 1024 and time.monotonic() - started < 30


def test_short_lines_of_nul_bytes_are_bad_lines_in_bounded_memory(tmp_path: Path) -> None:
    path = tmp_path / "nul.log.gz"
    path.write_bytes(gzip.compress((b"\0" * 100 + b"\n") * 20_000))
    tracemalloc.start()
    try:
        summary = replay(path, CONFIG)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert summary.stopped is None and summary.bad_lines == 20_000
    assert len(summary.bad_line_reports) == 20 and peak < 4 * 1024 * 1024


def test_a_blf_container_that_inflates_beyond_its_declared_size_is_refused(tmp_path: Path) -> None:
    import struct
    import zlib

    bomb = zlib.compress(bytes(64 * 1024 * 1024), 9)  # declares 4 kB, inflates to 64 MiB
    container = struct.pack("<H6xL4x", 2, 4096) + bomb
    obj = struct.pack("<4sHHLL", b"LOBJ", 16, 1, 16 + len(container), 10) + container
    header = struct.pack("<4sLBBBBBBBBQQLL8H8H", b"LOGG", 144, 5, 0, 0, 0, 2, 6, 8, 1,
                         144 + len(obj), 0, 1, 0, *([0] * 16))
    path = tmp_path / "bomb.blf"
    path.write_bytes(header.ljust(144, b"\0") + obj + b"\0" * (len(obj) % 4))
    tracemalloc.start()
    try:
        summary = replay(path, CONFIG)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert summary.stopped is not None and "inflates beyond the 4096 bytes" in summary.stopped
    assert peak < 32 * 1024 * 1024
