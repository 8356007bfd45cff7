"""``rtrate conductance``: a valve's sonic conductance C (and b) from an isothermal vent.

Paper §4.2, eq. 27, as derived in MEASUREMENT.md: while the valve is choked
(p_a/p_i ≤ b) the mass flow is G = ρ0 C p_i √(T0/θ) and the (isothermal) container stays
at θ, so::

    dp_i/dt = −(R θ/V) G = −p_i/τ,   1/τ = R ρ0 C √(T0 θ)/V
    ⇒ p_i(t) = p_is e^{−(t − t_s)/τ},   C = V/(R ρ0 √(T0 θ) τ)

ρ0 = 1.185 kg/m³ and T0 = 293.15 K are ISO 6358's reference conditions that define C
(not the ambient state). Procedure: find the vent (the longest run of falling p_i), its
opening (p_i leaves its rest level by 5 σ) and b: where the record continues into the subsonic
part (p_a/p_i up to 0.8 or more), p_i(t) of the isothermal vent
dp_i/dt = −(p_i/τ) φ(p_a/p_i), φ = √(1 − ((p_a/p_i − b)/(1 − b))²) above b, is matched to
the record by Gauss–Newton in (p_0, τ, b). The choked phase is p_a/p_i ≤ b with that b
(or ``b_given``; without either, the conservative 0.2), and there ln p_i = α − t/τ is
fitted by weighted linear least squares (weights p_i², i.e. σ(ln p) = σ_p/p_i), standard
errors inflated by the residuals' autocorrelation. C in dm³/(s·bar) is
C(m³/(s·Pa)) × 1e8. A significant quadratic term in ln p over the choked phase (its slope
changing by more than 1 %) is reported: the vent was not isothermal.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rtrate.calib.fit import Estimate, to_jsonable
from rtrate.calib.logdata import Grid, load_grid
from rtrate.calib.signal import (
    FloatArray,
    LinearFit,
    runs,
    savgol,
    savgol_coefficients,
    weighted_lstsq,
)
from rtrate.config.model import Config
from rtrate.errors import CalibrationError

ISO_RHO0_KG_M3 = 1.185
ISO_T0_K = 293.15
DM3_S_BAR = 1e8  # m³/(s·Pa) → dm³/(s·bar)
WINDOW = 11
MIN_CHOKED_SAMPLES = 15
B_FLOOR = 0.2  # without a known or fitted b: choked for sure where p_a/p_i ≤ 0.2 (valves: 0.2–0.5)


@dataclass(frozen=True, slots=True)
class ConductanceResult:
    """The vent's figures (SI; C also in dm³/(s·bar))."""

    source: str
    conductance_m3_s_pa: Estimate
    critical_ratio: Estimate | None  # None: the record does not determine b
    tau_s: Estimate
    p_start_pa: float  # p_is, at the opening
    p_fit_pa: float  # the fitted exponential's value at the start of the choked phase
    choked_from_pa: float
    choked_to_pa: float
    choked_samples: int
    t_open_s: float  # from the record's start
    t_fit_s: tuple[float, float]
    theta_k: float
    volume_m3: float
    rms_log: float
    r_squared: float
    inflation: float
    b_assumed: float  # the critical ratio that bounded the choked phase (fitted, given or 0.2)
    notes: tuple[str, ...]
    t_s: FloatArray  # for the plot: record time (from its start) and p_i
    p_i_pa: FloatArray

    @property
    def conductance_dm3_s_bar(self) -> Estimate:
        """C in dm³/(s·bar)."""
        c = self.conductance_m3_s_pa
        return Estimate(c.value * DM3_S_BAR, c.stderr * DM3_S_BAR)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready."""
        return to_jsonable({
            "source": self.source,
            "conductance_m3_s_pa": self.conductance_m3_s_pa.to_dict(),
            "conductance_dm3_s_bar": self.conductance_dm3_s_bar.to_dict(),
            "critical_ratio": self.critical_ratio.to_dict() if self.critical_ratio else None,
            "tau_s": self.tau_s.to_dict(), "p_start_pa": self.p_start_pa,
            "choked_phase": {"from_pa": self.choked_from_pa, "to_pa": self.choked_to_pa,
                             "samples": self.choked_samples, "t_s": list(self.t_fit_s),
                             "bounded_by_b": self.b_assumed},
            "t_open_s": self.t_open_s, "theta_k": self.theta_k, "volume_m3": self.volume_m3,
            "fit": {"rms_ln_p": self.rms_log, "r_squared": self.r_squared,
                    "autocorrelation_factor": self.inflation},
            "notes": list(self.notes)})

    def format(self) -> str:
        """Multi-line human summary."""
        c = self.conductance_dm3_s_bar
        lines = [
            f"sonic conductance from the vent in {self.source}",
            (f"  C            {c.value:.5g} ± {c.stderr:.2g} dm³/(s·bar) ({c.rel:.2%}) "
             f"= {self.conductance_m3_s_pa.value:.5g} m³/(s·Pa)"),
        ]
        if self.critical_ratio is not None:
            b = self.critical_ratio
            lines.append(f"  b            {b.value:.4f} ± {b.stderr:.2g}")
        else:
            lines.append("  b            not determined (see notes)")
        lines += [
            (f"  τ            {self.tau_s.value * 1e3:.4g} ± {self.tau_s.stderr * 1e3:.2g} ms "
             f"(V = {self.volume_m3:g} m³, θ = {self.theta_k:g} K)"),
            (f"  choked phase {self.choked_from_pa / 1e3:.1f} → {self.choked_to_pa / 1e3:.1f} kPa, "
             f"{self.choked_samples} samples, p_a/p_i ≤ {self.b_assumed:.3g}; vent opened at "
             f"{self.t_open_s:.4f} s from p_is = {self.p_start_pa / 1e3:.1f} kPa"),
            f"  fit          RMS(ln p) {self.rms_log:.2g}, R² {self.r_squared:.7f}",
        ]
        lines += [f"  note: {n}" for n in self.notes]
        return "\n".join(lines)


def _simulate_vent(t: FloatArray, p0: float, tau: float, b: float, p_a: float) -> FloatArray:
    """Isothermal vent dp/dt = −(p/τ) φ(p_a/p; b) from p0, RK4 with 4 substeps per sample."""
    sqrt = math.sqrt

    def f(x: float) -> float:
        if x <= p_a:
            return 0.0
        s = (p_a / x - b) / (1.0 - b)
        # dp/dt = −(p/τ) φ,  φ = 1 (choked) or √(1 − s²)
        return -x / tau if s <= 0.0 else -x / tau * sqrt(max(1.0 - s * s, 0.0))

    out = [0.0] * t.size
    p = out[0] = float(p0)
    times = t.tolist()
    for k in range(1, len(times)):
        h = (times[k] - times[k - 1]) / 4.0
        for _ in range(4):
            k1 = f(p)
            k2 = f(p + 0.5 * h * k1)
            k3 = f(p + 0.5 * h * k2)
            k4 = f(p + h * k3)
            p += h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        out[k] = p
    return np.asarray(out)


def _find_vent(grid: Grid, sigma_p: float) -> tuple[int, int, float]:
    """(opening index, end index, rest pressure before) of the vent with the largest drop."""
    p, dt = grid.p_i_pa, grid.dt_s
    rate = savgol(p, WINDOW, 3, 1, dt)
    finite = np.nan_to_num(rate, nan=0.0)
    if not np.any(finite < 0.0):
        raise CalibrationError(f"{grid.source}: p_i never falls; expected a vent of the container")
    sigma_rate = sigma_p * float(np.linalg.norm(savgol_coefficients(WINDOW, 3, 1))) / dt
    threshold = max(10.0 * sigma_rate, 0.02 * float(-finite.min()))
    best = None
    for a, b in runs(finite < -threshold):
        drop = p[a] - p[b - 1]
        if best is None or drop > best[2]:
            best = (a, b, drop)
    if best is None:
        raise CalibrationError(f"{grid.source}: no vent found (p_i never falls faster than "
                               f"{threshold / 1e3:.3g} kPa/s)")
    a, b, _ = best
    half = WINDOW // 2
    lead = max(a - half - round(0.03 / dt), 0)
    rest = float(np.median(p[lead:max(a - half, lead + 1)]))
    k_open = a
    for k in range(max(a - half - 2, 0), b):
        if p[k] < rest - 5.0 * sigma_p:
            k_open = k
            break
    return k_open, b + half, rest


def _choked_fit(t: FloatArray, p: FloatArray, lo: int, hi: int, sigma_p: float) -> LinearFit:
    """ln p = α − β (t − t_lo) over [lo, hi), weights p²/σ_p² (σ of ln p is σ_p/p)."""
    tt, pp = t[lo:hi], p[lo:hi]
    t0 = float(tt[0])
    a = np.column_stack([np.ones(tt.size), -(tt - t0)])
    w = (pp / sigma_p) ** 2 if sigma_p > 0.0 else np.ones(tt.size)
    return weighted_lstsq(a, np.log(pp), w, max_lag=WINDOW)


def measure_conductance(log: Path, config: Config, *, volume_m3: float | None = None,
                        theta_k: float | None = None, b_given: float | None = None,
                        skip_s: float = 0.002) -> ConductanceResult:
    """C (and b) of the valve that vented the container in ``log``."""
    grid = load_grid(log, config, need_pd=False)
    p, t = grid.p_i_pa, grid.t_s - grid.t_s[0]
    p_a = config.ambient.pressure_pa
    volume = config.device.volume_m3 if volume_m3 is None else volume_m3
    theta = config.ambient.temperature_k if theta_k is None else theta_k
    r_gas = config.gas.gas_constant_j_kg_k
    if not (volume > 0.0 and math.isfinite(volume)):
        raise CalibrationError(f"--volume-m3: expected a container volume > 0 m³, got {volume}")
    if not (theta > 0.0 and math.isfinite(theta)):
        raise CalibrationError(f"--temperature-k: expected an absolute temperature > 0 K, got {theta}")
    if b_given is not None and not 0.0 < b_given < 1.0:
        raise CalibrationError(f"--b: expected a critical pressure ratio in (0, 1), got {b_given}")
    sigma_p = grid.pi_noise_pa
    k_open, k_end, _rest = _find_vent(grid, sigma_p)
    k_end = min(k_end, p.size)
    notes: list[str] = []
    start = k_open + max(1, round(skip_s / grid.dt_s))

    def choked_range(b: float) -> tuple[int, int]:
        limit = p_a / b
        above = np.flatnonzero(p[start:k_end] < limit)
        return start, start + (int(above[0]) if above.size else k_end - start)

    # τ to start from: the first few milliseconds fall at the choked rate for any b
    first = min(start + max(5, round(0.005 / grid.dt_s)), k_end)
    slope0 = np.polyfit(t[start:first], np.log(p[start:first]), 1)[0] if first - start >= 3 else -1.0
    tau0 = -1.0 / slope0 if slope0 < 0.0 else 0.05
    b_est = _fit_b(t, p, start, k_end, p_a, tau0, notes)
    if b_given is not None:
        b_used = b_given
    elif b_est is not None:
        b_used = b_est.value
    else:
        b_used = B_FLOOR
        notes.append(f"choked phase bounded with b = {B_FLOOR:g} (choked for any b ≥ {B_FLOOR:g}); "
                     "give --b when the valve's b is known")
    lo, hi = choked_range(b_used)
    if hi - lo < MIN_CHOKED_SAMPLES or math.log(p[lo] / p[hi - 1]) < 0.05:
        raise CalibrationError(
            f"{grid.source}: no choked phase: the vent starts at p_i = {p[k_open] / 1e3:.1f} kPa "
            f"and stays above p_a/b = {p_a / b_used / 1e3:.1f} kPa (b = {b_used:.3g}) for "
            f"{max(hi - lo, 0)} samples; expected at least {MIN_CHOKED_SAMPLES} samples and a 5 % "
            f"fall there (vent from well above {p_a / b_used / 1e3:.0f} kPa absolute"
            f"{', or give --b' if b_given is None and b_est is None else ''})")
    fit = _choked_fit(t, p, lo, hi, sigma_p)
    beta, se_beta = float(fit.coef[1]), float(fit.stderr[1])
    if not beta > 0.0:
        raise CalibrationError(f"{grid.source}: the choked phase does not decay (β = {beta:.3g} 1/s)")
    tau = 1.0 / beta
    se_tau = se_beta / beta**2
    # C = V/(R ρ0 √(T0 θ) τ)
    c = volume / (r_gas * ISO_RHO0_KG_M3 * math.sqrt(ISO_T0_K * theta) * tau)
    curvature = _slope_change(t, p, lo, hi, sigma_p)
    if curvature is not None:
        notes.append(f"the choked phase is no clean exponential: its log-slope changes by "
                     f"{curvature:+.1%} across it (a quadratic term, > 3 σ); the vent was not "
                     "isothermal and C is biased — fill the container more densely or vent slower")
    notes.append(f"isothermal vent assumed (eq. 27, gas at θ = {theta:g} K throughout): gas that "
                 "cools biases C (the paper's Table 4 errors of 0.15–2.9 %); `rtrate thermal` "
                 "on a vent that ends in a closure shows how far θ fell")
    return ConductanceResult(
        source=grid.source, conductance_m3_s_pa=Estimate(c, c * se_tau / tau),
        critical_ratio=b_est, tau_s=Estimate(tau, se_tau), p_start_pa=float(p[k_open]),
        p_fit_pa=math.exp(float(fit.coef[0])),
        choked_from_pa=float(p[lo]), choked_to_pa=float(p[hi - 1]), choked_samples=hi - lo,
        t_open_s=float(t[k_open]), t_fit_s=(float(t[lo]), float(t[hi - 1])), theta_k=theta,
        volume_m3=volume, rms_log=fit.rms, r_squared=fit.r_squared, inflation=fit.inflation,
        b_assumed=b_used, notes=tuple(notes), t_s=t, p_i_pa=p)


def _slope_change(t: FloatArray, p: FloatArray, lo: int, hi: int, sigma_p: float) -> float | None:
    """Relative change of d ln p/dt across the choked phase when significant (> 3 σ and 1 %)."""
    tt = t[lo:hi] - t[lo]
    span = float(tt[-1])
    w = (p[lo:hi] / sigma_p) ** 2 if sigma_p > 0.0 else np.ones(tt.size)
    # ln p = α − β t + γ t²: the slope goes from −β to −β + 2γT
    quad = weighted_lstsq(np.column_stack([np.ones(tt.size), -tt, tt**2]), np.log(p[lo:hi]), w,
                          max_lag=WINDOW)
    beta, gamma, se_gamma = float(quad.coef[1]), float(quad.coef[2]), float(quad.stderr[2])
    change = -2.0 * gamma * span / beta if beta else 0.0
    if abs(gamma) > 3.0 * se_gamma and abs(change) > 0.01:
        return change
    return None


def _fit_b(t: FloatArray, p: FloatArray, lo: int, end: int, p_a: float, tau0: float,
           notes: list[str]) -> Estimate | None:
    """b from the vent's subsonic part by Gauss–Newton in (p0, τ, b); None when not determined."""
    ratio = p_a / p[lo:end]
    reach = np.flatnonzero(ratio >= 0.95)
    stop = lo + (int(reach[0]) if reach.size else ratio.size)
    if float(p_a / p[stop - 1]) < 0.8:
        notes.append(f"b not determined: the record reaches p_a/p_i = {p_a / p[stop - 1]:.2f} "
                     "only (expected the vent to continue to 0.8 or more)")
        return None
    tt, pp = t[lo:stop], p[lo:stop]
    x = np.array([pp[0], tau0, 0.4])
    for _ in range(30):
        f0 = _simulate_vent(tt, x[0], x[1], x[2], p_a)
        r = pp - f0
        jac = np.empty((tt.size, 3))
        for i, step in enumerate((1.0, 1e-6 * x[1], 1e-5)):
            dx = x.copy()
            dx[i] += step
            jac[:, i] = (_simulate_vent(tt, dx[0], dx[1], dx[2], p_a) - f0) / step
        lin = weighted_lstsq(jac, r)
        x_new = x + lin.coef
        x_new[2] = min(max(x_new[2], 0.01), 0.95)
        x_new[1] = max(x_new[1], 1e-6)
        moved = abs(x_new[2] - x[2])
        x = x_new
        if moved < 1e-7:
            break
    f0 = _simulate_vent(tt, x[0], x[1], x[2], p_a)
    jac = np.empty((tt.size, 3))
    for i, step in enumerate((1.0, 1e-6 * x[1], 1e-5)):
        dx = x.copy()
        dx[i] += step
        jac[:, i] = (_simulate_vent(tt, dx[0], dx[1], dx[2], p_a) - f0) / step
    stats = weighted_lstsq(jac, pp - f0, max_lag=WINDOW)
    b = Estimate(float(x[2]), float(stats.stderr[2]))
    if not (0.01 < b.value < 0.95 and b.stderr < 0.1 * b.value) or stats.condition > 1e6:
        notes.append(f"b not determined: fit gives {b.value:.3f} ± {b.stderr:.2g} (condition "
                     f"{stats.condition:.2g}); expected a relative standard error below 10 %")
        return None
    return b
