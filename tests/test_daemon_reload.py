"""Reload that never kills (issue 12, point 11): SIGHUP with any bad config or DBC.

Every case of tests/support/badconfigs.py is sent to a running daemon three ways: the
synchronous ``Service.reload`` on the fake bus (sensor frames flowing, VALID output
checked after), the daemon's own background reload on python-can's virtual bus in real
time (the keep-alives must not pause while the bad file is read), and a real
``rtrate run`` process that gets SIGHUP after SIGHUP. Each time: logged at error level,
the running config, pipeline, bus and output kept, no exit, no hang; a good config is
still taken afterwards.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import time
from itertools import pairwise
from pathlib import Path

import cantools
import pytest

from rtrate.config.model import load_config
from rtrate.daemon.runtime import Cause
from rtrate.daemon.service import Service
from rtrate.daemon.signals import Control
from rtrate.pipeline.pipeline import Pipeline
from rtrate.values import CanFrame, RateStatus
from tests.support.badconfigs import CASES, BadConfig
from tests.support.fakes import (
    DIAG_ID,
    RATE_ID,
    FakeClock,
    Medium,
    config_text,
    run_until,
    unique_channel,
    write_config,
)
from tests.synth import T0, stream

REPO = Path(__file__).resolve().parent.parent
DBC = REPO / "dbc" / "rtrate.dbc"


def _restore(path: Path, channel: str) -> None:
    path.unlink(missing_ok=True)  # a case may have made it a symlink to /dev/zero
    write_config(path, channel)


def _error_records(caplog: pytest.LogCaptureFixture) -> list[logging.LogRecord]:
    return [r for r in caplog.records if r.levelno >= logging.ERROR]


def _rejected(record: logging.LogRecord, case: BadConfig) -> bool:
    message = record.getMessage()
    return (message.startswith("reload rejected, keeping the running configuration: ")
            and case.fragment in message and record.levelno == logging.ERROR)


def _flowing(path: Path) -> tuple[FakeClock, Medium, Service]:
    """The service of the config at ``path`` on the fake bus, 0.1 s into 0.3 s of valid pairs."""
    clock = FakeClock(base=T0 - 0.01)
    medium = Medium(clock)
    medium.deliver(stream(0.3, lambda t: 200.0 + 100.0 * t, lambda t: 1.0), delay_s=1e-4)
    service = Service(load_config(path), load_config=lambda: load_config(path), clock=clock,
                      bus_factory=medium.factory)
    service.start()
    run_until(service, clock, T0 + 0.1)
    return clock, medium, service


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.id)
def test_a_bad_reload_keeps_the_running_config_pipeline_bus_and_valid_output(
        tmp_path: Path, caplog: pytest.LogCaptureFixture, case: BadConfig) -> None:
    caplog.set_level(logging.INFO, logger="rtrate")
    channel = unique_channel()
    path = write_config(tmp_path / "rtrate.yaml", channel)
    clock, medium, service = _flowing(path)
    before = service.config, service.pipeline, service.bus
    case.make(path, config_text(channel))
    assert service.reload() is False
    assert (service.config, service.pipeline, service.bus) == before
    assert service.stats.reload_failures == 1 and service.stats.reloads == 0
    errors = _error_records(caplog)
    assert len(errors) == 1 and _rejected(errors[0], case), [r.getMessage() for r in errors]
    t_reload = clock.time()
    run_until(service, clock, T0 + 0.25)
    after = [m for t, m in medium.sent if m.arbitration_id == RATE_ID and t > t_reload]
    statuses = {m.data[4] & 0x0F for m in after}
    assert len(after) >= 140 and statuses == {0}  # VALID estimates went on, one per PD sample
    assert len(medium.buses) == 1 and not medium.buses[0].closed
    _restore(path, channel)
    assert service.reload() and service.stats.reloads == 1  # and a good file is still taken
    service.stop()


class _RateTimes:
    def __init__(self) -> None:
        self.sent: list[float] = []

    def on_received(self, frame: CanFrame) -> None:
        pass

    def on_output(self, pipeline: Pipeline, frame: CanFrame, sent: bool, cause: Cause,
                  measured: object) -> None:
        if sent and frame.arbitration_id == RATE_ID:
            self.sent.append(time.monotonic())


def _step_until(service: Service, done: object, timeout_s: float) -> float:
    deadline = time.monotonic() + timeout_s
    while not done() and time.monotonic() < deadline:  # type: ignore[operator]
        service.step()
    assert done(), "the background reload did not finish"  # type: ignore[operator]
    return time.monotonic()


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.id)
def test_a_bad_reload_in_the_background_never_pauses_the_output(
        tmp_path: Path, caplog: pytest.LogCaptureFixture, case: BadConfig) -> None:
    # the daemon's own path (SIGHUP → build in a thread), real clock, virtual bus
    caplog.set_level(logging.INFO, logger="rtrate")
    channel = unique_channel()
    path = write_config(tmp_path / "rtrate.yaml", channel)
    control = Control()
    tap = _RateTimes()
    service = Service(load_config(path), load_config=lambda: load_config(path), control=control,
                      tap=tap, background_reload=True)
    service.start()
    try:
        _step_until(service, lambda: len(tap.sent) >= 5, 5.0)
        running = service.config, service.pipeline
        case.make(path, config_text(channel))
        t_hup = time.monotonic()
        control.on_signal(signal.SIGHUP)
        t_done = _step_until(service, lambda: service.stats.reload_failures == 1, 30.0)
        assert (service.config, service.pipeline) == running
        for _ in range(5):
            service.step()
        window = [t for t in tap.sent if t_hup - 0.05 <= t <= t_done + 0.05]
        gaps = [b - a for a, b in pairwise(window)]
        _restore(path, channel)
        control.on_signal(signal.SIGHUP)
        _step_until(service, lambda: service.stats.reloads == 1, 30.0)
    finally:
        service.stop()
    errors = _error_records(caplog)
    assert len(errors) == 1 and _rejected(errors[0], case), [r.getMessage() for r in errors]
    # keep-alives every 10 ms all along; a loaded 2-core host may deschedule the loop for a
    # while, so allow 0.5 s (a reload holding the GIL, as billion laughs did, takes minutes)
    assert window and max(gaps, default=0.0) < 0.5, (t_done - t_hup, max(gaps, default=0.0))
    assert t_done - t_hup < 10.0


_PROCESS_CASES = ("billion-laughs", "nesting-3000-deep", "not-utf8", "dev-zero", "dev-urandom",
                  "integer-over-4300-digits", "heat-transfer-0", "duplicate-stale-timeout",
                  "dbc-dev-zero", "dbc-garbage", "dbc-without-brake-rate")


def _wait_for(log_path: Path, text: str, count: int, proc: subprocess.Popen[str],
              timeout_s: float = 60.0) -> str:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        content = log_path.read_text(errors="replace")
        if content.count(text) >= count:
            return content
        assert proc.poll() is None, f"the daemon exited ({proc.returncode}):\n{content}"
        time.sleep(0.05)
    raise AssertionError(f"no {count}th {text!r} in the log:\n{log_path.read_text()}")


def test_sighup_with_each_bad_config_to_a_running_daemon_process(tmp_path: Path) -> None:
    cases = {case.id: case for case in CASES}
    channel = unique_channel()
    path = write_config(tmp_path / "rtrate.yaml", channel)
    log_path = tmp_path / "stderr.log"
    with log_path.open("w") as log_file:
        st = os.fstat(log_file.fileno())
        env = {**os.environ, "PYTHONPATH": str(REPO), "JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}"}
        env.pop("NOTIFY_SOCKET", None)
        proc = subprocess.Popen([sys.executable, "-m", "rtrate.cli", "run", "--config", str(path)],
                                env=env, cwd=REPO, text=True, stdout=subprocess.DEVNULL,
                                stderr=log_file)
        try:
            _wait_for(log_path, "rtrate.daemon: running on virtual channel", 1, proc)
            for n, name in enumerate(_PROCESS_CASES, start=1):
                cases[name].make(path, config_text(channel))
                proc.send_signal(signal.SIGHUP)
                text = _wait_for(log_path, "<3>rtrate.daemon: reload rejected, keeping the "
                                 "running configuration: ", n, proc)
                assert cases[name].fragment in text, name
                _restore(path, channel)
            proc.send_signal(signal.SIGHUP)
            _wait_for(log_path, "<6>rtrate.daemon: configuration reloaded", 1, proc)
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(timeout=30) == 0
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    text = log_path.read_text()
    assert "Traceback" not in text and "<6>rtrate.daemon: stopped (SIGTERM)" in text


@pytest.mark.parametrize("change", [{}, {"shed_after_s: 0.1 ": "shed_after_s: 0.2 "},
                                    {"container_volume_m3: 4.0e-5": "container_volume_m3: 4.1e-5"},
                                    {"temperature_stale_s: 0.5": "temperature_stale_s: 0.6"}],
                         ids=["same-estimator", "daemon-only-key", "new-device", "new-timing"])
def test_a_reload_keeps_the_alive_counters_and_an_unchanged_estimator_going(
        tmp_path: Path, caplog: pytest.LogCaptureFixture, change: dict[str, str]) -> None:
    # a Kalman filter with valid pairs flowing, then SIGHUP (the reload made on the fake
    # clock at an instant): the EBS's E2E check must see no jump of either message's alive
    # counter; a filter whose config did not change goes on warm, one whose device changed
    # starts cold (INITIALISING through its warm-up); shed_after_s, which only the daemon's
    # loop reads, changes neither the filter nor the output clock
    caplog.set_level(logging.INFO, logger="rtrate")
    channel = unique_channel()
    kalman = {"kind: isothermal": "kind: kalman"}
    path = write_config(tmp_path / "rtrate.yaml", channel, extra=kalman)
    clock, medium, service = _flowing(path)
    estimator = service.pipeline.estimator
    write_config(path, channel, extra=kalman | change)
    t_reload = clock.time()
    assert service.reload()
    run_until(service, clock, T0 + 0.2)
    service.stop()
    assert set(medium.alive_steps(RATE_ID)) == set(medium.alive_steps(DIAG_ID)) == {1}
    kept = not change or "shed_after_s: 0.1 " in change
    assert (service.pipeline.estimator is estimator) is kept
    assert ("estimator kept" if kept else "estimator started anew") in caplog.text
    statuses = [m.data[4] & 0x0F for t, m in medium.sent if m.arbitration_id == RATE_ID
                and t_reload <= t < T0 + 0.2]
    initialising = statuses.count(int(RateStatus.INITIALISING))
    # the output clock goes on where the timing section is the same: no INITIALISING frame
    # where the filter goes on; a cold filter's estimates say so through its 10 ms warm-up
    # (a new timing section: a new clock, and its first keep-alive too)
    assert initialising == 0 if kept else initialising >= 8, statuses[:20]
    clock_kept = "temperature_stale_s: 0.5" not in change
    assert ("output clock kept" if clock_kept else "output clock restarted") in caplog.text
    if kept:
        assert set(statuses) <= {int(RateStatus.VALID), int(RateStatus.DEGRADED)}, statuses
    # (DEGRADED: this synthetic drive never lets the filter converge)
    estimates = statuses.count(int(RateStatus.VALID)) + statuses.count(int(RateStatus.DEGRADED))
    assert estimates >= 80, statuses


def test_a_reload_carries_the_diag_totals_and_the_status_line_counts_on(tmp_path: Path) -> None:
    # five sensor frames missing from the alive counters' sequence at 30-33 ms, a reload
    # at 100 ms: RTRATE_DIAG's totals (page 1: received, rejected, lost) and the status
    # line's never fall back to zero after it, and go on counting from where they were
    channel = unique_channel()
    path = write_config(tmp_path / "rtrate.yaml", channel)
    clock = FakeClock(base=T0 - 0.01)
    medium = Medium(clock)
    frames = stream(0.3, lambda t: 200.0 + 100.0 * t, lambda t: 1.0, skip=lambda t: 0.030 < t < 0.033)
    medium.deliver(frames, delay_s=1e-4)
    service = Service(load_config(path), load_config=lambda: load_config(path), clock=clock,
                      bus_factory=medium.factory)
    service.start()
    run_until(service, clock, T0 + 0.1)
    before = service.pipeline.counters
    assert before.lost_frames == 5 and before.accepted > 150
    assert service.reload()
    run_until(service, clock, T0 + 0.25)
    after = service.pipeline.counters
    status = service.status_line()
    service.stop()
    received = sum(T0 + 0.1 <= f.timestamp_s < T0 + 0.25 for f in frames)
    # (give or take the frames the reload's instant and the stop put on either side)
    assert before.accepted + received - 4 <= after.accepted <= before.accepted + received + 4
    assert after.lost_frames == 5 and after.rejected == before.rejected == 0
    assert f"({after.accepted} sensor ok)" in status
    diag = cantools.database.load_file(DBC).get_message_by_name("RTRATE_DIAG")
    pages = [(t, diag.decode(m.data, decode_choices=False)) for t, m in medium.sent
             if m.arbitration_id == DIAG_ID and m.data[0] & 0x0F == 1]
    rx = [p["DIAG_RxSensorFrames"] for _, p in pages]
    assert rx == sorted(rx) and rx[-1] > before.accepted, rx
    assert [p["DIAG_LostFrames"] for t, p in pages if t > T0 + 0.05] == [5] * len(
        [t for t, _ in pages if t > T0 + 0.05])
    assert any(t > T0 + 0.1 for t, _ in pages)
