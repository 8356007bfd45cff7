"""Process model of the Kalman estimator: the container's mass and energy balance.

State x (shape (5,)), SI units::

    x[0] p_i   container pressure, Pa (absolute)
    x[1] θ     container gas temperature, K
    x[2] ln h  logarithm of the heat transfer coefficient h = h_i·S_i (W/K); logarithmic so
               that h stays positive and may move by factors (h·S → ∞: isothermal)
    x[3] θ_s   reading of the (slow, lagging) TI_SENSOR, K
    x[4] θ_b   brake chamber gas temperature, K (only seen through the inflow)

Input u = p_d − b (offset-corrected differential pressure, Pa), sampled at 1 kHz.

Flow through the capillaries (MEASUREMENT.md, compressible laminar flow; eq. 9)::

    G_a = c u (p_i + u/2),  c = π n r⁴/(8 μ(θ_a) L R θ_a)       at ambient temperature
    G   = ψ G_a,  ψ = μ(θ_a) θ_a/(μ(θ_m) θ_m)                    μ by Sutherland's law

The gas enters the tube at the upstream temperature θ_up (θ_b for inflow, θ for outflow)
and exchanges heat with the walls at θ_a over the tube (ε-NTU, laminar Nusselt number):

    N   = h_t/(|G_a| c_p),  h_t = n Nu k π L (W/K)
    θ_x = θ_a + (θ_up − θ_a) e^(−N)               at the exit
    θ_m = θ_a + (θ_up − θ_a) (1 − e^(−N))/N       length mean (sets μ and the density)

With ``tube_gas_temperature: ambient`` ψ = 1 and θ_x = θ_a (the paper's assumption).
Container (eqs. 28, 31–34, outflow generalised)::

    θ_in    = θ_x for inflow (G ≥ 0), θ for outflow
    B       = G (c_p θ_in − c_v θ) + h (θ_a − θ)                  W
    dθ/dt   = R θ/(c_v p_i V) · B                                (34)
    dp_i/dt = G R θ/V + (p_i/θ) dθ/dt = R/(c_v V) [c_p θ_in G + h (θ_a − θ)]   (31)
    d ln h/dt = w_h                                              random walk
    dθ_s/dt = (θ − θ_s)/τ_s                                      sensor lag
    dθ_b/dt = (θ_a − θ_b)/τ_b + w_b                              chamber gas, loosely
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from rtrate.physics import Gas, Tube, viscosity_pa_s

N_STATE = 5
I_P, I_THETA, I_H, I_SENSOR, I_CHAMBER = 0, 1, 2, 3, 4
_N_LARGE = 50.0  # above this NTU the tube gas is at the wall temperature


class Linearisation(NamedTuple):
    """f and its partial derivatives at one (x, u) (SI units; f_p = dp_i/dt, f_θ = dθ/dt).

    The order is the one the EKF step unpacks positionally; ∂/∂θ_s is zero throughout.
    """

    rate_pa_s: float  # f_p = dp_i/dt
    fp_p: float  # ∂f_p/∂p_i, 1/s
    fp_theta: float  # ∂f_p/∂θ, Pa/(s·K)
    fp_ln_h: float  # ∂f_p/∂ln h, Pa/s
    fp_theta_b: float  # ∂f_p/∂θ_b, Pa/(s·K)
    ft_p: float  # ∂f_θ/∂p_i, K/(s·Pa)
    ft_theta: float  # ∂f_θ/∂θ, 1/s
    ft_ln_h: float  # ∂f_θ/∂ln h, K/s
    ft_theta_b: float  # ∂f_θ/∂θ_b, 1/s
    fp_u: float  # β = ∂f_p/∂u, 1/s (the container's inverse time constant)
    ft_u: float  # ∂f_θ/∂u, K/(s·Pa)
    dtheta_k_s: float  # f_θ = dθ/dt
    mass_flow_kg_s: float  # G


_new_linearisation = tuple.__new__  # from a tuple: 0.33 µs, Linearisation(13 args) 0.50 µs (timeit)


class ContainerModel:
    """f(x, u), its Jacobians and the flow law for the state above (plain floats)."""

    __slots__ = (
        "a",
        "c_flow",
        "chamber_lag_s",
        "compressible",
        "cp",
        "cv",
        "gas",
        "mu_a_pa_s",
        "ntu",
        "r_gas",
        "sensor_lag_s",
        "sutherland_c_k",
        "theta_a_k",
        "tube",
        "tube_conductance_w_k",
        "volume_m3",
    )

    def __init__(
        self,
        gas: Gas,
        tube: Tube,
        volume_m3: float,
        theta_a_k: float,
        *,
        sensor_lag_s: float = 2.0,
        chamber_lag_s: float = 2.0,
        compressible: bool = True,
        tube_gas_temperature: str = "ntu",
        tube_nusselt: float = 3.66,
        gas_conductivity_w_m_k: float = 0.0257,
    ) -> None:
        self.gas = gas
        self.tube = tube
        self.volume_m3 = volume_m3
        self.theta_a_k = theta_a_k
        self.sensor_lag_s = max(sensor_lag_s, 1e-6)
        self.chamber_lag_s = max(chamber_lag_s, 1e-6)
        self.compressible = compressible
        self.ntu = tube_gas_temperature == "ntu"
        self.r_gas = gas.gas_constant_j_kg_k
        self.cv = gas.cv_j_kg_k
        self.cp = gas.cp_j_kg_k
        self.sutherland_c_k = gas.sutherland_c_k
        # a = R/(c_v V), Pa/J
        self.a = self.r_gas / (self.cv * volume_m3)
        self.mu_a_pa_s = viscosity_pa_s(theta_a_k, gas)
        # c = π n r⁴/(8 μ(θ_a) L R θ_a), kg/(s·Pa²)
        self.c_flow = (
            math.pi * tube.channels * tube.radius_m**4
            / (8.0 * self.mu_a_pa_s * tube.length_m * self.r_gas * theta_a_k)
        )
        # h_t = n Nu k π L, W/K (laminar, constant wall temperature)
        self.tube_conductance_w_k = tube.channels * tube_nusselt * gas_conductivity_w_m_k * math.pi * tube.length_m

    # -- flow ---------------------------------------------------------------------------
    def ambient_flow(self, p: float, u: float) -> float:
        """G_a, the mass flow with the tube gas at θ_a, kg/s (chamber → container positive)."""
        if self.compressible:
            return self.c_flow * u * (p + 0.5 * u)
        return self.c_flow * u * p

    def _tube(self, g_a: float, theta_up: float) -> tuple[float, float, float, float, float, float]:
        """(ψ, θ_x, ∂ψ/∂θ_up, ∂ψ/∂G_a, ∂θ_x/∂θ_up, ∂θ_x/∂G_a) of the ε-NTU tube."""
        theta_a = self.theta_a_k
        dup = theta_up - theta_a
        if not self.ntu or g_a == 0.0:
            return 1.0, theta_a, 0.0, 0.0, 0.0, 0.0
        n = self.tube_conductance_w_k / (abs(g_a) * self.cp)
        if n > _N_LARGE:
            e = 0.0
            q = 1.0 / n
            dq = -1.0 / (n * n)
        elif n < 1e-6:  # a flow far beyond the tube's range: no exchange with the walls
            e = 1.0 - n
            q = 1.0 - 0.5 * n
            dq = -0.5 + n / 3.0
        else:
            e = math.exp(-n)
            q = -math.expm1(-n) / n
            # q'(N) = (e^(−N) (N + 1) − 1)/N²
            dq = (e * (n + 1.0) - 1.0) / (n * n)
        theta_m = theta_a + dup * q
        theta_x = theta_a + dup * e
        # ψ = μ(θ_a) θ_a/(μ(θ_m) θ_m);  d ln ψ/dθ_m = −(2.5/θ_m − 1/(θ_m + S))
        mu_m = self.mu_a_pa_s * (theta_m / theta_a) ** 1.5 * (theta_a + self.sutherland_c_k) / (
            theta_m + self.sutherland_c_k)
        psi = self.mu_a_pa_s * theta_a / (mu_m * theta_m)
        dpsi_dm = -psi * (2.5 / theta_m - 1.0 / (theta_m + self.sutherland_c_k))
        # ∂N/∂G_a = −N/G_a
        dm_dg = -dup * dq * n / g_a
        dx_dg = dup * e * n / g_a
        return psi, theta_x, dpsi_dm * q, dpsi_dm * dm_dg, e, dx_dg

    def flow(self, p: float, u: float, theta: float, theta_b: float) -> tuple[float, float]:
        """(G kg/s, θ_in K): the mass flow into the container and its temperature there."""
        g_a = self.ambient_flow(p, u)
        if g_a >= 0.0:
            psi, theta_x = self._tube(g_a, theta_b)[:2]
            return psi * g_a, theta_x
        psi = self._tube(g_a, theta)[0]
        return psi * g_a, theta

    def mass_flow(self, p: float, u: float, theta: float | None = None, theta_b: float | None = None) -> float:
        """G, kg/s (tube gas at θ_a when the temperatures are not given)."""
        if theta is None or theta_b is None:
            return self.ambient_flow(p, u)
        return self.flow(p, u, theta, theta_b)[0]

    def rate_coefficient(self, theta_k: float) -> float:
        """K of dp_i/dt ≈ K p_i p_d at container temperature θ, 1/(Pa·s)."""
        # K = c R θ / V
        return self.c_flow * self.r_gas * theta_k / self.volume_m3

    def reynolds(self, g_kg_s: float) -> float:
        """Reynolds number per capillary, Re = 2|G|/(n π r μ(θ_a)) (eq. 11)."""
        t = self.tube
        return 2.0 * abs(g_kg_s) / (t.channels * math.pi * t.radius_m * self.mu_a_pa_s)

    # -- dynamics -----------------------------------------------------------------------
    def derivatives(
        self, p: float, theta: float, ln_h: float, theta_s: float, theta_b: float, u: float
    ) -> tuple[float, float, float, float]:
        """(dp_i/dt Pa/s, dθ/dt K/s, dθ_s/dt K/s, dθ_b/dt K/s); d ln h/dt = 0."""
        h = math.exp(ln_h)
        g, theta_in = self.flow(p, u, theta, theta_b)
        heat = h * (self.theta_a_k - theta)
        # dp_i/dt = R/(c_v V) [c_p θ_in G + h (θ_a − θ)]
        dp = self.a * (self.cp * theta_in * g + heat)
        # dθ/dt = R θ/(c_v p_i V) [G (c_p θ_in − c_v θ) + h (θ_a − θ)]
        dtheta = self.a * theta / p * (g * (self.cp * theta_in - self.cv * theta) + heat)
        return (
            dp,
            dtheta,
            (theta - theta_s) / self.sensor_lag_s,
            (self.theta_a_k - theta_b) / self.chamber_lag_s,
        )

    def rate(self, p: float, theta: float, ln_h: float, theta_b: float, u: float) -> float:
        """Container pressure rate dp_i/dt, Pa/s (eq. 31 with eq. 34)."""
        g, theta_in = self.flow(p, u, theta, theta_b)
        return self.a * (self.cp * theta_in * g + math.exp(ln_h) * (self.theta_a_k - theta))

    def linearise(self, p: float, theta: float, ln_h: float, theta_b: float, u: float) -> Linearisation:
        """Rates and partial derivatives at (x, u) (see :class:`Linearisation`)."""
        h = math.exp(ln_h)
        c = self.c_flow
        if self.compressible:
            g_a = c * u * (p + 0.5 * u)
            ga_u = c * (p + u)
        else:
            g_a = c * u * p
            ga_u = c * p
        ga_p = c * u
        cp, cv = self.cp, self.cv
        inflow = g_a >= 0.0
        psi, theta_x, dpsi_up, dpsi_g, dx_up, dx_g = self._tube(g_a, theta_b if inflow else theta)
        g = psi * g_a
        # ∂G/∂G_a = ψ + G_a ∂ψ/∂G_a
        dg_dga = psi + g_a * dpsi_g
        g_p, g_u = dg_dga * ga_p, dg_dga * ga_u
        if inflow:
            theta_in = theta_x
            g_th, g_thb = 0.0, g_a * dpsi_up
            tin_p, tin_u, tin_th, tin_thb = dx_g * ga_p, dx_g * ga_u, 0.0, dx_up
        else:
            theta_in = theta
            g_th, g_thb = g_a * dpsi_up, 0.0
            tin_p = tin_u = tin_thb = 0.0
            tin_th = 1.0
        dtheta_a = self.theta_a_k - theta
        # H = c_p θ_in G (enthalpy into the container), B = H − c_v θ G + h (θ_a − θ)
        hh = cp * theta_in * g
        b = hh - cv * theta * g + h * dtheta_a
        h_p = cp * (tin_p * g + theta_in * g_p)
        h_u = cp * (tin_u * g + theta_in * g_u)
        h_th = cp * (tin_th * g + theta_in * g_th)
        h_thb = cp * (tin_thb * g + theta_in * g_thb)
        b_p = h_p - cv * theta * g_p
        b_u = h_u - cv * theta * g_u
        b_th = h_th - cv * theta * g_th - cv * g - h
        b_thb = h_thb - cv * theta * g_thb
        a = self.a
        inv_p = 1.0 / p
        at_p = a * theta * inv_p
        # ∂/∂ln h = h ∂/∂h
        return _new_linearisation(Linearisation, (
            a * (hh + h * dtheta_a),
            a * h_p,
            a * (h_th - h),
            a * h * dtheta_a,
            a * h_thb,
            at_p * (b_p - b * inv_p),
            a * (b + theta * b_th) * inv_p,
            at_p * h * dtheta_a,
            at_p * b_thb,
            a * h_u,
            at_p * b_u,
            at_p * b,
            g,
        ))

    def jacobians(
        self, p: float, theta: float, ln_h: float, theta_b: float, u: float,
        a_out: np.ndarray, b_out: np.ndarray,
    ) -> None:
        """Fill A = ∂f/∂x (5×5) and b = ∂f/∂u (5,) in place (numpy form of :meth:`linearise`)."""
        lin = self.linearise(p, theta, ln_h, theta_b, u)
        f00, f01, f02, f04 = lin.fp_p, lin.fp_theta, lin.fp_ln_h, lin.fp_theta_b
        f10, f11, f12, f14 = lin.ft_p, lin.ft_theta, lin.ft_ln_h, lin.ft_theta_b
        b0, b1 = lin.fp_u, lin.ft_u
        a_out[:] = 0.0
        a_out[0, :] = (f00, f01, f02, 0.0, f04)
        a_out[1, :] = (f10, f11, f12, 0.0, f14)
        lag = 1.0 / self.sensor_lag_s
        a_out[3, 1] = lag
        a_out[3, 3] = -lag
        a_out[4, 4] = -1.0 / self.chamber_lag_s
        b_out[:] = (b0, b1, 0.0, 0.0, 0.0)


def chamber_drive(
    theta_b: float, rate_b_pa_s: float, p_b_pa: float, gamma: float, theta_a_k: float
) -> tuple[float, float]:
    """(dθ_b/dt K/s, its derivative with θ_b 1/s) from the chamber filling or emptying.

    Filling a vessel with gas at θ_a (adiabatic: d(p/θ)/dt = ṗ/(γ θ_a)) and emptying it
    (the remaining gas expands isentropically)::

        dθ_b/dt = (θ_b ṗ_b/p_b) (1 − θ_b/(γ θ_a))      ṗ_b ≥ 0
        dθ_b/dt = (θ_b ṗ_b/p_b) (γ − 1)/γ               ṗ_b < 0

    The heat exchange of the chamber is the (θ_a − θ_b)/τ_b of the process model; the
    random walk of θ_b covers the rest (the push rod's work, the brake's own losses).
    """
    s = rate_b_pa_s / max(p_b_pa, 1.0)
    if s >= 0.0:
        g = gamma * theta_a_k
        return theta_b * s * (1.0 - theta_b / g), s * (1.0 - 2.0 * theta_b / g)
    kappa = (gamma - 1.0) / gamma
    return theta_b * s * kappa, s * kappa
