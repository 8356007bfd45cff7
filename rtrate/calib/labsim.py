"""A laboratory rig for validating the calibration tools: the container on its own valve.

The brake simulator (:mod:`rtrate.sim`) always feeds the container through the laminar
tube from a brake chamber; the paper's laboratory procedures (§4.2: venting the
isothermal container through a solenoid valve, eq. 27; closing the valve and watching the
pressure recover, eq. 26) put a valve directly on the container with the tube's far end
closed (so p_d = 0). This module integrates that plant from MEASUREMENT.md's equations
and sends its p_i and p_d through the simulator's own sensor and CAN models, so the tools
read the same kind of log as from the brake simulator.

State: container gas mass m (kg) and internal energy U = m c_v θ (J); p = (R/c_v) U/V.
Valve by ISO 6358 (16, 18) as in the simulator, G = ρ0 C p_up √(T0/θ_up) φ, between the
container and the supply ("fill") or the atmosphere ("vent"), or shut ("closed")::

    dm/dt = G                                        (G > 0 into the container)
    dU/dt = c_p θ_in G + h_i S_i (θ_a − θ)           θ_in = θ_supply for inflow, θ for outflow
            (isothermal rig: dU/dt = c_v θ_a G, θ held at θ_a)

RK4 with a step below a quarter of the fastest thermal time constant m c_v/(h_i S_i).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from rtrate.calib.signal import FloatArray
from rtrate.sim.canlog import encode_stream, load_layouts, merge_frames
from rtrate.sim.model import iso6358_flow_kg_s
from rtrate.sim.params import PressureSensorParams
from rtrate.sim.sensors import STREAM_PD, STREAM_PI, pressure_stream, stream_rng
from rtrate.values import CanFrame

VALVE_STATES = ("closed", "fill", "vent")
DEFAULT_T0_S = 1_700_000_000.0
ISO_RHO0_KG_M3 = 1.185  # ISO 6358 reference density (ANR)
ISO_T0_K = 293.15  # ISO 6358 reference temperature


def _pi_sensor() -> PressureSensorParams:
    return PressureSensorParams(noise_pa=30.0, adc_min_pa=0.0, adc_max_pa=1.2e6)


def _pd_sensor() -> PressureSensorParams:
    return PressureSensorParams()


@dataclass(frozen=True, slots=True)
class LabRig:
    """The container, its valve's two paths and a schedule of [time_s, state] (SI)."""

    volume_m3: float = 4.0e-5
    heat_transfer_w_k: float = 1.12
    isothermal: bool = False
    ambient_pa: float = 101325.0
    ambient_k: float = 293.0
    supply_pa: float = 701325.0
    supply_k: float = 293.0
    fill_conductance_m3_s_pa: float = 2.0e-9
    fill_critical_ratio: float = 0.38
    vent_conductance_m3_s_pa: float = 1.1e-8
    vent_critical_ratio: float = 0.38
    initial_pa: float | None = None  # None: ambient
    schedule: tuple[tuple[float, str], ...] = ((0.1, "vent"),)
    duration_s: float = 1.0
    gas_constant_j_kg_k: float = 287.0
    cv_j_kg_k: float = 718.0
    laminar_ratio: float = 0.999  # the simulator's linearisation of φ near p_dn = p_up
    max_step_s: float = 5.0e-5
    pi_sensor: PressureSensorParams = field(default_factory=_pi_sensor)
    pd_sensor: PressureSensorParams = field(default_factory=_pd_sensor)


@dataclass(frozen=True, slots=True)
class LabRun:
    """Truth (every ``stride``-th step, simulation time) and the CAN frames (log clock)."""

    rig: LabRig
    t_s: FloatArray
    p_i_pa: FloatArray
    theta_k: FloatArray
    valve: tuple[str, ...]  # state in force from each truth row on
    switch_times_s: tuple[float, ...]
    frames: tuple[CanFrame, ...]
    t0_s: float


def _step_s(rig: LabRig) -> float:
    if rig.isothermal or rig.heat_transfer_w_k <= 0.0:
        return rig.max_step_s
    m_min = rig.ambient_pa * 0.5 * rig.volume_m3 / (rig.gas_constant_j_kg_k * rig.ambient_k)
    tau = m_min * rig.cv_j_kg_k / rig.heat_transfer_w_k
    return min(rig.max_step_s, 0.25 * tau)


def run_lab(rig: LabRig, seed: int = 0, *, t0_s: float = DEFAULT_T0_S, channel: str = "can0"
            ) -> LabRun:
    """Integrate the rig over its schedule and encode the p_i and p_d sensor frames."""
    r, cv = rig.gas_constant_j_kg_k, rig.cv_j_kg_k
    cp = r + cv
    vol, th_a, hs, iso = rig.volume_m3, rig.ambient_k, rig.heat_transfer_w_k, rig.isothermal
    root_t0 = math.sqrt(ISO_T0_K)
    k_fill = ISO_RHO0_KG_M3 * rig.fill_conductance_m3_s_pa * root_t0
    k_vent = ISO_RHO0_KG_M3 * rig.vent_conductance_m3_s_pa * root_t0
    b_f, b_v, r_lam = rig.fill_critical_ratio, rig.vent_critical_ratio, rig.laminar_ratio
    p_s, th_s, p_a = rig.supply_pa, rig.supply_k, rig.ambient_pa

    def rhs(m: float, u: float, state: int) -> tuple[float, float]:
        th = u / (m * cv)
        p = r * m * th / vol
        g = 0.0
        h_in = 0.0
        if state == 1:  # fill from the supply (or back into it)
            if p_s >= p:
                g = iso6358_flow_kg_s(p_s, th_s, p, k_fill, b_f, r_lam)
                h_in = cp * th_s * g
            else:
                g = -iso6358_flow_kg_s(p, th, p_s, k_fill, b_f, r_lam)
                h_in = cp * th * g
        elif state == 2:  # vent to the atmosphere
            if p >= p_a:
                g = -iso6358_flow_kg_s(p, th, p_a, k_vent, b_v, r_lam)
                h_in = cp * th * g
            else:
                g = iso6358_flow_kg_s(p_a, th_a, p, k_vent, b_v, r_lam)
                h_in = cp * th_a * g
        if iso:
            return g, cv * th_a * g
        # dU/dt = c_p θ_in G + h_i S_i (θ_a − θ)
        return g, h_in + hs * (th_a - th)

    h = _step_s(rig)
    n_steps = max(1, round(rig.duration_s / h))
    switch_at = {round(t / h): VALVE_STATES.index(s) for t, s in rig.schedule}
    p0 = rig.ambient_pa if rig.initial_pa is None else rig.initial_pa
    m = p0 * vol / (r * th_a)
    u = m * cv * th_a
    stride = max(1, round(1e-4 / h))
    ts: list[float] = []
    ps: list[float] = []
    ths: list[float] = []
    states: list[str] = []
    state = 0
    h2, h6 = 0.5 * h, h / 6.0
    for k in range(n_steps + 1):
        if k in switch_at:
            state = switch_at[k]
        if k % stride == 0:
            th = u / (m * cv)
            ts.append(k * h)
            ps.append(r * m * th / vol)
            ths.append(th)
            states.append(VALVE_STATES[state])
        if k == n_steps:
            break
        a0, a1 = rhs(m, u, state)
        b0, b1 = rhs(m + h2 * a0, u + h2 * a1, state)
        c0, c1 = rhs(m + h2 * b0, u + h2 * b1, state)
        d0, d1 = rhs(m + h * c0, u + h * c1, state)
        # y_{k+1} = y_k + h/6 (k1 + 2 k2 + 2 k3 + k4)
        m += h6 * (a0 + 2.0 * (b0 + c0) + d0)
        u += h6 * (a1 + 2.0 * (b1 + c1) + d1)
    t = np.asarray(ts)
    p_i = np.asarray(ps)
    layouts = load_layouts()
    streams = [
        pressure_stream("pi", rig.pi_sensor, t, p_i, rig.duration_s, stream_rng(seed, STREAM_PI)),
        # the tube's far end is closed: p_b = p_i, so the differential sensor reads zero
        pressure_stream("pd", rig.pd_sensor, t, np.zeros_like(t), rig.duration_s,
                        stream_rng(seed, STREAM_PD)),
    ]
    parts = [encode_stream(s, layouts[s.name], t0_s) for s in streams]
    frames = tuple(merge_frames(parts, channel))
    switches = tuple(sorted(k * h for k in switch_at))
    return LabRun(rig, t, p_i, np.asarray(ths), tuple(states), switches, frames, t0_s)


def truth_at(run: LabRun, t_sim_s: float) -> tuple[float, float]:
    """(p_i Pa, θ K) of the truth at simulation time ``t_sim_s`` (linear interpolation)."""
    return (float(np.interp(t_sim_s, run.t_s, run.p_i_pa)),
            float(np.interp(t_sim_s, run.t_s, run.theta_k)))
