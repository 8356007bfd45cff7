"""Zero-offset estimator of the differential pressure sensor, learned at rest.

A p_d sensor with a zero offset b reads p_d + b; the model then sees a flow that is not
there, K p_i b ≈ 0.75 kPa/s per Pa at 1 atm. The offset is learned only while the system
is at rest, over windows of ``window_s``:

    p_i(t) ≈ p̄_i + s (t − t̄)          least-squares line through the PI samples
    b_obs  = p̄_d − s/(K p̄_i)           the mean p_d minus what the slope s explains

A window counts as rest when |s| ≤ ``rate_limit_pa_s`` (p_i steady), the spread of p_d is
no more than noise, the container temperature is near ambient (so dp_i/dt = K p_i p_d
holds) and no sample was missed. Subtracting s/(K p̄_i) means that even a real slow flow
is never taken for an offset: the p_i slope measures it independently. The estimate is
b ← b + α (b_obs − b) (α = 1 for the first window), bounded by ±``limit_pa``.
"""

from __future__ import annotations

import math


class PdOffsetEstimator:
    """Learns the p_d zero offset b (Pa) from rest windows; see the module docstring."""

    __slots__ = (
        "_alpha",
        "_last_t",
        "_last_t_pi",
        "_limit",
        "_max_dt",
        "_n",
        "_n_pi",
        "_ok",
        "_rate_limit",
        "_sd",
        "_sdd",
        "_sp",
        "_spread_limit",
        "_st",
        "_stp",
        "_stt",
        "_t0",
        "_window_s",
        "at_bound",
        "learned",
        "offset_pa",
        "windows",
    )

    def __init__(
        self,
        *,
        window_s: float,
        rate_limit_pa_s: float,
        limit_pa: float,
        smoothing: float,
        pd_noise_pa: float,
        max_dt_s: float = 0.0025,
    ) -> None:
        self._window_s = window_s
        self._rate_limit = rate_limit_pa_s
        self._limit = limit_pa
        self._alpha = smoothing
        # the sample standard deviation of p_d at rest stays below this
        self._spread_limit = 3.0 * pd_noise_pa + 1.0
        self._max_dt = max_dt_s
        self.offset_pa = 0.0
        self.at_bound = False
        self.learned = False
        self.windows = 0  # rest windows used
        self.restart()

    def restart(self) -> None:
        """Start a new window (after a gap, a reset or a non-rest sample)."""
        self._t0 = math.nan
        self._n = 0
        self._n_pi = 0
        self._st = self._stt = self._sp = self._stp = 0.0
        self._sd = self._sdd = 0.0
        self._last_t = math.nan
        self._last_t_pi = math.nan
        self._ok = True

    def forget(self) -> None:
        """Forget the learned offset too."""
        self.offset_pa = 0.0
        self.at_bound = False
        self.learned = False
        self.windows = 0
        self.restart()

    def update(
        self, t_s: float, p_i_pa: float, t_pi_s: float | None, p_d_pa: float,
        k_per_pa_s: float, near_ambient: bool,
    ) -> bool:
        """Take one sample; return True when a rest window just updated the offset."""
        if self._n == 0:
            self._t0 = t_s
        elif not t_s - self._last_t <= self._max_dt:
            self.restart()
            self._t0 = t_s
        if not near_ambient:
            self._ok = False
        self._last_t = t_s
        self._n += 1
        if self._ok:  # a window that is no rest any more needs no sums: _close rejects it
            self._sd += p_d_pa
            self._sdd += p_d_pa * p_d_pa
            t_pi = t_s if t_pi_s is None else t_pi_s
            if t_pi != self._last_t_pi:  # a repeated PI sample adds nothing to the fit
                self._last_t_pi = t_pi
                tau = t_pi - self._t0
                self._n_pi += 1
                self._st += tau
                self._stt += tau * tau
                self._sp += p_i_pa
                self._stp += tau * p_i_pa
        if t_s - self._t0 < self._window_s:
            return False
        used = self._close(k_per_pa_s)
        self.restart()
        return used

    def _close(self, k_per_pa_s: float) -> bool:
        n, m = self._n, self._n_pi
        if not self._ok or n < 10 or m < 10:
            return False
        mean_d = self._sd / n
        var_d = max(self._sdd / n - mean_d * mean_d, 0.0)
        if math.sqrt(var_d) > self._spread_limit:
            return False
        denom = m * self._stt - self._st * self._st
        if denom <= 0.0:
            return False
        # s = (m Σtp − Σt Σp)/(m Σt² − (Σt)²), Pa/s
        slope = (m * self._stp - self._st * self._sp) / denom
        if abs(slope) > self._rate_limit:
            return False
        mean_p = self._sp / m
        # b_obs = p̄_d − s/(K p̄_i)
        b_obs = mean_d - slope / (k_per_pa_s * mean_p)
        alpha = self._alpha if self.learned else 1.0
        b = self.offset_pa + alpha * (b_obs - self.offset_pa)
        self.at_bound = abs(b_obs) > self._limit
        self.offset_pa = min(max(b, -self._limit), self._limit)
        self.learned = True
        self.windows += 1
        return True
