"""The live loop: its output equals the pure pipeline's, idle ticks follow the hold-back rule."""

from __future__ import annotations

import itertools
from pathlib import Path

import can
import pytest

from rtrate.daemon.runtime import Cause, LoopTiming
from rtrate.daemon.service import MAX_BATCH, Service
from rtrate.pipeline.pipeline import Pipeline
from rtrate.values import CanFrame, RateStatus
from tests.support.fakes import RATE_ID, START, FakeClock, Medium, Tap, fill, make_config, run_until
from tests.synth import T0, stream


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
    assert service.stats.overtaken == 0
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
    assert service.stats.overtaken == 0
    timeout = 1e-6  # the wait ends exactly at the due time plus the hold-back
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
        assert service.stats.overtaken == 0
    else:
        assert live != expected  # without the hold-back the keep-alive overtakes the pair
        # ... and the daemon says so: both frames of the pair came after it
        assert service.stats.overtaken == 2
        assert "overtaken 2;" in service.status_line()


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
    end = clock.t + 0.06
    while clock.t < end:
        service.step()
    after = tap.outputs[before:]
    assert len(after) < 12  # 60 ms: a few keep-alives and DIAG pages, no back-dated burst
    rate = [f for f, _, _, _ in after if f.arbitration_id == RATE_ID]
    assert set(rate_statuses(service.pipeline, rate)) == {RateStatus.INVALID_INPUT}
    assert abs(rate[-1].timestamp_s - clock.time()) < 0.1
    assert "receive clock moved" in caplog.text


def test_loop_timing_defaults_bound_the_wait_and_shed_only_far_behind(tmp_path: Path) -> None:
    config = make_config(tmp_path)
    timing = LoopTiming()
    assert timing.max_wait_s <= 0.1  # signals and a finished reload are seen within it
    assert config.timing.shed_after_s >= 10 * config.timing.keepalive_period_s
    assert timing.backoff_initial_s == 0.1 and timing.backoff_max_s == 2.0


def test_a_software_filtered_frame_followed_by_a_sensor_frame_gets_no_tick_between(
        tmp_path: Path) -> None:
    # A frame the id check drops is not a receive timeout: the loop must not tick on it
    # (a tick happens only when the queue is empty), it waits on for the sensor frame.
    _config, clock, medium, _tap, service = _scripted(tmp_path)
    frames = stream(0.004, fill, lambda t: 1.0)
    service.start()
    run_until(service, clock, T0 - 0.001)
    calls: list[str] = []
    tick, process = service._tick, service.pipeline.process
    service._tick = lambda: calls.append("tick") or tick()  # type: ignore[method-assign]
    service.pipeline.process = (  # type: ignore[method-assign]
        lambda f: calls.append("frame") or process(f))
    other = CanFrame(frames[0].timestamp_s - 0.0001, 0x0CF00400, bytes(8))
    medium.deliver([other] + frames[:1])
    while "frame" not in calls:
        service.step()
    assert calls == ["frame"]


def test_the_loop_sleeps_until_the_next_keepalive_instead_of_polling(tmp_path: Path) -> None:
    # wake only for work: idle, one receive per keep-alive period (the wait is the time to
    # the next due frame plus the hold-back), not one per fixed poll period
    config, clock, _medium, tap, service = _scripted(tmp_path, timing=LoopTiming(
        max_wait_s=0.5))
    service.start()
    steps = 0
    while clock.time() < START + 0.1:
        service.step()
        steps += 1
    rate = [f for f in tap.frames() if f.arbitration_id == RATE_ID]
    assert len(rate) == 10 + 1 and steps <= 12
    assert [round(f.timestamp_s - START, 6) for f in rate] == [
        round(k * config.timing.keepalive_period_s, 6) for k in range(len(rate))]


def _sent_rate(service: Service, medium: Medium, after: float = 0.0) -> list[tuple[float, int]]:
    """(fake send time, RATE_Status) of every BRAKE_RATE frame that went out."""
    return [(t, service.pipeline.describe_rate_frame(bytes(m.data))[2]) for t, m in medium.sent
            if m.arbitration_id == RATE_ID and t >= after]


def test_an_estimate_whose_inputs_are_stale_when_sent_is_counted_late_not_published(
        tmp_path: Path) -> None:
    # the loop is 8 ms behind (frames queue 8 ms after their stamp): every VALID frame would
    # go out with 8 ms old inputs, older than stale_timeout_s (5 ms)
    _config, clock, medium, tap, service = _scripted(tmp_path)
    frames = stream(0.05, fill, lambda t: 1.0)
    medium.deliver(frames, delay_s=0.008)
    service.start()
    run_until(service, clock, T0 + 0.07)
    published = [(t, s) for t, s in _sent_rate(service, medium)
                 if s in (RateStatus.VALID, RateStatus.DEGRADED)]
    assert published == []
    produced = [f for f, _, c, _ in tap.outputs if c is Cause.FRAME and f.arbitration_id == RATE_ID]
    assert service.stats.tx_late >= len(produced) - 1 > 40
    assert service.pipeline.counters.tx_late == service.stats.tx_late
    assert "not sent" in service.status_line() or "late" in service.status_line()


def test_estimates_fresh_when_sent_are_all_published(tmp_path: Path) -> None:
    _config, clock, medium, _tap, service = _scripted(tmp_path)
    medium.deliver(stream(0.05, fill, lambda t: 1.0), delay_s=0.0015)
    service.start()
    run_until(service, clock, T0 + 0.06)
    assert service.stats.tx_late == 0 and service.stats.shed == 0
    valid = [t for t, s in _sent_rate(service, medium) if s == RateStatus.VALID]
    assert len(valid) >= 45


def test_a_backlog_is_shed_and_the_output_goes_on_invalid_not_initialising(tmp_path: Path) -> None:
    # the process stalls for 350 ms while valid pairs flow: afterwards the frames older than
    # shed_after_s are shed (counted, not processed) instead of worked through, the output
    # clock goes on (no restart into INITIALISING) and the fresh frames are served
    _config, clock, medium, _tap, service = _scripted(tmp_path)
    frames = stream(0.5, fill, lambda t: 1.0)
    medium.deliver(frames)
    service.start()
    run_until(service, clock, T0 + 0.1)
    clock.set_time(T0 + 0.45)  # the stall: no step ran for 350 ms
    run_until(service, clock, T0 + 0.55)
    now = T0 + 0.45
    backlog = [f for f in frames if T0 + 0.1 <= f.timestamp_s < now]
    shed = [f for f in backlog if f.timestamp_s < now - service.config.timing.shed_after_s]
    assert abs(service.stats.shed - len(shed)) <= 2 and len(shed) > 400
    assert service.pipeline.counters.rx_shed == service.stats.shed
    statuses = [s for _, s in _sent_rate(service, medium, after=T0 + 0.1)]
    assert RateStatus.INITIALISING not in statuses  # no restart of the output clock
    fresh = [s for t, s in _sent_rate(service, medium, after=now) if t < T0 + 0.5]
    assert fresh.count(RateStatus.VALID) >= 40  # served again once caught up
    assert service.stats.tx_late > 0  # the processed part of the backlog was too old to send


def test_behind_the_bus_the_queued_frames_go_through_process_many_with_replays_output(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # the loop stalls three times (20, 45 and 70 ms) while valid pairs flow, with a 30 ms
    # outage of both sensors between: each time it reads the queued frames in batches of
    # up to MAX_BATCH through Pipeline.process_many; what it produces (sent or withheld as
    # late), and the pair each BRAKE_RATE frame reports to the tap, are replay's
    config, clock, medium, tap, service = _scripted(tmp_path)
    frames = stream(0.6, fill, lambda t: 1.0, skip=lambda t: 0.25 <= t < 0.28)
    medium.deliver(frames, delay_s=0.0002)
    batches: list[int] = []
    many = Pipeline.process_many

    def counted(self: Pipeline, batch, measured=None):  # type: ignore[no-untyped-def]
        batches.append(len(batch))
        return many(self, batch, measured)

    monkeypatch.setattr(Pipeline, "process_many", counted)
    service.start()
    for run_to, stall_to in ((0.1, 0.12), (0.2, 0.245), (0.35, 0.42)):
        run_until(service, clock, T0 + run_to)
        clock.set_time(T0 + stall_to)
    run_until(service, clock, T0 + 0.62)
    assert [(f.timestamp_s, f.data) for f in tap.received] == [
        (f.timestamp_s, f.data) for f in frames if f.timestamp_s <= T0 + 0.6]
    assert max(batches) == MAX_BATCH and sum(b for b in batches if b > 1) > 150
    # (the DIAG pages differ where they count what the loop withheld as late: replay knows
    # nothing of that)
    pipeline = Pipeline(config)
    expected = [(f, None) for f in pipeline.start(START)]
    for frame in tap.received:
        expected += [(f, pipeline.measured_of(f)) for f in pipeline.process(frame)]
    got = [(f, m) for (f, _, c, _), m in zip(tap.outputs, tap.measured) if c is not Cause.STOP]
    want = [x for x in expected if x[0].arbitration_id == RATE_ID]
    assert [x for x in got if x[0].arbitration_id == RATE_ID][:len(want)] == want
    assert sum(m is not None for _, m in expected) > 400
    assert service.stats.tx_late > 0  # the stalls' estimates were too old to send
    assert service.stats.overtaken == 0  # a stalled loop reads what is queued before it ticks


def test_keepalives_keep_their_period_idle_and_under_a_flood_of_error_frames(
        tmp_path: Path) -> None:
    # error frames pass every kernel filter: a flood of them (one every 0.2 ms) must not
    # stretch the INVALID_INPUT keep-alive period beyond 12 ms
    _config, clock, medium, _tap, service = _scripted(tmp_path)
    medium.deliver(stream(0.02, fill, lambda t: 1.0))
    flood = [CanFrame(round(T0 + 0.03 + k * 0.0002, 6), 0x004, bytes(8), True, "test",
                      is_error_frame=True) for k in range(500)]
    medium.deliver(flood)
    service.start()
    run_until(service, clock, T0 + 0.2)
    sent = _sent_rate(service, medium, after=T0 + 0.025)  # stale from T0 + 0.025 on
    assert {s for _, s in sent} == {RateStatus.INVALID_INPUT} and len(sent) > 15
    gaps = [b - a for (a, _), (b, _) in itertools.pairwise(sent)]
    assert max(gaps) <= 0.012 + 1e-4  # the period, at most the hold-back (2 ms) late
    assert service.stats.error_frames == 500


def test_through_a_silence_longer_than_the_jump_limit_replay_sends_what_the_daemon_sent(
        tmp_path: Path) -> None:
    """The daemon's idle ticks keep the keep-alives and DIAG pages going through a 3 s silence
    of the sensors (timestamp_jump_s is 1 s); `rtrate replay --start` of what it received
    gives the same frames, and both restart the output clock on the first frame after it."""
    from rtrate.logs.files import LogReader
    from rtrate.replay import replay
    from tests.synth import write_candump

    config, clock, medium, tap, service = _scripted(tmp_path)
    frames = stream(3.06, lambda t: 200.0, lambda t: 1.0, skip=lambda t: 0.030 <= t < 3.030)
    medium.deliver(frames)
    service.start()
    run_until(service, clock, T0 + 3.1)
    service.stop()
    live = [(f.timestamp_s, f.arbitration_id, f.data) for f in tap.frames(Cause.START, Cause.FRAME, Cause.TICK)]
    out = tmp_path / "replay.log"
    replay(write_candump(tap.received, tmp_path / "received.log"), config, output=out,
           start_s=START)  # the start the daemon logged
    with LogReader(out) as reader:
        replayed = [(f.timestamp_s, f.arbitration_id, f.data) for f in reader if isinstance(f, CanFrame)]
    silent = [f for f in live if T0 + 0.035 < f[0] < T0 + 3.0]
    assert len(silent) > 250 + 100  # every 10 ms a keep-alive, every 100 ms five DIAG pages
    assert replayed == live[:len(replayed)]
    assert live[len(replayed):] and all(  # after the last input only idle ticks' frames
        f[0] > frames[-1].timestamp_s for f in live[len(replayed):])
    after = [(round(t - T0, 4), service.pipeline.describe_rate_frame(data)[2])
             for t, ident, data in live if ident == RATE_ID and T0 + 3.0 < t < T0 + 3.032]
    # keep-alives on to the frame that ends the silence, which restarts the output clock
    assert after[:4] == [(3.0044, RateStatus.INVALID_INPUT), (3.0144, RateStatus.INVALID_INPUT),
                         (3.0244, RateStatus.INVALID_INPUT), (3.03, RateStatus.INITIALISING)]


def test_live_samples_beyond_the_sensor_ranges_are_rejected_counted_and_never_published(
        tmp_path: Path) -> None:
    """Over python-can's virtual bus: PI at 900 kPa (device.pi_max_pa 800 kPa + 5 %) from 40 ms
    on, and PD at 6 kPa (full scale 5 kPa + 5 %) from 100 ms on: no estimate from either, the
    rejections in DIAG page 1 and on the STATUS= line; the output is replay's."""
    import cantools

    from tests.synth import DBC

    config = make_config(tmp_path)
    frames = stream(0.15, lambda t: 200.0 if t < 0.04 else 900.0, lambda t: 1.0 if t < 0.1 else 6.0)
    clock = FakeClock(base=START)  # frozen: the frames' own times drive the output
    tap = Tap()
    service = Service(config, clock=clock, tap=tap)
    service.start()
    sender = can.Bus(interface="virtual", channel=config.can.channel, preserve_timestamps=True,
                     ignore_config=True)
    try:
        for frame in frames:
            sender.send(can.Message(timestamp=frame.timestamp_s, arbitration_id=frame.arbitration_id,
                                    data=frame.data, is_extended_id=True))
        for _ in range(len(frames) + 10):
            service.step()
            if len(tap.received) == len(frames):
                break
        status = service.status_line()
    finally:
        service.stop()
        sender.shutdown()
    live = tap.frames(Cause.START, Cause.FRAME, Cause.TICK)
    assert len(tap.received) == len(frames) and live == reference(config, tap.received)
    published = [f.timestamp_s - T0 for f in live if service.pipeline.carries_estimate(f)]
    assert published and max(published) < 0.041  # PD at 40.4 ms with PI at 39 ms, the last
    assert "rejected 160 (beyond sensor range 160)" in status  # 110 PI + 50 PD frames
    diag = cantools.database.load_file(DBC).get_message_by_name("RTRATE_DIAG")
    page1 = [diag.decode(f.data, decode_choices=False) for f in live
             if f.arbitration_id == 0x18FF6190 and f.timestamp_s == T0 + 0.14 and f.data[0] & 0x0F == 1]
    # page 1 at 140 ms reports its cycle's snapshot, taken at page 0 at 120 ms: PI from 40 ms
    # on and PD from 100.4 ms on rejected (80 + 20; the PI frame at 120 ms comes after the
    # page), 40 PI and 100 PD accepted
    assert [(p["DIAG_RxSensorFrames"], p["DIAG_RxRejected"]) for p in page1] == [(140, 100)]
