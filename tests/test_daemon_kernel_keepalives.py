"""Keep-alives from the kernel (CAN_BCM) while idle: the same bus traffic, far fewer wake-ups.

The kernel is :class:`tests.support.fakes.FakeKernel` on the scripted bus; the real one is
tested on vcan (tests/vcan/test_daemon_vcan.py).
"""

from __future__ import annotations

import itertools
import logging
from pathlib import Path

import pytest

from rtrate.daemon.runtime import Cause
from rtrate.daemon.sdnotify import SdNotifier
from rtrate.daemon.service import Service
from rtrate.pipeline.pipeline import Pipeline
from rtrate.values import CanFrame, RateStatus
from tests.support.fakes import (
    DIAG_ID,
    RATE_ID,
    START,
    FakeClock,
    FakeKernel,
    FakeSender,
    Medium,
    Tap,
    fill,
    make_config,
    run_until,
)
from tests.synth import T0, stream

KERNEL_OFF = {"kernel_keepalives: true": "kernel_keepalives: false"}  # (the default: true)


def traffic() -> list[CanFrame]:
    """Idle 0.5 s, pairs for 0.2 s, 0.4 s without (shorter than the jump limit), pairs
    for 0.1 s, 1.3 s without (longer: the next frame restarts the output clock), 0.05 s."""
    frames = stream(0.2, fill, lambda t: 1.0)
    frames += [f._replace(timestamp_s=round(f.timestamp_s + 0.6, 6))
               for f in stream(0.1, fill, lambda t: 1.5)]
    frames += [f._replace(timestamp_s=round(f.timestamp_s + 2.0, 6))
               for f in stream(0.05, fill, lambda t: 0.5)]
    return frames


def run(tmp_path: Path, frames: list[CanFrame], *, kernel: bool, until: float,
        lag_s: float = 0.0, delay_s: float = 0.0):  # type: ignore[no-untyped-def]
    """The service on a scripted SocketCAN bus, with (or without) the fake kernel."""
    sub = tmp_path / ("kernel" if kernel else "loop")
    sub.mkdir(exist_ok=True)
    config = make_config(sub, "can9", interface="socketcan", extra=None if kernel else KERNEL_OFF)
    clock = FakeClock(base=START)
    medium = Medium(clock)
    medium.deliver(frames, delay_s=delay_s)
    fake = FakeKernel(medium, lag_s=lag_s)
    tap = Tap(clock)
    service = Service(config, clock=clock, tap=tap, bus_factory=medium.factory,
                      cyclic_factory=fake.factory)
    service.start()
    run_until(service, clock, until)
    service.stop()  # settles the kernel's job: what it sent is counted
    return service, medium, fake, tap


def _kernel_service(tmp_path: Path) -> tuple[Service, FakeClock, Medium, FakeKernel]:
    """The service on a scripted SocketCAN bus with the fake kernel (the default config)."""
    config = make_config(tmp_path, "can9", interface="socketcan")
    clock = FakeClock(base=START)
    medium = Medium(clock)
    fake = FakeKernel(medium)
    service = Service(config, clock=clock, bus_factory=medium.factory, cyclic_factory=fake.factory)
    service.start()
    return service, clock, medium, fake


@pytest.fixture(autouse=True)
def _links_up(monkeypatch: pytest.MonkeyPatch) -> None:
    # the scripted bus has no /sys/class/net entry: take every link as up
    monkeypatch.setattr("rtrate.daemon.bus.link_problem", lambda channel, sys_net=None: None)


def bus_traffic(medium: Medium, before: float) -> dict[int, list[bytes]]:
    """The payloads of each message on the bus before ``before``, in order (each message
    keeps its order; two kernel jobs interleave the two messages their own way)."""
    out: dict[int, list[bytes]] = {RATE_ID: [], DIAG_ID: []}
    for t, m in medium.sent:
        if t < before:
            out[m.arbitration_id].append(bytes(m.data))
    return out




def produced(tap: Tap, before: float) -> list[CanFrame]:
    return [frame for frame in tap.frames() if frame.timestamp_s < before]


def test_the_bus_carries_the_same_frames_whoever_sends_the_keepalives(tmp_path: Path) -> None:
    frames = traffic()
    until = frames[-1].timestamp_s + 0.5
    cut = until - 0.25
    kernel, k_medium, fake, k_tap = run(tmp_path, frames, kernel=True, until=until)
    loop, l_medium, _, l_tap = run(tmp_path, frames, kernel=False, until=until)
    # what the pipeline produced, and what went on the bus, frame for frame
    assert produced(k_tap, cut) == produced(l_tap, cut)
    assert bus_traffic(k_medium, cut) == bus_traffic(l_medium, cut)
    assert kernel.stats.tx_frames == len(k_medium.sent) and loop.stats.tx_frames == len(l_medium.sent)
    assert kernel.stats.kernel_keepalives > 150 and loop.stats.kernel_keepalives == 0
    # per idle stretch a job for each message, cycling through the sixteen alive counters
    # (of each RTRATE_DIAG page); steered at the loop's wake-ups
    ids = [can_id for _, can_id, _ in fake.jobs]
    assert [set(ids[i:i + 2]) for i in range(0, len(ids), 2)] == [{RATE_ID, DIAG_ID}] * 4
    assert fake.opens == 2 and fake.steers > 10
    assert all(len(set(payloads)) == len(payloads) == (16 if can_id == RATE_ID else 80)
               for _, can_id, payloads in fake.jobs)
    assert kernel.stats.kernel_pages > 50 and loop.stats.kernel_pages == 0
    # the kernel sent the idle keep-alives at the times the loop does (due + hold-back)
    k_rate = [t for t, m in k_medium.sent if m.arbitration_id == RATE_ID and t < cut]
    l_rate = [t for t, m in l_medium.sent if m.arbitration_id == RATE_ID and t < cut]
    assert k_rate == pytest.approx(l_rate, abs=5e-6)  # (the fake clocks' sums at epoch)
    # and the RTRATE_DIAG pages at theirs
    k_diag = [t for t, m in k_medium.sent if m.arbitration_id == DIAG_ID and t < cut]
    l_diag = [t for t, m in l_medium.sent if m.arbitration_id == DIAG_ID and t < cut]
    assert k_diag == pytest.approx(l_diag, abs=5e-6)


def test_idle_the_loop_wakes_about_once_a_second(tmp_path: Path) -> None:
    # (for the kernel window and the STATUS= line; one kernel job per message all along)
    service, medium, fake, _ = run(tmp_path, [], kernel=True, until=START + 2.0)
    loop, _, _, _ = run(tmp_path, [], kernel=False, until=START + 2.0)
    assert service._steps / 2.0 <= 2.5 and [job[1] for job in fake.jobs] == [RATE_ID, DIAG_ID]
    assert loop._steps / 2.0 >= 100.0  # a keep-alive every 10 ms
    pages = [(t, bytes(m.data)) for t, m in medium.sent if m.arbitration_id == DIAG_ID]
    # a page every 20 ms, the pages in turn, the alive counter stepping by one
    assert len(pages) >= 99
    assert [b[0] - a[0] for a, b in itertools.pairwise(pages)] == pytest.approx(
        [0.020] * (len(pages) - 1), abs=1e-6)
    assert [data[0] & 0x0F for _, data in pages[:10]] == [0, 1, 2, 3, 4] * 2
    assert all(((b[1][6] & 0x0F) - (a[1][6] & 0x0F)) % 16 == 1 for a, b in itertools.pairwise(pages))
    rate = [t for t, m in medium.sent if m.arbitration_id == RATE_ID][:-1]  # (the stop's last)
    gaps = [b - a for a, b in itertools.pairwise(rate)]
    # the first one at the start, the next at its due time plus the hold-back, then 10 ms
    assert len(rate) >= 199 and gaps[0] == pytest.approx(0.012, abs=1e-6)
    assert gaps[1:] == pytest.approx([0.010] * (len(gaps) - 1), abs=1e-6)
    pipeline = service.pipeline
    idle = [bytes(m.data) for _, m in medium.sent if m.arbitration_id == RATE_ID][:-1]
    assert all(((b[6] & 0x0F) - (a[6] & 0x0F)) % 16 == 1 for a, b in itertools.pairwise(idle))
    assert {pipeline.describe_rate_frame(data)[2] for data in idle} == {RateStatus.INITIALISING}


def test_idle_with_a_watchdog_the_pings_and_status_go_with_the_wake_ups(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """WatchdogSec=2: a ping at least every second (half the interval), at the loop's
    wake-ups, which come about once a second; a wait it asked for is no clock jump."""
    config = make_config(tmp_path, "can9", interface="socketcan")
    clock = FakeClock(base=START)
    medium = Medium(clock)
    fake = FakeKernel(medium)
    pings: list[float] = []
    statuses: list[float] = []

    class Notifier(SdNotifier):
        def watchdog_interval_s(self) -> float | None:
            return 2.0

        def watchdog(self) -> bool:
            pings.append(clock.t)
            return True

        def status(self, text: str) -> bool:
            statuses.append(clock.t)
            return True

    service = Service(config, clock=clock, bus_factory=medium.factory,
                      cyclic_factory=fake.factory, notifier=Notifier({}))
    service.start()
    run_until(service, clock, START + 6.0)
    service.stop()
    assert len(pings) >= 6 and max(b - a for a, b in itertools.pairwise(pings)) <= 1.0 + 1e-6
    # (the start's wake-ups: the two jobs' first frames and their first steer, then one a second)
    assert len(statuses) >= 5 and service._steps <= clock.t + 5
    assert [job[1] for job in fake.jobs] == [RATE_ID, DIAG_ID]  # never restarted
    assert "receive clock moved" not in caplog.text


@pytest.mark.parametrize("lag_s", [0.0004, 0.0015])
def test_a_lagging_kernel_timer_changes_the_times_not_the_frames(tmp_path: Path,
                                                                 lag_s: float) -> None:
    # 0.4 ms a period is what the emulated guest shows; 1.5 ms makes the kernel fall more
    # than a period behind the output clock within a job
    frames = traffic()
    until = frames[-1].timestamp_s + 0.5
    cut = until - 0.25
    kernel, k_medium, _, k_tap = run(tmp_path, frames, kernel=True, until=until, lag_s=lag_s)
    _, l_medium, _, l_tap = run(tmp_path, frames, kernel=False, until=until)
    assert produced(k_tap, cut) == produced(l_tap, cut)
    # each message's frames in the same order; by the cut the lagging kernel has sent up to
    # as many frames fewer as its lag accumulated over the last idle stretch (0.75 s; the
    # fake does not steer its timer as the real sender does), and what it had not sent
    # when a frame arrived went out from the loop then
    k_bus, l_bus = bus_traffic(k_medium, cut), bus_traffic(l_medium, cut)
    behind = 0.75 / 0.010 - 0.75 / (0.010 + lag_s)
    for ident in (RATE_ID, DIAG_ID):
        assert k_bus[ident] == l_bus[ident][:len(k_bus[ident])]
        assert len(l_bus[ident]) - len(k_bus[ident]) <= 2 + behind
    assert kernel.stats.tx_frames == len(k_medium.sent) and kernel.stats.tx_dropped == 0


def test_a_frame_queued_late_behind_a_kernel_keepalive_comes_after_it_as_with_the_loop(
        tmp_path: Path) -> None:
    # every frame reaches the socket 3 ms after its stamp, beyond the 2 ms hold-back: the
    # first one arrives after the keep-alive due just after its stamp went out
    frames = traffic()
    until = frames[-1].timestamp_s + 0.5
    cut = until - 0.25
    kernel, k_medium, _, k_tap = run(tmp_path, frames, kernel=True, until=until, delay_s=0.003)
    loop, l_medium, _, l_tap = run(tmp_path, frames, kernel=False, until=until, delay_s=0.003)
    assert produced(k_tap, cut) == produced(l_tap, cut)
    assert bus_traffic(k_medium, cut) == bus_traffic(l_medium, cut)
    # both count the frames that came after a periodic frame due after their stamps (replay
    # puts them before it): here one at about each RTRATE_DIAG page due while the pairs flow
    # (0.35 s of them, a page every 20 ms), the tick at its due time plus the hold-back
    # coming before the frame stamped up to 1 ms before it
    assert kernel.stats.overtaken == loop.stats.overtaken, (kernel.stats, loop.stats)
    assert 10 <= kernel.stats.overtaken <= 0.35 / 0.020 + 3, kernel.stats


def test_without_the_kernel_sender_the_loop_sends_the_keepalives(tmp_path: Path,
                                                                 caplog: pytest.LogCaptureFixture) -> None:
    config = make_config(tmp_path, "can9", interface="socketcan")
    clock = FakeClock(base=START)
    medium = Medium(clock)

    def no_bcm(channel: str, monotonic: object) -> FakeSender:
        raise OSError(93, "Protocol not supported")

    service = Service(config, clock=clock, bus_factory=medium.factory, cyclic_factory=no_bcm)
    service.start()
    run_until(service, clock, START + 0.2)
    assert len(medium.sent_frames(RATE_ID)) >= 19 and service.stats.kernel_keepalives == 0
    assert "keep-alives from the kernel are not available" in caplog.text


def test_a_failing_kernel_job_hands_the_keepalives_back_to_the_loop(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    config = make_config(tmp_path, "can9", interface="socketcan")
    clock = FakeClock(base=START)
    medium = Medium(clock)
    fake = FakeKernel(medium)
    fake.fail_start = OSError(19, "No such device")
    service = Service(config, clock=clock, bus_factory=medium.factory, cyclic_factory=fake.factory)
    service.start()
    run_until(service, clock, START + 0.2)
    rate = [m for m in medium.sent_frames(RATE_ID)]
    assert len(rate) >= 19 and service.stats.kernel_keepalives == 0 and not fake.jobs
    assert "keep-alives from the kernel failed" in caplog.text


def test_other_interfaces_and_a_config_that_says_so_never_use_the_kernel(tmp_path: Path) -> None:
    for interface, extra in (("virtual", None), ("socketcan", KERNEL_OFF)):
        sub = tmp_path / interface
        sub.mkdir()
        config = make_config(sub, "can9", interface=interface, extra=extra)
        clock = FakeClock(base=START)
        medium = Medium(clock)
        fake = FakeKernel(medium)
        service = Service(config, clock=clock, bus_factory=medium.factory,
                          cyclic_factory=fake.factory)
        service.start()
        run_until(service, clock, START + 0.1)
        assert fake.opens == 0 and len(medium.sent_frames(RATE_ID)) >= 9


def test_stop_reload_and_bus_faults_end_the_kernel_job(tmp_path: Path) -> None:
    config = make_config(tmp_path, "can9", interface="socketcan")
    clock = FakeClock(base=START)
    medium = Medium(clock)
    fake = FakeKernel(medium)
    from rtrate.config.model import load_config

    service = Service(config, clock=clock, bus_factory=medium.factory, cyclic_factory=fake.factory,
                      load_config=lambda: load_config(tmp_path / "rtrate.yaml"))
    service.start()
    run_until(service, clock, START + 0.155)
    assert fake.running
    service.reload()  # a new pipeline: the old one's keep-alives stop
    assert not fake.running
    run_until(service, clock, clock.time() + 0.15)  # (an idle wait lasts up to 1 s)
    assert fake.running
    service.stop()
    assert not fake.running
    last = medium.sent[-1][1]
    assert last.arbitration_id == RATE_ID
    assert service.pipeline.describe_rate_frame(bytes(last.data))[2] == RateStatus.NOT_AVAILABLE
    # the alive counter steps by one, also across the reload (Pipeline.carry_on)
    assert all(step == 1 for step in medium.alive_steps(RATE_ID))


def _going_stale(tmp_path: Path) -> Pipeline:
    """A pipeline 20 ms into pairs, whose inputs go stale if nothing else comes."""
    pipeline = Pipeline(make_config(tmp_path))
    pipeline.start(START)
    for frame in stream(0.02, fill, lambda t: 1.0):
        pipeline.process(frame)
    return pipeline


def test_planned_keepalives_are_what_advance_emits_and_change_nothing(tmp_path: Path) -> None:
    pipeline = _going_stale(tmp_path)
    assert pipeline.planned_keepalives(5) == []  # pairs are fresh: nothing is planned
    pipeline.advance(T0 + 0.04)  # stale now: INVALID_INPUT keep-alives every period
    plan = pipeline.planned_keepalives(25)
    again = pipeline.planned_keepalives(25)
    out = [f for f in pipeline.advance(plan[-1].timestamp_s) if f.arbitration_id == RATE_ID]
    assert plan == again == out
    assert {pipeline.describe_rate_frame(f.data)[2] for f in out} == {RateStatus.INVALID_INPUT}
    assert [t.timestamp_s for t in out] == sorted({t.timestamp_s for t in out})


def test_planned_diag_pages_are_what_advance_emits_and_change_nothing(tmp_path: Path) -> None:
    pipeline = _going_stale(tmp_path)
    assert pipeline.planned_diag(5) == []  # pairs are fresh: nothing is planned
    pipeline.advance(T0 + 0.04)  # stale now
    pipeline.note_tx_dropped()  # a sticky health bit: on the next page 0 only
    plan = pipeline.planned_diag(85)
    assert plan == pipeline.planned_diag(85)
    out = [f for f in pipeline.advance(plan[-1].timestamp_s) if f.arbitration_id == DIAG_ID]
    assert plan == out
    zeros = [f.data for f in out if f.data[0] & 0x0F == 0]
    assert zeros[0][1] != zeros[1][1] and len({data[1] for data in zeros[1:]}) == 1


def test_a_diag_page_that_changed_under_the_kernel_job_goes_out_from_the_loop_after_it(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """Idle, a counter that changes (a frame the loop could not send) changes the pages the
    kernel cycles: the pages it sent stand, the job stops, the loop sends the new ones and
    hands them to a new job; the alive counter steps by one throughout."""
    caplog.set_level(logging.INFO, logger="rtrate.daemon")
    service, clock, medium, fake = _kernel_service(tmp_path)
    run_until(service, clock, START + 0.3)
    keepalives, pages = service._jobs
    assert keepalives.cycle and pages.cycle
    service.pipeline.note_tx_dropped()  # DIAG_TxDropped and the sticky bit change
    run_until(service, clock, clock.time() + 1.2)
    service.stop()
    diag = [(t, bytes(m.data)) for t, m in medium.sent if m.arbitration_id == DIAG_ID]
    assert all(((b[1][6] & 0x0F) - (a[1][6] & 0x0F)) % 16 == 1 for a, b in itertools.pairwise(diag))
    assert [data[0] & 0x0F for _, data in diag] == [i % 5 for i in range(len(diag))]
    page2 = [data[3] for _, data in diag if data[0] & 0x0F == 2]  # DIAG_TxDropped, low byte
    assert page2[0] == 0 and page2[-1] == 1
    assert len(fake.jobs) == 3 and fake.jobs[-1][1] == DIAG_ID  # a new job with the new pages
    assert "changed under the kernel's job" in caplog.text and "out of step" not in caplog.text
    assert service.stats.tx_frames == len(medium.sent)


def test_a_pipeline_failure_or_a_handover_out_of_step_stops_the_kernel_job(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture) -> None:
    service, clock, medium, fake = _kernel_service(tmp_path)
    run_until(service, clock, START + 0.15)
    assert fake.running
    # the pipeline fails in a tick: rebuilt, and the old one's keep-alives stop with it
    failing = service.pipeline

    def broken(t_s: float) -> list[CanFrame]:
        raise RuntimeError("estimator bug")

    monkeypatch.setattr(failing, "advance", broken)
    run_until(service, clock, clock.time() + 1.1)  # (an idle wait lasts up to 1 s)
    assert service.pipeline is not failing and service.stats.pipeline_errors == 1
    assert "pipeline failed" in caplog.text
    # the new pipeline's keep-alives go to the kernel again; a frame it did not plan ends
    # their job (the DIAG pages' job runs on)
    run_until(service, clock, clock.time() + 0.15)
    keepalives, pages = service._jobs
    assert fake.running and keepalives.cycle and pages.cycle
    wrong = service.pipeline.planned_keepalives(1)[0]._replace(data=bytes(8))
    service._emit([wrong], Cause.TICK)
    assert not keepalives.cycle and pages.cycle
    assert [sender.running for sender in fake.senders[-2:]] == [False, True]
    assert "handover out of step" in caplog.text
    assert medium.sent_frames(RATE_ID)[-1].data == bytes(8)  # sent by the loop instead


def test_a_stalled_loop_takes_over_what_the_kernel_sent_meanwhile_without_a_restart(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    service, clock, medium, fake = _kernel_service(tmp_path)
    run_until(service, clock, START + 0.5)
    assert fake.running
    clock.t += 1.5  # the loop stalls beyond the jump limit; the kernel keeps sending
    run_until(service, clock, clock.time() + 1.0)  # (an idle wait lasts up to 1 s)
    service.stop()
    rate = [(t, bytes(m.data)) for t, m in medium.sent if m.arbitration_id == RATE_ID][:-1]
    gaps = [b[0] - a[0] for a, b in itertools.pairwise(rate)]
    # (the first at the start, the next at its due time plus the hold-back, then 10 ms; the
    # job restarted after the stall on the fake clock, whose sums at epoch are µs apart)
    assert len(rate) >= 249 and max(gaps[1:]) == pytest.approx(0.010, abs=1e-5)
    # the pipeline emitted every keep-alive the kernel sent, once: the counter steps by one
    assert all(((b[1][6] & 0x0F) - (a[1][6] & 0x0F)) % 16 == 1 for a, b in itertools.pairwise(rate))
    assert service.stats.kernel_keepalives >= len(rate) - 6
    assert service.stats.tx_frames == len(medium.sent)
    assert "receive clock moved" not in caplog.text  # no restart: the bus never went quiet


def test_a_clock_step_under_a_kernel_job_restarts_the_output_clock_without_a_burst(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    service, clock, medium, fake = _kernel_service(tmp_path)
    run_until(service, clock, START + 0.5)
    assert fake.running
    clock.base += 3600.0  # the receive clock steps an hour forward
    run_until(service, clock, clock.time() + 1.0)  # (an idle wait lasts up to 1 s)
    service.stop()
    assert "receive clock moved" in caplog.text
    rate = [t for t, m in medium.sent if m.arbitration_id == RATE_ID]
    # about a keep-alive per 10 ms of the seconds the run lasted, not an hour's worth
    lasted_s = clock.monotonic()
    assert 95 * lasted_s <= len(rate) <= 105 * lasted_s and lasted_s < 3.0
    assert service.stats.tx_frames == len(medium.sent)
    assert len(fake.jobs) == 2  # the first job stopped at the step, a new one after the restart
