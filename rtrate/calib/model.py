"""The temperature-corrected container model, run along recorded p_i and p_d (SI).

Unknowns: K (1/(Pa·s)) and h_i·S_i (W/K). With c = K V/(R θ_a) the tube's mass flow is
(MEASUREMENT.md, compressible laminar flow at the wall temperature θ_a)::

    G_a = c u (p_i + u/2)        (u = p_d − offset; the paper's form: G_a = c u p_i)

Inflow enters at θ_a (the tube walls hold the gas there: inflow upstream temperature is
not observed, so the model takes it as ambient). Outflow leaves at the container's θ;
with ``tube_gas_temperature: ntu`` its viscosity and density follow the ε-NTU mean
temperature θ_m as in the Kalman estimator: N = h_t/(|G_a| c_p),
θ_m = θ_a + (θ − θ_a)(1 − e^−N)/N, G = ψ G_a with ψ = μ(θ_a) θ_a/(μ(θ_m) θ_m).

Container (eqs. 28, 31, 34; outflow form for G < 0), a = R/(c_v V)::

    B       = G (c_p θ_in − c_v θ) + h (θ_a − θ)
    dθ/dt   = a θ B / p_i                                    (34)
    dp_i/dt = a [c_p θ_in G + h (θ_a − θ)]                   (31 with 34)

dθ/dt has the form θ (A − B' θ) with A, B' ≥ 0 for frozen p_i and G: inflow
A = a (c_p θ_a G + h θ_a)/p_i, B' = a (c_v G + h)/p_i; outflow A = a h θ_a/p_i,
B' = a (h − R G)/p_i. Each grid step solves that logistic equation exactly with p_i and
u at the step's midpoint (G from a half-step predictor): unconditionally stable, second
order, so a large trial h_i·S_i during the fit cannot blow the integration up.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rtrate.calib.signal import FloatArray
from rtrate.config.model import Config
from rtrate.physics import viscosity_pa_s

_N_LARGE = 50.0  # above this NTU the tube gas is at the wall temperature


@dataclass(frozen=True, slots=True)
class ContainerSetup:
    """Known constants of the container model (SI)."""

    volume_m3: float
    theta_a_k: float
    gas_constant_j_kg_k: float
    cv_j_kg_k: float
    compressible: bool  # G_a = c u (p_i + u/2) rather than the paper's c u p_i
    ntu: bool  # outflow gas viscosity/density at the ε-NTU mean temperature
    tube_conductance_w_k: float  # h_t = n Nu k π L
    mu_a_pa_s: float
    sutherland_c_k: float

    @classmethod
    def from_config(cls, config: Config, *, compressible: bool | None = None,
                    ntu: bool | None = None) -> ContainerSetup:
        """The model constants of ``config`` (flow law and tube gas as the Kalman estimator's)."""
        kc = config.estimator.kalman
        tube = config.device.tube
        nusselt = float(getattr(kc, "tube_nusselt", 3.66))
        conductivity = float(getattr(kc, "tube_gas_conductivity_w_m_k", 0.0257))
        theta_a = config.ambient.temperature_k
        return cls(
            volume_m3=config.device.volume_m3,
            theta_a_k=theta_a,
            gas_constant_j_kg_k=config.gas.gas_constant_j_kg_k,
            cv_j_kg_k=config.gas.cv_j_kg_k,
            compressible=bool(getattr(kc, "compressible_flow", True)) if compressible is None else compressible,
            ntu=(getattr(kc, "tube_gas_temperature", "ntu") == "ntu") if ntu is None else ntu,
            tube_conductance_w_k=tube.channels * nusselt * conductivity * math.pi * tube.length_m,
            mu_a_pa_s=viscosity_pa_s(theta_a, config.gas),
            sutherland_c_k=config.gas.sutherland_c_k,
        )

    def flow_driver(self, p_i: FloatArray, u: FloatArray) -> FloatArray:
        """u (p_i + u/2) (compressible) or u p_i, Pa²: G_a = K V/(R θ_a) · driver."""
        return u * (p_i + 0.5 * u) if self.compressible else u * p_i


@dataclass(frozen=True, slots=True)
class ModelRun:
    """The model along the record: predicted dp_i/dt (Pa/s), θ (K) and G (kg/s) per grid point."""

    rate_pa_s: FloatArray
    theta_k: FloatArray
    mass_flow_kg_s: FloatArray


def run_model(setup: ContainerSetup, k_per_pa_s: float, hs_w_k: float, p_i: FloatArray,
              u: FloatArray, dt_s: float, theta0_k: float | None = None) -> ModelRun:
    """Integrate θ along p_i, u from θ0 (θ_a: the run starts at rest) and predict dp_i/dt."""
    r_gas, cv = setup.gas_constant_j_kg_k, setup.cv_j_kg_k
    cp = r_gas + cv
    th_a = setup.theta_a_k
    a = r_gas / (cv * setup.volume_m3)
    c = k_per_pa_s * setup.volume_m3 / (r_gas * th_a)  # kg/(s·Pa²)
    h = hs_w_k
    ntu, h_t, suth = setup.ntu, setup.tube_conductance_w_k, setup.sutherland_c_k
    comp = setup.compressible
    exp, expm1 = math.exp, math.expm1

    def flow(p: float, uu: float, th: float) -> tuple[float, float]:
        """(G, θ_in) for container pressure p, differential uu and container temperature th."""
        g_a = c * uu * (p + 0.5 * uu) if comp else c * uu * p
        if g_a >= 0.0:
            return g_a, th_a
        if ntu and th != th_a:
            n = h_t / (-g_a * cp)
            q = 1.0 / n if n > _N_LARGE else -expm1(-n) / n
            th_m = th_a + (th - th_a) * q
            # ψ = μ(θ_a) θ_a/(μ(θ_m) θ_m), Sutherland: μ ∝ θ^1.5/(θ + S)
            mu_ratio = (th_m / th_a) ** 1.5 * (th_a + suth) / (th_m + suth)
            return g_a * th_a / (mu_ratio * th_m), th
        return g_a, th

    def step(th: float, p: float, g: float, tau: float) -> float:
        """Exact solution of dθ/dt = θ (A − B θ) over ``tau`` with frozen p, G."""
        if g >= 0.0:
            aa = a * (g * cp * th_a + h * th_a) / p
            bb = a * (g * cv + h) / p
        else:
            aa = a * h * th_a / p
            bb = a * (h - g * r_gas) / p
        # θ(τ) = θ0 e^{Aτ} / (1 + θ0 B (e^{Aτ} − 1)/A)
        growth = expm1(aa * tau) / aa if aa > 0.0 else tau
        return th * exp(aa * tau) / (1.0 + th * bb * growth)

    ps = p_i.tolist()
    us = u.tolist()
    n_pts = len(ps)
    theta = [0.0] * n_pts
    rate = [0.0] * n_pts
    mass = [0.0] * n_pts
    th = th_a if theta0_k is None else theta0_k
    half = 0.5 * dt_s
    for k in range(n_pts):
        p = ps[k]
        g, th_in = flow(p, us[k], th)
        theta[k] = th
        mass[k] = g
        # dp_i/dt = a [c_p θ_in G + h (θ_a − θ)]
        rate[k] = a * (cp * th_in * g + h * (th_a - th))
        if k + 1 < n_pts:
            pm = 0.5 * (p + ps[k + 1])
            um = 0.5 * (us[k] + us[k + 1])
            g_half = flow(pm, um, th)[0]
            th_half = step(th, pm, g_half, half)
            th = step(th, pm, flow(pm, um, th_half)[0], dt_s)
    return ModelRun(np.asarray(rate), np.asarray(theta), np.asarray(mass))
