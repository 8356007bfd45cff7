"""Plant physics: brake chamber, valve, push rod, laminar tube and container (ODEs, SI).

State (6 integrated + 2 accumulators), all scalars:
    m_b  chamber gas mass, kg            U_b  chamber gas internal energy m_b c_v θ_b, J
    x    push-rod stroke, m              v    push-rod velocity, m/s
    m_i  container gas mass, kg          U_i  container gas internal energy, J
    M_s  mass taken from the supply, kg  M_e  mass sent to atmosphere, kg
Pressures follow from p V = m R θ = (R/c_v) U. Mass and energy are the integrated
quantities, so the integrator conserves mass exactly (a linear invariant of RK4) and the
temperature equations of MEASUREMENT.md (20, 21, 32-34 and their outflow forms) are
their consequences: m c_v dθ/dt = Σ G_in (c_p θ_in − c_v θ) − Σ G_out R θ − p dV/dt + hS(θ_a − θ).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from rtrate.sim.params import APPLY, EXHAUST, TUBE_GAS_MODES, Scenario

Rhs = Callable[[float, float, float, float, float, float, int], tuple[float, ...]]
UPSTREAM_MODE, AMBIENT_MODE, NTU_MODE = 0, 1, 2


@dataclass(frozen=True, slots=True)
class Plant:
    """Constants derived once from a scenario (SI); see module docstring for the state."""

    r: float  # gas constant R, J/(kg K)
    cv: float  # c_v, J/(kg K)
    cp: float  # c_p = c_v + R
    p_a: float  # ambient pressure, Pa
    theta_a: float  # ambient temperature, K
    p_s: float  # supply pressure (absolute), Pa
    theta_s: float  # supply gas temperature, K
    k_apply: float  # ρ0 C √T0 of the apply path, kg/(s Pa) K^0.5
    b_apply: float
    k_exhaust: float  # ρ0 C √T0 of the exhaust path
    b_exhaust: float
    r_lam: float  # pressure ratio above which the valve law is linearised
    v_cone: float  # dV_b/dx = π A_b / 3, m²
    x0: float  # x_b0, m
    stroke: float  # s_b, m
    mass: float  # m_b, kg
    k_spring: float  # k_b, N/m
    preload: float  # F_b0, N
    piston_area: float  # A_bp, m²
    damping: float  # rod damping, N s/m
    slack: float  # free stroke before the brake's contact spring, m
    k_contact: float  # brake contact stiffness, N/m
    c_contact: float  # brake contact damping, N s/m
    smoothing: float  # contact engagement length δ_s, m
    hs_b: float  # h_b S_b, W/K
    k_tube: float  # π n r⁴/(16 L R), so that G = k_tube (p_b² − p_i²)/(μ θ) in kg/s
    tube_mode: int  # TUBE_GAS_MODES index: upstream, ambient, ntu
    tube_ha: float  # wall conductance of the capillaries n Nu k π L, W/K
    mu_ref: float
    t_ref: float
    sutherland: float
    volume: float  # container V, m³
    hs_i: float  # h_i S_i, W/K
    isothermal: bool


def make_plant(s: Scenario) -> Plant:
    """Derive the plant constants of scenario ``s``."""
    c = s.chamber
    # A_b = (D_b/2)² + (d_b/2)² + D_b d_b / 4 (22–24); V_b = (π/3) A_b (x_b0 + x_b)
    a_b = (c.d_outer_m / 2) ** 2 + (c.d_inner_m / 2) ** 2 + c.d_outer_m * c.d_inner_m / 4
    v_cone = math.pi * a_b / 3.0
    # A_bp defaults to dV_b/dx so that the rod's work equals the gas's p dV (virtual work)
    piston_area = c.piston_area_m2 if c.piston_area_m2 is not None else v_cone
    t = s.tube
    root_t0 = math.sqrt(s.valve.ref_temperature_k)
    return Plant(
        r=s.gas.r_j_kg_k, cv=s.gas.cv_j_kg_k, cp=s.gas.cv_j_kg_k + s.gas.r_j_kg_k,
        p_a=s.ambient.pressure_pa, theta_a=s.ambient.temperature_k,
        p_s=s.supply.pressure_pa, theta_s=s.supply.temperature_k,
        k_apply=s.valve.ref_density_kg_m3 * s.valve.apply.conductance_m3_s_pa * root_t0,
        b_apply=s.valve.apply.critical_ratio,
        k_exhaust=s.valve.ref_density_kg_m3 * s.valve.exhaust.conductance_m3_s_pa * root_t0,
        b_exhaust=s.valve.exhaust.critical_ratio,
        r_lam=s.valve.laminar_ratio,
        v_cone=v_cone, x0=c.x0_m, stroke=c.stroke_m, mass=c.mass_kg, k_spring=c.spring_n_m,
        preload=c.preload_n, piston_area=piston_area, damping=c.damping_n_s_m,
        slack=c.slack_m, k_contact=c.contact_stiffness_n_m,
        c_contact=c.contact_damping_n_s_m, smoothing=c.contact_smoothing_m, hs_b=c.h_w_m2_k * c.area_m2,
        k_tube=math.pi * t.channels * t.radius_m**4 / (16.0 * t.length_m * s.gas.r_j_kg_k),
        tube_mode=TUBE_GAS_MODES.index(t.gas_temperature),
        tube_ha=t.channels * t.nusselt * t.gas_conductivity_w_m_k * math.pi * t.length_m,
        mu_ref=s.gas.mu_ref_pa_s, t_ref=s.gas.t_ref_k, sutherland=s.gas.sutherland_k,
        volume=s.container.volume_m3, hs_i=s.container.hs_w_k,
        isothermal=s.container.isothermal,
    )


def iso6358_flow_kg_s(
    p_up: float, theta_up: float, p_dn: float, k: float, b: float, r_lam: float
) -> float:
    """ISO 6358 mass flow from p_up to p_dn ≤ p_up, kg/s; ``k`` = ρ0 C √T0."""
    ratio = p_dn / p_up
    if ratio <= b:
        phi = 1.0
    elif ratio < r_lam:
        # φ = √(1 − ((p_dn/p_up − b)/(1 − b))²)   (16, 18), subsonic
        s = (ratio - b) / (1.0 - b)
        phi = math.sqrt(1.0 - s * s)
    else:
        # near p_dn = p_up the √ law has infinite slope; continue it linearly to zero
        s = (r_lam - b) / (1.0 - b)
        phi = math.sqrt(1.0 - s * s) * (1.0 - ratio) / (1.0 - r_lam)
    # G = ρ0 C p_up √(T0/θ_up) φ
    return k * p_up * phi / math.sqrt(theta_up)


def viscosity_pa_s(theta_k: float, plant: Plant) -> float:
    """Sutherland viscosity μ(θ), Pa s."""
    # μ = μ0 (θ/T0)^1.5 (T0 + S)/(θ + S)
    t0, s = plant.t_ref, plant.sutherland
    return plant.mu_ref * (theta_k / t0) ** 1.5 * (t0 + s) / (theta_k + s)


def make_rhs(plant: Plant) -> Rhs:
    """The state derivative ``rhs(m_b, U_b, x, v, m_i, U_i, valve) -> 8 derivatives``."""
    p = plant
    r_cv, cv, cp = p.r / p.cv, p.cv, p.cp
    p_a, th_a, p_s, th_s = p.p_a, p.theta_a, p.p_s, p.theta_s
    k_ap, b_ap, k_ex, b_ex, r_lam = p.k_apply, p.b_apply, p.k_exhaust, p.b_exhaust, p.r_lam
    v_cone, x0, stroke, mass = p.v_cone, p.x0, p.stroke, p.mass
    k_b, f0, a_bp, c_b = p.k_spring, p.preload, p.piston_area, p.damping
    slack, k_c, c_c, d_s, hs_b = p.slack, p.k_contact, p.c_contact, p.smoothing, p.hs_b
    k_t, mode, ha, hs_i, iso = p.k_tube, p.tube_mode, p.tube_ha, p.hs_i, p.isothermal
    vol, mu0, t0, suth = p.volume, p.mu_ref, p.t_ref, p.sutherland
    flow = iso6358_flow_kg_s
    exp = math.exp

    def rhs(m_b: float, u_b: float, x: float, v: float, m_i: float, u_i: float,
            valve: int) -> tuple[float, ...]:
        v_b = v_cone * (x0 + x)
        p_b = r_cv * u_b / v_b  # p V = (R/c_v) U
        th_b = u_b / (m_b * cv)
        p_i = r_cv * u_i / vol
        th_i = u_i / (m_i * cv)
        # valve: apply (supply ⇄ chamber) or exhaust (chamber ⇄ atmosphere), signed into chamber
        g_v = h_v = 0.0
        if valve == APPLY:
            if p_s >= p_b:
                g_v = flow(p_s, th_s, p_b, k_ap, b_ap, r_lam)
                h_v = cp * th_s * g_v
            else:
                g_v = -flow(p_b, th_b, p_s, k_ap, b_ap, r_lam)
                h_v = cp * th_b * g_v
        elif valve == EXHAUST:
            if p_b >= p_a:
                g_v = -flow(p_b, th_b, p_a, k_ex, b_ex, r_lam)
                h_v = cp * th_b * g_v
            else:
                g_v = flow(p_a, th_a, p_b, k_ex, b_ex, r_lam)
                h_v = cp * th_a * g_v
        # laminar tube, compressible: G = π n r⁴ (p_b² − p_i²) / (16 μ(θ) L R θ), chamber → container
        dp2 = p_b * p_b - p_i * p_i
        th_up = th_b if dp2 >= 0.0 else th_i
        if mode == AMBIENT_MODE:
            th_m = th_x = th_a
        elif mode == UPSTREAM_MODE:
            th_m = th_x = th_up
        else:
            # NTU = h A/(|G| c_p): exit θ_x = θ_a + (θ_up − θ_a) e^−NTU; length mean θ_m
            g_0 = k_t * dp2 / (mu0 * (th_up / t0) ** 1.5 * (t0 + suth) / (th_up + suth) * th_up)
            if g_0 != 0.0:
                ntu = ha / (abs(g_0) * cp)
                e_ntu = exp(-ntu)
                th_x = th_a + (th_up - th_a) * e_ntu
                th_m = th_a + (th_up - th_a) * (1.0 - e_ntu) / ntu
            else:
                th_m = th_x = th_a
        mu = mu0 * (th_m / t0) ** 1.5 * (t0 + suth) / (th_m + suth)
        g_t = k_t * dp2 / (mu * th_m)
        if dp2 >= 0.0:
            h_tb = cp * th_b * g_t  # leaves the chamber at θ_b
            h_ti = cp * th_x * g_t  # enters the container at the tube exit temperature
        else:
            h_tb = cp * th_x * g_t
            h_ti = cp * th_i * g_t  # leaves the container at its own θ_i
        # push rod (25) with the brake's contact spring after the slack stroke:
        # m_b a = (p_b − p_a) A_bp − F_b0 − k_b x − c v − F_contact
        force = (p_b - p_a) * a_bp - f0 - k_b * x - c_b * v
        if x > slack:
            # F_contact = (k_c δ + c_c v) δ/(δ + δ_s): soft engagement, then linear
            delta = x - slack
            w = delta / (delta + d_s)
            f_contact = (k_c * delta + c_c * v) * w
            if f_contact > 0.0:
                force -= f_contact
        acc = force / mass
        if (x <= 0.0 and v <= 0.0 and acc < 0.0) or (x >= stroke and v >= 0.0 and acc > 0.0):
            acc = 0.0  # resting on an end stop
        dv_b = v_cone * v
        # dU_b/dt = H_valve − H_tube − p_b dV_b/dt + h_b S_b (θ_a − θ_b)
        du_b = h_v - h_tb - p_b * dv_b + hs_b * (th_a - th_b)
        if iso:
            du_i = cv * th_a * g_t  # θ_i held at θ_a
        else:
            # dU_i/dt = H_tube + h_i S_i (θ_a − θ_i)
            du_i = h_ti + hs_i * (th_a - th_i)
        g_s = g_v if valve == APPLY else 0.0
        g_e = -g_v if valve == EXHAUST else 0.0
        return (g_v - g_t, du_b, v, acc, g_t, du_i, g_s, g_e)

    return rhs


def equilibrium_stroke_m(p_b_pa: float, plant: Plant) -> float:
    """Static push-rod position for chamber pressure p_b (force balance of (25)), m."""
    drive = (p_b_pa - plant.p_a) * plant.piston_area - plant.preload
    if drive <= 0.0:
        return 0.0
    k_b, k_c, d_s = plant.k_spring, plant.k_contact, plant.smoothing
    x = drive / k_b if k_b > 0.0 else math.inf
    if x > plant.slack and k_b + k_c > 0.0:
        # A0 = drive − k_b slack = k_b δ + k_c δ²/(δ + δ_s)  ⇒
        # (k_b + k_c) δ² − (A0 − k_b δ_s) δ − A0 δ_s = 0
        a0 = drive - k_b * plant.slack
        half_b = a0 - k_b * d_s
        k = k_b + k_c
        delta = (half_b + math.sqrt(half_b * half_b + 4.0 * k * a0 * d_s)) / (2.0 * k)
        x = plant.slack + delta
    return min(x, plant.stroke)


def initial_state(pressure_pa: float, plant: Plant) -> tuple[float, ...]:
    """Chamber and container at ``pressure_pa`` and θ_a, rod at rest in equilibrium."""
    x = equilibrium_stroke_m(pressure_pa, plant)
    v_b = plant.v_cone * (plant.x0 + x)
    # m = p V / (R θ), U = m c_v θ
    m_b = pressure_pa * v_b / (plant.r * plant.theta_a)
    m_i = pressure_pa * plant.volume / (plant.r * plant.theta_a)
    th = plant.theta_a
    return (m_b, m_b * plant.cv * th, x, 0.0, m_i, m_i * plant.cv * th, 0.0, 0.0)


def observe(state: tuple[float, ...], valve: int, rhs: Rhs, plant: Plant) -> tuple[float, ...]:
    """Derived truth at one state: (p_b, p_i, dp_b/dt, dp_i/dt, θ_b, θ_i, G_tube)."""
    m_b, u_b, x, v, m_i, u_i = state[:6]
    d = rhs(m_b, u_b, x, v, m_i, u_i, valve)
    r_cv = plant.r / plant.cv
    v_b = plant.v_cone * (plant.x0 + x)
    p_b = r_cv * u_b / v_b
    p_i = r_cv * u_i / plant.volume
    # p = (R/c_v) U / V  ⇒  dp/dt = (R/c_v) (dU/dt)/V − p (dV/dt)/V
    dpb = r_cv * d[1] / v_b - p_b * plant.v_cone * d[2] / v_b
    dpi = r_cv * d[5] / plant.volume
    return (p_b, p_i, dpb, dpi, u_b / (m_b * plant.cv), u_i / (m_i * plant.cv), d[4])
