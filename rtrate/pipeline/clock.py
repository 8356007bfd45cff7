"""The pipeline's output clock: when keep-alives, RTRATE_DIAG periods and restarts are due.

Time is the frames' timestamps (and ``advance(t)`` from the daemon between frames)::

    keep-alive due  = t_last_pair + stale_timeout   while pairs flow
                    = t_next_keepalive              otherwise (every keepalive_period)
    DIAG due        = t_start + k · diag_period
    restart         when t − t_last > timestamp_jump, or t < t_last − max_skew

:class:`OutputClock` says what is due, in order, as :class:`Due` values; the pipeline
renders them into frames and forgets its inputs on a ``RESET``. Nothing is due for a
frame with ``last_t <= t < quiet_until``: a caller may skip :meth:`OutputClock.tick` for
it and set ``last_t = t``, which is all that tick would change but for the window.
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
    DIAG = "diag"  # the RTRATE_DIAG pages


class Due(NamedTuple):
    """One thing due at ``t_s``: ``status`` is a keep-alive's RATE_Status (else unused),
    ``inputs_stale`` whether no pair arrived since the start or the last reset (for DIAG)."""

    kind: DueKind
    t_s: float
    status: RateStatus = RateStatus.INITIALISING
    inputs_stale: bool = False


_NOTHING: tuple[Due, ...] = ()
_RESET, _KEEPALIVE, _DIAG = DueKind.RESET, DueKind.KEEPALIVE, DueKind.DIAG


class OutputClock:
    """Schedules the periodic output frames of a pipeline; see the module docstring."""

    __slots__ = ("_diag_s", "_idle_status", "_jump_bound", "_jump_s", "_keepalive_s", "_last_pair_t",
                 "_max_skew_s", "_next_diag_t", "_next_keepalive_t", "_stale_s", "_started",
                 "_t_limit", "last_t", "quiet_until")

    def __init__(self, timing: TimingConfig) -> None:
        """Take the periods from ``timing``; the clocks start with the first frame."""
        self._stale_s = timing.stale_timeout_s
        self._keepalive_s = timing.keepalive_period_s
        self._diag_s = timing.diag_period_s
        self._jump_s = timing.timestamp_jump_s
        self._max_skew_s = timing.max_skew_s
        self._started = False
        self.last_t = 0.0  # the latest frame's timestamp (or the start's)
        self._last_pair_t: float | None = None  # None: no valid pair since start/reset
        self._next_keepalive_t = 0.0
        self._next_diag_t = 0.0
        # Frames with last_t <= t < quiet_until need no clock work: quiet_until is the earliest
        # periodic output and at most _jump_bound, below which t - last_t <= timestamp_jump_s.
        self.quiet_until = -math.inf
        self._jump_bound = -math.inf
        self._t_limit = -math.inf  # min(_next_diag_t, _jump_bound)
        self._idle_status = RateStatus.INITIALISING  # keep-alive status while no pairs flow

    # -- what is due ------------------------------------------------------------------
    def start(self, t_s: float) -> list[Due]:
        """Start the clocks at ``t_s`` (the daemon's start, or the first frame in replay)."""
        self._started = True
        self.last_t = t_s
        self._last_pair_t = None
        self._next_keepalive_t = t_s
        self._next_diag_t = t_s + self._diag_s
        return self.advance(t_s)

    def advance(self, t_s: float) -> list[Due]:
        """What is due up to ``t_s``, in order: keep-alives (after a RESET when stale), DIAG."""
        if not self._started:
            return self.start(t_s)
        out: list[Due] = []
        while True:
            keepalive_due = self._keepalive_due()
            due = min(keepalive_due, self._next_diag_t)
            if due > t_s:
                self._set_bounds(due)
                return out
            if keepalive_due <= self._next_diag_t:
                self._keepalive(keepalive_due, out)
            else:
                out.append(Due(_DIAG, self._next_diag_t, inputs_stale=self._last_pair_t is None))
                self._next_diag_t += self._diag_s

    def next_due_s(self) -> float:
        """Time of the next periodic frame (keep-alive or RTRATE_DIAG page); -inf before start."""
        if not self._started:
            return -math.inf
        return min(self._keepalive_due(), self._next_diag_t)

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

    def note_pair(self, t_s: float) -> None:
        """Inputs are fresh at ``t_s``: the next keep-alive is due when they go stale."""
        self._last_pair_t = t_s
        due = t_s + self._stale_s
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

    def _keepalive_due(self) -> float:
        if self._last_pair_t is not None:
            # Pairs are flowing: the next keep-alive is due when they go stale.
            return self._last_pair_t + self._stale_s
        return self._next_keepalive_t

    def _keepalive(self, t_s: float, out: list[Due]) -> None:
        if self._last_pair_t is not None:
            # Inputs went stale: forget state so that nothing old is ever reused.
            out.append(Due(_RESET, t_s))
            self._last_pair_t = None
            self._idle_status = RateStatus.INVALID_INPUT
        self._next_keepalive_t = t_s + self._keepalive_s
        out.append(Due(_KEEPALIVE, t_s, self._idle_status))

    def _restart(self, t_s: float) -> list[Due]:
        """Time jumped (log concatenation, clock step): restart cleanly from ``t_s``."""
        out = [Due(_RESET, t_s)] if self._last_pair_t is not None else []
        self._idle_status = RateStatus.INITIALISING
        return out + self.start(t_s)
