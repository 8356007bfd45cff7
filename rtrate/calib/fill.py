"""K from a fill of the container between two rests: the equilibrium mass balance.

Between two states at rest the container gas is at ambient temperature both times, so
whatever heating and cooling happened in between cancels out of the mass it gained::

    Δm = V Δp_i/(R θ_a) = ∫ G dt = K V/(R θ_a) ∫ u (p_i + u/2) dt
    ⇒ K = Δp_i / ∫ u (p_i + u/2) dt            (the paper's flow law: ∫ u p_i dt)

with u = p_d − zero offset. It needs neither h_i·S_i nor a thermal model, only that the
gas entering the tube is at ambient temperature — true for a fill from a supply through
a rigid, well heat-exchanged volume (the calibration rig), not for a brake chamber whose
gas heats on compression (with the ε-NTU tube the inflow's viscosity then follows the
unknown chamber temperature). Uncertainty: the rest means' standard errors in Δp_i, and
the zero offset's standard error times ∫ (p_i + u) dt in the integral.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rtrate.calib.fit import Estimate, Prepared
from rtrate.errors import CalibrationError

MIN_FILL_PA = 1000.0
ONE_WAY = 0.8  # the net flow integral must be at least this share of the gross


@dataclass(frozen=True, slots=True)
class MassBalance:
    """The fill's mass balance: K and what it came from (SI)."""

    k: Estimate  # 1/(Pa·s)
    delta_p_pa: Estimate
    integral_pa2_s: Estimate  # ∫ u (p_i + u/2) dt
    t_from_s: float  # end of the first rest window, s from the record's start
    t_to_s: float  # start of the last rest window

    def to_dict(self) -> dict[str, object]:
        """JSON-ready."""
        return {"k_per_pa_s": self.k.to_dict(), "delta_p_i_pa": self.delta_p_pa.to_dict(),
                "flow_integral_pa2_s": self.integral_pa2_s.to_dict(),
                "t_from_s": self.t_from_s, "t_to_s": self.t_to_s}


def mass_balance(prep: Prepared) -> MassBalance:
    """K from the first and last rest windows of the record; CalibrationError without a fill between."""
    grid = prep.grid
    rests = prep.rests
    if len(rests) < 2:
        found = ", ".join(f"{w.t_start_s - grid.t_s[0]:.3f}–{w.t_stop_s - grid.t_s[0]:.3f} s"
                          for w in rests) or "none"
        raise CalibrationError(
            f"{grid.source}: the fill method needs the record to start and end at rest "
            f"(p_i and p_d steady); rest windows found: {found}. Expected rest before the fill "
            "and a hold long enough for the container gas to return to ambient temperature")
    a, b = rests[0], rests[-1]
    delta = b.p_i_pa - a.p_i_pa
    sigma_delta = math.hypot(a.p_i_stderr_pa, b.p_i_stderr_pa)
    if not abs(delta) >= max(MIN_FILL_PA, 20.0 * sigma_delta):
        raise CalibrationError(
            f"{grid.source}: no net fill between the rests at {a.t_mid_s - grid.t_s[0]:.3f} s and "
            f"{b.t_mid_s - grid.t_s[0]:.3f} s: Δp_i = {delta:.4g} Pa; expected at least "
            f"{max(MIN_FILL_PA, 20.0 * sigma_delta):.4g} Pa (the fill method needs a one-way fill)")
    # the flow happens between the rests: integrate from the end of the first to the start
    # of the last (at rest u is the offset's noise, which would only add error)
    sel = slice(a.stop - 1, b.start + 1)
    t = grid.t_s[sel]
    u = prep.u[sel]
    p = prep.p_i[sel]
    driver = prep.setup.flow_driver(p, u)
    integral = float(np.trapezoid(driver, t))
    # the zero offset's error δb shifts ∫ u (p_i + u/2) by −δb ∫ (p_i + u) dt
    sigma_b = math.sqrt(0.5 * (a.p_d_stderr_pa**2 + b.p_d_stderr_pa**2))
    sigma_int = sigma_b * abs(float(np.trapezoid(p + u, t)))
    gross = float(np.trapezoid(np.abs(driver), t))
    if not abs(integral) >= ONE_WAY * gross:
        raise CalibrationError(
            f"{grid.source}: the flow between the rests at {a.t_stop_s - grid.t_s[0]:.3f} s and "
            f"{b.t_start_s - grid.t_s[0]:.3f} s goes both ways (net {abs(integral):.3g} of "
            f"{gross:.3g} Pa²·s); expected a one-way fill for the fill method — use the "
            "dynamic method for an application and release")
    k = delta / integral
    rel = math.hypot(sigma_delta / delta, sigma_int / integral)
    if not k > 0.0:
        raise CalibrationError(
            f"{grid.source}: the mass balance gives K = {k:.4g} 1/(Pa·s) (Δp_i = {delta:.4g} Pa, "
            f"∫ u (p_i + u/2) dt = {integral:.4g} Pa²·s); expected a positive K — is p_d's sign "
            "(p_b − p_i) right?")
    return MassBalance(Estimate(k, abs(k) * rel), Estimate(delta, sigma_delta),
                       Estimate(integral, sigma_int), a.t_stop_s - grid.t_s[0],
                       b.t_start_s - grid.t_s[0])
