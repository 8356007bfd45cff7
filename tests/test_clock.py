"""The output clock says what is due: keep-alives, RTRATE_DIAG periods, resets, restarts."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from rtrate.config.model import TimingConfig
from rtrate.pipeline.clock import Due, DueKind, OutputClock
from rtrate.values import RateStatus

TIMING = TimingConfig(max_skew_s=0.002, stale_timeout_s=0.005, keepalive_period_s=0.01,
                      diag_period_s=0.1, temperature_stale_s=0.5, timestamp_jump_s=1.0)
KEEPALIVE, DIAG, RESET = DueKind.KEEPALIVE, DueKind.DIAG, DueKind.RESET


def kinds(due: object) -> list[tuple[DueKind, float]]:
    return [(d.kind, round(d.t_s, 6)) for d in due]  # type: ignore[attr-defined]


def test_start_sends_an_initialising_keepalive_then_one_every_period() -> None:
    clock = OutputClock(TIMING)
    assert clock.start(10.0) == [Due(KEEPALIVE, 10.0, RateStatus.INITIALISING)]
    assert clock.tick(10.004) == ()
    due = clock.tick(10.0105)
    assert kinds(due) == [(KEEPALIVE, 10.01)]
    assert due[0].status is RateStatus.INITIALISING


def test_the_first_frame_starts_the_clock() -> None:
    clock = OutputClock(TIMING)
    assert kinds(clock.tick(5.0)) == [(KEEPALIVE, 5.0)]


def test_stale_pairs_reset_the_inputs_before_an_invalid_input_keepalive() -> None:
    clock = OutputClock(TIMING)
    clock.start(0.0)
    clock.note_pair(0.001)
    assert clock.tick(0.0059) == ()  # pairs fresh: no keep-alive at 0.01 either
    due = clock.tick(0.0061)
    assert due == [Due(RESET, 0.006), Due(KEEPALIVE, 0.006, RateStatus.INVALID_INPUT)]
    # no pairs since the reset: keep-alives every period, still INVALID_INPUT
    assert clock.advance(0.016) == [Due(KEEPALIVE, 0.016, RateStatus.INVALID_INPUT)]


def test_diag_pages_spread_over_the_period_say_whether_the_inputs_are_stale() -> None:
    clock = OutputClock(TIMING)
    clock.start(0.0)
    due: list[Due] = []
    for k in range(1, 101):
        due += clock.tick(k * 0.001)
        clock.note_pair(k * 0.001)
    # one page every 20 ms, pages 0 to 4, each page every 100 ms
    assert due == [Due(DIAG, (p + 1) * 20_000 / 1e6, inputs_stale=False, page=p) for p in range(5)]
    due = list(clock.advance(0.2))
    assert [d for d in due if d.kind is DIAG] == [
        Due(DIAG, (p + 6) * 20_000 / 1e6, inputs_stale=True, page=p) for p in range(5)]
    assert kinds(due)[:2] == [(RESET, 0.105), (KEEPALIVE, 0.105)]
    assert clock.idle_diag(3) == [(0.22, 0), (0.24, 1), (0.26, 2)]


def test_runs_may_span_diag_pages_1_to_4_not_page_0() -> None:
    """span_limit: the next page 0 (pages 1-4 report their cycle's snapshot), never beyond the
    jump bound; diag_due_until lists the pages due without moving the schedule."""
    clock = OutputClock(TIMING)
    clock.start(0.0)
    assert clock.span_limit == clock.t_limit == 0.02  # the first page is a page 0
    for k in range(1, 22):
        clock.tick(k * 0.001)
        clock.note_pair(k * 0.001)
    assert (clock.t_limit, clock.span_limit) == (0.04, 0.12)
    assert clock.diag_due_until(0.1) == [0.04, 0.06, 0.08, 0.1]
    assert clock.diag_due_until(0.039) == []
    assert clock.next_diag_s == 0.04
    late = OutputClock(TimingConfig(max_skew_s=0.002, stale_timeout_s=0.005,
                                    keepalive_period_s=0.01, diag_period_s=10.0,
                                    temperature_stale_s=0.5, timestamp_jump_s=1.0))
    late.start(0.0)
    late.advance(2.0)  # page 0 due at 2 s
    late.tick(2.0005)
    assert late.span_limit == late.t_limit == 2.0005 + 0.5  # the jump bound comes first


def test_a_time_jump_restarts_and_resets_only_while_pairs_flow() -> None:
    clock = OutputClock(TIMING)
    clock.start(0.0)
    clock.note_pair(0.001)
    assert clock.tick(0.002) == ()
    assert clock.tick(5.0) == [Due(RESET, 5.0), Due(KEEPALIVE, 5.0, RateStatus.INITIALISING)]
    # backwards by more than max_skew: restart, nothing to reset
    assert clock.tick(4.99) == [Due(KEEPALIVE, 4.99, RateStatus.INITIALISING)]
    # backwards within max_skew: nothing due
    assert clock.tick(4.989) == ()


steps = st.lists(
    st.tuples(
        st.one_of(st.floats(0.0, 0.003), st.floats(-0.004, 0.0), st.floats(0.0, 2.0)),
        st.booleans(),
    ),
    max_size=300,
)


@settings(derandomize=True, database=None, deadline=None, max_examples=300)
@given(steps)
def test_skipping_tick_inside_the_quiet_window_changes_nothing(moves: list[tuple[float, bool]]) -> None:
    """The pipeline's shortcut (last_t <= t < quiet_until: set last_t) equals calling tick."""
    every, skipping = OutputClock(TIMING), OutputClock(TIMING)
    t = 100.0
    for dt, paired in moves:
        t += dt
        expected = list(every.tick(t))
        if skipping.last_t <= t < skipping.quiet_until:
            skipping.last_t = t
            got: list[Due] = []
        else:
            got = list(skipping.tick(t))
        assert got == expected
        assert expected or every.last_t == skipping.last_t
        if paired:
            every.note_pair(t)
            skipping.note_pair(t)
    assert every.advance(t + 1.0) == skipping.advance(t + 1.0)


EPOCH_US = 1_700_000_000_000_000  # 2023-11-14, as a SocketCAN or candump stamp


def stamp(t_us: int) -> float:
    """The float a log's 6-decimal stamp of ``t_us`` microseconds parses to."""
    return float(f"{t_us // 1_000_000}.{t_us % 1_000_000:06d}")


def test_diag_and_idle_keepalives_do_not_drift_on_epoch_timestamps() -> None:
    """DIAG pages at t0 + n·period/5, keep-alives at t_idle + k·period: no sum of periods
    (which loses 3.4 ms an hour at 1.7e9 s)."""
    clock = OutputClock(TIMING)
    due = clock.start(stamp(EPOCH_US)) + clock.advance(stamp(EPOCH_US + 3_600_000_000))
    diag = [d.t_s for d in due if d.kind is DIAG]
    keepalives = [d.t_s for d in due if d.kind is KEEPALIVE]
    assert diag == [stamp(EPOCH_US + n * 20_000) for n in range(1, 180_001)]
    assert [d.page for d in due if d.kind is DIAG][-6:] == [4, 0, 1, 2, 3, 4]
    assert keepalives == [stamp(EPOCH_US + k * 10_000) for k in range(360_001)]


def test_keepalives_after_the_inputs_went_stale_stay_on_their_grid() -> None:
    clock = OutputClock(TIMING)
    clock.start(stamp(EPOCH_US))
    clock.tick(stamp(EPOCH_US + 1_234))
    clock.note_pair(stamp(EPOCH_US + 1_234))
    due = clock.advance(stamp(EPOCH_US + 600_000_000))  # ten minutes idle
    keepalives = [d.t_s for d in due if d.kind is KEEPALIVE]
    stale_us = EPOCH_US + 1_234 + 5_000
    assert keepalives == [stamp(stale_us + k * 10_000) for k in range(len(keepalives))]
    assert keepalives[-1] == stamp(stale_us + 59_999 * 10_000)


def schedule(offset_us: int, frames: list[tuple[int, bool]], end_us: int) -> list[tuple[str, int]]:
    """(kind, µs from the log's zero) of what is due over frames at µs ``offset_us + t``."""
    clock = OutputClock(TIMING)
    out: list[Due] = []
    for t_us, paired in frames:
        t = stamp(offset_us + t_us)
        out.extend(clock.tick(t))
        if paired:
            clock.note_pair(t)
    out.extend(clock.advance(stamp(offset_us + end_us)))
    return [(d.kind.value, round(d.t_s * 1e6) - offset_us) for d in out]


def test_frames_due_at_one_instant_come_out_keepalive_first_in_any_stamp_format() -> None:
    # pairs until 45 ms: stale at 50 ms, keep-alives at 60, 70, 80 ms, where a DIAG page is due
    frames = [(k * 1_000, k > 0) for k in range(46)]
    relative = schedule(0, frames, 200_000)
    assert relative[relative.index(("reset", 50_000)):][:6] == [
        ("reset", 50_000), ("keepalive", 50_000), ("keepalive", 60_000), ("diag", 60_000),
        ("keepalive", 70_000), ("keepalive", 80_000)]
    assert schedule(EPOCH_US, frames, 200_000) == relative


@settings(derandomize=True, database=None, deadline=None, max_examples=200)
@given(st.lists(st.tuples(st.integers(0, 30_000), st.booleans()), max_size=120))
def test_absolute_and_relative_stamps_give_the_same_schedule(moves: list[tuple[int, bool]]) -> None:
    """A log with absolute stamps (candump) and the same log relative to its start (.asc):
    the same periodic frames at the same microseconds, in the same order."""
    t, frames = 0, []
    for dt_us, paired in moves:
        t += dt_us
        frames.append((t, paired))
    assert schedule(EPOCH_US, frames, t + 500_000) == schedule(0, frames, t + 500_000)
