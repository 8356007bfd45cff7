"""Signal handling for the daemon: the handlers only set flags the main loop polls.

SIGTERM and SIGINT request a stop, SIGHUP a reload. The main loop waits for a frame at most
until its next periodic output is due -- a keep-alive at least every 10 ms, and never more
than ``LoopTiming.max_wait_s`` -- so it sees the flags within milliseconds, well within
systemd's stop timeout; idle, while the kernel sends the keep-alives (rtrate.daemon.bcm), it
waits until the next RTRATE_DIAG pages, at most ``LoopTiming.kernel_window_s``. Tests call :meth:`Control.on_signal` directly instead of sending signals.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType

STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)
RELOAD_SIGNALS = (signal.SIGHUP,)


class Control:
    """Requests from signal handlers (or another thread) to the main loop."""

    def __init__(self) -> None:
        self.stop_requested = False
        self.reload_requested = False
        self.stop_reason = ""
        self.signals_received = 0

    def on_signal(self, signum: int, frame: FrameType | None = None) -> None:
        """Signal handler: set a flag, nothing else (no I/O, no locks)."""
        del frame
        self.signals_received += 1
        if signum in RELOAD_SIGNALS:
            self.reload_requested = True
        else:
            self.stop_requested = True
            if not self.stop_reason:
                self.stop_reason = signal.Signals(signum).name

    def request_stop(self, reason: str = "requested") -> None:
        """Ask the loop to stop (from another thread)."""
        if not self.stop_reason:
            self.stop_reason = reason
        self.stop_requested = True


@contextmanager
def installed(control: Control, *, reload: bool = True) -> Iterator[Control]:
    """Install the handlers (main thread only) and restore the previous ones on exit."""
    if threading.current_thread() is not threading.main_thread():
        raise RuntimeError("signal handlers can only be installed from the main thread")
    wanted = STOP_SIGNALS + (RELOAD_SIGNALS if reload else ())
    previous = {signum: signal.signal(signum, control.on_signal) for signum in wanted}
    try:
        yield control
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
