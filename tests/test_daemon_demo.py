"""``rtrate demo`` end to end (a short scenario, in a subprocess) and its live display."""

from __future__ import annotations

import io
import os
import subprocess
import sys
from itertools import pairwise
from pathlib import Path

from rtrate.config.model import BUNDLED_CONFIG_PATH, load_config
from rtrate.daemon.demo import Recorder, replay_check
from rtrate.daemon.display import LiveDisplay, Reading, format_reading
from rtrate.daemon.runtime import Cause
from rtrate.logs.files import iter_log
from rtrate.pipeline.pipeline import Pipeline
from rtrate.values import CanFrame, RateStatus
from tests.synth import T0, stream

REPO = Path(__file__).resolve().parent.parent


def test_demo_runs_the_daemon_live_and_writes_logs_csv_accuracy_and_plot(tmp_path: Path) -> None:
    out_dir = tmp_path / "demo"
    proc = subprocess.run(
        [sys.executable, "-m", "rtrate.cli", "demo", "--scenario", "paper", "--set", "duration_s=0.25",
         "--out", str(out_dir)],
        env={**os.environ, "PYTHONPATH": str(REPO), "MPLCONFIGDIR": str(tmp_path / "mpl")},
        cwd=REPO, capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    out = proc.stdout
    assert "output frames identical" in out
    assert "accuracy against truth" in out and "plot:" in out
    lines = [line for line in out.splitlines() if line.startswith("t ")]
    assert 1 <= len(lines) <= 30  # not a terminal: sparse plain lines
    for name in ("received.log", "sent.log", "live.csv", "truth.csv", "truth.meta.json", "live.png"):
        assert (out_dir / name).stat().st_size > 0, name
    received = [item for item in iter_log(out_dir / "received.log")]
    assert {f.arbitration_id for f in received} == {0x0CFF5080, 0x0CFF5181}  # filtered
    sent = list(iter_log(out_dir / "sent.log"))
    assert sent[-1].arbitration_id == 0x0CFF6090 and sent[-1].data[4] & 0x0F == RateStatus.NOT_AVAILABLE
    header = (out_dir / "live.csv").read_text().splitlines()[0]
    assert header == "t_s,p_i_kpa,p_d_kpa,p_b_kpa,dpdt_kpa_s,temperature_c,status"


def _readings(duration_s: float, step_s: float) -> list[Reading]:
    n = int(duration_s / step_s)
    return [Reading(k * step_s, 1000.0 + k, 200.0 + k, 0, k, k // 2) for k in range(n)]


def test_in_a_log_the_display_prints_sparse_lines_and_never_more_than_30() -> None:
    for duration in (1.0, 2.0, 20.0):
        stream = io.StringIO()
        display = LiveDisplay(stream, tty=False, duration_s=duration)
        for reading in _readings(duration, 0.01):
            display.show(reading)
        display.finish()
        lines = stream.getvalue().splitlines()
        assert "\r" not in stream.getvalue()
        assert len(lines) <= 30 and len(lines) >= min(10, int(duration / 0.1)) - 1
        stamps = [float(line.split()[1]) for line in lines]
        step = max(0.1, duration / 30)
        assert all(b - a >= step - 1e-9 for a, b in pairwise(stamps))


def test_on_a_terminal_the_display_rewrites_one_line() -> None:
    stream = io.StringIO()
    display = LiveDisplay(stream, tty=True, duration_s=1.0)
    for reading in _readings(0.05, 0.01):
        display.show(reading)
    display.finish()
    text = stream.getvalue()
    assert text.count("\r") == 5 and text.endswith("\n") and text.count("\n") == 1


def test_a_reading_without_values_shows_dashes_and_the_status_name() -> None:
    text = format_reading(Reading(1.5, None, None, RateStatus.INVALID_INPUT, 10, 5))
    assert "rate      - kPa/s" in text and "p_b       - kPa" in text and "INVALID_INPUT" in text
    assert "VALID" in format_reading(Reading(0.0, -12.0, 101.3, 0, 0, 0))


def _recorded(withheld: int | None) -> tuple[Recorder, list[CanFrame]]:
    """What the demo's tap records of a daemon that kept up, except that it withheld its
    ``withheld``-th BRAKE_RATE frame as late (counted, as Service._emit counts it); and
    the plain pipeline's output over the same frames."""
    config = load_config(BUNDLED_CONFIG_PATH)
    frames = stream(0.3, lambda t: 200.0 + 100.0 * t, lambda t: 1.0 + 2.0 * t)
    recorder, live, plain = Recorder(), Pipeline(config), Pipeline(config)
    expected = plain.start(T0)
    recorder.outputs += [(frame, True, Cause.START) for frame in live.start(T0)]
    rates = 0
    for frame in frames:
        recorder.received.append(frame)
        expected += plain.process(frame)
        for out in live.process(frame):
            sent = True
            if out.arbitration_id == live.rate_frame_id:
                rates += 1
                if rates == withheld:
                    sent = False
                    live.note_tx_late()
            recorder.outputs.append((out, sent, Cause.FRAME))
    return recorder, expected


def test_the_demos_check_compares_every_brake_rate_frame_and_the_diag_pages_up_to_a_withheld_one() -> None:
    # a loaded machine: the daemon withheld one estimate as late (real time), so the DIAG
    # pages after it count it and differ from the plain pipeline's; the check still passes,
    # and still finds a BRAKE_RATE frame that differs after it, or a DIAG page before it
    config = load_config(BUNDLED_CONFIG_PATH)
    recorder, expected = _recorded(withheld=40)
    live = [frame for frame, _, _ in recorder.outputs]
    unsent = next(i for i, (_, sent, _) in enumerate(recorder.outputs) if not sent)
    differs = [i for i, (a, b) in enumerate(zip(live, expected)) if a != b]
    assert differs and min(differs) > unsent  # (the DIAG pages that count the late frame)
    check = replay_check(config, recorder)
    assert (check.compared, check.mismatch, check.first_unsent) == (len(expected), None, unsent)
    rate_id = Pipeline(config).rate_frame_id
    after = next(i for i in range(unsent + 1, len(live)) if live[i].arbitration_id == rate_id)
    before = next(i for i in range(unsent) if live[i].arbitration_id != rate_id)
    for index in (after, before):
        tampered = Recorder()
        tampered.received = recorder.received
        tampered.outputs = list(recorder.outputs)
        frame, sent, cause = tampered.outputs[index]
        tampered.outputs[index] = (frame._replace(data=bytes(8)), sent, cause)
        assert replay_check(config, tampered).mismatch == index
    assert replay_check(config, _recorded(withheld=None)[0]) == (len(expected), None, None)
