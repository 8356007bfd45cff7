"""Device physics of the laminar-tube / isothermal-container rate sensor (pure, SI).

Equation numbers are those of Hu et al., Sensors 2022, 22, 3023, as restated in
MEASUREMENT.md. Pressures are absolute (Pa), temperatures in K, rates in Pa/s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

LAMINAR_REYNOLDS_LIMIT = 2000.0


@dataclass(frozen=True, slots=True)
class Gas:
    """Ideal-gas and Sutherland-viscosity constants of the working gas (air by default)."""

    gas_constant_j_kg_k: float = 287.0
    cv_j_kg_k: float = 718.0
    sutherland_mu0_pa_s: float = 1.716e-5
    sutherland_t0_k: float = 273.15
    sutherland_c_k: float = 110.4

    @property
    def cp_j_kg_k(self) -> float:
        """Specific heat at constant pressure c_p = c_v + R, J/(kg·K)."""
        return self.cv_j_kg_k + self.gas_constant_j_kg_k

    @property
    def gamma(self) -> float:
        """Ratio of specific heats c_p/c_v."""
        return self.cp_j_kg_k / self.cv_j_kg_k


@dataclass(frozen=True, slots=True)
class Tube:
    """Laminar flow resistance tube: ``channels`` parallel capillaries."""

    channels: int
    radius_m: float
    length_m: float


def viscosity_pa_s(theta_k: float, gas: Gas) -> float:
    """Dynamic viscosity μ(θ) by Sutherland's law, Pa·s."""
    # μ = μ0 (θ/T0)^1.5 (T0 + C)/(θ + C)
    t0 = gas.sutherland_t0_k
    c = gas.sutherland_c_k
    return gas.sutherland_mu0_pa_s * (theta_k / t0) ** 1.5 * (t0 + c) / (theta_k + c)


def ambient_density_kg_m3(pressure_pa: float, theta_k: float, gas: Gas) -> float:
    """Ambient air density from the ideal gas law ρ_a = p_a/(R θ_a), kg/m³."""
    return pressure_pa / (gas.gas_constant_j_kg_k * theta_k)


def flow_resistance(
    tube: Tube, mu_pa_s: float, ambient_pressure_pa: float, ambient_density_kg_m3: float
) -> float:
    """Flow resistance coefficient r_s of the tube (eq. 8), Pa·s/m³ · Pa/(kg/m³) = Pa²·s/kg."""
    # r_s = 8 p_a μ L / (ρ_a π n r⁴)
    return (
        8.0
        * ambient_pressure_pa
        * mu_pa_s
        * tube.length_m
        / (ambient_density_kg_m3 * math.pi * tube.channels * tube.radius_m**4)
    )


def rate_coefficient(
    r_s: float, volume_m3: float, theta_k: float, gas: Gas
) -> float:
    """K in dp_i/dt = K p_i p_d (eq. 10 rearranged), 1/(Pa·s)."""
    # dp_i/dt = p_i p_d R θ / (r_s V)  →  K = R θ / (r_s V)
    return gas.gas_constant_j_kg_k * theta_k / (r_s * volume_m3)


def rate_coefficient_direct(tube: Tube, mu_pa_s: float, volume_m3: float) -> float:
    """K = π n r⁴ / (8 μ L V), 1/(Pa·s): eq. 10 with p_a/ρ_a = R θ_a."""
    return math.pi * tube.channels * tube.radius_m**4 / (8.0 * mu_pa_s * tube.length_m * volume_m3)


def isothermal_rate_pa_s(p_i_pa: float, p_d_pa: float, k_per_pa_s: float) -> float:
    """Container pressure rate of the isothermal model (eq. 10), Pa/s."""
    # dp_i/dt = K p_i p_d
    return k_per_pa_s * p_i_pa * p_d_pa


def time_constant_s(p_i_pa: float, k_per_pa_s: float) -> float:
    """First-order lag time constant T = K_a p_i = 1/(K p_i) (eqs. 13-15), s."""
    return 1.0 / (k_per_pa_s * p_i_pa)


def mass_flow_kg_s(rate_pa_s: float, volume_m3: float, theta_k: float, gas: Gas) -> float:
    """Mass flow into the isothermal container for a pressure rate, G = V/(R θ) dp/dt (eq. 4), kg/s."""
    return volume_m3 / (gas.gas_constant_j_kg_k * theta_k) * rate_pa_s


def reynolds_number(mass_flow: float, tube: Tube, mu_pa_s: float) -> float:
    """Reynolds number per capillary, Re = 2 |G| / (n π r μ) (eq. 11)."""
    return 2.0 * abs(mass_flow) / (tube.channels * math.pi * tube.radius_m * mu_pa_s)


def reynolds_at_rate(
    rate_pa_s: float, tube: Tube, volume_m3: float, theta_k: float, gas: Gas
) -> float:
    """Reynolds number per capillary at a container pressure rate (eq. 11 with G of eq. 4)."""
    mu = viscosity_pa_s(theta_k, gas)
    return reynolds_number(mass_flow_kg_s(rate_pa_s, volume_m3, theta_k, gas), tube, mu)


def rate_at_reynolds(
    reynolds: float, tube: Tube, volume_m3: float, theta_k: float, gas: Gas
) -> float:
    """Container pressure rate at which the Reynolds number reaches ``reynolds``, Pa/s."""
    # Re = 2 G/(n π r μ), G = V/(R θ) dp/dt  →  dp/dt = Re n π r μ R θ / (2 V)
    mu = viscosity_pa_s(theta_k, gas)
    return (
        reynolds * tube.channels * math.pi * tube.radius_m * mu
        * gas.gas_constant_j_kg_k * theta_k / (2.0 * volume_m3)
    )


def differential_pressure_pa(rate_pa_s: float, p_i_pa: float, k_per_pa_s: float) -> float:
    """Differential pressure a container rate produces at p_i, p_d = (dp/dt)/(K p_i), Pa."""
    return rate_pa_s / (k_per_pa_s * p_i_pa)


def corrected_rate_pa_s(
    p_i_pa: float,
    p_d_pa: float,
    theta_k: float,
    dtheta_dt_k_s: float,
    theta_tube_k: float,
    tube: Tube,
    volume_m3: float,
    gas: Gas,
) -> float:
    """Temperature-corrected container rate (eqs. 28, 31), Pa/s.

    ``theta_k`` is the container gas temperature, ``theta_tube_k`` the temperature of the
    gas in the capillaries (ambient: the tube walls hold it there), which sets μ and the
    density in eq. 9.
    """
    # G = p_i p_d / r_s with r_s = 8 p_a μ L/(ρ_a π n r⁴), p_a/ρ_a = R θ_tube
    mu = viscosity_pa_s(theta_tube_k, gas)
    g = math.pi * tube.channels * tube.radius_m**4 * p_i_pa * p_d_pa / (
        8.0 * mu * tube.length_m * gas.gas_constant_j_kg_k * theta_tube_k
    )
    # dp_i/dt = G R θ / V + (p_i/θ) dθ/dt
    return g * gas.gas_constant_j_kg_k * theta_k / volume_m3 + p_i_pa / theta_k * dtheta_dt_k_s
