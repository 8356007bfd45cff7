"""The live loop: its output equals the pure pipeline's, idle ticks follow the hold-back rule."""

from __future__ import annotations

from pathlib import Path

import can
import pytest

from rtrate.daemon.runtime import Cause, LoopTiming
from rtrate.daemon.service import Service
from rtrate.pipeline.pipeline import Pipeline
from rtrate.values import CanFrame, RateStatus
from tests.synth import T0, stream
from tests.test_daemon_fakes import RATE_ID, FakeClock, Medium, make_config

START = T0 - 0.5  # the daemon starts half a second before the sensors


class Tap:
    """Records what the service received and produced, with the fake time of production."""

    def __init__(self, clock: FakeClock | None = None) -> None:
        self.clock = clock
        self.received: list[CanFrame] = []
        self.outputs: list[tuple[CanFrame, bool, Cause, float]] = []

    def on_received(self, frame: CanFrame) -> None:
        self.received.append(frame)

    def on_output(self, pipeline: Pipeline, frame: CanFrame, sent: bool, cause: Cause) -> None:
        self.outputs.append((frame, sent, cause, self.clock.time() if self.clock else 0.0))

    def frames(self, *causes: Cause) -> list[CanFrame]:
        return [f for f, _, c, _ in self.outputs if not causes or c in causes]


def reference(config, frames: list[CanFrame], start: float = START,  # type: ignore[no-untyped-def]
              advance_to: float | None = None) -> list[CanFrame]:
    """What replay computes: the pipeline started at the daemon's start, then every frame."""
    pipeline = Pipeline(config)
    out = pipeline.start(start)
    for frame in frames:
        out.extend(pipeline.process(frame))
    if advance_to is not None:
        out.extend(pipeline.advance(advance_to))
    return out


def rate_statuses(pipeline: Pipeline, frames: list[CanFrame]) -> list[int]:
    return [pipeline.describe_rate_frame(f.data)[2] for f in frames if f.arbitration_id == RATE_ID]


def fill(t: float) -> float:
    return 150.0 + 400.0 * t


def test_live_output_over_a_virtual_bus_equals_the_pipeline_over_the_same_frames(tmp_path: Path) -> None:
    config = make_config(tmp_path)
    # 150 ms with a 30 ms outage of both sensors (keep-alives inside), a corrupted frame,
    # an error frame, and traffic the filter must keep away from the pipeline.
    frames = stream(0.15, fill, lambda t: 1.0, skip=lambda t: 0.060 <= t < 0.090)
    frames.insert(40, frames[40]._replace(data=frames[40].data[:7] + b"\x00"))
    error = CanFrame(T0 + 0.1005, 0x004, bytes(8), True, "can0", is_error_frame=True)
    frames.append(error)
    frames.sort(key=lambda f: f.timestamp_s)
    unrelated = [CanFrame(T0 + 0.001 * k + 0.0002, 0x0CF00400, bytes(8)) for k in range(150)]
    clock = FakeClock(base=START)  # frozen: no idle tick reaches the frames' times
    tap = Tap()
    service = Service(config, clock=clock, tap=tap)
    service.start()
    sender = can.Bus(interface="virtual", channel=config.can.channel, preserve_timestamps=True,
                     ignore_config=True)
    try:
        for frame in sorted(frames + unrelated, key=lambda f: f.timestamp_s):
            msg = can.Message(timestamp=frame.timestamp_s, arbitration_id=frame.arbitration_id,
                              data=frame.data, is_extended_id=not frame.is_error_frame,
                              is_error_frame=frame.is_error_frame)
            sender.send(msg)
        for _ in range(len(frames) + len(unrelated) + 10):
            service.step()
            if len(tap.received) == len(frames):
                break
        for _ in range(5):  # idle ticks on the frozen clock add nothing
            service.step()
    finally:
        service.stop()
        sender.shutdown()
    assert [(f.timestamp_s, f.arbitration_id, f.data) for f in tap.received] == [
        (f.timestamp_s, f.arbitration_id, f.data) for f in frames]
    live = tap.frames(Cause.START, Cause.FRAME, Cause.TICK)
    assert live == reference(config, tap.received)
    assert service.stats.error_frames == 1 and service.pipeline.counters.bus_errors == 1
    statuses = rate_statuses(service.pipeline, live)
    assert statuses[0] == RateStatus.INITIALISING
    assert RateStatus.INVALID_INPUT in statuses and statuses[-1] == RateStatus.VALID


def _scripted(tmp_path: Path, **kwargs):  # type: ignore[no-untyped-def]
    config = make_config(tmp_path)
    clock = FakeClock(base=START)
    medium = Medium(clock)
    tap = Tap(clock)
    service = Service(config, clock=clock, tap=tap, bus_factory=medium.factory, **kwargs)
    return config, clock, medium, tap, service


def run_until(service: Service, clock: FakeClock, wall_s: float, max_steps: int = 100_000) -> None:
    for _ in range(max_steps):
        if clock.time() >= wall_s:
            return
        service.step()
    raise AssertionError("the loop did not reach the time")


def test_idle_ticks_send_the_keepalives_replay_computes_and_never_before_due_plus_hold_back(
        tmp_path: Path) -> None:
    config, clock, medium, tap, service = _scripted(tmp_path)
    frames = stream(0.03, fill, lambda t: 1.0)
    medium.deliver(frames)
    service.start()
    run_until(service, clock, T0 + 0.08)
    live = tap.frames(Cause.START, Cause.FRAME, Cause.TICK)
    hold = config.timing.max_skew_s
    assert service.hold_back_s == hold
    assert live == reference(config, frames, advance_to=clock.time() - hold)
    timeout = service.timing.recv_timeout_s
    for frame, sent, cause, produced_at in tap.outputs:
        assert sent
        if cause is Cause.TICK:
            assert frame.timestamp_s + hold <= produced_at + 1e-9
            assert produced_at <= frame.timestamp_s + hold + timeout + 1e-9
    # INVALID_INPUT from stale_timeout after the last pair, then every keep-alive period
    last_pd = frames[-1].timestamp_s
    ticks = [f for f, _, c, _ in tap.outputs if c is Cause.TICK and f.arbitration_id == RATE_ID
             and f.timestamp_s > T0]
    assert [round(f.timestamp_s - last_pd, 6) for f in ticks] == [
        round(config.timing.stale_timeout_s + k * config.timing.keepalive_period_s, 6)
        for k in range(len(ticks))]
    assert set(rate_statuses(service.pipeline, ticks)) == {RateStatus.INVALID_INPUT}
    assert len(ticks) >= 4


def test_before_the_first_pair_initialising_keepalives_go_out_every_period(tmp_path: Path) -> None:
    config, clock, medium, tap, service = _scripted(tmp_path)
    service.start()
    run_until(service, clock, START + 0.1)
    rate = [f for f in tap.frames() if f.arbitration_id == RATE_ID]
    assert set(rate_statuses(service.pipeline, rate)) == {RateStatus.INITIALISING}
    assert [round(f.timestamp_s - START, 6) for f in rate] == [
        round(k * config.timing.keepalive_period_s, 6) for k in range(len(rate))]
    assert len(rate) >= 9
    assert medium.sent_frames(RATE_ID)  # they were sent, not only produced


@pytest.mark.parametrize("hold_back_s", [None, 0.0])
def test_a_frame_stamped_before_a_due_keepalive_but_queued_late_is_not_overtaken(
        tmp_path: Path, hold_back_s: float | None) -> None:
    config, clock, medium, tap, service = _scripted(tmp_path, hold_back_s=hold_back_s)
    frames = stream(0.02, fill, lambda t: 1.0)
    last_pd = frames[-1].timestamp_s
    due = last_pd + config.timing.stale_timeout_s
    # one more pair, stamped 0.3 ms before the keep-alive is due, queued 1.5 ms later
    late = [f._replace(timestamp_s=round(due - 0.0003 + 0.0001 * i, 6))
            for i, f in enumerate(stream(0.021, fill, lambda t: 1.0)[-2:])]
    medium.deliver(frames)
    medium.deliver(late, delay_s=0.0015)
    service.start()
    run_until(service, clock, T0 + 0.05)
    live = tap.frames(Cause.START, Cause.FRAME, Cause.TICK)
    hold = service.hold_back_s
    expected = reference(config, frames + late, advance_to=clock.time() - hold)
    if hold_back_s is None:
        assert live == expected  # the rule: ticks stay max_skew behind the receive clock
    else:
        assert live != expected  # without the hold-back the keep-alive overtakes the pair


def test_shutdown_sends_not_available_last(tmp_path: Path) -> None:
    _config, clock, medium, tap, service = _scripted(tmp_path)
    medium.deliver(stream(0.02, fill, lambda t: 1.0))
    service.start()
    run_until(service, clock, T0 + 0.021)
    service.stop()
    service.stop()  # idempotent
    last, sent, cause, _ = tap.outputs[-1]
    assert cause is Cause.STOP and sent
    rate, pressure, status, _ = service.pipeline.describe_rate_frame(last.data)
    assert (rate, pressure, status) == (None, None, RateStatus.NOT_AVAILABLE)
    assert medium.buses[-1].closed and service.bus is None
    assert medium.sent_frames()[-1].arbitration_id == RATE_ID


@pytest.mark.parametrize("jump_s", [30.0, -30.0])
def test_a_receive_clock_jump_restarts_the_output_clock_without_a_burst(
        tmp_path: Path, jump_s: float, caplog: pytest.LogCaptureFixture) -> None:
    _config, clock, medium, tap, service = _scripted(tmp_path)
    medium.deliver(stream(0.02, fill, lambda t: 1.0))
    service.start()
    run_until(service, clock, T0 + 0.05)
    before = len(tap.outputs)
    clock.base += jump_s  # NTP stepped the clock
    for _ in range(30):
        service.step()
    after = tap.outputs[before:]
    assert len(after) < 12  # 30 ticks of 2 ms: a few keep-alives, no back-dated burst
    rate = [f for f, _, _, _ in after if f.arbitration_id == RATE_ID]
    assert set(rate_statuses(service.pipeline, rate)) == {RateStatus.INVALID_INPUT}
    assert abs(rate[-1].timestamp_s - clock.time()) < 0.1
    assert "receive clock moved" in caplog.text


def test_loop_timing_defaults_tick_faster_than_the_keepalive_period(tmp_path: Path) -> None:
    config = make_config(tmp_path)
    timing = LoopTiming()
    assert timing.recv_timeout_s <= config.timing.keepalive_period_s / 4
    assert timing.backoff_initial_s == 0.1 and timing.backoff_max_s == 2.0
