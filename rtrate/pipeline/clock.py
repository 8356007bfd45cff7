"""The pipeline's output clock: keep-alives, RTRATE_DIAG periods and time jumps.

Time is the frames' timestamps (and ``advance(t)`` from the daemon between frames)::

    keep-alive due  = t_last_pair + stale_timeout   while pairs flow
                    = t_next_keepalive              otherwise (every keepalive_period)
    DIAG due        = t_start + k · diag_period
    restart         when t − t_last > timestamp_jump, or t < t_last − max_skew

:class:`OutputClock` is the base of :class:`rtrate.pipeline.pipeline.Pipeline`: it owns the clock
state and asks the pipeline, through three hooks, for the frames to send
(``_rate_frame``, ``_diag_frames``) and to forget the inputs (``_reset_inputs``). Frames
with ``_last_t <= t < _t_safe`` need no clock work; the pipeline checks that inline.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod

from rtrate.config.model import TimingConfig
from rtrate.values import CanFrame, Estimate, RateStatus


class OutputClock(ABC):
    """Schedules the periodic output frames of a pipeline; see the module docstring."""

    def _init_clock(self, timing: TimingConfig) -> None:
        """Take the periods from ``timing``; the clocks start with the first frame."""
        self._stale_s = timing.stale_timeout_s
        self._keepalive_s = timing.keepalive_period_s
        self._diag_s = timing.diag_period_s
        self._jump_s = timing.timestamp_jump_s
        self._max_skew_s = timing.max_skew_s
        self._started = False
        self._last_t = 0.0
        self._last_pair_t: float | None = None  # None: no valid pair since start/reset
        self._next_keepalive_t = 0.0
        self._next_diag_t = 0.0
        # Frames with _last_t <= t < _t_safe need no clock work: _t_safe is the earliest
        # periodic output and at most _jump_bound, below which t - _last_t <= timestamp_jump_s.
        self._t_safe = -math.inf
        self._jump_bound = -math.inf
        self._t_limit = -math.inf  # min(_next_diag_t, _jump_bound)
        self._idle_status = RateStatus.INITIALISING  # keep-alive status while no pairs flow

    # -- hooks ------------------------------------------------------------------------
    @abstractmethod
    def _rate_frame(self, t_s: float, estimate: Estimate | None, status: RateStatus) -> CanFrame:
        """The BRAKE_RATE frame at ``t_s`` for ``estimate`` (None: markers) and ``status``."""

    @abstractmethod
    def _diag_frames(self, t_s: float) -> list[CanFrame]:
        """The RTRATE_DIAG page frames at ``t_s``."""

    @abstractmethod
    def _reset_inputs(self) -> None:
        """Forget the inputs' state (pairs, counters, estimator); sets ``_last_pair_t`` None."""

    # -- clock ------------------------------------------------------------------------
    def start(self, t_s: float) -> list[CanFrame]:
        """Start the clocks at ``t_s`` (the daemon's start, or the first frame in replay)."""
        self._started = True
        self._last_t = t_s
        self._last_pair_t = None
        self._next_keepalive_t = t_s
        self._next_diag_t = t_s + self._diag_s
        return self.advance(t_s)

    def advance(self, t_s: float) -> list[CanFrame]:
        """Emit the periodic frames due up to ``t_s``: keep-alives and RTRATE_DIAG."""
        if not self._started:
            return self.start(t_s)
        out: list[CanFrame] = []
        while True:
            keepalive_due = self._keepalive_due()
            due = min(keepalive_due, self._next_diag_t)
            if due > t_s:
                self._set_bounds(due)
                return out
            if keepalive_due <= self._next_diag_t:
                out.append(self._keepalive(keepalive_due))
            else:
                out.extend(self._diag_frames(self._next_diag_t))
                self._next_diag_t += self._diag_s

    def next_due_s(self) -> float:
        """Time of the next periodic frame (keep-alive or RTRATE_DIAG page); -inf before start."""
        if not self._started:
            return -math.inf
        return min(self._keepalive_due(), self._next_diag_t)

    def _set_bounds(self, due: float) -> None:
        """``_t_safe`` and its parts, for the earliest periodic output ``due`` and ``_last_t``."""
        last_t = self._last_t
        bound = last_t + 0.5 * self._jump_s
        # t < bound then gives t - last_t <= jump (rounding is monotonic), for any later last_t
        self._jump_bound = bound if bound - last_t <= self._jump_s else last_t
        self._t_limit = min(self._next_diag_t, self._jump_bound)
        self._t_safe = min(due, self._jump_bound)

    def _keepalive_due(self) -> float:
        if self._last_pair_t is not None:
            # Pairs are flowing: the next keep-alive is due when they go stale.
            return self._last_pair_t + self._stale_s
        return self._next_keepalive_t

    def _keepalive(self, t_s: float) -> CanFrame:
        if self._last_pair_t is not None:
            # Inputs went stale: forget state so that nothing old is ever reused.
            self._reset_inputs()
            self._idle_status = RateStatus.INVALID_INPUT
        self._next_keepalive_t = t_s + self._keepalive_s
        return self._rate_frame(t_s, None, self._idle_status)

    def _restart(self, t_s: float) -> list[CanFrame]:
        """Time jumped (log concatenation, clock step): restart cleanly from ``t_s``."""
        if self._last_pair_t is not None:
            self._reset_inputs()
        self._idle_status = RateStatus.INITIALISING
        return self.start(t_s)

    def _note_pair(self, t_s: float) -> None:
        """Inputs are fresh at ``t_s``: the next keep-alive is due when they go stale."""
        self._last_pair_t = t_s
        self._t_safe = min(t_s + self._stale_s, self._t_limit)

    def _clock(self, t: float) -> list[CanFrame]:
        """The clock checks of a frame at ``t`` outside ``_last_t <= t < _t_safe``."""
        last_t = self._last_t
        # Time jumped (log concatenation, clock step): restart cleanly from here. Before the
        # start that is the same as starting, and 0 <= t <= jump starts by way of advance().
        if t >= last_t:
            if t - last_t > self._jump_s:
                return self._restart(t)
            self._last_t = t
        elif t < last_t - self._max_skew_s:
            return self._restart(t)
        due = min(self._keepalive_due(), self._next_diag_t)
        if t >= due or not self._started:
            return self.advance(t)
        self._set_bounds(due)
        return []
