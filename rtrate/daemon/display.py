"""The demo's one-line live display: rate, pressure, status, traffic.

On a terminal the line is rewritten in place (``\\r``) about ten times a second; in a log
(CI) a plain line is printed every ``max(0.1 s, duration / max_lines)`` of simulated time,
so a run never prints more than ``max_lines`` lines.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TextIO

from rtrate.daemon.state import status_name


@dataclass(frozen=True, slots=True)
class Reading:
    """What the display shows at one moment (None: no value published)."""

    sim_t_s: float
    rate_kpa_s: float | None
    pressure_kpa: float | None
    status: int
    rx_frames: int
    tx_frames: int


def format_reading(r: Reading) -> str:
    """``t   0.500 s  rate  1234 kPa/s  p_b  345.67 kPa  VALID          rx 1000  tx 500``."""
    rate = f"{r.rate_kpa_s:6.0f}" if r.rate_kpa_s is not None else "     -"
    pressure = f"{r.pressure_kpa:7.2f}" if r.pressure_kpa is not None else "      -"
    return (f"t {r.sim_t_s:7.3f} s  rate {rate} kPa/s  p_b {pressure} kPa  "
            f"{status_name(r.status):<14} rx {r.rx_frames:6d}  tx {r.tx_frames:6d}")


class LiveDisplay:
    """Writes readings to ``stream``: in place on a terminal, sparse plain lines otherwise."""

    def __init__(self, stream: TextIO, *, tty: bool, duration_s: float, max_lines: int = 30,
                 period_s: float = 0.1) -> None:
        self._stream = stream
        self._tty = tty
        self._step_s = max(period_s, duration_s / max_lines) if duration_s > 0 else period_s
        self._max_lines = max_lines
        self._next_t: float | None = None
        self.lines = 0
        self._width = 0

    def show(self, reading: Reading) -> None:
        """Show ``reading`` (call about ten times a second)."""
        text = format_reading(reading)
        if self._tty:
            pad = max(0, self._width - len(text))
            self._stream.write("\r" + text + " " * pad)
            self._width = len(text)
            self._stream.flush()
            return
        if self.lines >= self._max_lines:
            return
        if self._next_t is not None and reading.sim_t_s < self._next_t:
            return
        self._stream.write(text + "\n")
        self._stream.flush()
        self.lines += 1
        self._next_t = reading.sim_t_s + self._step_s

    def finish(self) -> None:
        """End the in-place line on a terminal."""
        if self._tty and self._width:
            self._stream.write("\n")
            self._stream.flush()
            self._width = 0
