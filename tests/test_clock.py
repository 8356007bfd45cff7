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


def test_diag_every_period_says_whether_the_inputs_are_stale() -> None:
    clock = OutputClock(TIMING)
    clock.start(0.0)
    for k in range(1, 100):
        clock.tick(k * 0.001)
        clock.note_pair(k * 0.001)
    due = clock.tick(0.1)
    assert due == [Due(DIAG, 0.1, inputs_stale=False)]
    due = clock.advance(0.2)
    assert [d for d in due if d.kind is DIAG] == [Due(DIAG, 0.2, inputs_stale=True)]
    assert kinds(due)[:2] == [(RESET, 0.104), (KEEPALIVE, 0.104)]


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
