"""The simulator's library API: ``simulate(scenario, seed) -> SimResult`` (truth + frames).

Truth is reported at ``integration.truth_step_s`` (default 0.1 ms) on the log's clock
(t0 + simulation time), derivatives from the model's right-hand side (not by
differencing), with the valve state in force from each row on (right-continuous).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from rtrate.sim.canlog import (
    background_frames,
    encode_stream,
    load_layouts,
    merge_frames,
)
from rtrate.sim.integrate import Trajectory, integrate
from rtrate.sim.model import Plant, make_plant, make_rhs, observe, viscosity_pa_s
from rtrate.sim.params import DEFAULT_T0_S, Scenario
from rtrate.sim.scenarios import load_scenario
from rtrate.sim.sensors import (
    STREAM_BACKGROUND,
    STREAM_PD,
    STREAM_PI,
    STREAM_TI,
    SensorStream,
    pressure_stream,
    stream_rng,
    temperature_stream,
)
from rtrate.values import CanFrame

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class Truth:
    """Ground truth at the output resolution; ``t_s`` on the log's clock (SI throughout)."""

    t_s: FloatArray
    p_b_pa: FloatArray  # brake chamber pressure (absolute)
    p_i_pa: FloatArray  # container pressure (absolute)
    p_d_pa: FloatArray  # p_b − p_i
    dpb_dt_pa_s: FloatArray  # the rate to measure
    dpi_dt_pa_s: FloatArray
    theta_i_k: FloatArray  # container gas temperature
    theta_b_k: FloatArray  # chamber gas temperature
    x_b_m: FloatArray  # push-rod stroke
    mass_flow_kg_s: FloatArray  # through the laminar tube, chamber → container positive
    reynolds: FloatArray  # per capillary, 2|G|/(n π r μ(θ_a))
    valve_state: npt.NDArray[np.int8]  # 0 hold, 1 apply, 2 exhaust


TRUTH_COLUMNS = (
    ("t_s", "%.6f"), ("p_b_pa", "%.4f"), ("p_i_pa", "%.4f"), ("p_d_pa", "%.4f"),
    ("dpb_dt_pa_s", "%.3f"), ("dpi_dt_pa_s", "%.3f"), ("theta_i_k", "%.5f"),
    ("theta_b_k", "%.5f"), ("x_b_m", "%.7f"), ("mass_flow_kg_s", "%.6e"),
    ("reynolds", "%.2f"), ("valve_state", "%d"),
)


@dataclass(frozen=True, slots=True)
class SimResult:
    """Everything one simulation produced; times on the log's clock unless noted."""

    scenario: Scenario
    seed: int
    t0_s: float
    truth: Truth
    frames: tuple[CanFrame, ...]
    streams: Mapping[str, SensorStream]  # "pi", "pd", "ti"; times relative to t0
    switch_times_s: tuple[float, ...]
    switch_states: tuple[str, ...]
    trajectory: Trajectory  # every integration step, simulation time
    plant: Plant
    cpu_s: float  # integration CPU time (not part of any output file)


def truth_from_trajectory(traj: Trajectory, plant: Plant, scenario: Scenario,
                          t0_s: float) -> Truth:
    """Evaluate the truth columns at every ``truth_step_s``-th step."""
    stride = max(1, round(scenario.integration.truth_step_s / traj.step_s))
    rows = range(0, traj.t_s.size, stride)
    rhs = make_rhs(plant)
    states, valves = traj.states, traj.valve
    values = np.array([observe(tuple(states[k]), int(valves[k]), rhs, plant) for k in rows],
                      dtype=np.float64)
    p_b, p_i, dpb, dpi, th_b, th_i, g_t = values.T
    idx = np.arange(0, traj.t_s.size, stride)
    tube = scenario.tube
    mu_a = viscosity_pa_s(plant.theta_a, plant)
    # Re = ρ v d/μ = 2 G/(n π r μ) per capillary (11)
    reynolds = 2.0 * np.abs(g_t) / (tube.channels * math.pi * tube.radius_m * mu_a)
    return Truth(
        t_s=t0_s + traj.t_s[idx], p_b_pa=p_b, p_i_pa=p_i, p_d_pa=p_b - p_i,
        dpb_dt_pa_s=dpb, dpi_dt_pa_s=dpi, theta_i_k=th_i, theta_b_k=th_b,
        x_b_m=states[idx, 2].copy(), mass_flow_kg_s=g_t, reynolds=reynolds,
        valve_state=valves[idx].copy(),
    )


def sensor_streams(traj: Trajectory, plant: Plant, s: Scenario, seed: int
                   ) -> dict[str, SensorStream]:
    """The PI, PD and (if enabled) TI sensor streams of a trajectory."""
    st = traj.states
    r_cv = plant.r / plant.cv
    p_b = r_cv * st[:, 1] / (plant.v_cone * (plant.x0 + st[:, 2]))
    p_i = r_cv * st[:, 5] / plant.volume
    theta_i = st[:, 5] / (st[:, 4] * plant.cv)
    d = s.duration_s
    streams = {
        "pi": pressure_stream("pi", s.sensors.pi, traj.t_s, p_i, d, stream_rng(seed, STREAM_PI)),
        "pd": pressure_stream("pd", s.sensors.pd, traj.t_s, p_b - p_i, d,
                              stream_rng(seed, STREAM_PD)),
    }
    if s.sensors.ti.enabled:
        streams["ti"] = temperature_stream(s.sensors.ti, traj.t_s, theta_i, d,
                                           stream_rng(seed, STREAM_TI))
    return streams


def simulate(
    scenario: Scenario | str | Path,
    seed: int = 0,
    *,
    t0_s: float = DEFAULT_T0_S,
    channel: str = "can0",
    dbc_path: Path | None = None,
) -> SimResult:
    """Run ``scenario`` (object, bundled name or YAML path) with noise seed ``seed``."""
    s = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    layouts = load_layouts(dbc_path)
    plant = make_plant(s)
    start = time.process_time()
    traj = integrate(plant, s)
    cpu_s = time.process_time() - start
    streams = sensor_streams(traj, plant, s, seed)
    parts = [encode_stream(stream, layouts[name], t0_s) for name, stream in streams.items()]
    parts.append(background_frames(s.background, s.duration_s,
                                   stream_rng(seed, STREAM_BACKGROUND), t0_s))
    return SimResult(
        scenario=s, seed=seed, t0_s=t0_s,
        truth=truth_from_trajectory(traj, plant, s, t0_s),
        frames=tuple(merge_frames(parts, channel)), streams=streams,
        switch_times_s=tuple(t0_s + t for t in traj.switch_times_s),
        switch_states=traj.switch_states, trajectory=traj, plant=plant, cpu_s=cpu_s,
    )


def settled_mask(result: SimResult, after_switch_s: float = 0.005) -> npt.NDArray[np.bool_]:
    """Truth rows not within ``after_switch_s`` after a valve switch (benchmark masking)."""
    t = result.truth.t_s
    keep = np.ones(t.size, dtype=bool)
    for t_switch in result.switch_times_s:
        keep &= ~((t >= t_switch) & (t < t_switch + after_switch_s))
    return keep


def nominal_device(s: Scenario) -> dict[str, Any]:
    """The device parameters an estimator under test should be configured with."""
    n = s.nominal
    return {
        "volume_m3": s.container.volume_m3 if n.volume_m3 is None else n.volume_m3,
        "channels": s.tube.channels if n.channels is None else n.channels,
        "radius_m": s.tube.radius_m if n.radius_m is None else n.radius_m,
        "length_m": s.tube.length_m if n.length_m is None else n.length_m,
        "hs_w_k": s.container.hs_w_k if n.hs_w_k is None else n.hs_w_k,
    }
