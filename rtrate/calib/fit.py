"""The dynamic fit of K and h_i·S_i to a calibration record (the ``rtrate calibrate`` core).

Target: the container rate averaged over a centred window of 2m samples,
y = [P(t + m dt) − P(t − m dt)]/(2 m dt), with P = p_i (the device's sensor) or, with a
chamber-side reference sensor, P = p_b,ref − p_d (since p_b = p_i + p_d). The model of
:mod:`rtrate.calib.model` integrates θ along the recorded p_i and p_d and its rate is
averaged over the same window, so the offline smoothing is the same linear operator on
both sides and adds no bias. Gauss–Newton on x = (K/K_cfg, h/h_cfg) with Huber weights
(c = 3 robust σ, so the few windows the 1 kHz record cannot resolve right after a valve
switch do not pull the fit); standard errors s² (JᵀWJ)⁻¹ inflated by the residuals'
autocorrelation factor 1 + 2 Σρ_k.

Refusals (thresholds in :class:`FitOptions`): no flow above the p_d noise; a 2-parameter
fit whose column-scaled Jacobian has a condition number above ``max_condition`` or whose
h_i·S_i has a relative standard error above ``max_hs_rel_stderr`` falls back to K alone
with the configured h_i·S_i (said in the result); K with a relative standard error above
``max_k_rel_stderr`` is an error.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rtrate.calib.logdata import Grid, SampleSeries
from rtrate.calib.model import ContainerSetup, ModelRun, run_model
from rtrate.calib.phases import (
    RestWindow,
    offset_windows,
    pd_offset,
    rest_windows,
)
from rtrate.calib.signal import (
    BoolArray,
    FloatArray,
    LinearFit,
    robust_sigma,
    savgol,
    spread_invalid,
    weighted_lstsq,
)
from rtrate.config.model import Config
from rtrate.errors import CalibrationError

METHODS = ("dynamic", "fill")
INFLOW_POLICIES = ("auto", "include", "exclude")
HUBER_C = 3.0
MAX_ITERATIONS = 40


@dataclass(frozen=True, slots=True)
class FitOptions:
    """How to fit; thresholds of the refusals."""

    method: str = "dynamic"
    inflow: str = "auto"  # auto: exclude inflow when the tube model is ε-NTU (dynamic method)
    window: int = 11  # the rate is averaged over this many samples, centred (odd)
    order: int = 3  # Savitzky–Golay polynomial order of the smoothed p_d (phases, plots)
    fit_heat_transfer: bool = True
    compressible: bool | None = None  # None: estimator.kalman.compressible_flow
    ntu: bool | None = None  # None: estimator.kalman.tube_gas_temperature == "ntu"
    max_condition: float = 1e3
    max_k_rel_stderr: float = 0.02
    max_hs_rel_stderr: float = 0.25
    min_flow_pa: float = 20.0  # |p_d − zero| must exceed this (and 10 σ) ...
    min_flow_s: float = 0.05  # ... for at least this long
    rest_rate_pa_s: float = 2000.0
    min_rest_s: float = 0.02
    max_reference_lag_s: float = 0.05


@dataclass(frozen=True, slots=True)
class Estimate:
    """A fitted value and its standard error (same unit)."""

    value: float
    stderr: float

    @property
    def rel(self) -> float:
        """Relative standard error."""
        return abs(self.stderr / self.value) if self.value else math.inf

    def to_dict(self) -> dict[str, float]:
        """JSON-ready."""
        return {"value": self.value, "stderr": self.stderr}


@dataclass(frozen=True, slots=True)
class Curves:
    """What the plot shows (not part of the JSON): grid time and per-point series."""

    t_s: FloatArray
    target_pa_s: FloatArray  # measured rate (NaN where unusable)
    model_pa_s: FloatArray
    isothermal_pa_s: FloatArray  # K p_i u with the fitted K (eq. 10)
    theta_k: FloatArray
    used: BoolArray


@dataclass(frozen=True, slots=True)
class DynamicFit:
    """Result of the dynamic fit."""

    k: Estimate  # 1/(Pa·s)
    heat_transfer: Estimate  # W/K (stderr 0 when held)
    heat_transfer_fitted: bool
    rms_pa_s: float
    r_squared: float
    condition: float
    inflation: float
    samples: int
    note: str | None
    curves: Curves


@dataclass(frozen=True, slots=True)
class Prepared:
    """The record ready for the model: raw inputs, the target pressure, masks and the p_d zero."""

    grid: Grid
    setup: ContainerSetup
    half: int  # m: the rate is averaged over 2m·dt, centred
    p_i: FloatArray  # model input, Pa (as measured)
    u: FloatArray  # model input p_d − zero offset, Pa
    u_smooth: FloatArray  # Savitzky–Golay smoothed u (phases, plots), Pa
    target: FloatArray  # measured window-mean container rate, Pa/s (NaN at the edges)
    usable: BoolArray  # window centres whose whole window was sampled
    rests: list[RestWindow]
    zero_from: list[RestWindow]  # the rest windows that set the p_d zero
    pd_sigma_pa: float
    reference_lag_s: float | None
    notes: list[str] = field(default_factory=list)


def window_rate(x: FloatArray, half: int, dt_s: float) -> FloatArray:
    """Centred window-mean rate (x(t + m dt) − x(t − m dt))/(2 m dt); NaN where the window leaves the data."""
    out = np.full(x.shape, np.nan)
    if x.size > 2 * half:
        out[half:x.size - half] = (x[2 * half:] - x[:x.size - 2 * half]) / (2 * half * dt_s)
    return out


def window_mean(f: FloatArray, half: int, dt_s: float) -> FloatArray:
    """The same centred window mean of a rate f: (F(t + m dt) − F(t − m dt))/(2 m dt), F its trapezoid integral."""
    big_f = np.concatenate(([0.0], np.cumsum(0.5 * (f[1:] + f[:-1]) * dt_s)))
    return window_rate(big_f, half, dt_s)


def prepare(grid: Grid, config: Config, options: FitOptions,
            reference: SampleSeries | None = None) -> Prepared:
    """Find rests and the p_d zero, build the target rate; refuse a record without flow."""
    w, o, dt = options.window, options.order, grid.dt_s
    half = w // 2
    if grid.t_s.size < 4 * w:
        raise CalibrationError(f"{grid.source}: {grid.t_s.size} samples; expected at least "
                               f"{4 * w} for a {w}-sample window")
    notes: list[str] = []
    rests = rest_windows(grid, rest_rate_pa_s=options.rest_rate_pa_s, min_rest_s=options.min_rest_s)
    zero_from = offset_windows(grid, rests)
    if rests and len(zero_from) < 2:
        notes.append("p_d zero from the leading rest only: a zero drift is not followed (end the "
                     "run with at least 0.2 s at rest)")
    if rests:
        offset = pd_offset(grid, zero_from)
        if rests[0].start > 0:
            notes.append(f"the record does not start at rest (first rest at "
                         f"{rests[0].t_start_s - grid.t_s[0]:.3f} s): θ(0) = θ_a is assumed")
    else:
        offset = np.zeros_like(grid.t_s)
        notes.append("no rest window: the p_d zero offset is taken as 0 and θ(0) = θ_a "
                     "(start and end the run at rest)")
    u = grid.p_d_pa - offset
    u_smooth = savgol(u, w, o, 0, dt)
    usable = spread_invalid(grid.valid, half)
    lag = None
    if reference is None:
        target = window_rate(grid.p_i_pa, half, dt)
    else:
        pressure, ref_ok, lag = _reference_pressure(grid, reference, options)
        # the container pressure the reference implies: p_i = p_b,ref − p_d
        target = window_rate(pressure - grid.p_d_pa, half, dt)
        usable &= ref_ok
        notes.append(f"reference aligned by {lag * 1e3:+.2f} ms (cross-correlation of the rates)")
    usable &= np.isfinite(target) & np.isfinite(u_smooth)
    pd_sigma = grid.pd_noise_pa
    threshold = max(options.min_flow_pa, 10.0 * pd_sigma if math.isfinite(pd_sigma) else 0.0)
    flowing = int(np.count_nonzero(usable & (np.abs(u_smooth) > threshold)))
    if flowing * dt < options.min_flow_s:
        peak = float(np.nanmax(np.abs(u_smooth[usable]))) if usable.any() else 0.0
        raise CalibrationError(
            f"{grid.source}: no excitation: |p_d − zero| exceeds {threshold:.3g} Pa for only "
            f"{flowing * dt * 1e3:.0f} ms (peak {peak:.3g} Pa, noise σ {pd_sigma:.2g} Pa); expected "
            f"flow through the tube for at least {options.min_flow_s * 1e3:.0f} ms "
            "(record a brake application and release, or a fill)")
    setup = ContainerSetup.from_config(config, compressible=options.compressible, ntu=options.ntu)
    return Prepared(grid, setup, half, grid.p_i_pa, u, u_smooth, target, usable, rests, zero_from,
                    pd_sigma, lag, notes)


def _reference_pressure(grid: Grid, reference: SampleSeries, options: FitOptions
                        ) -> tuple[FloatArray, BoolArray, float]:
    """p_b,ref on the grid, shifted by the lag that best matches its rate to d(p_i + p_d)/dt."""
    w, o, dt = options.window, options.order, grid.dt_s
    t_ref = reference.t_s
    if t_ref[-1] < grid.t_s[0] or t_ref[0] > grid.t_s[-1]:
        raise CalibrationError(
            f"reference covers t = {t_ref[0]:.3f}..{t_ref[-1]:.3f} s, the log "
            f"{grid.t_s[0]:.3f}..{grid.t_s[-1]:.3f} s; expected the same clock (log time)")
    own = savgol(grid.p_i_pa + grid.p_d_pa, w, o, 1, dt)
    max_shift = max(1, round(options.max_reference_lag_s / dt))
    ref0 = savgol(np.interp(grid.t_s, t_ref, reference.value), w, o, 1, dt)
    ok = np.isfinite(own) & np.isfinite(ref0)
    a, b = np.where(ok, own, 0.0), np.where(ok, ref0, 0.0)
    n = a.size
    shifts = list(range(-max_shift, max_shift + 1))
    # c(s) = Σ own(t) ref(t + s dt): the reference runs late by s dt where c peaks
    score = np.array([float(a[max(0, -s):n - max(0, s)] @ b[max(0, s):n - max(0, -s)]) for s in shifts])
    j = int(np.argmax(score))
    frac = 0.0
    if 0 < j < score.size - 1:
        den = score[j - 1] - 2.0 * score[j] + score[j + 1]
        frac = 0.5 * (score[j - 1] - score[j + 1]) / den if den != 0.0 else 0.0
    lag = float((shifts[j] + frac) * dt)
    t_query = grid.t_s + lag
    pressure = np.interp(t_query, t_ref, reference.value)
    # the reference must actually be sampled around each grid point
    period = float(np.median(np.diff(t_ref)))
    idx = np.searchsorted(t_ref, t_query)
    inside = (idx > 0) & (idx < t_ref.size)
    idx = np.clip(idx, 1, t_ref.size - 1)
    ref_ok = inside & (t_ref[idx] - t_ref[idx - 1] <= 3.0 * period)
    return pressure, spread_invalid(ref_ok, w // 2), lag


def inflow_excluded(prep: Prepared, options: FitOptions) -> bool:
    """Whether inflow samples stay out of the fit (auto: when the tube model is ε-NTU)."""
    if options.inflow == "auto":
        return options.method == "dynamic" and prep.setup.ntu
    return options.inflow == "exclude"


def fit_mask(prep: Prepared, exclude_inflow: bool) -> BoolArray:
    """Samples the fit uses: usable, and (optionally) not flowing into the container."""
    mask = prep.usable.copy()
    if exclude_inflow:
        threshold = max(3.0 * prep.pd_sigma_pa, 2.0) if math.isfinite(prep.pd_sigma_pa) else 2.0
        m = prep.half
        # a window that holds any inflow is out (the window mean integrates it)
        peak = np.full(prep.u.size, np.inf)
        u_s = np.nan_to_num(prep.u_smooth, nan=np.inf)
        peak[m:prep.u.size - m] = np.lib.stride_tricks.sliding_window_view(u_s, 2 * m + 1).max(axis=1)
        mask &= peak <= threshold
    return mask


def _huber(r: FloatArray) -> FloatArray:
    s = robust_sigma(r)
    if not s > 0.0:
        return np.ones_like(r)
    a = np.abs(r) / (HUBER_C * s)
    return np.where(a <= 1.0, 1.0, 1.0 / np.maximum(a, 1e-300))


def dynamic_fit(prep: Prepared, k0: float, h0: float, options: FitOptions, *,
                fit_k: bool = True, fit_h: bool = True, exclude_inflow: bool | None = None) -> DynamicFit:
    """Gauss–Newton fit of (K, h_i·S_i) — or either alone — to the measured rate."""
    if exclude_inflow is None:
        exclude_inflow = inflow_excluded(prep, options)
    mask = fit_mask(prep, exclude_inflow)
    if np.count_nonzero(mask) < 50:
        raise CalibrationError(f"{prep.grid.source}: only {np.count_nonzero(mask)} usable samples "
                               "for the fit; expected at least 50")
    free = [i for i, on in enumerate((fit_k, fit_h)) if on]
    h_scale = h0 if h0 > 0.0 else 1.0
    x = np.array([1.0, h0 / h_scale])
    y = prep.target[mask]
    dt = prep.grid.dt_s

    m = prep.half

    def evaluate(xv: FloatArray) -> tuple[ModelRun, FloatArray]:
        run = run_model(prep.setup, k0 * xv[0], h_scale * xv[1], prep.p_i, prep.u, dt)
        return run, window_mean(run.rate_pa_s, m, dt)[mask]

    run, f = evaluate(x)
    r = y - f
    wts = _huber(r)
    cost = float(np.sum(wts * r * r))
    jac = np.zeros((y.size, len(free)))
    for _ in range(MAX_ITERATIONS):
        for col, i in enumerate(free):
            dx = x.copy()
            step = 1e-6 * max(abs(x[i]), 1e-3)
            dx[i] += step
            jac[:, col] = (evaluate(dx)[1] - f) / step
        lin = weighted_lstsq(jac, r, wts)
        delta = np.zeros(2)
        delta[free] = lin.coef
        lam, accepted = 1.0, False
        while lam >= 1e-3:
            x_new = x + lam * delta
            x_new[1] = max(x_new[1], 0.0)  # h_i·S_i ≥ 0
            if x_new[0] > 0.0:
                run_new, f_new = evaluate(x_new)
                r_new = y - f_new
                if float(np.sum(wts * r_new * r_new)) <= cost:
                    accepted = True
                    break
            lam *= 0.5
        if not accepted:
            break  # no step lowers the cost: converged as far as the data allow
        moved = float(np.max(np.abs(x_new - x)))
        x, run, f, r = x_new, run_new, f_new, r_new
        wts = _huber(r)
        cost = float(np.sum(wts * r * r))
        if moved < 1e-7:
            break
    for col, i in enumerate(free):
        dx = x.copy()
        step = 1e-6 * max(abs(x[i]), 1e-3)
        dx[i] += step
        jac[:, col] = (evaluate(dx)[1] - f) / step
    stats: LinearFit = weighted_lstsq(jac, r, wts, max_lag=4 * options.window)
    se = np.zeros(2)
    se[free] = stats.stderr
    model = window_mean(run.rate_pa_s, m, dt)
    y_all = prep.target
    ss_res = float(np.sum(r * r))
    ss_tot = float(np.sum((y - y.mean()) ** 2))
    k = k0 * x[0]
    curves = Curves(
        t_s=prep.grid.t_s, target_pa_s=np.where(prep.usable, y_all, np.nan), model_pa_s=model,
        isothermal_pa_s=window_mean(k * prep.p_i * prep.u, m, dt), theta_k=run.theta_k, used=mask)
    return DynamicFit(
        k=Estimate(k, k0 * se[0]), heat_transfer=Estimate(h_scale * x[1], h_scale * se[1]),
        heat_transfer_fitted=fit_h, rms_pa_s=math.sqrt(ss_res / y.size),
        r_squared=1.0 - ss_res / ss_tot if ss_tot > 0.0 else math.nan,
        condition=stats.condition if len(free) > 1 else 1.0, inflation=stats.inflation,
        samples=int(y.size), note=None, curves=curves)


def fit_k_and_heat_transfer(prep: Prepared, k0: float, h0: float, options: FitOptions) -> DynamicFit:
    """Both parameters, else K alone when h_i·S_i is not identifiable; refuse an ill-determined K."""
    note = None
    fit = None
    if options.fit_heat_transfer:
        fit = dynamic_fit(prep, k0, h0, options)
        reason = None
        if not fit.condition <= options.max_condition:
            reason = (f"condition number {fit.condition:.3g} > {options.max_condition:g}")
        elif not fit.heat_transfer.rel <= options.max_hs_rel_stderr:
            reason = (f"its relative standard error {fit.heat_transfer.rel:.1%} > "
                      f"{options.max_hs_rel_stderr:.0%}")
        if reason is not None:
            note = (f"h_i·S_i is not identifiable from this run ({reason}); held at the configured "
                    f"{h0:g} W/K and K fitted alone (a run with fast applications heats the gas "
                    "enough to see it)")
            fit = None
    if fit is None:
        fit = dynamic_fit(prep, k0, h0, options, fit_h=False)
        if note is None:
            note = f"h_i·S_i held at the configured {h0:g} W/K (--no-heat-transfer)"
    check_k(fit.k, options, prep.grid.source)
    return DynamicFit(fit.k, fit.heat_transfer, fit.heat_transfer_fitted, fit.rms_pa_s, fit.r_squared,
                      fit.condition, fit.inflation, fit.samples, note, fit.curves)


def check_k(k: Estimate, options: FitOptions, source: str) -> None:
    """Refuse a K that the record does not determine."""
    if not (k.value > 0.0 and k.rel <= options.max_k_rel_stderr):
        raise CalibrationError(
            f"{source}: K is ill-determined: {k.value:.4g} ± {k.stderr:.2g} 1/(Pa·s) "
            f"(relative standard error {k.rel:.2%}, limit {options.max_k_rel_stderr:.0%}); "
            "expected a run with more flow through the tube")


def to_jsonable(value: Any) -> Any:
    """Floats that JSON can carry (NaN/inf become null)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    return value
