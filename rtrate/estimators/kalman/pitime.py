"""The PI sample's own time: shifting the filter's p_i to it (PI and PD are not synchronised).

A PD sample at t_k is paired with the latest PI sample, taken at t_PI up to max_skew
earlier (or later, out of order). The filter's state is at t_k, so the PI sample is
compared with

    ẑ = p_i(t_k) − ∫_{t_PI}^{t_k} ṗ_i dt

over the piecewise-linear history of dp_i/dt at the last PD samples (constant before the
oldest, extrapolated with the current rate after t_k). At 2000 kPa/s a 0.5 ms skew is
1 kPa, 25 times the p_i noise: without the shift such a sample would fail the gate.
"""

from __future__ import annotations

import math

HISTORY = 3  # PD steps of history (max_skew 2 ms at 1 kHz)


class RateHistory:
    """dp_i/dt at the last few PD sample times."""

    __slots__ = ("_r", "_t")

    def __init__(self) -> None:
        self._t = [math.nan] * HISTORY
        self._r = [0.0] * HISTORY

    def restart(self, t: float = math.nan, rate: float = 0.0) -> None:
        """Forget the history; optionally start it with one point."""
        self._t = [math.nan] * (HISTORY - 1) + [t]
        self._r = [0.0] * (HISTORY - 1) + [rate]

    @property
    def last_rate(self) -> float:
        """The newest dp_i/dt, Pa/s."""
        return self._r[-1]

    def push(self, t: float, rate: float) -> None:
        """Append dp_i/dt at t (the oldest point drops out)."""
        ht, hr = self._t, self._r
        ht[0], ht[1], ht[2] = ht[1], ht[2], t
        hr[0], hr[1], hr[2] = hr[1], hr[2], rate

    def shift_pa(self, t_pi: float, t: float, rate_now: float) -> float:
        """∫_{t_PI}^{t} ṗ_i dt, Pa, with ``rate_now`` the rate at t."""
        if t_pi >= t:
            return -(t_pi - t) * rate_now
        total = 0.0
        t_hi, r_hi = t, rate_now
        ht, hr = self._t, self._r
        for j in range(HISTORY - 1, -1, -1):
            t_j = ht[j]
            if not t_j < t_hi:  # nan (no history yet) or out of order
                break
            r_j = hr[j]
            if t_pi >= t_j:
                # trapezoid from t_PI (rate interpolated) to t_hi
                r_lo = r_j + (r_hi - r_j) * (t_pi - t_j) / (t_hi - t_j)
                return total + 0.5 * (r_lo + r_hi) * (t_hi - t_pi)
            total += 0.5 * (r_j + r_hi) * (t_hi - t_j)
            t_hi, r_hi = t_j, r_j
        return total + r_hi * (t_hi - t_pi)
