"""What the service is built from besides the config: clocks, loop timing, taps."""

from __future__ import annotations

import time as _time
from dataclasses import dataclass
from enum import Enum
from typing import Protocol

from rtrate.daemon.bus import SensorId
from rtrate.pipeline.pipeline import Measured, Pipeline
from rtrate.values import CanFrame


class Clock(Protocol):
    """The receive clock, a monotonic clock for scheduling, and sleep (fakes in tests)."""

    def time(self) -> float:
        """Receive-clock seconds (the clock of ``msg.timestamp``)."""
        ...

    def monotonic(self) -> float:
        """Monotonic seconds for watchdog, status and backoff."""
        ...

    def sleep(self, seconds: float) -> None:
        """Block for ``seconds``."""
        ...


class SystemClock:
    """time.time (CLOCK_REALTIME, SocketCAN's and the virtual bus's clock), time.monotonic.

    The functions themselves, not methods that call them: the loop reads the clocks several
    times per frame, and a Python frame per reading is a cost for nothing.
    """

    time = staticmethod(_time.time)  # receive-clock seconds
    monotonic = staticmethod(_time.monotonic)  # monotonic seconds
    sleep = staticmethod(_time.sleep)  # block for the given seconds


class Cause(Enum):
    """Why the pipeline produced an output frame."""

    START = "start"
    FRAME = "frame"  # Pipeline.process: what replay produces for the same frames
    TICK = "tick"  # Pipeline.advance on an idle tick
    STOP = "stop"


class Tap(Protocol):
    """Observer of the loop's traffic (the demo's recorder, tests); runs in the loop's thread."""

    def on_received(self, frame: CanFrame) -> None:
        """A frame passed the receive filter."""
        ...

    def on_output(self, pipeline: Pipeline, frame: CanFrame, sent: bool, cause: Cause,
                  measured: Measured | None) -> None:
        """The pipeline produced ``frame``; ``sent`` is False when it was dropped; ``measured``
        is the (p_i, p_d) in Pa of the pair a BRAKE_RATE frame was published for, else None."""
        ...


@dataclass(frozen=True, slots=True)
class LoopTiming:
    """The loop's own periods (s) and limits."""

    # The longest the loop waits for a frame: it bounds the reaction to signals and to a
    # finished background reload. The wait ends earlier at the next periodic output (a
    # keep-alive at most every keepalive_period_s), watchdog ping or STATUS= update.
    max_wait_s: float = 0.05
    # While the kernel sends the idle keep-alives and RTRATE_DIAG pages (rtrate.daemon.bcm),
    # the loop sleeps at most this long (and at most the watchdog's ping period): it bounds
    # the reaction to signals then, and how often the kernel's timers are steered; the
    # watchdog ping and the STATUS= line go out at these wake-ups.
    kernel_window_s: float = 1.0
    status_period_s: float = 1.0
    backoff_initial_s: float = 0.1
    backoff_max_s: float = 2.0
    rx_error_limit: int = 10  # consecutive receive errors before the bus is reopened


def sensor_ids(pipeline: Pipeline) -> list[SensorId]:
    """(identifier, extended) of every configured input (PI, PD, TI if enabled)."""
    decoder = pipeline.decoder
    layouts = [decoder.decoder(quantity).layout for quantity in decoder.quantities]
    return [(layout.frame_id, layout.is_extended) for layout in layouts]
