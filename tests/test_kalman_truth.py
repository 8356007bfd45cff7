"""A small truth model for the Kalman estimator's tests (independent of rtrate's code).

Brake chamber of fixed volume filled/exhausted through an ISO 6358 valve, container fed
through the laminar tube by the exact compressible law, energy balance with h·S; sensors
sampled at 1 kHz on two free-running clocks with noise and quantisation; each PD sample is
paired with the latest PI sample, as rtrate.pipeline.pairing does. Integrated by RK4 at 25 µs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from rtrate.values import Measurement

R_GAS, CV = 287.0, 718.0
CP = CV + R_GAS
THETA_A = 293.0
P_A = 101325.0
N_TUBE, R_TUBE, L_TUBE, V_CONT = 54, 0.4e-3, 0.100, 4.0e-5
HS_NOMINAL = 1.12


def mu_sutherland(theta: float) -> float:
    return 1.716e-5 * (theta / 273.15) ** 1.5 * (273.15 + 110.4) / (theta + 110.4)


@dataclass
class Truth:
    """Truth and sensor settings of one run."""

    duration_s: float = 1.2
    # valve program: (time s, mode) with mode "fill", "hold" or "exhaust"
    program: list[tuple[float, str]] = field(
        default_factory=lambda: [(0.0, "hold"), (0.3, "fill"), (0.7, "hold"), (0.9, "exhaust")]
    )
    supply_pa: float = 7.01e5
    conductance_m3_s_pa: float = 2.2e-8
    critical_ratio: float = 0.38
    chamber_volume_m3: float = 1.1e-3
    chamber_polytropic: float = 1.3
    hs_w_k: float = HS_NOMINAL
    pd_offset_pa: float = 0.0
    pi_noise_pa: float = 40.0
    pd_noise_pa: float = 2.0
    pi_phase_s: float = 0.00037
    pd_phase_s: float = 0.0
    pi_drift: float = 30e-6  # relative clock error of the PI sensor
    lost_pd: float = 0.0  # probability of a lost PD frame
    lost_pi: float = 0.0
    theta_sensor: bool = False
    theta_sensor_lag_s: float = 2.0
    dt_int_s: float = 25e-6


@dataclass
class Run:
    """Truth at the PD sample times and the paired measurements."""

    t_s: np.ndarray
    p_b: np.ndarray
    p_i: np.ndarray
    theta: np.ndarray
    dpb_dt: np.ndarray
    dpi_dt: np.ndarray
    measurements: list[Measurement]
    switch_s: list[float]


def _valve_flow(p_up: float, p_dn: float, theta_up: float, c: float, b: float) -> float:
    rho_a = P_A / (R_GAS * THETA_A)
    ratio = p_dn / p_up
    phi = 1.0 if ratio <= b else math.sqrt(max(0.0, 1.0 - ((ratio - b) / (1.0 - b)) ** 2))
    return rho_a * c * p_up * math.sqrt(THETA_A / theta_up) * phi


def simulate_truth(cfg: Truth, seed: int = 1) -> Run:
    """Integrate the truth model and sample the sensors."""
    c_tube = math.pi * N_TUBE * R_TUBE**4 / (16.0 * mu_sutherland(THETA_A) * L_TUBE * R_GAS * THETA_A)
    program = sorted(cfg.program)

    def mode_at(t: float) -> str:
        mode = program[0][1]
        for ts, md in program:
            if t >= ts:
                mode = md
        return mode

    def deriv(t: float, y: tuple[float, float, float], mode: str) -> tuple[float, float, float, float, float]:
        p_b, m, th = y
        p_i = m * R_GAS * th / V_CONT
        if mode == "fill":
            g_v = _valve_flow(cfg.supply_pa, p_b, THETA_A, cfg.conductance_m3_s_pa, cfg.critical_ratio)
        elif mode == "exhaust" and p_b > P_A:
            g_v = -_valve_flow(p_b, P_A, THETA_A, cfg.conductance_m3_s_pa, cfg.critical_ratio)
        else:
            g_v = 0.0
        dpb = cfg.chamber_polytropic * R_GAS * THETA_A * g_v / cfg.chamber_volume_m3
        # G = π n r⁴ (p_b² − p_i²)/(16 μ L R θ_t)
        g = c_tube * (p_b * p_b - p_i * p_i)
        th_in = THETA_A if g >= 0 else th
        heat = cfg.hs_w_k * (THETA_A - th)
        # d(m c_v θ)/dt = c_p θ_in G + h S (θ_a − θ)
        dth = (CP * th_in * g + heat - CV * th * g) / (m * CV)
        dpi = R_GAS / (CV * V_CONT) * (CP * th_in * g + heat)
        return dpb, g, dth, dpi, p_i

    n = round(cfg.duration_s / cfg.dt_int_s) + 1
    h = cfg.dt_int_s
    ts = np.arange(n) * h
    pb_a = np.empty(n)
    pi_a = np.empty(n)
    th_a = np.empty(n)
    dpb_a = np.empty(n)
    dpi_a = np.empty(n)
    y = (P_A, P_A * V_CONT / (R_GAS * THETA_A), THETA_A)
    for k in range(n):
        t = ts[k]
        mode = mode_at(t + 0.5 * h)
        d1 = deriv(t, y, mode)
        pb_a[k], th_a[k], pi_a[k] = y[0], y[2], d1[4]
        dpb_a[k], dpi_a[k] = d1[0], d1[3]
        y2 = (y[0] + 0.5 * h * d1[0], y[1] + 0.5 * h * d1[1], y[2] + 0.5 * h * d1[2])
        d2 = deriv(t, y2, mode)
        y3 = (y[0] + 0.5 * h * d2[0], y[1] + 0.5 * h * d2[1], y[2] + 0.5 * h * d2[2])
        d3 = deriv(t, y3, mode)
        y4 = (y[0] + h * d3[0], y[1] + h * d3[1], y[2] + h * d3[2])
        d4 = deriv(t, y4, mode)
        y = tuple(y[i] + h / 6.0 * (d1[i] + 2 * d2[i] + 2 * d3[i] + d4[i]) for i in range(3))  # type: ignore[assignment]

    rng = np.random.default_rng(seed)
    t_pd = np.arange(cfg.pd_phase_s + 0.001, cfg.duration_s - 0.002, 0.001)
    t_pi = (np.arange(cfg.pi_phase_s, cfg.duration_s - 0.001, 0.001)) * (1.0 + cfg.pi_drift)
    pd_true = np.interp(t_pd, ts, pb_a - pi_a)
    pd_meas = np.round(pd_true + cfg.pd_offset_pa + rng.normal(0.0, cfg.pd_noise_pa, t_pd.size))
    pi_meas = np.round((np.interp(t_pi, ts, pi_a) + rng.normal(0.0, cfg.pi_noise_pa, t_pi.size)) / 20.0) * 20.0
    keep_pd = rng.random(t_pd.size) >= cfg.lost_pd
    keep_pi = rng.random(t_pi.size) >= cfg.lost_pi
    theta_s = None
    if cfg.theta_sensor:
        # first-order lag of the gas temperature, read every 100 ms
        lag = np.empty(n)
        acc = THETA_A
        alpha = h / cfg.theta_sensor_lag_s
        for k in range(n):
            acc += alpha * (th_a[k] - acc)
            lag[k] = acc
        theta_s = lag
    measurements: list[Measurement] = []
    truth_idx: list[int] = []
    j = -1
    for k in range(t_pd.size):
        if not keep_pd[k]:
            continue
        while j + 1 < t_pi.size and t_pi[j + 1] <= t_pd[k]:
            j += 1
        jj = j
        while jj >= 0 and not keep_pi[jj]:
            jj -= 1
        if jj < 0 or t_pd[k] - t_pi[jj] > 0.002:
            continue
        th_k = None
        if theta_s is not None:
            t_read = math.floor(t_pd[k] / 0.1) * 0.1
            th_k = round(float(np.interp(t_read, ts, theta_s)) / 0.03125) * 0.03125
        measurements.append(Measurement(float(t_pd[k]), float(pi_meas[jj]), float(pd_meas[k]), th_k, float(t_pi[jj])))
        truth_idx.append(k)
    idx = np.array(truth_idx)
    tt = t_pd[idx]
    switch = [ts_ for ts_, _ in program if ts_ > 0.0]
    return Run(
        t_s=tt,
        p_b=np.interp(tt, ts, pb_a),
        p_i=np.interp(tt, ts, pi_a),
        theta=np.interp(tt, ts, th_a),
        dpb_dt=np.interp(tt, ts, dpb_a),
        dpi_dt=np.interp(tt, ts, dpi_a),
        measurements=measurements,
        switch_s=switch,
    )


def test_truth_model_is_consistent() -> None:
    run = simulate_truth(Truth(duration_s=0.6, program=[(0.0, "hold"), (0.1, "fill"), (0.4, "hold")]))
    # the fill reaches about 2000 kPa/s and heats the container gas by several kelvin
    assert 1.5e6 < run.dpb_dt.max() < 2.6e6
    assert run.theta.max() - THETA_A > 3.0
    # p_b = p_i + p_d: the differential pressure follows the rate with the 1.3 ms lag
    k = int(np.argmax(run.t_s > 0.2))
    assert run.p_b[k] - run.p_i[k] > 0
