"""The daemon's bookkeeping: counters, the systemd status line, backoff, log throttling."""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass

from rtrate.pipeline.pipeline import PipelineCounters
from rtrate.values import RateStatus


@dataclass(slots=True)
class DaemonStats:
    """The daemon's own totals since start (a reload keeps them, as it keeps the pipeline's)."""

    rx_frames: int = 0
    tx_frames: int = 0
    tx_dropped: int = 0
    error_frames: int = 0
    bus_faults: int = 0
    rx_errors: int = 0
    reopens: int = 0
    pipeline_errors: int = 0
    reloads: int = 0
    reload_failures: int = 0
    kernel_drops: int = 0  # frames the kernel dropped from the full receive queue
    shed: int = 0  # sensor frames too old when read: skipped unprocessed (the loop was behind)
    tx_late: int = 0  # frames too old when due to be sent: not sent (see Service._emit)
    # frames that reached the loop after a tick had emitted a periodic frame due later than
    # their stamp (queued more than the hold-back late): live output may differ from replay's
    overtaken: int = 0
    kernel_keepalives: int = 0  # keep-alives the kernel sent for the loop (CAN_BCM)
    kernel_pages: int = 0  # RTRATE_DIAG pages the kernel sent for the loop (CAN_BCM)
    kernel_ambiguous: int = 0  # kernel jobs stopped without knowing if their last frame went out


def status_name(status: int) -> str:
    """RATE_Status name (``VALID``), or the number for an unknown value."""
    try:
        return RateStatus(status).name
    except ValueError:
        return str(status)


def status_line(stats: DaemonStats, counters: PipelineCounters, output_status: RateStatus,
                channel: str, bus_up: bool) -> str:
    """The ``STATUS=`` text shown by ``systemctl status``: output, traffic, faults."""
    bus = f"{channel} up" if bus_up else f"{channel} DOWN"
    return (
        f"{output_status.name}; bus {bus}; rx {stats.rx_frames} frames "
        f"({counters.accepted} sensor ok), rejected {counters.rejected} (beyond sensor range "
        f"{counters.beyond_sensor_range}), tx {stats.tx_frames}; behind: kernel drops "
        f"{stats.kernel_drops}, shed {stats.shed}, late {stats.tx_late}, overtaken "
        f"{stats.overtaken}; faults: error frames {stats.error_frames}, bus {stats.bus_faults}, "
        f"rx {stats.rx_errors}, "
        f"tx dropped {stats.tx_dropped}, reopens {stats.reopens}, "
        f"pipeline {stats.pipeline_errors}, reload failures {stats.reload_failures}"
    )


class Backoff:
    """Reopen delays: ``initial_s``, doubling up to ``max_s``; reset once the bus works."""

    def __init__(self, initial_s: float = 0.1, max_s: float = 2.0) -> None:
        self.initial_s = initial_s
        self.max_s = max_s
        self._next_s = initial_s
        # the next delay is initial_s (an attribute: the loop reads it at every step)
        self.at_initial = True

    def next_delay(self) -> float:
        """The delay before the next attempt (and grow the one after)."""
        delay = self._next_s
        self._next_s = min(self._next_s * 2.0, self.max_s)
        self.at_initial = self._next_s == self.initial_s
        return delay

    def reset(self) -> None:
        """Back to ``initial_s``."""
        self._next_s = self.initial_s
        self.at_initial = True


class LogThrottle:
    """Logs the first ``burst`` events of a key, then one summary per ``period_s`` (journal-safe)."""

    def __init__(self, logger: logging.Logger, burst: int = 5, period_s: float = 10.0) -> None:
        self._log = logger
        self._burst = burst
        self._period_s = period_s
        self._seen: dict[str, int] = {}
        self._suppressed: dict[str, int] = {}
        self._next_summary: dict[str, float] = {}

    def log(self, key: str, now_s: float, level: int, msg: str, *args: object) -> None:
        """Log ``msg`` unless ``key`` is over its burst; then summarise every ``period_s``."""
        seen = self._seen.get(key, 0) + 1
        self._seen[key] = seen
        if seen <= self._burst:
            suffix = " (further ones summarised)" if seen == self._burst else ""
            self._log.log(level, msg + suffix, *args)
            self._next_summary[key] = now_s + self._period_s
            return
        self._suppressed[key] = self._suppressed.get(key, 0) + 1
        if now_s >= self._next_summary.get(key, 0.0):
            self._log.log(level, msg + " (%d like it in the last %.0f s)", *args,
                          self._suppressed[key], self._period_s)
            self._suppressed[key] = 0
            self._next_summary[key] = now_s + self._period_s

    def reset(self, key: str) -> None:
        """Forget ``key`` (the condition cleared): its next event is logged at once."""
        self._seen.pop(key, None)
        self._suppressed.pop(key, None)


class ErrorBudget:
    """At most ``limit`` failures within ``window_s``; beyond that the daemon gives up."""

    def __init__(self, limit: int = 10, window_s: float = 60.0) -> None:
        self._limit = limit
        self._window_s = window_s
        self._times: deque[float] = deque()

    def spend(self, now_s: float) -> bool:
        """Record a failure at ``now_s``; False when the budget is exhausted."""
        times = self._times
        times.append(now_s)
        while times and times[0] < now_s - self._window_s:
            times.popleft()
        return len(times) <= self._limit
