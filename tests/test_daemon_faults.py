"""Faults survived without a restart: the real errno values, recovery, counters, resumed output."""

from __future__ import annotations

import errno
from itertools import pairwise
from pathlib import Path

import can
import pytest

from rtrate.daemon.runtime import Cause
from rtrate.daemon.service import Service
from rtrate.errors import BusError, RtrateError
from rtrate.pipeline.pipeline import Pipeline
from rtrate.values import CanFrame, RateStatus
from tests.support.fakes import RATE_ID, START, FakeClock, Medium, Tap, fill, make_config, run_until
from tests.synth import T0, stream


def can_error(code: int, text: str = "Failed to transmit") -> can.CanOperationError:
    """What python-can's socketcan backend raises: the errno in ``error_code``."""
    return can.CanOperationError(f"{text}: {errno.errorcode[code]}", code)


def scripted(tmp_path: Path) -> tuple[FakeClock, Medium, Tap, Service]:
    config = make_config(tmp_path)
    clock = FakeClock(base=START)
    medium = Medium(clock)
    tap = Tap(clock)
    service = Service(config, clock=clock, tap=tap, bus_factory=medium.factory)
    return clock, medium, tap, service


def sent_statuses(service: Service, medium: Medium, after_wall: float = 0.0) -> list[int]:
    return [service.pipeline.describe_rate_frame(bytes(m.data))[2]
            for t, m in medium.sent if m.arbitration_id == RATE_ID and t >= after_wall]


def test_enobufs_is_retried_a_bounded_number_of_times_then_counted_as_dropped(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    clock, medium, tap, service = scripted(tmp_path)
    service.start()
    medium.send_faults.extend([can_error(errno.ENOBUFS)] * 3)  # first keep-alive: all attempts
    medium.send_faults.append(can.CanOperationError("Transmit buffer full"))  # next: 1 attempt
    sleeps_before = len(clock.sleeps)
    run_until(service, clock, START + 0.035)
    retry_sleeps = [s for s in clock.sleeps[sleeps_before:] if s == service._tx.retry_sleep_s]
    assert len(retry_sleeps) == 2  # 3 attempts, 2 pauses, then no retries while congested
    assert service.stats.tx_dropped == 2
    assert service.pipeline.counters.tx_dropped == 2
    assert [sent for _, sent, _, _ in tap.outputs[:4]] == [True, False, False, True]
    assert service.bus is not None  # a full queue is no reason to reopen
    assert "transmit queue full" in caplog.text and "tx dropped 2" in service.status_line()


def test_a_transmit_queue_that_stays_full_for_a_second_reopens_the_bus(tmp_path: Path) -> None:
    clock, medium, _tap, service = scripted(tmp_path)
    service.start()
    medium.send_faults.extend([can_error(errno.ENOBUFS)] * 200)  # > 1 s of output (150 frames/s)
    run_until(service, clock, START + 1.3)
    assert service.stats.bus_faults == 1 and service.stats.reopens == 1
    assert len(medium.opens) == 2
    assert service.bus is not None


@pytest.mark.parametrize("code", [errno.ENETDOWN, errno.ENODEV, errno.ENXIO])
def test_link_errors_on_receive_close_and_reopen_the_bus_and_the_output_resumes(
        tmp_path: Path, code: int) -> None:
    clock, medium, _tap, service = scripted(tmp_path)
    medium.deliver(stream(0.02, fill, lambda t: 1.0))
    fault_at = T0 + 0.0205
    medium.fail_recv_at(fault_at, can_error(code, "Error receiving"))
    medium.deliver([f._replace(timestamp_s=round(f.timestamp_s + 0.3, 6))
                    for f in stream(0.05, fill, lambda t: 1.0)])
    service.start()
    run_until(service, clock, fault_at + 0.05)
    assert service.bus is None and service.stats.bus_faults == 1
    dropped_while_down = service.stats.tx_dropped
    assert dropped_while_down >= 3  # the pipeline's clock kept running: keep-alives produced
    run_until(service, clock, T0 + 0.4)
    reopen_t = medium.opens[1][0]
    assert reopen_t - (fault_at - START) == pytest.approx(service.timing.backoff_initial_s, abs=0.003)
    counters = service.pipeline.counters
    assert counters.bus_reopens == 1 and counters.bus_errors >= 1
    assert counters.tx_dropped == service.stats.tx_dropped > dropped_while_down
    after = sent_statuses(service, medium, after_wall=START + reopen_t)
    # after the reopen: INVALID_INPUT keep-alives until pairs return, then VALID again
    assert after[0] == RateStatus.INVALID_INPUT
    assert RateStatus.VALID in after  # pairs returned at T0 + 0.3 s
    assert service.stats.reopens == 1 and service.bus is not None


def test_reopen_backs_off_from_100_ms_doubling_to_2_s_and_resets_once_the_bus_works(
        tmp_path: Path) -> None:
    clock, medium, _tap, service = scripted(tmp_path)
    service.start()
    medium.fail_recv_at(START + 0.01, OSError(errno.ENODEV, "No such device"))
    medium.open_faults.extend([OSError(errno.ENODEV, "No such device")] * 7)
    run_until(service, clock, START + 12.0)
    attempts = [t for t, _ in medium.opens[1:]]
    gaps = [round(b - a, 3) for a, b in pairwise(attempts)]
    assert gaps[:7] == [0.2, 0.4, 0.8, 1.6, 2.0, 2.0, 2.0]
    assert round(attempts[0] - 0.01, 2) == 0.1
    assert service.bus is not None and service.stats.reopens == 1
    # the reopened bus works (it sent keep-alives): the next fault waits 100 ms again
    fault_t = clock.time() + 0.01
    medium.fail_recv_at(fault_t, can_error(errno.ENETDOWN, "Error receiving"))
    run_until(service, clock, fault_t + 0.3)
    assert round(medium.opens[-1][0] - (fault_t - START), 2) == 0.1


def test_enxio_on_send_is_a_link_fault(tmp_path: Path) -> None:
    clock, medium, _tap, service = scripted(tmp_path)
    service.start()
    medium.send_faults.append(can_error(errno.ENXIO))
    run_until(service, clock, START + 0.3)
    assert service.stats.bus_faults == 1 and service.stats.reopens == 1


def test_permission_errors_are_not_retried(tmp_path: Path) -> None:
    clock, medium, _tap, service = scripted(tmp_path)
    service.start()
    medium.fail_recv_at(START + 0.01, PermissionError(errno.EPERM, "Operation not permitted"))
    with pytest.raises(BusError, match="EPERM"):
        run_until(service, clock, START + 0.1)
    service.stop()


def test_other_receive_errors_are_counted_and_only_repeated_ones_reopen(tmp_path: Path) -> None:
    clock, medium, _tap, service = scripted(tmp_path)
    service.start()
    medium.fail_recv_at(START + 0.010, ValueError("bad frame from a backend"))
    medium.deliver(stream(0.01, fill, lambda t: 1.0))
    run_until(service, clock, T0 + 0.011)
    assert service.stats.rx_errors == 1 and service.stats.bus_faults == 0
    assert service.pipeline.counters.accepted == 20  # the receive path carried on
    for k in range(service.timing.rx_error_limit):
        medium.fail_recv_at(T0 + 0.02 + k * 1e-6, can.CanOperationError("garbled"))
    run_until(service, clock, T0 + 0.2)
    assert service.stats.rx_errors == 1 + service.timing.rx_error_limit
    assert service.stats.bus_faults == 1 and service.stats.reopens == 1


def test_error_frames_are_counted_and_bus_off_reopens(tmp_path: Path) -> None:
    clock, medium, _tap, service = scripted(tmp_path)
    medium.deliver([
        CanFrame(START + 0.010, 0x004, bytes(8), True, "x", is_error_frame=True),  # controller
        CanFrame(START + 0.020, 0x040, bytes(8), True, "x", is_error_frame=True),  # bus-off
        CanFrame(START + 0.200, 0x100, bytes(8), True, "x", is_error_frame=True),  # restarted
    ])
    service.start()
    run_until(service, clock, START + 0.3)
    assert service.stats.error_frames == 3
    assert service.pipeline.counters.bus_errors >= 3
    assert service.stats.bus_faults == 1 and service.stats.reopens == 1


def test_a_pipeline_exception_rebuilds_the_pipeline_and_output_continues(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    clock, medium, _tap, service = scripted(tmp_path)
    medium.deliver(stream(0.05, fill, lambda t: 1.0))
    calls = {"n": 0}
    original = Pipeline.process

    def flaky(self: Pipeline, frame: CanFrame) -> list[CanFrame]:
        calls["n"] += 1
        if calls["n"] == 30:
            raise FloatingPointError("estimator blew up")
        return original(self, frame)

    monkeypatch.setattr(Pipeline, "process", flaky)
    service.start()
    first = service.pipeline
    run_until(service, clock, T0 + 0.06)
    assert service.stats.pipeline_errors == 1 and service.pipeline is not first
    assert service.pipeline.estimator is not first.estimator  # the failed one's state is not kept
    assert all(step == 1 for step in medium.alive_steps(RATE_ID))  # but the alive counter goes on
    assert sent_statuses(service, medium)[-1] == RateStatus.INVALID_INPUT
    assert RateStatus.VALID in sent_statuses(service, medium, after_wall=T0 + 0.02)
    service.stop()


def test_a_pipeline_that_keeps_failing_ends_the_daemon(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    clock, medium, _tap, service = scripted(tmp_path)
    medium.deliver(stream(0.05, fill, lambda t: 1.0))

    def broken(self: Pipeline, frame: CanFrame) -> list[CanFrame]:
        raise FloatingPointError("estimator blew up")

    service.start()
    monkeypatch.setattr(Pipeline, "process", broken)
    with pytest.raises(RtrateError, match="too often"):
        run_until(service, clock, T0 + 0.06)
    service.stop()


def test_every_fault_shows_in_the_status_line(tmp_path: Path) -> None:
    clock, medium, tap, service = scripted(tmp_path)
    service.start()
    medium.send_faults.extend([can_error(errno.ENOBUFS)] * 3)
    medium.deliver([CanFrame(START + 0.03, 0x004, bytes(8), True, "x", is_error_frame=True)])
    medium.fail_recv_at(START + 0.05, can_error(errno.ENETDOWN, "Error receiving"))
    run_until(service, clock, START + 0.08)
    line = service.status_line()
    assert "bus x" not in line and "DOWN" in line
    assert "error frames 1" in line and "bus 1" in line and "tx dropped" in line
    run_until(service, clock, START + 0.3)
    assert "reopens 1" in service.status_line() and "up" in service.status_line()
    assert [c for _, _, c, _ in tap.outputs].count(Cause.START) == 1
