"""Physics of the simulator against conservation laws and closed forms."""

from __future__ import annotations

import numpy as np
import pytest

from rtrate.sim.integrate import integrate
from rtrate.sim.model import initial_state, make_plant, make_rhs, observe
from rtrate.sim.scenarios import load_scenario
from rtrate.sim.simulation import settled_mask, simulate, truth_from_trajectory

P_A = 101325.0
P_S = 701325.0
THETA_A = 293.0
GAMMA = (718.0 + 287.0) / 718.0
R = 287.0
V = 4.0e-5


def _truth(name: str, *overrides: str):  # type: ignore[no-untyped-def]
    scenario = load_scenario(name, list(overrides))
    plant = make_plant(scenario)
    traj = integrate(plant, scenario)
    return scenario, plant, traj, truth_from_trajectory(traj, plant, scenario, 0.0)


@pytest.fixture(scope="module")
def paper():  # type: ignore[no-untyped-def]
    return simulate("paper", seed=3)


def test_mass_is_conserved_over_a_closed_cycle(paper) -> None:  # type: ignore[no-untyped-def]
    st = paper.trajectory.states
    stored = st[:, 0] + st[:, 4]  # m_b + m_i
    supplied, exhausted = st[:, 6], st[:, 7]
    # mass in − mass out = change of stored mass (chamber + container), at every step
    balance = (supplied - exhausted) - (stored - stored[0])
    assert supplied[-1] > 5e-3 and exhausted[-1] > 5e-3  # both directions really happened
    assert np.max(np.abs(balance)) < 1e-12 * supplied[-1] + 1e-15


def test_paper_case_shape(paper) -> None:  # type: ignore[no-untyped-def]
    truth, keep = paper.truth, settled_mask(paper)
    peak = truth.dpb_dt_pa_s[keep].max()
    assert 1.7e6 < peak < 2.6e6  # the paper's maximum rate is about 2000 kPa/s
    t = truth.t_s - paper.t0_s
    rise = t[np.argmax(truth.p_b_pa > P_A + 0.9 * (P_S - P_A))] - 0.05
    assert 0.25 < rise < 0.6
    assert truth.theta_i_k.max() - THETA_A > 10.0  # tens of kelvin in a fast application
    assert THETA_A - truth.theta_i_k.min() > 10.0  # and cooling in the exhaust
    assert truth.dpb_dt_pa_s[keep].min() < -1.0e6


def test_steady_state_reaches_supply() -> None:
    _, _, _, truth = _truth("paper", "valve.schedule=[[0.05, apply]]", "duration_s=2.0")
    assert abs(truth.p_b_pa[-1] - P_S) < 5e-4 * P_S  # still refilling what cooling takes
    assert abs(truth.p_i_pa[-1] - truth.p_b_pa[-1]) < 2.0
    assert abs(truth.dpb_dt_pa_s[-1]) < 2e3


def test_exhaust_reaches_atmosphere() -> None:
    _, _, traj, truth = _truth("release", "duration_s=3.0")
    assert abs(truth.p_b_pa[-1] - P_A) < 50.0
    assert abs(truth.p_i_pa[-1] - P_A) < 50.0
    assert traj.states[-1, 2] < 0.02  # the rod is back in its slack range


def test_adiabatic_inflow_closed_form() -> None:
    # h_i S_i = 0, gas entering at θ_a: dU = c_p θ_a dm with U = c_v p V / R gives
    # p − p1 = γ R θ_a (m − m1)/V, hence θ(p) = p / (p1/θ1 + (p − p1)/(γ θ_a))   (not p/ρ^γ);
    # from p1 = p_a, θ1 = θ_a: θ(p) = γ θ_a p / (p + (γ − 1) p_a), 387.8 K at 7 bar.
    _, _, traj, truth = _truth("paper", "container.hs_w_k=0", "tube.gas_temperature=ambient",
                               "valve.schedule=[[0.05, apply]]", "duration_s=0.7")
    # the rod's start-up oscillation briefly reverses the flow; start after the last reversal
    start = int(np.flatnonzero(truth.mass_flow_kg_s < 0.0)[-1]) + 1
    assert truth.t_s[start] < 0.07
    p1, th1 = truth.p_i_pa[start], truth.theta_i_k[start]
    p = truth.p_i_pa[start:]
    expected = p / (p1 / th1 + (p - p1) / (GAMMA * THETA_A))
    assert np.max(np.abs(truth.theta_i_k[start:] - expected)) < 1e-6
    m_i = traj.states[:, 4]
    p_i = R / 718.0 * traj.states[:, 5] / V
    k1 = start * 5  # truth rows are every 5th step
    assert np.allclose(p_i[k1:] - p_i[k1], GAMMA * R * THETA_A * (m_i[k1:] - m_i[k1]) / V,
                       rtol=1e-9, atol=1e-5)
    assert truth.theta_i_k.max() > 380.0


def test_adiabatic_outflow_is_isentropic() -> None:
    # outflow, h_i S_i = 0: m c_v dθ = −G R θ dt ⇒ p/ρ^γ constant ⇒ θ = θ0 (p/p0)^((γ−1)/γ)
    _, _, _, truth = _truth("release", "container.hs_w_k=0", "duration_s=0.8")
    assert np.all(truth.mass_flow_kg_s <= 1e-12)  # only outflow from the container
    expected = THETA_A * (truth.p_i_pa / P_S) ** ((GAMMA - 1.0) / GAMMA)
    assert np.max(np.abs(truth.theta_i_k - expected)) < 1e-6
    assert truth.theta_i_k.min() < 230.0


def test_isothermal_limit_large_heat_exchange() -> None:
    # h_i S_i → ∞: θ_i → θ_a and dp_i/dt → G R θ_a / V
    _, _, traj, truth = _truth("paper", "container.hs_w_k=1000", "duration_s=1.2")
    keep = np.ones(truth.t_s.size, dtype=bool)
    for t_switch in traj.switch_times_s:  # not during the switching transients
        keep &= ~((truth.t_s >= t_switch) & (truth.t_s < t_switch + 0.01))
    assert np.max(np.abs(truth.theta_i_k[keep] - THETA_A)) < 0.1
    isothermal = truth.mass_flow_kg_s * R * THETA_A / V
    peak = np.max(np.abs(truth.dpi_dt_pa_s[keep]))
    assert np.max(np.abs(truth.dpi_dt_pa_s[keep] - isothermal[keep])) < 5e-3 * peak


def test_ideal_isothermal_container_is_exact() -> None:
    _, _, _, truth = _truth("paper", "container.isothermal=true", "duration_s=1.2")
    assert np.max(np.abs(truth.theta_i_k - THETA_A)) < 1e-9
    isothermal = truth.mass_flow_kg_s * R * THETA_A / V
    assert np.allclose(truth.dpi_dt_pa_s, isothermal, rtol=1e-9, atol=1e-6)


def test_compressible_laminar_law_and_time_constant() -> None:
    # G = π n r⁴ (p_b² − p_i²)/(16 μ(θ) L R θ), θ = θ_a; isothermal container: dp_i/dt = G R θ_a/V
    scenario = load_scenario("paper", ["container.isothermal=true", "tube.gas_temperature=ambient"])
    plant = make_plant(scenario)
    state = list(initial_state(P_A, plant))
    state[0] *= 1.01  # 1 % more gas in the chamber at the same temperature
    state[1] *= 1.01
    p_b, p_i, _, dpi, _, _, g_t = observe(tuple(state), 0, make_rhs(plant), plant)
    mu = 1.716e-5 * (THETA_A / 273.15) ** 1.5 * (273.15 + 110.4) / (THETA_A + 110.4)
    expected_g = np.pi * 54 * (4e-4) ** 4 * (p_b**2 - p_i**2) / (16 * mu * 0.1 * R * THETA_A)
    assert p_b == pytest.approx(1.01 * P_A, rel=1e-12)
    assert g_t == pytest.approx(expected_g, rel=1e-12)
    assert dpi == pytest.approx(g_t * R * THETA_A / V, rel=1e-12)
    # T = 1/(K p_a) with K = π n r⁴/(8 μ L V): the paper's 1.3 ms for the final design
    k = np.pi * 54 * (4e-4) ** 4 / (8 * mu * 0.1 * V)
    assert 1.2e-3 < 1.0 / (k * P_A) < 1.4e-3


def test_step_halving_converges() -> None:
    base = ["valve.schedule=[[0.01, apply]]", "duration_s=0.3", "integration.truth_step_s=1e-4"]
    _, _, _, coarse = _truth("paper", *base, "integration.step_s=2e-5")
    _, _, _, fine = _truth("paper", *base, "integration.step_s=1e-5")
    keep = coarse.t_s > 0.016
    peak = np.max(np.abs(fine.dpb_dt_pa_s[keep]))
    assert np.max(np.abs(coarse.dpb_dt_pa_s[keep] - fine.dpb_dt_pa_s[keep])) < 1e-4 * peak
    assert np.max(np.abs(coarse.p_b_pa - fine.p_b_pa)) < 1.0


def test_stroke_end_stops() -> None:
    # without the brake's contact spring (the paper's own chamber model) the rod runs to
    # s_b = 0.08 m and rests there; after the release it rests on x = 0 again
    _, plant, traj, truth = _truth("paper", "chamber.contact_stiffness_n_m=0",
                                   "valve.schedule=[[0.05, apply], [0.9, exhaust]]",
                                   "duration_s=2.0", "valve.exhaust.conductance_m3_s_pa=3e-7")
    x, v = traj.states[:, 2], traj.states[:, 3]
    assert x.max() == plant.stroke == 0.08
    assert np.all(x >= 0.0)
    at_stop = x == plant.stroke
    assert at_stop.sum() > 1000 and np.all(v[at_stop] <= 0.0)
    assert x[-1] == 0.0 and v[-1] == 0.0
    stored = traj.states[:, 0] + traj.states[:, 4]
    balance = traj.states[:, 6] - traj.states[:, 7] - (stored - stored[0])
    assert np.max(np.abs(balance)) < 1e-15 + 1e-12 * traj.states[-1, 6]
    # full stroke, V_b = 2.24 L: the choked rate is about γ R θ G / V_b ≈ 1 MPa/s
    on_stop = (truth.x_b_m == plant.stroke) & (truth.p_b_pa < 2.5e5)
    assert 0.7e6 < np.median(truth.dpb_dt_pa_s[on_stop]) < 1.1e6
