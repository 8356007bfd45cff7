"""The Kalman estimator's building blocks: model Jacobians, the plain-float EKF step against
filterpy, Joseph-form invariants, the lag compensation and the zero-offset estimator."""

from __future__ import annotations

import math

import numpy as np
import pytest
from filterpy.kalman import ExtendedKalmanFilter

from rtrate.estimators.kalman.core import ContainerEKF
from rtrate.estimators.kalman.model import N_STATE, ContainerModel
from rtrate.estimators.kalman.reference import FilterpyEKFCore, transition
from rtrate.estimators.lagcomp import RateSmoother, lag_compensated_rate, lag_weights
from rtrate.estimators.offset import PdOffsetEstimator
from rtrate.physics import Gas, Tube

GAS = Gas()
TUBE = Tube(54, 0.4e-3, 0.100)
V = 4.0e-5


def _model(mode: str = "ntu") -> ContainerModel:
    return ContainerModel(GAS, TUBE, V, 293.0, tube_gas_temperature=mode)


def _core(model: ContainerModel, cls: type = ContainerEKF) -> ContainerEKF:
    core = cls(model, q_theta=1.0, q_h=0.05, q_b=500.0, var_u=4.0, flow_error=0.002)
    rng = np.random.default_rng(3)
    a = rng.normal(size=(N_STATE, N_STATE))
    p = a @ a.T + np.diag([1600.0, 4.0, 0.1, 4.0, 100.0])
    core.set([2.5e5, 310.0, math.log(1.2), 300.0, 320.0], p)
    return core


@pytest.mark.parametrize("mode", ["ntu", "ambient"])
@pytest.mark.parametrize("u", [800.0, -600.0, 3.0])
def test_linearise_matches_finite_differences(mode: str, u: float) -> None:
    model = _model(mode)
    x0 = (2.5e5, 310.0, 1.2, 300.0, 330.0)  # p, θ, h, θ_s, θ_b
    lin = model.linearise(x0[0], x0[1], x0[2], x0[4], u)

    def f(x: tuple[float, ...], uu: float) -> tuple[float, float]:
        d = model.derivatives(x[0], x[1], x[2], x[3], x[4], uu)
        return d[0], d[1]

    assert lin[0] == pytest.approx(f(x0, u)[0], rel=1e-12)
    assert lin[11] == pytest.approx(f(x0, u)[1], rel=1e-12)
    steps = {0: 1.0, 1: 1e-3, 2: 1e-6, 4: 1e-3}
    # (∂f_p/∂x_j, ∂f_θ/∂x_j) at positions of the tuple
    where = {0: (1, 5), 1: (2, 6), 2: (3, 7), 4: (4, 8)}
    for j, h in steps.items():
        xp = list(x0)
        xm = list(x0)
        xp[j] += h
        xm[j] -= h
        for row in (0, 1):
            numeric = (f(tuple(xp), u)[row] - f(tuple(xm), u)[row]) / (2 * h)
            analytic = lin[where[j][row]]
            assert analytic == pytest.approx(numeric, rel=2e-4, abs=1e-6 * (1 + abs(numeric))), (j, row)
    du = 1e-3
    for row, pos in ((0, 9), (1, 10)):
        numeric = (f(x0, u + du)[row] - f(x0, u - du)[row]) / (2 * du)
        assert lin[pos] == pytest.approx(numeric, rel=2e-4)


def test_lean_step_equals_filterpy_extended_kalman_filter() -> None:
    model = _model()
    lean = _core(model)
    ref = _core(model, FilterpyEKFCore)
    for k in range(20):
        u0, u1 = 400.0 + 10 * k, 410.0 + 10 * k
        lean.predict(0.001, u0, u1, 2.0)
        ref.predict(0.001, u0, u1, 2.0)
        np.testing.assert_allclose(lean.x_array(), ref.x_array(), rtol=1e-12)
        np.testing.assert_allclose(lean.p_array(), ref.p_array(), rtol=1e-9, atol=1e-12)
        s = lean.P[0][0] + 1700.0
        lean.update_scalar(0, 25.0, 1700.0, s)
        ref.update_scalar(0, 25.0, 1700.0, s)
        np.testing.assert_allclose(lean.x_array(), ref.x_array(), rtol=1e-12)
        np.testing.assert_allclose(lean.p_array(), ref.p_array(), rtol=1e-9, atol=1e-12)


def test_filterpy_joseph_update_is_the_one_used() -> None:
    """filterpy's own update (no wrappers) gives the same posterior as the plain floats."""
    model = _model()
    lean = _core(model)
    kf = ExtendedKalmanFilter(dim_x=N_STATE, dim_z=1)
    kf.x = lean.x_array().reshape(N_STATE, 1)
    kf.P = lean.p_array()
    h = np.zeros((1, N_STATE))
    h[0, 0] = 1.0
    kf.update(np.array([[lean.x[0] + 30.0]]), lambda _x: h, lambda x: h @ x, R=np.array([[900.0]]))
    lean.update_scalar(0, 30.0, 900.0, lean.P[0][0] + 900.0)
    np.testing.assert_allclose(lean.p_array(), kf.P, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(lean.x_array(), kf.x.ravel(), rtol=1e-12)


def test_transition_matrix_is_the_lean_cores() -> None:
    model = _model()
    core = _core(model)
    f, q, _ = transition(core, 0.001, 500.0, 520.0)
    p0 = core.p_array()
    core.predict(0.001, 500.0, 520.0)
    np.testing.assert_allclose(core.p_array(), f @ p0 @ f.T + q, rtol=1e-10, atol=1e-12)


def test_joseph_update_with_frozen_states_stays_symmetric_positive_definite() -> None:
    model = _model()
    core = _core(model)
    rng = np.random.default_rng(5)
    for k in range(2000):
        core.predict(0.001, 300.0 * math.sin(k / 50), 300.0 * math.sin((k + 1) / 50))
        frozen = (2,) if k % 3 else (2, 4)
        core.update_scalar(0, float(rng.normal(0, 40)), 1700.0, core.P[0][0] + 1700.0, frozen)
        if k % 64 == 0:
            core.floor_eigenvalues()
    p = core.p_array()
    np.testing.assert_array_equal(p, p.T)
    assert np.linalg.eigvalsh(p).min() > 0.0


def test_lag_compensation_is_exact_for_a_rate_step() -> None:
    # first-order container: du/dt = r_b − β u with r_b stepping to R at t = 0
    beta, rate, dt = 1064.0, 2.0e6, 0.001
    u = [rate / beta * (1.0 - math.exp(-beta * k * dt)) for k in range(6)]
    for k in range(1, 6):
        r_i = beta * u[k]
        r_b, _ = lag_compensated_rate(r_i, u[k] - u[k - 1], dt, beta, 0.0)
        assert r_b == pytest.approx(rate, rel=1e-9)
    # the plain sum dp_i/dt + Δp_d/Δt overshoots by about 25 % one sample after the step
    plain = beta * u[1] + (u[1] - u[0]) / dt
    assert plain > 1.2 * rate


@pytest.mark.parametrize("z", [1e-9, 1e-5, 0.3, 1.0, 7.0, 60.0])
def test_lag_weights_limits(z: float) -> None:
    w, g = lag_weights(z / 0.001, 0.001)
    assert 0.0 <= w <= 1.0
    assert w == pytest.approx(z / math.expm1(z) if z < 50 else 0.0, rel=1e-3, abs=1e-12)
    assert g == pytest.approx((1.0 - w) / (z / 0.001), rel=1e-3)


def test_rate_smoother_follows_a_ramp_without_lag_and_restarts_on_a_step() -> None:
    sm = RateSmoother(1e8, 4.0)
    rng = np.random.default_rng(1)
    out = []
    for k in range(400):
        truth = 1.0e6 - 2.0e6 * k * 0.001 if k < 300 else 5.0e5
        out.append(sm.update(0.001, truth + rng.normal(0, 5e3), (5e3) ** 2) - truth)
    err = np.array(out)
    assert np.sqrt(np.mean(err[50:300] ** 2)) < 2.5e3  # smoothed below the 5 kPa/s noise
    assert abs(np.mean(err[50:300])) < 1e3  # no ramp lag
    assert sm.restarts >= 1
    assert abs(err[302]) < 2e4  # the step is followed at once


def _rest_samples(est: PdOffsetEstimator, p_d: float, slope: float, seconds: float, rng: np.random.Generator,
                  k: float = 0.0075 * 101325.0 / 101325.0) -> None:
    for n in range(int(seconds * 1000)):
        t = n * 0.001
        p_i = 101325.0 + slope * t + rng.normal(0, 30.0)
        est.update(t, p_i, t - 0.0004, p_d + rng.normal(0, 2.0), k, True)


def test_offset_is_learned_at_rest_and_bounded() -> None:
    rng = np.random.default_rng(2)
    est = PdOffsetEstimator(window_s=0.03, rate_limit_pa_s=2000.0, limit_pa=100.0, smoothing=0.3, pd_noise_pa=2.0)
    _rest_samples(est, 40.0, 0.0, 0.5, rng)
    assert est.learned and est.offset_pa == pytest.approx(40.0, abs=1.5)
    assert not est.at_bound
    big = PdOffsetEstimator(window_s=0.03, rate_limit_pa_s=2000.0, limit_pa=100.0, smoothing=0.3, pd_noise_pa=2.0)
    _rest_samples(big, 180.0, 0.0, 0.2, rng)
    assert big.offset_pa == 100.0 and big.at_bound


def test_offset_never_hides_a_real_slow_flow() -> None:
    """A real slow ramp with its small p_d passes the rest test, but the p_i slope explains it."""
    rng = np.random.default_rng(4)
    k = 0.0075
    slope = 1200.0  # Pa/s, below the rest limit
    p_d = slope / (k * 101325.0)  # the p_d that this flow really needs (≈1.6 Pa)
    est = PdOffsetEstimator(window_s=0.03, rate_limit_pa_s=2000.0, limit_pa=100.0, smoothing=0.3, pd_noise_pa=2.0)
    for n in range(1000):
        t = n * 0.001
        est.update(t, 101325.0 + slope * t + rng.normal(0, 30.0), t, p_d + rng.normal(0, 2.0), k, True)
    assert est.learned
    assert abs(est.offset_pa) < 0.6
