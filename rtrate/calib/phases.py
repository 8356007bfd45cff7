"""Phases of a calibration record: sensor noise, rest windows, the p_d zero between them.

A rest window is a stretch where p_i and p_d are both steady: their local slopes (centred
linear fits over ``REST_FIT_S``) stay below max(``rest_rate_pa_s``, 5 σ) and
max(20 Pa/s, 5 σ) (σ of the slope from the sensor noise) for at least ``min_rest_s``. At
rest no gas flows, so the mean p_d there is the differential sensor's zero offset (see
:func:`offset_windows` for which windows are trusted with it); between two such windows
the offset is interpolated linearly in time (this follows a slow drift). At rest after a
flow the container gas has also returned to ambient temperature.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rtrate.calib.logdata import Grid
from rtrate.calib.signal import FloatArray, runs, savgol, spread_invalid

REST_FIT_S = 0.03  # window of the slope used to find rest
DEFAULT_REST_RATE_PA_S = 2000.0
DEFAULT_PD_RATE_PA_S = 20.0
DEFAULT_MIN_REST_S = 0.02
MIN_TRAILING_REST_S = 0.2


@dataclass(frozen=True, slots=True)
class RestWindow:
    """A steady stretch of the record; means with their standard errors (SI)."""

    t_start_s: float
    t_stop_s: float
    start: int  # grid index range [start, stop)
    stop: int
    p_i_pa: float
    p_i_stderr_pa: float
    p_d_pa: float  # the p_d zero offset there
    p_d_stderr_pa: float
    slope_pa_s: float  # residual dp_i/dt (what is left of a thermal relaxation)

    @property
    def t_mid_s(self) -> float:
        """Centre of the window, s."""
        return 0.5 * (self.t_start_s + self.t_stop_s)

    def to_dict(self) -> dict[str, float]:
        """JSON-ready summary."""
        return {"t_start_s": self.t_start_s, "t_stop_s": self.t_stop_s, "p_i_pa": self.p_i_pa,
                "p_i_stderr_pa": self.p_i_stderr_pa, "p_d_offset_pa": self.p_d_pa,
                "p_d_offset_stderr_pa": self.p_d_stderr_pa, "slope_pa_s": self.slope_pa_s}


def _slope_limit(sigma: float, half: int, dt: float, floor: float) -> float:
    """max(floor, 5 σ) of a centred least-squares slope over 2·half + 1 samples of noise σ."""
    # σ of a least-squares slope: σ_x/(dt √Σj²), Σj² = h(h+1)(2h+1)/3
    sigma_slope = sigma / (dt * math.sqrt(half * (half + 1) * (2 * half + 1) / 3.0))
    return max(floor, 5.0 * sigma_slope) if math.isfinite(sigma_slope) else floor


def _merge(spans: list[tuple[int, int]], max_gap: int) -> list[tuple[int, int]]:
    """Join runs separated by at most ``max_gap`` samples (a noise spike, not a valve event)."""
    out: list[tuple[int, int]] = []
    for a, b in spans:
        if out and a - out[-1][1] <= max_gap:
            out[-1] = (out[-1][0], b)
        else:
            out.append((a, b))
    return out


def rest_windows(grid: Grid, *, rest_rate_pa_s: float = DEFAULT_REST_RATE_PA_S,
                 min_rest_s: float = DEFAULT_MIN_REST_S) -> list[RestWindow]:
    """The rest windows of ``grid`` (p_i and p_d both steady), in time order."""
    dt = grid.dt_s
    width = max(5, round(REST_FIT_S / dt) | 1)
    half = width // 2
    steady = spread_invalid(grid.valid, half)
    slope_i = savgol(grid.p_i_pa, width, 1, 1, dt)
    steady &= np.abs(np.nan_to_num(slope_i, nan=np.inf)) < _slope_limit(
        grid.pi_noise_pa, half, dt, rest_rate_pa_s)
    if grid.has_pd:
        # a thermal relaxation fed through the tube keeps p_i steady but p_d decays
        slope_d = savgol(grid.p_d_pa, width, 1, 1, dt)
        steady &= np.abs(np.nan_to_num(slope_d, nan=np.inf)) < _slope_limit(
            grid.pd_noise_pa, half, dt, DEFAULT_PD_RATE_PA_S)
    # the slope test dilutes a flow at the window's edge: keep a margin inside each run
    margin = half // 2
    min_len = max(round(min_rest_s / dt), 10)
    out: list[RestWindow] = []
    # a valve event keeps the slope high for a whole slope window; shorter breaks are noise
    for a, b in _merge(runs(steady), half):
        if a > 0 and a <= half + 1:
            a = 0  # the slope is undefined over the first half window: a run from there began at the start
        elif a > 0:
            a += margin
        if b < grid.t_s.size and b >= grid.t_s.size - half - 1:
            b = grid.t_s.size
        elif b < grid.t_s.size:
            b -= margin
        if b - a < min_len:
            continue
        sel = slice(a, b)
        valid = grid.valid[sel]
        pi, pd, t = grid.p_i_pa[sel][valid], grid.p_d_pa[sel][valid], grid.t_s[sel][valid]
        n = pi.size
        if n < 10:
            continue
        fit = np.polyfit(t - t.mean(), pi, 1)
        out.append(RestWindow(
            t_start_s=float(grid.t_s[a]), t_stop_s=float(grid.t_s[b - 1]), start=a, stop=b,
            p_i_pa=float(pi.mean()), p_i_stderr_pa=grid.pi_noise_pa / math.sqrt(n),
            p_d_pa=float(pd.mean()), p_d_stderr_pa=grid.pd_noise_pa / math.sqrt(n),
            slope_pa_s=float(fit[0])))
    return out


def offset_windows(grid: Grid, windows: list[RestWindow]) -> list[RestWindow]:
    """The rest windows that set the p_d zero: the first, and the last if it is long enough.

    In mid-record a container relaxing thermally while the chamber holds a steady pressure
    looks steady too, yet gas still flows; and at low pressure a slow tail of a release
    keeps p_i nearly steady with a few pascals across the tube. So the zero comes from the
    first window (the run starts at rest) and, to follow a drift, from a last window of at
    least ``MIN_TRAILING_REST_S`` that reaches the end of the record.
    """
    if not windows or not grid.has_pd:
        return []
    used = [windows[0]]
    last = windows[-1]
    if len(windows) > 1 and last.stop >= grid.t_s.size - 1 and (
            last.t_stop_s - last.t_start_s >= MIN_TRAILING_REST_S):
        used.append(last)
    return used


def pd_offset(grid: Grid, used: list[RestWindow]) -> FloatArray:
    """The p_d zero offset at each grid point (linear in time between the windows used), Pa."""
    if not used:
        return np.zeros_like(grid.t_s)
    t_mid = np.array([w.t_mid_s for w in used])
    b = np.array([w.p_d_pa for w in used])
    return np.interp(grid.t_s, t_mid, b)
