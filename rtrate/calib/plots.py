"""Figures of the calibration tools (matplotlib from the ``plot`` extra, imported lazily)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from rtrate.analysis.plotting import require_matplotlib

if TYPE_CHECKING:
    from rtrate.calib.calibrate import CalibrationResult
    from rtrate.calib.conductance import ConductanceResult
    from rtrate.calib.thermal import ThermalResult


def _save(fig: object, plt: object, out: Path) -> Path:
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()  # type: ignore[attr-defined]
    fig.savefig(out, dpi=110)  # type: ignore[attr-defined]
    plt.close(fig)  # type: ignore[attr-defined]
    return out


def plot_calibration(result: CalibrationResult, out: Path) -> Path:
    """Measured and fitted container rate, the residual and the modelled gas temperature."""
    plt = require_matplotlib()
    c = result.curves
    t = c.t_s - c.t_s[0]
    fig, axes = plt.subplots(3, 1, figsize=(9.0, 8.0), sharex=True,
                             gridspec_kw={"height_ratios": [3, 1.3, 1.3]})
    ax = axes[0]
    ax.plot(t, c.target_pa_s / 1e3, color="0.6", lw=1.0, label=f"measured ({result.target})")
    ax.plot(t, c.isothermal_pa_s / 1e3, color="tab:blue", lw=0.8, ls="--", label="isothermal K p_i p_d (eq. 10)")
    ax.plot(t, c.model_pa_s / 1e3, color="tab:red", lw=1.0, label="fitted model (eqs. 31, 34)")
    ax.set_ylabel("dp_i/dt / kPa/s")
    ax.set_title(f"K = {result.k.value:.5g} 1/(Pa·s) ± {result.k.rel:.2%}, h_i·S_i = "
                 f"{result.heat_transfer.value:.3g} W/K ({result.method}, inflow {result.inflow})")
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(alpha=0.3)
    ax = axes[1]
    resid = np.where(c.used, c.target_pa_s - c.model_pa_s, np.nan)
    ax.plot(t, resid / 1e3, color="tab:red", lw=0.7, label="residual (fitted samples)")
    ax.set_ylabel("residual / kPa/s")
    ax.grid(alpha=0.3)
    ax = axes[2]
    ax.plot(t, c.theta_k - 273.15, color="k", lw=1.0)
    ax.set_ylabel("model θ_i / °C")
    ax.set_xlabel("time / s")
    ax.grid(alpha=0.3)
    return _save(fig, plt, out)


def plot_conductance(result: ConductanceResult, out: Path) -> Path:
    """The vent on a log scale with the choked-phase exponential."""
    plt = require_matplotlib()
    fig, axes = plt.subplots(2, 1, figsize=(8.0, 6.5), sharex=True,
                             gridspec_kw={"height_ratios": [3, 1.2]})
    t, p = result.t_s, result.p_i_pa
    lo, hi = result.t_fit_s
    tau = result.tau_s.value
    sel = (t >= lo) & (t <= hi)
    # p = p_s e^{−(t − t_s)/τ} through the fitted start
    p_fit = result.p_fit_pa * np.exp(-(t - lo) / tau)
    show = (t >= result.t_open_s - 0.02) & (t <= hi + 3.0 * tau)
    line = show & (t >= result.t_open_s) & (t <= hi + tau)
    ax = axes[0]
    ax.semilogy(t[show], p[show] / 1e3, color="0.5", lw=1.0, label="p_i")
    ax.semilogy(t[line], p_fit[line] / 1e3, color="tab:red", lw=0.9, ls="--", label="choked-phase exponential")
    ax.axvspan(lo, hi, color="tab:red", alpha=0.08, label="choked phase")
    c = result.conductance_dm3_s_bar
    ax.set_title(f"C = {c.value:.4g} ± {c.stderr:.2g} dm³/(s·bar), τ = {tau * 1e3:.3g} ms")
    ax.set_ylabel("p_i / kPa")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, which="both")
    ax = axes[1]
    ax.plot(t[sel], (p[sel] - p_fit[sel]), color="tab:red", lw=0.8)
    ax.set_ylabel("residual / Pa")
    ax.set_xlabel("time / s")
    ax.grid(alpha=0.3)
    return _save(fig, plt, out)


def plot_thermal(result: ThermalResult, out: Path) -> Path:
    """p_i with each closure's recovery fit, and the temperatures at the closures."""
    plt = require_matplotlib()
    fig, axes = plt.subplots(2, 1, figsize=(9.0, 7.0), gridspec_kw={"height_ratios": [2.2, 1.2]})
    ax = axes[0]
    ax.plot(result.t_s, result.p_i_pa / 1e3, color="0.5", lw=1.0, label="p_i")
    for i, c in enumerate(result.closures):
        tt = np.linspace(c.t_close_s, c.t_end_s, 200)
        amp = c.p_close_pa.value - c.p_final_pa.value
        pp = c.p_final_pa.value + amp * np.exp(-(tt - c.t_close_s) / c.tau_s.value)
        ax.plot(tt, pp / 1e3, color="tab:red", lw=0.9, ls="--", label="recovery fit" if i == 0 else None)
        ax.plot([c.t_close_s], [c.p_close_pa.value / 1e3], "o", color="tab:red", ms=4)
    ax.set_ylabel("p_i / kPa")
    ax.set_xlabel("time / s")
    title = "valve closures (eq. 26)"
    if result.heat_transfer_w_k is not None:
        title += f": h_i·S_i = {result.heat_transfer_w_k.value:.3g} W/K"
    ax.set_title(title)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    ax = axes[1]
    th = [c.theta_close_k.value - 273.15 for c in result.closures]
    err = [c.theta_close_k.stderr for c in result.closures]
    ax.errorbar([c.p_close_pa.value / 1e3 for c in result.closures], th, yerr=err, fmt="o",
                color="tab:red")
    ax.axhline(result.theta_a_k - 273.15, color="k", lw=0.8, ls=":")
    ax.set_xlabel("p_i at closure / kPa")
    ax.set_ylabel("θ_i1 / °C")
    ax.grid(alpha=0.3)
    return _save(fig, plt, out)
