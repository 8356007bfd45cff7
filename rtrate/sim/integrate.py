"""Fixed-step classical Runge–Kutta (RK4) integration of the plant through valve switching.

Valve switching instants are rounded to the step grid, so every switch falls on a step
boundary and no step straddles a discontinuity of the right-hand side; the rounded
instants are the ones recorded. The push rod's end stops are inelastic: after each step
the stroke is clipped to [0, s_b] and a velocity into the stop is zeroed (the right-hand
side already holds a rod at rest on a stop). The step is explicit, so it must resolve the
fastest time constant; :func:`check_step` refuses a step that would be unstable.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from rtrate.errors import ScenarioError
from rtrate.sim.model import Plant, Rhs, initial_state, make_rhs
from rtrate.sim.params import HOLD, VALVE_STATES, Scenario

RK4_STABILITY = 2.5  # |λ h| below the RK4 real-axis limit 2.785, with a margin


@dataclass(frozen=True, slots=True)
class Trajectory:
    """The plant state at every step: ``states[k]`` at ``t_s[k]`` (simulation time)."""

    t_s: npt.NDArray[np.float64]  # shape (N+1,)
    states: npt.NDArray[np.float64]  # shape (N+1, 8), see rtrate.sim.model
    valve: npt.NDArray[np.int8]  # valve state in force from t_s[k] on (right-continuous)
    switch_times_s: tuple[float, ...]  # rounded to the step grid
    switch_states: tuple[str, ...]
    step_s: float


def stiffest_rate_per_s(plant: Plant, scenario: Scenario) -> tuple[float, str]:
    """Largest decay rate |λ| the explicit step must resolve, and what causes it (1/s)."""
    p_lo = plant.p_a if scenario.initial.pressure_pa is None else min(
        plant.p_a, scenario.initial.pressure_pa)
    p_hi = max(plant.p_s, p_lo)
    m_lo = p_lo * plant.volume / (plant.r * plant.theta_a)
    mu = plant.mu_ref * (plant.theta_a / plant.t_ref) ** 1.5 * (
        plant.t_ref + plant.sutherland) / (plant.theta_a + plant.sutherland)
    # isothermal tube + container: dp_i/dt = 2 k_t R θ p_i p_d/(μ θ V) ⇒ λ = 2 k_t R p_i/(μ V)
    rates = {
        "tube and container (1/T at the highest pressure)": 2.0 * plant.k_tube * plant.r * p_hi
        / (mu * plant.volume),
        "container heat exchange h_i S_i/(m_i c_v)": 0.0 if plant.isothermal
        else plant.hs_i / (m_lo * plant.cv),
        "brake contact spring": math.sqrt(plant.k_contact / plant.mass)
        + plant.c_contact / plant.mass,
    }
    cause = max(rates, key=lambda key: rates[key])
    return rates[cause], cause


def check_step(plant: Plant, scenario: Scenario) -> None:
    """Raise ScenarioError when integration.step_s is too long for the plant's stiffness."""
    rate, cause = stiffest_rate_per_s(plant, scenario)
    h = scenario.integration.step_s
    if rate * h > RK4_STABILITY:
        raise ScenarioError(
            f"integration.step_s: expected at most {RK4_STABILITY / rate:.3g} s for this "
            f"plant (fastest rate {rate:.4g} 1/s from {cause}), got {h!r}")


def integrate(plant: Plant, scenario: Scenario) -> Trajectory:
    """Integrate ``scenario`` from its initial state over its duration."""
    check_step(plant, scenario)
    h = scenario.integration.step_s
    n_steps = max(1, round(scenario.duration_s / h))
    switch_at: dict[int, int] = {}
    for t_switch, state in scenario.valve.schedule:
        k = round(t_switch / h)
        if k < n_steps:  # entries at or after the end never take effect
            switch_at[k] = VALVE_STATES.index(state)  # a later entry on the same step wins
    p0 = plant.p_a if scenario.initial.pressure_pa is None else scenario.initial.pressure_pa
    y = initial_state(p0, plant)
    rhs = make_rhs(plant)
    valves = _run(rhs, y, h, n_steps, switch_at, plant.stroke)
    states, valve_codes = valves
    switches = sorted(switch_at.items())
    return Trajectory(
        t_s=np.arange(n_steps + 1, dtype=np.float64) * h,
        states=states,
        valve=valve_codes,
        switch_times_s=tuple(k * h for k, _ in switches),
        switch_states=tuple(VALVE_STATES[code] for _, code in switches),
        step_s=h,
    )


def _run(
    rhs: Rhs, y: tuple[float, ...], h: float, n_steps: int, switch_at: dict[int, int],
    stroke: float,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int8]]:
    """The RK4 loop (kept flat: locals only, one tuple per step)."""
    m_b, u_b, x, v, m_i, u_i, m_s, m_e = y
    h2, h6 = 0.5 * h, h / 6.0
    valve = HOLD
    out = [(m_b, u_b, x, v, m_i, u_i, m_s, m_e)]
    codes = bytearray(n_steps + 1)
    for k in range(n_steps):
        code = switch_at.get(k)
        if code is not None:
            valve = code
        codes[k] = valve
        a0, a1, a2, a3, a4, a5, a6, a7 = rhs(m_b, u_b, x, v, m_i, u_i, valve)
        b0, b1, b2, b3, b4, b5, b6, b7 = rhs(
            m_b + h2 * a0, u_b + h2 * a1, x + h2 * a2, v + h2 * a3, m_i + h2 * a4,
            u_i + h2 * a5, valve)
        c0, c1, c2, c3, c4, c5, c6, c7 = rhs(
            m_b + h2 * b0, u_b + h2 * b1, x + h2 * b2, v + h2 * b3, m_i + h2 * b4,
            u_i + h2 * b5, valve)
        d0, d1, d2, d3, d4, d5, d6, d7 = rhs(
            m_b + h * c0, u_b + h * c1, x + h * c2, v + h * c3, m_i + h * c4,
            u_i + h * c5, valve)
        # y_{k+1} = y_k + h/6 (k1 + 2 k2 + 2 k3 + k4)
        m_b += h6 * (a0 + 2.0 * (b0 + c0) + d0)
        u_b += h6 * (a1 + 2.0 * (b1 + c1) + d1)
        x += h6 * (a2 + 2.0 * (b2 + c2) + d2)
        v += h6 * (a3 + 2.0 * (b3 + c3) + d3)
        m_i += h6 * (a4 + 2.0 * (b4 + c4) + d4)
        u_i += h6 * (a5 + 2.0 * (b5 + c5) + d5)
        m_s += h6 * (a6 + 2.0 * (b6 + c6) + d6)
        m_e += h6 * (a7 + 2.0 * (b7 + c7) + d7)
        if x <= 0.0:
            x = 0.0
            v = max(v, 0.0)
        elif x >= stroke:
            x = stroke
            v = min(v, 0.0)
        out.append((m_b, u_b, x, v, m_i, u_i, m_s, m_e))
    codes[n_steps] = valve
    return np.array(out, dtype=np.float64), np.frombuffer(bytes(codes), dtype=np.int8).copy()
