"""The corpus run's progress bar: logs done / failed / total and sensor frames per second."""

from __future__ import annotations

import sys
from typing import TextIO

_WIDTH = 24


class CorpusProgress:
    """A one-line bar redrawn on a terminal stream as logs finish."""

    def __init__(self, stream: TextIO, total: int) -> None:
        self._stream, self._total = stream, total
        self._drawn = False

    def update(self, done: int, failed: int, cached: int, frames: int, elapsed_s: float) -> None:
        """Redraw: ``done`` logs finished (``failed`` of them failed, ``cached`` found in
        RUN_DIR), ``frames`` sensor frames replayed in ``elapsed_s``."""
        share = done / self._total if self._total else 1.0
        bar = "#" * int(share * _WIDTH)
        rate = frames / elapsed_s if elapsed_s > 0 else 0.0
        self._stream.write(
            f"\rcorpus [{bar:<{_WIDTH}}] {done}/{self._total} logs, {failed} failed, "
            f"{cached} cached, {rate:,.0f} sensor frames/s ")
        self._stream.flush()
        self._drawn = True

    def finish(self) -> None:
        """End the line."""
        if self._drawn:
            self._stream.write("\n")
            self._stream.flush()


def progress_stream() -> TextIO | None:
    """stderr when it is a terminal, else None (no bar in logs and CI)."""
    return sys.stderr if sys.stderr.isatty() else None
