"""`rtrate replay` end to end: generated logs, odd lines, determinism, never VALID from garbage."""

from __future__ import annotations

import hashlib
from pathlib import Path

import cantools
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rtrate.cli import EXIT_ERROR, EXIT_STRICT, main
from rtrate.config.model import BUNDLED_CONFIG_PATH, load_config
from rtrate.logs.files import format_candump_line
from rtrate.matrix.decode import Verdict
from rtrate.matrix.e2e import e2e_crc
from rtrate.pipeline.pipeline import Pipeline
from rtrate.replay import CSV_HEADER, replay
from rtrate.values import CanFrame, RateStatus
from tests.synth import DBC, T0, stream, write_candump

DB = cantools.database.load_file(DBC)
RATE = DB.get_message_by_name("BRAKE_RATE")
CONFIG = load_config(BUNDLED_CONFIG_PATH)
PI_ID, PD_ID, TI_ID = 0x0CFF5080, 0x0CFF5181, 0x18FF5282


def ramp_log(path: Path, duration_s: float = 0.3) -> Path:
    # p_i rising, p_d shaped like an application: 0 → 1.5 kPa → 0
    return write_candump(
        stream(duration_s, lambda t: 101.3 + 400.0 * t, lambda t: 1.5 * max(0.0, 1.0 - abs(t - 0.15) / 0.15)),
        path,
    )


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_replay_output_decodes_with_cantools_and_matches_the_csv(tmp_path: Path) -> None:
    log = ramp_log(tmp_path / "in.log")
    out, csv = tmp_path / "out.log", tmp_path / "out.csv"
    summary = replay(log, CONFIG, output=out, csv_path=csv)
    assert summary.sensor_frames == summary.accepted == 600
    assert summary.outputs_by_status == {"VALID": 300, "INITIALISING": 1}
    assert summary.diag_frames == 14  # a page every 20 ms, 0.02 to 0.28 s (the log ends before 0.3 s)
    rows = csv.read_text().splitlines()
    assert rows[0] + "\n" == CSV_HEADER
    frames = [line for line in out.read_text().splitlines() if "0CFF6090#" in line]
    assert len(frames) == len(rows) - 1
    k = CONFIG.rate_coefficient_per_pa_s()
    for line, row in zip(frames, rows[1:]):
        ts, _, frame = line.split()
        decoded = RATE.decode(bytes.fromhex(frame.split("#")[1]), decode_choices=False)
        t_s, p_i, p_d, p_b, rate, _temp, status = row.split(",")
        assert ts.strip("()") == t_s
        if status == "VALID":
            assert decoded["RATE_Status"] == 0
            assert decoded["RATE_DpDt"] == pytest.approx(float(rate))
            assert float(rate) == pytest.approx(k * float(p_i) * 1e3 * float(p_d) * 1e3 / 1e3, abs=0.51)
            assert decoded["RATE_Pressure"] == pytest.approx(float(p_b), abs=0.011)


def test_two_runs_give_byte_identical_outputs(tmp_path: Path) -> None:
    log = ramp_log(tmp_path / "in.log")
    for run in ("a", "b"):
        assert main(["replay", str(log), "--output", str(tmp_path / f"{run}.log"),
                     "--csv", str(tmp_path / f"{run}.csv"), "--quiet"]) == 0
    assert digest(tmp_path / "a.log") == digest(tmp_path / "b.log")
    assert digest(tmp_path / "a.csv") == digest(tmp_path / "b.csv")


def test_real_candump_oddities_are_accepted_and_malformed_lines_reported(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    lines = ramp_log(tmp_path / "base.log", 0.02).read_text().splitlines()
    odd = [
        "",
        "DROPCOUNT: dropped 3 CAN frames on 'can0' socket (total drops 3)",
        "(1700000000.000050) can0 20000004#0004000000000000",  # error frame
        "(1700000000.000060) can0 123#R",  # remote frame
        "(1700000000.000070) can0 0CFF5181##1" + "00" * 12,  # CAN FD frame on a sensor id
        lines[0] + " R",  # direction suffix
        "(1700000000.000080) can0 18FEF100#FFFFFFFFFFFFFFFF",  # unrelated id
        "this is not a frame",
        "(1700000000.000090) can0 0CFF5080#ZZ",
    ]
    log = tmp_path / "odd.log"
    log.write_text("\n".join(odd[:6] + lines[1:10] + odd[6:] + lines[10:]) + "\n")
    assert main(["replay", str(log)]) == 0
    out = capsys.readouterr().out
    assert "malformed lines    2" in out
    assert "odd.log:17:" in out and "odd.log:18:" in out
    assert "kernel drops       3" in out
    assert "fd_frame" in out
    # --strict turns the first malformed line into a non-zero exit, without a traceback
    assert main(["replay", str(log), "--strict", "--quiet"]) == EXIT_STRICT
    err = capsys.readouterr().err
    assert "odd.log:17" in err and "Traceback" not in err


def test_missing_input_is_a_clear_error(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    assert main(["replay", str(tmp_path / "nope.log")]) == EXIT_ERROR
    assert "nope.log" in capsys.readouterr().err


def _sensor_frame(can_id: int, data: bytes, t: float, fix_crc: bool) -> CanFrame:
    data_id = {PI_ID: 0xFF50, PD_ID: 0xFF51, TI_ID: 0xFF52}.get(can_id)
    if fix_crc and data_id is not None and len(data) == 8:
        data = data[:7] + bytes([e2e_crc(data_id, data)])
    return CanFrame(t, can_id, data, True, "can0")


frames_strategy = st.lists(
    st.tuples(
        st.sampled_from([PI_ID, PD_ID, TI_ID, 0x0CFF6090, 0x123]),
        st.binary(min_size=0, max_size=9),
        st.floats(min_value=0.0, max_value=0.004),
        st.booleans(),
    ),
    max_size=60,
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(frames_strategy)
def test_random_frames_never_raise_and_valid_only_from_valid_pairs(spec: list) -> None:  # type: ignore[type-arg]
    pipeline = Pipeline(CONFIG)
    t = T0
    valid_pd_times: set[float] = set()
    for can_id, data, dt, fix in spec:
        t = round(t + dt, 6)
        frame = _sensor_frame(can_id, data, t, fix)
        before = pipeline.decoder.counts.get(Verdict.VALID, 0)
        out = pipeline.process(frame)
        if can_id == PD_ID and pipeline.decoder.counts.get(Verdict.VALID, 0) > before:
            valid_pd_times.add(t)
        for o in out:
            if o.arbitration_id == 0x0CFF6090:
                decoded = RATE.decode(o.data, decode_choices=False, scaling=False)
                if decoded["RATE_Status"] in (RateStatus.VALID, RateStatus.DEGRADED):
                    # a published value only ever comes from a PD frame that decoded valid
                    assert o.timestamp_s in valid_pd_times
                    assert decoded["RATE_DpDt"] < 0xFB00 and decoded["RATE_Pressure"] < 0xFB00


@settings(max_examples=100, deadline=None)
@given(st.lists(st.text(alphabet="()0123456789.# abcdefABCDEFRTxX_-:can\t", max_size=60), max_size=40))
def test_random_log_lines_never_raise(tmp_path_factory, lines: list[str]) -> None:  # type: ignore[no-untyped-def]
    path = tmp_path_factory.mktemp("h") / "r.log"
    path.write_text("\n".join(lines) + "\n")
    summary = replay(path, CONFIG)
    assert summary.outputs_by_status.get("VALID", 0) == 0


def test_format_of_output_lines_is_candump(tmp_path: Path) -> None:
    log = ramp_log(tmp_path / "in.log", 0.01)
    out = tmp_path / "o.log"
    replay(log, CONFIG, output=out)
    first = out.read_text().splitlines()[0]
    assert first == format_candump_line(CanFrame(T0, 0x0CFF6090, bytes.fromhex(first.split("#")[1]), True, "can0"))


def test_start_option_starts_the_output_clock_like_the_daemon(tmp_path: Path) -> None:
    log = ramp_log(tmp_path / "in.log", 0.01)
    csv = tmp_path / "o.csv"
    replay(log, CONFIG, csv_path=csv, start_s=T0 - 0.025)
    rows = [r.split(",") for r in csv.read_text().splitlines()[1:]]
    initialising = [float(r[0]) for r in rows if r[-1] == "INITIALISING"]
    # keep-alives every 10 ms from the daemon's start until the first pair
    assert initialising == pytest.approx([T0 - 0.025, T0 - 0.015, T0 - 0.005])
    assert rows[len(initialising)][-1] == "VALID"


def test_frames_of_other_ids_are_skipped_before_the_pipeline(tmp_path: Path) -> None:
    log = ramp_log(tmp_path / "in.log", 0.02)
    text = log.read_text()
    noisy = tmp_path / "noisy.log"
    noisy.write_text(text.replace("\n", "\n(1700000000.000000) can0 18FEF100#FFFFFFFFFFFFFFFF\n", 5))
    out_a, out_b = tmp_path / "a.log", tmp_path / "b.log"
    replay(log, CONFIG, output=out_a)
    summary = replay(noisy, CONFIG, output=out_b)
    assert summary.frames_read == 40 + 5 and summary.sensor_frames == 40
    assert out_a.read_bytes() == out_b.read_bytes()


@pytest.mark.parametrize("how", ["same path", "other spelling", "symlink", "hard link", "csv"])
def test_an_output_that_is_the_input_is_refused_before_anything_is_opened(
        tmp_path: Path, capsys, how: str) -> None:  # type: ignore[no-untyped-def]
    log = ramp_log(tmp_path / "in.log")
    before = digest(log)
    target = {"same path": log, "other spelling": tmp_path / "." / "in.log",
              "symlink": tmp_path / "link.log", "hard link": tmp_path / "hard.log",
              "csv": log}[how]
    if how == "symlink":
        target.symlink_to(log)
    if how == "hard link":
        target.hardlink_to(log)
    option = "--csv" if how == "csv" else "--output"
    assert main(["replay", str(log), option, str(target)]) == 2
    err = capsys.readouterr().err
    assert "refusing to overwrite" in err and option in err
    assert digest(log) == before  # the input is untouched


def test_the_two_outputs_may_not_be_one_file(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    log = ramp_log(tmp_path / "in.log")
    out = tmp_path / "out"
    assert main(["replay", str(log), "--output", str(out), "--csv", str(out)]) == 2
    assert "--csv" in capsys.readouterr().err and not out.exists()


def test_a_failed_run_leaves_no_half_output_under_the_final_names(tmp_path: Path) -> None:
    log = ramp_log(tmp_path / "in.log")
    with log.open("a", encoding="ascii") as f:
        f.write("this is not a candump line\n")
    out, csv = tmp_path / "out.log", tmp_path / "out.csv"
    assert main(["replay", str(log), "--output", str(out), "--csv", str(csv), "--strict"]) \
        == EXIT_STRICT
    assert not out.exists() and not csv.exists()
    assert not list(tmp_path.glob(".*partial*"))  # the temporary files are gone too
    assert main(["replay", str(log), "--output", str(out), "--csv", str(csv), "--quiet"]) == 0
    assert out.stat().st_size > 0 and csv.read_text(encoding="ascii").startswith(CSV_HEADER)
    assert not list(tmp_path.glob(".*partial*"))


def test_replay_sends_keepalives_and_diag_through_a_silence_longer_than_the_jump_limit(
        tmp_path: Path) -> None:
    """As the daemon's idle ticks do: INVALID_INPUT every 10 ms and a DIAG page every 20 ms on
    their grids until the hold-back before the frame that ends the silence; that frame
    restarts."""
    frames = stream(2.56, lambda t: 200.0, lambda t: 1.0, skip=lambda t: 0.030 <= t < 2.530)
    out, csv = tmp_path / "out.log", tmp_path / "out.csv"
    replay(write_candump(frames, tmp_path / "in.log"), CONFIG, output=out, csv_path=csv)
    rows = [r.split(",") for r in csv.read_text().splitlines()[1:]]
    invalid = [round(float(r[0]) - T0, 6) for r in rows if r[-1] == "INVALID_INPUT"]
    # the last pair at 29.4 ms, stale 5 ms later; the last keep-alive before 2.530 − 0.002 s
    assert invalid == [round(0.0344 + 0.01 * k, 6) for k in range(250)]
    diag = sorted({round(float(line[1:18]) - T0, 6) for line in out.read_text().splitlines()
                   if "18FF6190#" in line})
    # pages before 2.530 − 0.002 s, then the restarted clock's first at 2.53 + 0.02 s
    assert diag == [round(0.02 * n, 6) for n in range(1, 127)] + [2.55]
    after = [(round(float(r[0]) - T0, 6), r[-1]) for r in rows if float(r[0]) >= T0 + 2.53]
    assert after[0] == (2.53, "INITIALISING") and after[1][1] == "VALID"


def test_a_long_silence_is_handed_out_a_second_at_a_time() -> None:
    import itertools

    pipeline = Pipeline(CONFIG)
    pipeline.start(T0)
    chunks = pipeline.idle_frames(T0 + 600.0)
    first = list(itertools.islice(chunks, 3))  # lazily: the ten minutes are not computed up front
    # a second of schedule (both ends included): 101 keep-alives and 50 or 51 DIAG pages
    assert [len(c) for c in first] == [151, 152, 151]
    # at one instant the keep-alive, then the DIAG page (the fixed order)
    assert [(round(f.timestamp_s - T0, 6), f.arbitration_id) for f in first[2][-6:]] == [
        (3.0, 0x0CFF6090), (3.0, 0x18FF6190), (3.01, 0x0CFF6090), (3.02, 0x0CFF6090),
        (3.02, 0x18FF6190), (3.03, 0x0CFF6090)]
    sizes = [len(c) for c in chunks]
    assert max(sizes) <= 152  # 101 keep-alives and at most 51 DIAG pages
    # keep-alives at 0.01 .. 599.99 s, DIAG pages at 0.02 .. 599.98 s: before 600 s − max_skew
    assert sum(sizes) == 59_999 + 29_999 - (151 + 152 + 151)
    assert list(pipeline.idle_frames(T0 + 600.0)) == []  # now only a frame restarts it


def test_a_minute_of_silence_costs_the_frames_the_daemon_would_send(tmp_path: Path) -> None:
    frames = stream(0.03, lambda t: 200.0, lambda t: 1.0)
    frames += [f._replace(timestamp_s=round(f.timestamp_s + 60.0, 6)) for f in stream(0.03, lambda t: 200.0, lambda t: 1.0)]
    summary = replay(write_candump(frames, tmp_path / "in.log"), CONFIG)
    # keep-alives at 34.4 ms + k · 10 ms and DIAG pages at n · 20 ms, before 60 s − max_skew;
    # then the restarted clock's first page, at 60.02 s
    assert summary.outputs_by_status["INVALID_INPUT"] == 5997
    assert summary.diag_frames == 2_999 + 1


def test_a_gap_beyond_a_day_is_a_clock_step_not_a_silence_to_fill(tmp_path: Path) -> None:
    """--start decades before epoch-stamped frames owes no keep-alives for the years between
    (before the cap replay ran for days): the first frame only restarts the clock."""
    frames = stream(0.03, lambda t: 200.0, lambda t: 1.0)
    log = write_candump(frames, tmp_path / "in.log")
    summary = replay(log, CONFIG, start_s=T0 - 30 * 365 * 86_400.0)
    assert summary.outputs_by_status["INITIALISING"] >= 1
    assert sum(summary.outputs_by_status.values()) < 100 and summary.diag_frames <= 5
    pipeline = Pipeline(CONFIG)
    pipeline.start(T0)
    assert list(pipeline.idle_frames(T0 + 86_400.0 + 1.0)) == []
    assert next(pipeline.idle_frames(T0 + 86_400.0), None)  # a day is still filled


@pytest.mark.parametrize(("p_i_kpa", "p_d_kpa"), [(900.0, 1.0), (200.0, 6.0), (200.0, -6.0)])
def test_samples_beyond_the_sensor_ranges_are_rejected_and_counted_never_published(
        tmp_path: Path, p_i_kpa: float, p_d_kpa: float) -> None:
    """PI above device.pi_max_pa (800 kPa) + 5 %, |PD| above pd_full_scale_pa (5 kPa) + 5 %:
    valid until 20 ms, then the bad input; no estimate from it, INVALID_INPUT once stale."""
    frames = stream(0.1, lambda t: 200.0 if t < 0.02 else p_i_kpa,
                    lambda t: 1.0 if t < 0.02 else p_d_kpa)
    csv = tmp_path / "o.csv"
    summary = replay(write_candump(frames, tmp_path / "in.log"), CONFIG, csv_path=csv)
    assert summary.rejections["beyond_sensor_range"] == 80  # the PI or PD frames from 20 ms on
    rows = [r.split(",") for r in csv.read_text().splitlines()[1:]]
    published = [float(r[0]) - T0 for r in rows if r[-1] in ("VALID", "DEGRADED")]
    assert published and max(published) < 0.021  # the last: PD at 20.4 ms with PI at 19 ms
    later = {r[-1] for r in rows if float(r[0]) > T0 + 0.03}
    assert later == {"INVALID_INPUT"}


def test_at_the_edge_of_the_differential_range_degraded_beyond_the_margin_rejected(tmp_path: Path) -> None:
    """|p_d| at full scale (5 kPa) and up to the 5 % margin: used, DEGRADED; one bit beyond: rejected."""
    for p_d_kpa, used in ((5.1, True), (5.25, True), (5.251, False), (-5.25, True), (-5.251, False)):
        csv = tmp_path / "o.csv"
        summary = replay(write_candump(stream(0.02, lambda t: 600.0, lambda t, v=p_d_kpa: v),
                                       tmp_path / "in.log"), CONFIG, csv_path=csv)
        statuses = {r.split(",")[-1] for r in csv.read_text().splitlines()[1:]} - {"INITIALISING"}
        assert statuses == ({"DEGRADED"} if used else set()), p_d_kpa
        assert summary.rejections.get("beyond_sensor_range", 0) == (0 if used else 20), p_d_kpa
