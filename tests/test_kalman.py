"""KalmanEstimator on measurements of the small truth model (tests/test_kalman_truth.py)."""

from __future__ import annotations

import dataclasses
import math
from functools import cache

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rtrate.config.model import BUNDLED_CONFIG_PATH, Config, InputConfig, load_config
from rtrate.errors import ConfigError
from rtrate.estimators import make_estimator
from rtrate.estimators.isothermal import IsothermalEstimator
from rtrate.estimators.kalman.estimator import KalmanEstimator
from rtrate.values import (
    HEALTH_CORRECTION_UNAVAILABLE,
    HEALTH_FILTER_RESET,
    HEALTH_LAMINAR_LIMIT,
    HEALTH_TEMP_SENSOR_USED,
    Estimate,
    Health,
    Measurement,
)

try:  # tests/ is a package
    from .test_kalman_truth import THETA_A, Run, Truth, simulate_truth
except ImportError:  # pragma: no cover - tests/ on sys.path instead
    from test_kalman_truth import THETA_A, Run, Truth, simulate_truth  # type: ignore[no-redef]

BASE = load_config(BUNDLED_CONFIG_PATH)
SHORT = [(0.0, "hold"), (0.3, "fill"), (0.6, "hold"), (0.75, "exhaust")]


def kalman_config(rate_output: str | None = None, theta_sensor: bool = False, **kalman: object) -> Config:
    """The bundled config with the Kalman estimator; the tube gas at ambient, as in the truth model."""
    kalman.setdefault("tube_gas_temperature", "ambient")
    kc = dataclasses.replace(BASE.estimator.kalman, **kalman)
    est = dataclasses.replace(BASE.estimator, kind="kalman", kalman=kc, rate_output=rate_output)
    can = BASE.can
    if theta_sensor:
        can = dataclasses.replace(can, theta_i=InputConfig(
            "theta_i", "TI_SENSOR", "TI_Temperature", "TI_Counter", "TI_CRC", True, 0xFF52))
    return dataclasses.replace(BASE, estimator=est, can=can)


@cache
def truth(duration: float = 1.0, seed: int = 1, **kw: object) -> Run:
    return simulate_truth(Truth(duration_s=duration, program=list(SHORT), **kw), seed)  # type: ignore[arg-type]


def run(est, r: Run) -> list[Estimate]:  # type: ignore[no-untyped-def]
    return [est.update(m) for m in r.measurements]


def settled_error(r: Run, out: list[Estimate], target: np.ndarray | None = None) -> tuple[float, float]:
    """(RMS, p99) of |error| in % of peak, leaving out the start and 5 ms after switches."""
    target = r.dpb_dt if target is None else target
    rate = np.array([o.rate_pa_s for o in out])
    keep = r.t_s > 0.05
    for ts in r.switch_s:
        keep &= ~((r.t_s >= ts) & (r.t_s < ts + 0.005))
    err = np.abs(rate - target)[keep] / np.abs(r.dpb_dt).max() * 100.0
    return float(np.sqrt(np.mean(err**2))), float(np.percentile(err, 99))


# -- invariants -------------------------------------------------------------------------
def test_covariance_stays_symmetric_positive_definite_with_gated_outliers() -> None:
    r = truth()
    est = KalmanEstimator(kalman_config())
    rng = np.random.default_rng(7)
    for k, m in enumerate(r.measurements):
        if rng.random() < 0.02:
            m = dataclasses.replace(m, p_i_pa=m.p_i_pa + rng.choice([-1, 1]) * 20 * 40.0)
        est.update(m)
        if k % 25 == 0:
            p = est.P
            np.testing.assert_array_equal(p, p.T)
            assert np.linalg.eigvalsh(p).min() > 0.0, k
    assert est.rejections >= 10
    assert est.resets == 0


def test_gate_rejects_a_20_sigma_p_i_spike() -> None:
    r = truth()
    clean = KalmanEstimator(kalman_config())
    spiked = KalmanEstimator(kalman_config())
    k_spike = int(np.searchsorted(r.t_s, 0.45))  # mid-application
    for k, m in enumerate(r.measurements):
        a = clean.update(m)
        if k == k_spike:
            m = dataclasses.replace(m, p_i_pa=m.p_i_pa + 20 * 40.0)
        b = spiked.update(m)
        if k == k_spike:
            assert spiked.rejections == clean.rejections + 1
            # rejected: the state kept its prior, a few pascals from the clean posterior,
            # not the 800 Pa of the spike
            assert abs(spiked.x[0] - clean.x[0]) < 40.0
            assert b.rate_pa_s == pytest.approx(a.rate_pa_s, abs=3e3)
            assert b.health == a.health
        if k == k_spike + 50:
            assert abs(spiked.x[0] - clean.x[0]) < 5.0


def test_reset_clears_the_state_and_restarts_degraded_until_converged() -> None:
    r = truth()
    est = KalmanEstimator(kalman_config())
    k0 = int(np.searchsorted(r.t_s, 0.45))
    for m in r.measurements[:k0]:
        est.update(m)
    est.reset()
    assert not est.initialised
    np.testing.assert_array_equal(est.x, np.zeros(5))
    first = est.update(r.measurements[k0 + 20])
    assert first.health is Health.INITIALISING
    assert est.x[0] == r.measurements[k0 + 20].p_i_pa
    later = [est.update(m) for m in r.measurements[k0 + 21:]]
    assert later[0].health is Health.DEGRADED and later[0].health_bits & HEALTH_FILTER_RESET
    assert any(o.health is Health.OK for o in later)


def test_filter_resets_itself_when_time_goes_backwards_or_jumps() -> None:
    r = truth()
    est = KalmanEstimator(kalman_config())
    ms = r.measurements
    for m in ms[:300]:
        est.update(m)
    back = est.update(dataclasses.replace(ms[300], timestamp_s=ms[299].timestamp_s - 0.0005))
    assert est.resets == 1 and back.health is Health.INITIALISING
    for m in ms[301:400]:
        est.update(m)
    jumped = est.update(ms[450])  # a 50 ms gap: longer than max_gap_s
    assert est.resets == 2 and jumped.health is Health.INITIALISING
    after = est.update(ms[451])
    assert after.health_bits & HEALTH_FILTER_RESET or after.health is Health.OK


def test_lost_frames_are_bridged_without_a_reset() -> None:
    r = truth(lost_pd=0.05, lost_pi=0.05)
    est = KalmanEstimator(kalman_config())
    out = run(est, r)
    assert est.resets == 0
    avail = np.mean([o.health in (Health.OK, Health.DEGRADED) for o in out])
    assert avail > 0.98
    rms, _ = settled_error(r, out)
    assert rms < 1.0


# -- accuracy and robustness --------------------------------------------------------------
def test_accuracy_and_gain_over_the_isothermal_formula() -> None:
    r = truth()
    k_rms, k_p99 = settled_error(r, run(KalmanEstimator(kalman_config()), r))
    i_rms, _ = settled_error(r, run(IsothermalEstimator(BASE), r))
    assert k_rms < 0.6 and k_p99 < 2.0
    assert i_rms > 2.5 * k_rms


def test_converges_from_a_wrong_initial_temperature() -> None:
    r = truth()
    est = KalmanEstimator(kalman_config())
    ms = r.measurements
    est.update(ms[0])
    x, p = est.x, est.P
    x[1] += 15.0  # θ 15 K off, and the filter told so
    p[1, 1] = 10.0**2
    est.ekf.set(x, p)
    for m in ms[1:200]:
        est.update(m)
    assert abs(est.x[1] - THETA_A) < 0.5


def test_agrees_with_the_isothermal_estimator_when_the_container_is_isothermal() -> None:
    r = truth(hs_w_k=500.0)  # h·S → ∞ (thermal time constant 70 µs): θ stays at θ_a
    assert np.abs(r.theta - THETA_A).max() < 0.3
    # the filter told so (h·S = 500 W/K: its stiff θ mode is integrated exponentially)
    cfg = kalman_config("dpi_dt")
    cfg = dataclasses.replace(cfg, device=dataclasses.replace(cfg.device, heat_transfer_w_k=500.0))
    est = KalmanEstimator(cfg)
    out = run(est, r)
    assert np.abs([o.temperature_k - THETA_A for o in out]).max() < 0.5
    kal = np.array([o.rate_pa_s for o in out])
    iso = np.array([o.rate_pa_s for o in run(IsothermalEstimator(BASE), r)])
    keep = r.t_s > 0.05
    peak = np.abs(r.dpb_dt).max()
    diff = np.sqrt(np.mean((kal - iso)[keep] ** 2)) / peak * 100
    assert diff < 1.5  # the compressible flow law accounts for most of it (p_d/(2 p_i))
    err_k = np.sqrt(np.mean((kal - r.dpi_dt)[keep] ** 2))
    err_i = np.sqrt(np.mean((iso - r.dpi_dt)[keep] ** 2))
    assert err_k <= err_i


@pytest.mark.parametrize("hs", [2.24, 0.56])
def test_robust_to_heat_transfer_wrong_by_a_factor_of_two(hs: float) -> None:
    r = truth(hs_w_k=hs)
    est = KalmanEstimator(kalman_config())
    out = run(est, r)
    k_rms, k_p99 = settled_error(r, out)
    i_rms, _ = settled_error(r, run(IsothermalEstimator(BASE), r))
    assert k_rms < 0.8 and k_p99 < 3.0
    assert i_rms > 2.5 * k_rms
    # the estimate of h·S moved from the nominal 1.12 W/K towards the truth
    assert abs(est.x[2] - math.log(hs)) < abs(math.log(1.12 / hs))


def test_robust_to_a_differential_pressure_offset() -> None:
    r = truth(pd_offset_pa=40.0)
    est = KalmanEstimator(kalman_config())
    out = run(est, r)
    assert est.offset.learned
    assert est.offset.offset_pa == pytest.approx(40.0, abs=2.0)
    assert out[-1].pd_offset_pa == pytest.approx(est.offset.offset_pa)
    k_rms, _ = settled_error(r, out)
    assert k_rms < 0.8


def test_rate_output_dpi_dt_is_the_container_rate() -> None:
    r = truth()
    out = run(KalmanEstimator(kalman_config("dpi_dt")), r)
    rms_i, _ = settled_error(r, out, r.dpi_dt)
    assert rms_i < 0.6


def test_temperature_sensor_is_used_when_configured() -> None:
    r = truth(theta_sensor=True)
    assert r.measurements[0].theta_sensor_k is not None
    out = run(KalmanEstimator(kalman_config(theta_sensor=True)), r)
    assert out[-1].health_bits & HEALTH_TEMP_SENSOR_USED
    rms, _ = settled_error(r, out)
    assert rms < 0.8


# -- health ----------------------------------------------------------------------------
def test_diagnostics_are_filled() -> None:
    r = truth()
    est = KalmanEstimator(kalman_config())
    out = run(est, r)
    k = int(np.searchsorted(r.t_s, 0.4))
    o = out[k]
    assert o.heat_transfer_w_k > 0.0
    assert o.reynolds > 100.0
    assert 1e-4 < o.time_constant_s < 2e-3
    assert math.isfinite(o.pd_offset_pa) and math.isfinite(o.temp_innovation_k)
    assert any(abs(x.temp_innovation_k) > 0 for x in out)
    assert out[0].health is Health.INITIALISING
    assert o.temperature_k == pytest.approx(r.theta[k], abs=1.5)


def test_laminar_limit_degrades_and_reports_the_reynolds_number() -> None:
    est = KalmanEstimator(kalman_config())
    t = 0.0
    for _ in range(30):
        t += 0.001
        est.update(Measurement(t, 101325.0, 0.0, None, t - 0.0003))
    p_i = 101325.0
    out = None
    for _ in range(5):
        t += 0.001
        p_i += 3.0e3
        out = est.update(Measurement(t, p_i, 4000.0, None, t - 0.0003))
    assert out is not None
    assert out.reynolds > 2000.0
    assert out.health is Health.DEGRADED and out.health_bits & HEALTH_LAMINAR_LIMIT


_bad_float = st.sampled_from([math.nan, math.inf, -math.inf])


@st.composite
def _garbage(draw: st.DrawFn) -> dict[str, object]:
    field = draw(st.sampled_from(["p_i_pa", "p_d_pa", "timestamp_s", "theta_sensor_k", "p_i_timestamp_s", "negative"]))
    if field == "negative":
        return {"p_i_pa": -draw(st.floats(0.0, 1e6))}
    return {field: draw(_bad_float)}


@settings(max_examples=60, deadline=None)
@given(bad=st.lists(_garbage(), min_size=1, max_size=5), where=st.integers(40, 80))
def test_invalid_input_never_yields_ok(bad: list[dict[str, object]], where: int) -> None:
    r = truth()
    est = KalmanEstimator(kalman_config())
    ms = r.measurements
    for m in ms[:where]:
        est.update(m)
    for i, change in enumerate(bad):
        m = dataclasses.replace(ms[where + i], **change)  # type: ignore[arg-type]
        out = est.update(m)
        assert out.health is not Health.OK
        assert out.health_bits & HEALTH_CORRECTION_UNAVAILABLE
        assert not math.isfinite(out.rate_pa_s)
    nxt = est.update(ms[where + len(bad)])
    assert math.isfinite(nxt.rate_pa_s)


# -- wiring ----------------------------------------------------------------------------
def test_make_estimator_chooses_by_kind() -> None:
    est = make_estimator(kalman_config())
    assert isinstance(est, KalmanEstimator) and est.name == "kalman"
    assert isinstance(make_estimator(BASE), IsothermalEstimator)


def test_bundled_config_kalman_section_is_validated() -> None:
    kc = BASE.estimator.kalman
    assert kc.gate_sigma == 5.0 and kc.pd_offset_limit_pa == 100.0
    text = BUNDLED_CONFIG_PATH.read_text().replace("    gate_sigma: 5.0", "    gate_sigma: 5.0\n    gate_sigmaa: 3.0")
    with pytest.raises(ConfigError, match="gate_sigmaa"):
        from rtrate.config.model import parse_config

        parse_config(text, source=BUNDLED_CONFIG_PATH)


def test_config_file_lists_every_kalman_parameter_at_its_default() -> None:
    import yaml

    from rtrate.config.schema import Section
    from rtrate.estimators.kalman.params import parse_kalman_config

    listed = yaml.safe_load(BUNDLED_CONFIG_PATH.read_text())["estimator"]["kalman"]
    defaults = parse_kalman_config(Section({}, "estimator.kalman"))
    names = [f.name for f in dataclasses.fields(defaults)]
    assert sorted(listed) == sorted(names)
    assert BASE.estimator.kalman == defaults


def test_isothermal_dpb_dt_option_compensates_the_lag() -> None:
    r = truth()
    lagged = IsothermalEstimator(BASE)
    cfg = dataclasses.replace(BASE, estimator=dataclasses.replace(BASE.estimator, rate_output="dpb_dt"))
    compensated = IsothermalEstimator(cfg)
    a = np.array([o.rate_pa_s for o in run(lagged, r)])
    b = np.array([o.rate_pa_s for o in run(compensated, r)])
    # just after the valve opens, dp_i/dt still lags dp_b/dt by T ≈ 1 ms (the isothermal
    # β = K p_i misses the container's adiabatic first response, γ K p_i, so not exactly)
    window = (r.t_s > 0.3005) & (r.t_s < 0.306)
    err_a = np.abs(a - r.dpb_dt)[window].mean()
    err_b = np.abs(b - r.dpb_dt)[window].mean()
    assert err_b < 0.75 * err_a
    compensated.reset()
    assert compensated.update(r.measurements[0]).rate_pa_s == lagged.update(r.measurements[0]).rate_pa_s
