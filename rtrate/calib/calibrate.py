"""``rtrate calibrate``: K (equivalently r_s) and h_i·S_i of the device from a recorded run.

Methods (see :mod:`rtrate.calib.fit` and :mod:`rtrate.calib.fill`):

* ``dynamic`` — K and h_i·S_i from the temperature-corrected model fitted to the
  measured container rate (the p_i sensor's, or a chamber-side reference sensor's minus
  dp_d/dt, each averaged over a centred window). With the ε-NTU tube model, inflow windows are left out by default: the
  chamber gas enters the tube at a temperature nobody measures (release and rest phases
  carry the container's own, modelled, temperature).
* ``fill`` — K from the equilibrium mass balance of a fill between two rests (no thermal
  model involved), then h_i·S_i alone from the dynamic fit with that K, inflow included.

K relates to the paper's r_s by K = R θ_a/(r_s V) (eqs. 8, 10) and to an effective
capillary radius by K ∝ r⁴ (the configured n, L, V kept).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from rtrate.calib.fill import MassBalance, mass_balance
from rtrate.calib.fit import (
    Curves,
    Estimate,
    FitOptions,
    check_k,
    dynamic_fit,
    fit_k_and_heat_transfer,
    inflow_excluded,
    prepare,
    to_jsonable,
)
from rtrate.calib.logdata import SampleSeries, load_grid
from rtrate.config.model import Config
from rtrate.errors import CalibrationError


@dataclass(frozen=True, slots=True)
class CalibrationResult:
    """What ``rtrate calibrate`` found (SI); ``curves`` feed the plot and stay out of the JSON."""

    source: str
    method: str
    target: str  # "p_i sensor" or the reference's path
    inflow: str  # "excluded" or "included"
    k: Estimate  # 1/(Pa·s), at θ_a
    heat_transfer: Estimate  # W/K
    heat_transfer_fitted: bool
    k_configured: float
    heat_transfer_configured: float
    flow_resistance: Estimate  # r_s of eq. 8, Pa²·s/kg
    effective_radius_m: Estimate  # tube_radius_m that gives K with the configured n, L, V
    configured_radius_m: float
    rms_pa_s: float
    r_squared: float
    condition: float
    inflation: float
    samples: int
    duration_s: float
    pd_zero: tuple[dict[str, float], ...]
    mass_balance: MassBalance | None
    dynamic_k: Estimate | None  # fill method: the dynamic fit's K, as a cross-check
    reference_lag_s: float | None
    notes: tuple[str, ...]
    curves: Curves

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary (NaN/inf as null)."""
        out: dict[str, Any] = {
            "source": self.source, "method": self.method, "target": self.target,
            "inflow": self.inflow,
            "k_per_pa_s": self.k.to_dict(), "k_configured_per_pa_s": self.k_configured,
            "k_change": self.k.value / self.k_configured - 1.0,
            "heat_transfer_w_k": self.heat_transfer.to_dict(),
            "heat_transfer_fitted": self.heat_transfer_fitted,
            "heat_transfer_configured_w_k": self.heat_transfer_configured,
            "flow_resistance_pa2_s_kg": self.flow_resistance.to_dict(),
            "effective_tube_radius_m": self.effective_radius_m.to_dict(),
            "configured_tube_radius_m": self.configured_radius_m,
            "fit": {"rms_residual_pa_s": self.rms_pa_s, "r_squared": self.r_squared,
                    "condition_number": self.condition, "autocorrelation_factor": self.inflation,
                    "samples": self.samples, "duration_s": self.duration_s},
            "pd_zero_offsets": list(self.pd_zero),
            "mass_balance": self.mass_balance.to_dict() if self.mass_balance else None,
            "dynamic_k_per_pa_s": self.dynamic_k.to_dict() if self.dynamic_k else None,
            "reference_lag_s": self.reference_lag_s,
            "notes": list(self.notes),
        }
        return to_jsonable(out)

    def format(self) -> str:
        """Multi-line human summary."""
        k, h = self.k, self.heat_transfer
        lines = [
            (f"calibration of {self.source} ({self.method} method, target: {self.target}, "
             f"inflow {self.inflow})"),
            (f"  K            {k.value:.6g} ± {k.stderr:.2g} 1/(Pa·s) ({k.rel:.2%}); configured "
             f"{self.k_configured:.6g} ({self.k.value / self.k_configured - 1.0:+.2%})"),
            f"  r_s          {self.flow_resistance.value:.6g} ± {self.flow_resistance.stderr:.2g} Pa²·s/kg (eq. 8)",
            (f"  tube radius  {self.effective_radius_m.value * 1e3:.5f} ± "
             f"{self.effective_radius_m.stderr * 1e3:.2g} mm effective (configured "
             f"{self.configured_radius_m * 1e3:.5g} mm)"),
        ]
        if self.heat_transfer_fitted:
            lines.append(f"  h_i·S_i      {h.value:.4g} ± {h.stderr:.2g} W/K ({h.rel:.1%}); configured "
                         f"{self.heat_transfer_configured:.4g}")
        else:
            lines.append(f"  h_i·S_i      {h.value:.4g} W/K held (not fitted)")
        if self.mass_balance is not None:
            mb = self.mass_balance
            lines.append(f"  mass balance Δp_i = {mb.delta_p_pa.value / 1e3:.3f} kPa, flow integrated "
                         f"{mb.t_from_s:.3f}–{mb.t_to_s:.3f} s between the rests")
        if self.dynamic_k is not None:
            lines.append(f"  dynamic K    {self.dynamic_k.value:.6g} ± {self.dynamic_k.stderr:.2g} "
                         f"({self.dynamic_k.value / k.value - 1.0:+.2%} vs the mass balance)")
        lines.append(f"  fit          RMS {self.rms_pa_s / 1e3:.3g} kPa/s, R² {self.r_squared:.5f}, "
                     f"condition {self.condition:.3g}, {self.samples} samples "
                     f"(autocorrelation factor {self.inflation:.3g})")
        for zero in self.pd_zero:
            lines.append(f"  p_d zero     {zero['p_d_offset_pa']:+.2f} ± {zero['p_d_offset_stderr_pa']:.2f} Pa "
                         f"at rest {zero['t_start_s']:.3f}–{zero['t_stop_s']:.3f} s")
        for note in self.notes:
            lines.append(f"  note: {note}")
        return "\n".join(lines)


def calibrate(log: Path, config: Config, options: FitOptions | None = None,
              reference: SampleSeries | None = None, reference_name: str | None = None
              ) -> CalibrationResult:
    """Fit K and h_i·S_i to the calibration run in ``log``."""
    options = options or FitOptions()
    if options.method not in ("dynamic", "fill"):
        raise CalibrationError(f"method: expected dynamic or fill, got {options.method!r}")
    grid = load_grid(log, config)
    prep = prepare(grid, config, options, reference)
    k0 = config.rate_coefficient_per_pa_s()
    h0 = config.device.heat_transfer_w_k
    notes = list(prep.notes)
    balance = None
    dynamic_k = None
    if options.method == "fill":
        balance = mass_balance(prep)
        check_k(balance.k, options, grid.source)
        excluded = inflow_excluded(prep, options)
        if options.fit_heat_transfer:
            fit = dynamic_fit(prep, balance.k.value, h0, options, fit_k=False,
                              exclude_inflow=excluded)
            if not fit.heat_transfer.rel <= options.max_hs_rel_stderr:
                notes.append(f"h_i·S_i is not identifiable from this run (relative standard error "
                             f"{fit.heat_transfer.rel:.1%} > {options.max_hs_rel_stderr:.0%}); held at "
                             f"the configured {h0:g} W/K")
                fit = dynamic_fit(prep, balance.k.value, h0, options, fit_k=False, fit_h=False,
                                  exclude_inflow=excluded)
        else:
            fit = dynamic_fit(prep, balance.k.value, h0, options, fit_k=False, fit_h=False,
                              exclude_inflow=excluded)
        if fit.heat_transfer_fitted:
            # h_i·S_i was fitted with K held: carry K's uncertainty over, σ_h² += (∂h/∂K σ_K)²
            shifted = dynamic_fit(prep, balance.k.value + balance.k.stderr, h0, options,
                                  fit_k=False, exclude_inflow=excluded)
            dh = shifted.heat_transfer.value - fit.heat_transfer.value
            total = Estimate(fit.heat_transfer.value, math.hypot(fit.heat_transfer.stderr, dh))
            fit = replace(fit, heat_transfer=total)
        try:
            dynamic_k = dynamic_fit(prep, k0, h0, options, exclude_inflow=excluded).k
        except CalibrationError:
            dynamic_k = None
        k = balance.k
    else:
        excluded = inflow_excluded(prep, options)
        fit = fit_k_and_heat_transfer(prep, k0, h0, options)
        k = fit.k
    if fit.note:
        notes.append(fit.note)
    if excluded:
        notes.append("inflow windows left out: the chamber gas enters the ε-NTU tube at an "
                     "unmeasured temperature (use --inflow include for a rig whose supply side "
                     "stays at ambient temperature)")
    r_gas = config.gas.gas_constant_j_kg_k
    theta_a = config.ambient.temperature_k
    volume = config.device.volume_m3
    # K = R θ_a/(r_s V)  ⇒  r_s = R θ_a/(K V)   (eqs. 8, 10)
    r_s = r_gas * theta_a / (k.value * volume)
    r_cfg = config.device.tube.radius_m
    # K ∝ r⁴ at fixed n, L, V: r_eff = r (K/K_cfg)^(1/4)
    r_eff = r_cfg * (k.value / k0) ** 0.25
    zero = tuple({**w.to_dict(), "t_start_s": w.t_start_s - grid.t_s[0],
                  "t_stop_s": w.t_stop_s - grid.t_s[0]} for w in prep.zero_from)
    return CalibrationResult(
        source=grid.source, method=options.method,
        target="p_i sensor" if reference is None else (reference_name or "reference"),
        inflow="excluded" if excluded else "included", k=k, heat_transfer=fit.heat_transfer,
        heat_transfer_fitted=fit.heat_transfer_fitted, k_configured=k0, heat_transfer_configured=h0,
        flow_resistance=Estimate(r_s, r_s * k.rel), effective_radius_m=Estimate(r_eff, 0.25 * r_eff * k.rel),
        configured_radius_m=r_cfg, rms_pa_s=fit.rms_pa_s, r_squared=fit.r_squared,
        condition=fit.condition, inflation=fit.inflation, samples=fit.samples,
        duration_s=grid.duration_s, pd_zero=zero, mass_balance=balance, dynamic_k=dynamic_k,
        reference_lag_s=prep.reference_lag_s, notes=tuple(notes), curves=fit.curves,
    )

