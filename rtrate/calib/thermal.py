"""``rtrate thermal``: gas temperature at valve closures and the container's h_i·S_i.

Paper eq. 26: after the valve closes, the container's mass m and volume V are fixed, so
p = m R θ/V follows the gas temperature while it returns to ambient::

    m c_v dθ/dt = h_i S_i (θ_a − θ)  ⇒  p_i(t) = p_∞ + A e^{−(t − t_c)/τ},  τ = m c_v/(h_i S_i)
    θ_i1 = θ_i2 · p_i1/p_i2 = θ_a (p_∞ + A)/p_∞                              (26)
    h_i S_i = m c_v/τ,  m = p_∞ V/(R θ_a)

(p_i1 at the closure, p_i2 = p_∞ after the recovery). This needs the container isolated
at the closure: its own valve shut and the tube's far end closed (the laboratory rig), not
a tube still open to a brake chamber.

Closures are found in the centred Savitzky–Golay derivative r(t) of p_i: a valve event
is an abrupt change Δ(t) = r(t + g) − r(t − g) (g just beyond the filter's half width, so
r(t ± g) lie outside the ramp a step in dp_i/dt leaves), a local peak of |Δ| above 10 σ
that is at least half the larger of the two rates — a thermal relaxation changes r far
more slowly. A closure is an event after which |r| is smaller than before (flow stopped;
the relaxation that follows has the opposite sign). t_c is where r crosses the mean of
its levels before and after. The exponential is fitted to the raw p_i from t_c + skip to
the next event (variable projection: linear in p_∞, A; a 1-D search in log τ), standard
errors from the Jacobian, the residuals and their autocorrelation. The closure instant
itself is refined as the meeting point of a quadratic through the last 6 ms of raw p_i
before t_c and the recovery's backward extrapolation (p is continuous there), and p_i1 is
the recovery curve's value at that instant.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rtrate.calib.fit import Estimate, to_jsonable
from rtrate.calib.logdata import load_grid
from rtrate.calib.signal import FloatArray, savgol, savgol_coefficients, weighted_lstsq
from rtrate.config.model import Config
from rtrate.errors import CalibrationError

WINDOW = 11
MIN_RELAX_S = 0.05
PRE_FIT_S = 0.006  # the quadratic before a closure spans this long
MAX_TAU_REL = 0.3  # τ with a larger relative standard error does not count for h_i·S_i


@dataclass(frozen=True, slots=True)
class Closure:
    """One valve closure and the recovery after it (SI; times from the record's start)."""

    t_close_s: float
    t_end_s: float  # end of the recovery segment used
    kind: str  # "after inflow" or "after outflow"
    p_close_pa: Estimate  # p_i1 = p_∞ + A
    p_final_pa: Estimate  # p_i2 = p_∞
    theta_close_k: Estimate  # θ_i1 by eq. 26
    tau_s: Estimate
    heat_transfer_w_k: Estimate | None  # None when τ is not determined
    recovery_taus: float  # segment length / τ
    rms_pa: float

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready."""
        return {"t_close_s": self.t_close_s, "t_end_s": self.t_end_s, "kind": self.kind,
                "p_close_pa": self.p_close_pa.to_dict(), "p_final_pa": self.p_final_pa.to_dict(),
                "theta_close_k": self.theta_close_k.to_dict(), "tau_s": self.tau_s.to_dict(),
                "heat_transfer_w_k": self.heat_transfer_w_k.to_dict() if self.heat_transfer_w_k else None,
                "recovery_time_constants": self.recovery_taus, "rms_pa": self.rms_pa}


@dataclass(frozen=True, slots=True)
class ThermalResult:
    """The closures of a record and the combined h_i·S_i."""

    source: str
    closures: tuple[Closure, ...]
    heat_transfer_w_k: Estimate | None
    birge_ratio: float  # √(χ²/(n − 1)) of the closures' h_i·S_i about their mean
    theta_a_k: float
    volume_m3: float
    notes: tuple[str, ...]
    t_s: FloatArray  # for the plot
    p_i_pa: FloatArray

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready."""
        return to_jsonable({
            "source": self.source, "theta_a_k": self.theta_a_k, "volume_m3": self.volume_m3,
            "heat_transfer_w_k": self.heat_transfer_w_k.to_dict() if self.heat_transfer_w_k else None,
            "birge_ratio": self.birge_ratio,
            "closures": [c.to_dict() for c in self.closures], "notes": list(self.notes)})

    def format(self) -> str:
        """Multi-line human summary."""
        lines = [f"valve closures in {self.source} (θ_a = {self.theta_a_k:g} K, V = {self.volume_m3:g} m³)",
                 "  t_close/s  kind           p_i1/kPa  p_i2/kPa  θ_i1/K          τ/ms          h_i·S_i/(W/K)"]
        for c in self.closures:
            hs = (f"{c.heat_transfer_w_k.value:.4g} ± {c.heat_transfer_w_k.stderr:.2g}"
                  if c.heat_transfer_w_k else "—")
            lines.append(
                f"  {c.t_close_s:9.4f}  {c.kind:<13}  {c.p_close_pa.value / 1e3:8.2f}  "
                f"{c.p_final_pa.value / 1e3:8.2f}  {c.theta_close_k.value:6.2f} ± {c.theta_close_k.stderr:<5.2g}  "
                f"{c.tau_s.value * 1e3:6.1f} ± {c.tau_s.stderr * 1e3:<5.2g}  {hs}")
        if self.heat_transfer_w_k is not None:
            h = self.heat_transfer_w_k
            lines.append(f"  h_i·S_i      {h.value:.4g} ± {h.stderr:.2g} W/K ({h.rel:.1%}) from "
                         f"{sum(c.heat_transfer_w_k is not None for c in self.closures)} closures "
                         f"(Birge ratio {self.birge_ratio:.2g})")
        lines += [f"  note: {n}" for n in self.notes]
        return "\n".join(lines)


def _fit_relaxation(t: FloatArray, p: FloatArray, sigma_p: float
                    ) -> tuple[FloatArray, FloatArray, float, bool]:
    """p = p_∞ + A e^{−t/τ} (t from the closure): (p_∞, A, τ), covariance, RMS, τ at a search bound?"""
    span = float(t[-1] - t[0])
    dt = float(t[1] - t[0])

    def solve(tau: float) -> tuple[float, FloatArray]:
        a = np.column_stack([np.ones(t.size), np.exp(-t / tau)])
        coef, *_ = np.linalg.lstsq(a, p, rcond=None)
        r = p - a @ coef
        return float(r @ r), coef

    lo, hi = math.log(2.0 * dt), math.log(20.0 * span)
    grid = np.linspace(lo, hi, 80)
    costs = [solve(math.exp(g))[0] for g in grid]
    j = int(np.argmin(costs))
    a_, b_ = grid[max(j - 1, 0)], grid[min(j + 1, grid.size - 1)]
    golden = (math.sqrt(5.0) - 1.0) / 2.0
    for _ in range(60):
        c_ = b_ - golden * (b_ - a_)
        d_ = a_ + golden * (b_ - a_)
        if solve(math.exp(c_))[0] < solve(math.exp(d_))[0]:
            b_ = d_
        else:
            a_ = c_
    tau = math.exp(0.5 * (a_ + b_))
    cost, (p_inf, amp) = solve(tau)
    e = np.exp(-t / tau)
    # ∂p/∂(p_∞, A, τ) = (1, e, A t e/τ²)
    jac = np.column_stack([np.ones(t.size), e, amp * t * e / tau**2])
    r = p - (p_inf + amp * e)
    stats = weighted_lstsq(jac, r, max_lag=WINDOW)
    at_bound = j in (0, grid.size - 1)
    return np.array([p_inf, amp, tau]), stats.cov, math.sqrt(cost / t.size), at_bound


def _closure_instant(t: FloatArray, p: FloatArray, t_c: float, p_inf: float, amp: float,
                     tau: float, dt: float) -> float:
    """Where the pressure before the closure (a local quadratic) meets the recovery's extrapolation.

    p is continuous at the closure, so the two curves meet there; the fast flow curve pins
    the instant far better than the smoothed rate's level crossing does.
    """
    pre = (t >= t_c - PRE_FIT_S) & (t <= t_c - 0.5 * dt)
    if np.count_nonzero(pre) < 4:
        return t_c
    coef = np.polyfit(t[pre] - t_c, p[pre], 2)

    def gap(x: float) -> float:
        return float(np.polyval(coef, x)) - (p_inf + amp * math.exp(-x / tau))

    lo, hi = -PRE_FIT_S / 2.0, PRE_FIT_S / 2.0
    g_lo, g_hi = gap(lo), gap(hi)
    if g_lo * g_hi > 0.0:
        return t_c
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        g_mid = gap(mid)
        if g_lo * g_mid <= 0.0:
            hi = mid
        else:
            lo, g_lo = mid, g_mid
    return t_c + 0.5 * (lo + hi)


def find_closures(t: FloatArray, p: FloatArray, dt: float, sigma_p: float) -> list[tuple[int, float, int]]:
    """Valve closures as (event index, t_c, index of the next event or the end)."""
    m = WINDOW // 2
    g = m + 1
    rate = savgol(p, WINDOW, 3, 1, dt)
    sigma_rate = sigma_p * float(np.linalg.norm(savgol_coefficients(WINDOW, 3, 1))) / dt
    n = p.size
    delta = np.full(n, np.nan)
    delta[g:n - g] = rate[2 * g:] - rate[:n - 2 * g]
    mag = np.nan_to_num(np.abs(delta), nan=0.0)
    threshold = 10.0 * math.sqrt(2.0) * sigma_rate
    events: list[int] = []
    reach = 2 * g
    for k in (int(i) for i in np.flatnonzero(mag > threshold)):
        lo, hi = max(k - reach, 0), min(k + reach + 1, n)
        if mag[k] < mag[lo:hi].max():
            continue
        before, after = rate[k - g], rate[k + g]
        if not (math.isfinite(before) and math.isfinite(after)):
            continue
        if mag[k] < 0.5 * max(abs(before), abs(after)):
            continue  # gradual: a relaxation, not a valve
        if events and k - events[-1] <= reach:
            continue
        events.append(k)
    out: list[tuple[int, float, int]] = []
    for i, k in enumerate(events):
        before, after = float(rate[k - g]), float(rate[k + g])
        if not (abs(after) < abs(before) and abs(before) > 10.0 * sigma_rate):
            continue  # an opening, or a change between two flows
        level = 0.5 * (before + after)
        seg = rate[k - g:k + g + 1] - level
        idx = np.flatnonzero(np.sign(seg[:-1]) != np.sign(seg[1:]))
        if idx.size:
            j = int(idx[0])
            frac = seg[j] / (seg[j] - seg[j + 1])
            t_c = float(t[k - g + j] + frac * dt)
        else:
            t_c = float(t[k])
        nxt = events[i + 1] - g - 1 if i + 1 < len(events) else n
        out.append((k, t_c, nxt))
    return out


def measure_thermal(log: Path, config: Config, *, volume_m3: float | None = None,
                    skip_s: float = 0.003) -> ThermalResult:
    """Temperatures at the valve closures in ``log`` and h_i·S_i from their recoveries."""
    grid = load_grid(log, config, need_pd=False)
    t, p, dt = grid.t_s - grid.t_s[0], grid.p_i_pa, grid.dt_s
    theta_a = config.ambient.temperature_k
    volume = config.device.volume_m3 if volume_m3 is None else volume_m3
    r_gas, cv = config.gas.gas_constant_j_kg_k, config.gas.cv_j_kg_k
    if not (volume > 0.0 and math.isfinite(volume)):
        raise CalibrationError(f"--volume-m3: expected a container volume > 0 m³, got {volume}")
    sigma_p = grid.pi_noise_pa
    notes: list[str] = []
    closures: list[Closure] = []
    found = find_closures(t, p, dt, sigma_p)
    skip = max(1, round(skip_s / dt))
    rate = savgol(p, WINDOW, 3, 1, dt)
    for k, t_c, nxt in found:
        i0 = int(np.searchsorted(t, t_c)) + skip
        i1 = nxt
        if (i1 - i0) * dt < MIN_RELAX_S or i1 - i0 < 20:
            notes.append(f"closure at {t_c:.4f} s skipped: only {(i1 - i0) * dt * 1e3:.0f} ms before "
                         f"the next valve event (expected at least {MIN_RELAX_S * 1e3:.0f} ms)")
            continue
        sel = slice(i0, i1)
        valid = grid.valid[sel]
        tt, pp = t[sel][valid] - t_c, p[sel][valid]
        x, cov, rms, at_bound = _fit_relaxation(tt, pp, sigma_p)
        p_inf, amp, tau = (float(v) for v in x)
        se = np.sqrt(np.maximum(np.diag(cov), 0.0))
        t_star = _closure_instant(t, p, t_c, p_inf, amp, tau, dt)
        # p_i1 = p_∞ + A e^{−s/τ} at the closure instant s = t* − t_c
        s_ = t_star - t_c
        e_ = math.exp(-s_ / tau)
        p1 = p_inf + amp * e_
        # θ_i1 = θ_a p_i1/p_∞; gradients of p_i1 and θ_i1 in (p_∞, A, τ)
        g_p1 = np.array([1.0, e_, amp * s_ * e_ / tau**2])
        grad = theta_a * (g_p1 / p_inf - np.array([p1 / p_inf**2, 0.0, 0.0]))
        theta1 = theta_a * p1 / p_inf
        se_theta = math.sqrt(max(float(grad @ cov @ grad), 0.0))
        se_p1 = math.sqrt(max(float(g_p1 @ cov @ g_p1), 0.0))
        t_c = t_star
        span = float(tt[-1])
        tau_est = Estimate(tau, float(se[2]))
        hs = None
        if not at_bound and tau_est.rel <= MAX_TAU_REL:
            # h_i S_i = m c_v/τ, m = p_∞ V/(R θ_a)
            h = p_inf * volume * cv / (r_gas * theta_a * tau)
            hs = Estimate(h, h * math.hypot(tau_est.rel, float(se[0]) / p_inf))
        else:
            notes.append(f"closure at {t_c:.4f} s: τ not determined ({tau * 1e3:.3g} ± "
                         f"{se[2] * 1e3:.2g} ms; the recovery is too small or too short)")
        if hs is not None and span < 3.0 * tau:
            notes.append(f"closure at {t_c:.4f} s: recovery watched for {span / tau:.1f} τ only; "
                         "p_i2 is extrapolated")
        kind = "after inflow" if float(rate[k - WINDOW // 2 - 1]) > 0.0 else "after outflow"
        closures.append(Closure(
            t_close_s=t_c, t_end_s=float(t[i1 - 1]), kind=kind, p_close_pa=Estimate(p1, se_p1),
            p_final_pa=Estimate(p_inf, float(se[0])), theta_close_k=Estimate(theta1, se_theta),
            tau_s=tau_est, heat_transfer_w_k=hs, recovery_taus=span / tau, rms_pa=rms))
    if not closures:
        raise CalibrationError(
            f"{grid.source}: no valve closure found: expected a flow (|dp_i/dt| well above "
            f"the noise) that stops abruptly, followed by at least {MIN_RELAX_S * 1e3:.0f} ms of "
            "pressure recovery with the container isolated")
    combined, birge = _combine([c.heat_transfer_w_k for c in closures if c.heat_transfer_w_k])
    return ThermalResult(grid.source, tuple(closures), combined, birge, theta_a, volume,
                         tuple(notes), t, p)


def _combine(values: list[Estimate]) -> tuple[Estimate | None, float]:
    """Inverse-variance mean; its error scaled by the Birge ratio when the spread exceeds it."""
    if not values:
        return None, math.nan
    v = np.array([e.value for e in values])
    w = 1.0 / np.array([max(e.stderr, 1e-12 * abs(e.value)) for e in values]) ** 2
    mean = float(np.sum(w * v) / np.sum(w))
    se = 1.0 / math.sqrt(float(np.sum(w)))
    birge = math.sqrt(float(np.sum(w * (v - mean) ** 2)) / (v.size - 1)) if v.size > 1 else math.nan
    if math.isfinite(birge) and birge > 1.0:
        se *= birge
    return Estimate(mean, se), birge
