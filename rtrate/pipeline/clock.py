"""The pipeline's output clock: when keep-alives, RTRATE_DIAG periods and restarts are due.

Time is the frames' timestamps (and ``advance(t)`` from the daemon between frames). The
schedule is kept in whole microseconds, the resolution of every log rtrate reads or
writes (candump -L prints 6 decimals; rtrate.logs rounds python-can's formats to 1 µs):
with t0 the start, t_pair the last valid pair's PD timestamp, µ(t) = round(t · 10⁶)::

    DIAG page due   = t0 + ⌊n · µ(diag_period)/5⌋ µs             n = 1, 2, …, page (n − 1) mod 5
    keep-alive due  = µ(t_pair) + stale_timeout                  while pairs flow
                    = t_idle + k · keepalive_period              otherwise, k = 0, 1, …
                      (t_idle: t0, or the instant the inputs went stale)
    restart         when t − t_last > timestamp_jump, or t < t_last − max_skew

Each due time is computed from its anchor and an integer count, never by adding periods
up: at epoch timestamps (1.7e9 s, a float step of 0.24 µs) 36,000 additions of 0.1 s lose
3.4 ms an hour. Every due time is the float nearest to a whole microsecond, which is the
float a log's ``1700000000.100000`` parses to, so "due at the same instant as a frame" or
"two frames due at one instant" is decided on the same integers whether the log's stamps
are absolute (candump) or relative to its start (.asc).

The five RTRATE_DIAG pages are spread over the period, one every diag_period/5 (20 ms by
default), each page every diag_period: idle, the kernel can then send them from one cyclic
job at a fixed interval as it sends the keep-alives (rtrate.daemon.bcm), and the bus gets
no burst. Frames due at one instant come out in this fixed order: the inputs' RESET (when
they went stale then), the BRAKE_RATE keep-alive, the RTRATE_DIAG page; the periodic frames
due at a received frame's timestamp come before that frame's own estimate (the pipeline
ticks the clock before it decodes the frame).

:class:`OutputClock` says what is due, in order, as :class:`Due` values; the pipeline
renders them into frames and forgets its inputs on a ``RESET``. Nothing is due for a
frame with ``last_t <= t < quiet_until``: a caller may skip :meth:`OutputClock.tick` for
it and set ``last_t = t``, which is all that tick would change but for the window.
``advance`` does not move ``last_t``: only frames (and the start) do, so the first frame
after a silence longer than ``timestamp_jump_s`` restarts the clock even where the daemon's
idle ticks kept the keep-alives going through it (replay reproduces those ticks:
:meth:`rtrate.pipeline.pipeline.Pipeline.idle_frames`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from enum import Enum
from typing import NamedTuple

from rtrate.config.model import TimingConfig
from rtrate.values import RateStatus


class DueKind(Enum):
    """What the clock asks the pipeline for."""

    RESET = "reset"  # forget the inputs (pairs, decoder counters, estimator)
    KEEPALIVE = "keepalive"  # a BRAKE_RATE marker frame with ``status``
    DIAG = "diag"  # an RTRATE_DIAG page


class Due(NamedTuple):
    """One thing due at ``t_s``: ``status`` is a keep-alive's RATE_Status (else unused);
    for DIAG, ``inputs_stale`` whether no pair arrived since the start or the last reset and
    ``page`` the RTRATE_DIAG page (0 to 4)."""

    kind: DueKind
    t_s: float
    status: RateStatus = RateStatus.INITIALISING
    inputs_stale: bool = False
    page: int = 0


_NOTHING: tuple[Due, ...] = ()
_RESET, _KEEPALIVE, _DIAG = DueKind.RESET, DueKind.KEEPALIVE, DueKind.DIAG
_US = 1e6  # the schedule's grid: whole microseconds
DIAG_PAGES = 5  # RTRATE_DIAG's pages (rtrate.matrix.diag), spread over its period
_ONE_US = 1e-6


def micros(t_s: float) -> int:
    """``t_s`` as whole microseconds, the nearest one (the schedule's grid)."""
    return round(t_s * _US)


def grid_s(t_us: int) -> float:
    """The float nearest to ``t_us`` microseconds (what a log's 6-decimal stamp parses to)."""
    return t_us / _US


class OutputClock:
    """Schedules the periodic output frames of a pipeline; see the module docstring."""

    __slots__ = ("_diag_n", "_diag_us", "_idle_k", "_idle_status", "_idle_us", "_jump_bound",
                 "_jump_s", "_keepalive_us", "_last_pair_t", "_max_skew_s", "_next_diag_t",
                 "_next_keepalive_t", "_stale_quiet_s", "_stale_us", "_start_us", "_started",
                 "_t_limit", "last_t", "quiet_until")

    def __init__(self, timing: TimingConfig) -> None:
        """Take the periods from ``timing`` (to the microsecond); the clocks start with the first frame."""
        self._stale_us = max(1, micros(timing.stale_timeout_s))
        self._keepalive_us = max(1, micros(timing.keepalive_period_s))
        self._diag_us = max(1, micros(timing.diag_period_s))
        # note_pair's quiet window ends 1 µs before the keep-alive it makes due: never after it,
        # whatever the rounding of µ(t_pair), and a frame in that last microsecond only ticks
        self._stale_quiet_s = grid_s(self._stale_us) - _ONE_US
        self._jump_s = timing.timestamp_jump_s
        self._max_skew_s = timing.max_skew_s
        self._started = False
        self.last_t = 0.0  # the latest frame's timestamp (or the start's)
        self._last_pair_t: float | None = None  # None: no valid pair since start/reset
        self._start_us = 0  # t0, the DIAG schedule's anchor
        self._diag_n = 1  # the next DIAG page is t0 + ⌊n · diag_period/5⌋, page (n − 1) mod 5
        self._idle_us = 0  # t_idle, the idle keep-alives' anchor
        self._idle_k = 0  # the next idle keep-alive is t_idle + k · keepalive_period
        self._next_keepalive_t = 0.0  # both next times as floats, kept with their counts
        self._next_diag_t = 0.0
        # Frames with last_t <= t < quiet_until need no clock work: quiet_until is the earliest
        # periodic output and at most _jump_bound, below which t - last_t <= timestamp_jump_s.
        self.quiet_until = -math.inf
        self._jump_bound = -math.inf
        self._t_limit = -math.inf  # min(_next_diag_t, _jump_bound)
        self._idle_status = RateStatus.INITIALISING  # keep-alive status while no pairs flow

    def carry_on(self, previous: OutputClock) -> None:
        """Go on with ``previous``'s schedule, started or not (a pipeline built for the same
        timing section, at a reload): the next keep-alive and RTRATE_DIAG page fall due when
        and as they would have."""
        for name in OutputClock.__slots__:
            setattr(self, name, getattr(previous, name))

    # -- what is due ------------------------------------------------------------------
    @property
    def started(self) -> bool:
        """True once :meth:`start` ran (by a call, or with the first frame)."""
        return self._started

    @property
    def start_s(self) -> float:
        """t0, the instant the clocks (re)started on, to the microsecond; -inf before the start."""
        return grid_s(self._start_us) if self._started else -math.inf

    @property
    def t_limit(self) -> float:
        """No frame at or after this is quiet however fresh the pairs: the next DIAG, or the
        bound beyond which a frame could be a jump (see :meth:`note_pair`)."""
        return self._t_limit

    @property
    def span_limit(self) -> float:
        """No steady run spans this: the next RTRATE_DIAG page 0, or the jump bound (as in
        :attr:`t_limit`). The pages 1 to 4 before it report the snapshot their cycle's page 0
        took, so a run may tick them in passing (rtrate.pipeline.runs)."""
        n = self._diag_n
        page0_n = n + (-(n - 1)) % DIAG_PAGES
        due = self._next_diag_t if page0_n == n else self._diag_due(page0_n)
        return min(due, self._jump_bound)

    def diag_due_until(self, t_s: float) -> list[float]:
        """Due times of the RTRATE_DIAG pages due up to ``t_s``, in order (nothing changes)."""
        out: list[float] = []
        n, due = self._diag_n, self._next_diag_t
        while due <= t_s:
            out.append(due)
            n += 1
            due = self._diag_due(n)
        return out

    @property
    def stale_quiet_s(self) -> float:
        """After a pair at t, frames before t + this (and before :attr:`t_limit`) are quiet."""
        return self._stale_quiet_s

    def start(self, t_s: float) -> list[Due]:
        """Start the clocks at ``t_s`` to the microsecond (the daemon's start, or replay's first frame)."""
        start_us = micros(t_s)
        t0 = grid_s(start_us)
        self._started = True
        self.last_t = t0
        self._last_pair_t = None
        self._start_us = start_us
        self._diag_n = 1
        self._next_diag_t = self._diag_due(1)
        self._set_idle(start_us)
        return self.advance(t0)

    def advance(self, t_s: float) -> list[Due]:
        """What is due up to ``t_s``, in order: keep-alives (after a RESET when stale), DIAG."""
        if not self._started:
            return self.start(t_s)
        out: list[Due] = []
        while True:
            keepalive_due = self._keepalive_due()
            diag_due = self._next_diag_t
            if keepalive_due <= diag_due:  # at one instant: the keep-alive first
                if keepalive_due > t_s:
                    self._set_bounds(keepalive_due)
                    return out
                self._keepalive(out)
            else:
                if diag_due > t_s:
                    self._set_bounds(diag_due)
                    return out
                n = self._diag_n
                out.append(Due(_DIAG, diag_due, RateStatus.INITIALISING, self._last_pair_t is None,
                               (n - 1) % DIAG_PAGES))
                self._diag_n = n + 1
                self._next_diag_t = self._diag_due(n + 1)

    def next_due_s(self) -> float:
        """Time of the next periodic frame (keep-alive or RTRATE_DIAG page); -inf before start."""
        if not self._started:
            return -math.inf
        return min(self._keepalive_due(), self._next_diag_t)

    def idle_keepalives(self, count: int) -> tuple[RateStatus, list[float]] | None:
        """Status and due times of the next ``count`` keep-alives if no frame comes; None while
        pairs are fresh (the next keep-alive then depends on when they go stale)."""
        if not self._started or self._last_pair_t is not None:
            return None
        anchor, k, period = self._idle_us, self._idle_k, self._keepalive_us
        return self._idle_status, [grid_s(anchor + (k + j) * period) for j in range(count)]

    def idle_diag(self, count: int) -> list[tuple[float, int]] | None:
        """Due times and pages of the next ``count`` RTRATE_DIAG pages if no frame comes; None
        while pairs are fresh (as :meth:`idle_keepalives`)."""
        if not self._started or self._last_pair_t is not None:
            return None
        n = self._diag_n
        return [(self._diag_due(n + j), (n + j - 1) % DIAG_PAGES) for j in range(count)]

    @property
    def next_keepalive_s(self) -> float:
        """Due time of the next keep-alive (while pairs flow: when they would go stale)."""
        return self._keepalive_due()

    @property
    def next_diag_s(self) -> float:
        """Due time of the next RTRATE_DIAG page."""
        return self._next_diag_t

    def tick(self, t_s: float) -> Sequence[Due]:
        """What is due at the timestamp ``t_s`` of a received frame (usually nothing)."""
        last_t = self.last_t
        # Time jumped (log concatenation, clock step): restart cleanly from here. Before the
        # start that is the same as starting, and 0 <= t <= jump starts by way of advance().
        if t_s >= last_t:
            if t_s - last_t > self._jump_s:
                return self._restart(t_s)
            self.last_t = t_s
        elif t_s < last_t - self._max_skew_s:
            return self._restart(t_s)
        due = min(self._keepalive_due(), self._next_diag_t)
        if t_s >= due or not self._started:
            return self.advance(t_s)
        self._set_bounds(due)
        return _NOTHING

    @property
    def last_pair_t(self) -> float | None:
        """The time of the last pair noted since start or reset; None: none."""
        return self._last_pair_t

    def note_pair(self, t_s: float) -> None:
        """Inputs are fresh at ``t_s``: the next keep-alive is due when they go stale."""
        self._last_pair_t = t_s
        due = t_s + self._stale_quiet_s  # at most the keep-alive's due time (see __init__)
        limit = self._t_limit
        self.quiet_until = due if due < limit else limit  # noqa: FURB136 (min(): 0.4 µs, this 0.05)

    # -- internals --------------------------------------------------------------------
    def _set_bounds(self, due: float) -> None:
        """``quiet_until`` and its parts, for the earliest periodic output ``due`` and ``last_t``."""
        last_t = self.last_t
        bound = last_t + 0.5 * self._jump_s
        # t < bound then gives t - last_t <= jump (rounding is monotonic), for any later last_t
        self._jump_bound = bound if bound - last_t <= self._jump_s else last_t
        self._t_limit = min(self._next_diag_t, self._jump_bound)
        self.quiet_until = min(due, self._jump_bound)

    def _diag_due(self, n: int) -> float:
        """The n-th RTRATE_DIAG page's due time: each page exactly diag_period after its last."""
        return grid_s(self._start_us + n * self._diag_us // DIAG_PAGES)

    def _set_idle(self, anchor_us: int) -> None:
        """Idle keep-alives from ``anchor_us`` on: t_idle + k · keepalive_period, k = 0, 1, …"""
        self._idle_us = anchor_us
        self._idle_k = 0
        self._next_keepalive_t = grid_s(anchor_us)

    def _keepalive_due(self) -> float:
        t_pair = self._last_pair_t
        if t_pair is not None:
            # Pairs are flowing: the next keep-alive is due when they go stale.
            return grid_s(micros(t_pair) + self._stale_us)
        return self._next_keepalive_t

    def _keepalive(self, out: list[Due]) -> None:
        """The keep-alive due now (``_keepalive_due``), after a RESET if the inputs just went stale."""
        t_pair = self._last_pair_t
        if t_pair is not None:
            # Inputs went stale: forget state so that nothing old is ever reused.
            stale_us = micros(t_pair) + self._stale_us
            out.append(Due(_RESET, grid_s(stale_us)))
            self._last_pair_t = None
            self._idle_status = RateStatus.INVALID_INPUT
            self._set_idle(stale_us)
        out.append(Due(_KEEPALIVE, self._next_keepalive_t, self._idle_status))
        self._idle_k += 1
        self._next_keepalive_t = grid_s(self._idle_us + self._idle_k * self._keepalive_us)

    def _restart(self, t_s: float) -> list[Due]:
        """Time jumped (log concatenation, clock step): restart cleanly from ``t_s``."""
        out = [Due(_RESET, grid_s(micros(t_s)))] if self._last_pair_t is not None else []
        self._idle_status = RateStatus.INITIALISING
        return out + self.start(t_s)
