"""Sensor models: sampling phase and clock, latency and jitter, noise, offset and drift,
ADC clipping and quantisation, the slow temperature sensor's lag, lost frames and outages.

Every sensor samples the truth at its own instants t_k = φ + k T (1 + ppm·1e-6) and its
frame is received at t_k + latency + U(0, jitter) (bus arbitration and driver delay only
ever add). Pressures are taken from the per-step trajectory by linear interpolation (the
step is 20 µs, four orders below the dynamics' curvature scale). A lost frame still
advances the sender's alive counter (it was sent, the bus or receiver lost it), so an
outage longer than three frames shows as a counter jump. Randomness comes from one
seeded generator per sensor, so changing one sensor's settings never reshuffles another.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from rtrate.sim.params import PressureSensorParams, TemperatureSensorParams

FloatArray = npt.NDArray[np.float64]
STREAM_PI, STREAM_PD, STREAM_TI, STREAM_BACKGROUND = 1, 2, 3, 4


@dataclass(frozen=True, slots=True)
class SensorStream:
    """One sensor's output in simulation time: a value per sampling instant (SI)."""

    name: str  # "pi", "pd" or "ti"
    sample_time_s: FloatArray  # when the sensor sampled the truth
    timestamp_s: FloatArray  # when its frame was received (the log's time, minus t0)
    true_value: FloatArray  # the truth at the sampling instant (Pa or K)
    value: FloatArray  # what the sensor reports: lag, offset, drift, noise, ADC (Pa or K)
    counter: npt.NDArray[np.uint8]  # alive counter of each frame
    sent: npt.NDArray[np.bool_]  # False where the frame was lost
    phase_s: float  # φ, the first sampling instant


def stream_rng(seed: int, stream: int) -> np.random.Generator:
    """The independent, reproducible generator of one sensor (or the background traffic)."""
    return np.random.default_rng([seed, stream])


def sampling_times_s(
    period_s: float, phase_s: float, clock_ppm: float, duration_s: float
) -> FloatArray:
    """Sampling instants φ + k T (1 + ppm·1e-6) within [0, duration]."""
    period = period_s * (1.0 + clock_ppm * 1e-6)
    count = math.floor((duration_s - phase_s) / period + 1e-9) + 1
    return phase_s + period * np.arange(max(count, 0), dtype=np.float64)


def _lost_mask(
    rng: np.random.Generator, t_s: FloatArray, probability: float,
    outages: tuple[tuple[float, float], ...],
) -> npt.NDArray[np.bool_]:
    lost = rng.random(t_s.size) < probability
    for start, duration in outages:
        lost |= (t_s >= start) & (t_s < start + duration)
    return lost


def _adc(value: FloatArray, lo: float, hi: float, bits: int) -> FloatArray:
    """Clip to the ADC range and round to its LSB = (hi − lo)/(2^bits − 1)."""
    lsb = (hi - lo) / (2**bits - 1)
    return lo + np.rint((np.clip(value, lo, hi) - lo) / lsb) * lsb


def pressure_stream(
    name: str, p: PressureSensorParams, t_grid_s: FloatArray, truth: FloatArray,
    duration_s: float, rng: np.random.Generator,
) -> SensorStream:
    """A pressure sensor sampling ``truth`` (given on ``t_grid_s``)."""
    phase = float(rng.uniform(0.0, p.period_s)) if p.phase_s is None else p.phase_s
    t_k = sampling_times_s(p.period_s, phase, p.clock_ppm, duration_s)
    jitter = rng.uniform(0.0, p.jitter_s, t_k.size) if p.jitter_s > 0.0 else np.zeros(t_k.size)
    noise = rng.standard_normal(t_k.size)
    lost = _lost_mask(rng, t_k, p.loss_probability, p.outages)
    true_value = np.interp(t_k, t_grid_s, truth)
    # reading = truth + offset + drift·t + σ·n, then ADC clipping and quantisation
    reading = true_value + p.offset_pa + p.drift_pa_s * t_k + p.noise_pa * noise
    return SensorStream(
        name=name, sample_time_s=t_k, timestamp_s=t_k + p.latency_s + jitter,
        true_value=true_value, value=_adc(reading, p.adc_min_pa, p.adc_max_pa, p.adc_bits),
        counter=(np.arange(t_k.size) % 16).astype(np.uint8), sent=~lost, phase_s=phase,
    )


def first_order_lag(t_grid_s: FloatArray, signal: FloatArray, tau_s: float) -> FloatArray:
    """y' = (u − y)/τ on a uniform grid, y(0) = u(0) (exact for u held over each step)."""
    if tau_s <= 0.0 or signal.size < 2:
        return signal.copy()
    h = float(t_grid_s[1] - t_grid_s[0])
    alpha = 1.0 - math.exp(-h / tau_s)
    out = [0.0] * signal.size
    y = out[0] = float(signal[0])
    for k, u in enumerate(signal[:-1].tolist(), start=1):
        # y_k = y_{k−1} + α (u_{k−1} − y_{k−1}),  α = 1 − e^(−h/τ)
        y += alpha * (u - y)
        out[k] = y
    return np.array(out, dtype=np.float64)


def temperature_stream(
    p: TemperatureSensorParams, t_grid_s: FloatArray, theta_k: FloatArray,
    duration_s: float, rng: np.random.Generator,
) -> SensorStream:
    """The slow container gas temperature sensor: first-order lag τ, noise, offset."""
    phase = float(rng.uniform(0.0, p.period_s)) if p.phase_s is None else p.phase_s
    t_k = sampling_times_s(p.period_s, phase, 0.0, duration_s)
    jitter = rng.uniform(0.0, p.jitter_s, t_k.size) if p.jitter_s > 0.0 else np.zeros(t_k.size)
    noise = rng.standard_normal(t_k.size)
    lost = _lost_mask(rng, t_k, p.loss_probability, p.outages)
    lagged = np.interp(t_k, t_grid_s, first_order_lag(t_grid_s, theta_k, p.time_constant_s))
    return SensorStream(
        name="ti", sample_time_s=t_k, timestamp_s=t_k + p.latency_s + jitter,
        true_value=np.interp(t_k, t_grid_s, theta_k),
        value=lagged + p.offset_k + p.noise_k * noise,
        counter=(np.arange(t_k.size) % 16).astype(np.uint8), sent=~lost, phase_s=phase,
    )
