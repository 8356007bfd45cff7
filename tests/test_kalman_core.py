"""The Kalman estimator's building blocks: model Jacobians, the plain-float EKF step against
filterpy, Joseph-form invariants, the lag compensation and the zero-offset estimator."""

from __future__ import annotations

import math

import numpy as np
import pytest
from filterpy.kalman import ExtendedKalmanFilter
from hypothesis import example, given, settings
from hypothesis import strategies as st

from rtrate.estimators.kalman.core import _REUSE_MAX_DU_PA, MAX_SUBSTEP_S, ContainerEKF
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

    assert lin.rate_pa_s == pytest.approx(f(x0, u)[0], rel=1e-12)
    assert lin.dtheta_k_s == pytest.approx(f(x0, u)[1], rel=1e-12)
    steps = {0: 1.0, 1: 1e-3, 2: 1e-6, 4: 1e-3}
    # (∂f_p/∂x_j, ∂f_θ/∂x_j)
    where = {0: ("fp_p", "ft_p"), 1: ("fp_theta", "ft_theta"), 2: ("fp_ln_h", "ft_ln_h"),
             4: ("fp_theta_b", "ft_theta_b")}
    for j, h in steps.items():
        xp = list(x0)
        xm = list(x0)
        xp[j] += h
        xm[j] -= h
        for row in (0, 1):
            numeric = (f(tuple(xp), u)[row] - f(tuple(xm), u)[row]) / (2 * h)
            analytic = getattr(lin, where[j][row])
            assert analytic == pytest.approx(numeric, rel=2e-4, abs=1e-6 * (1 + abs(numeric))), (j, row)
    du = 1e-3
    for row, name in ((0, "fp_u"), (1, "ft_u")):
        numeric = (f(x0, u + du)[row] - f(x0, u - du)[row]) / (2 * du)
        assert getattr(lin, name) == pytest.approx(numeric, rel=2e-4)


# (u_a, Δu, δ transient) over 1 ms steps: held flow, filling, venting, a fast ramp
_STEPS = [(400.0, 10.0, 2.0), (-600.0, -50.0, -20.0), (2000.0, 300.0, 0.0), (900.0, 150.0, 120.0)]


def _driven(core: ContainerEKF) -> ContainerEKF:
    core.chamber_drive, core.chamber_drive_gain = 3.0, -0.5
    return core


@pytest.mark.parametrize("mode", ["ntu", "ambient"])
@pytest.mark.parametrize(("ua", "du", "transient"), _STEPS)
@pytest.mark.parametrize("dt", [0.001, MAX_SUBSTEP_S])
def test_lean_mean_agrees_with_an_independent_rk4_integration(
    mode: str, ua: float, du: float, transient: float, dt: float
) -> None:
    """x⁻ of the closed-form step against filterpy's predict with an RK4 mean (reference.py).

    The lean step is second order, the RK4 reference fourth: over 1 ms they agree to about
    1e-4 of the increment of p_i and θ, the difference growing as Δt² relative to the
    increment (MAX_SUBSTEP_S, the longest step taken whole, is 2.5 ms: 6.25×); a dropped or
    mis-signed term of the step (the Δt²/2 A f term, the a01 ∫(θ − θ₀) coupling, b1 Δu)
    moves p_i or θ by 1e-3 to 1e-2 at 1 ms, more over a longer step.
    """
    model = _model(mode)
    lean, ref = _driven(_core(model)), _driven(_core(model, FilterpyEKFCore))
    x0 = lean.x_array()
    du *= dt / 0.001  # the same input ramp rate
    lean.predict(dt, ua, ua + du, transient)
    ref.predict(dt, ua, ua + du, transient)
    d_lean, d_ref = lean.x_array() - x0, ref.x_array() - x0
    assert d_lean[2] == d_ref[2] == 0.0  # ln h: a random walk
    growth = (dt / 0.001) ** 2
    for i, rel in ((0, 3e-4), (1, 3e-4), (3, 5e-3), (4, 1e-6)):
        assert d_lean[i] == pytest.approx(d_ref[i], rel=rel * growth), i
    # the covariance: the same F and Q, filterpy's F P Fᵀ + Q against the sparse products
    np.testing.assert_allclose(lean.p_array(), ref.p_array(), rtol=1e-12, atol=1e-12)


def test_a_sample_step_up_to_max_substep_is_predicted_whole_a_longer_gap_in_equal_steps() -> None:
    """A 500 Hz sample step (2 ms) is one prediction; a 6 ms gap three equal ones of 2 ms
    (the fewest no longer than MAX_SUBSTEP_S), the input interpolated linearly, the
    transient correction left out of a cut gap -- what the estimator's cost per sample at
    500 Hz and its accuracy after a lost frame rest on (bench/README.md)."""
    model = _model()
    whole, by_hand = _driven(_core(model)), _driven(_core(model))
    whole.predict(0.002, 400.0, 440.0, 5.0)
    by_hand._substep(0.002, 400.0, 440.0, 5.0, None)
    assert whole.x == by_hand.x and whole.P == by_hand.P
    gap, steps = _driven(_core(model)), _driven(_core(model))
    gap.predict(0.006, 400.0, 460.0, 5.0)
    for k in range(3):
        steps._substep(0.002, 400.0 + 20.0 * k, 400.0 + 20.0 * (k + 1), 0.0, None)
    np.testing.assert_allclose(gap.x_array(), steps.x_array(), rtol=1e-15)
    np.testing.assert_allclose(gap.p_array(), steps.p_array(), rtol=1e-13, atol=1e-20)


@pytest.mark.parametrize("mode", ["ntu", "ambient"])
def test_transient_correction_matches_integrating_the_exponential_input(mode: str) -> None:
    """b D of the lean step against RK4 with u(t) the container's exponential response."""
    model = _model(mode)
    shifts = []
    for cls in (ContainerEKF, FilterpyEKFCore):
        plain, bent = _driven(_core(model, cls)), _driven(_core(model, cls))
        plain.predict(0.001, 300.0, 700.0, 0.0)
        bent.predict(0.001, 300.0, 700.0, 400.0)
        shifts.append(bent.x_array() - plain.x_array())
    lean, ref = shifts
    assert abs(ref[0]) > 5.0  # Pa: a correction the test can see
    assert lean[0] == pytest.approx(ref[0], rel=0.02)
    assert lean[1] == pytest.approx(ref[1], rel=0.05)


def test_lean_step_equals_filterpy_extended_kalman_filter() -> None:
    """From the same x and P each step: x⁻ close to the RK4 reference, P⁻ and the update
    (filterpy's own Joseph form) equal to rounding."""
    model = _model()
    lean = _core(model)
    ref = _core(model, FilterpyEKFCore)
    for k in range(20):
        u0, u1 = 400.0 + 10 * k, 410.0 + 10 * k
        ref.set(lean.x, lean.P)
        x0 = lean.x_array()
        lean.predict(0.001, u0, u1, 2.0)
        ref.predict(0.001, u0, u1, 2.0)
        np.testing.assert_allclose(lean.x_array() - x0, ref.x_array() - x0, rtol=3e-4, atol=1e-9)
        np.testing.assert_allclose(lean.p_array(), ref.p_array(), rtol=1e-9, atol=1e-12)
        ref.set(lean.x, lean.P)
        s = lean.P[0][0] + 1700.0
        lean.update_scalar(0, 25.0, 1700.0, s)
        ref.update_scalar(0, 25.0, 1700.0, s)
        np.testing.assert_allclose(lean.x_array(), ref.x_array(), rtol=1e-12)
        np.testing.assert_allclose(lean.p_array(), ref.p_array(), rtol=1e-9, atol=1e-12)


@settings(max_examples=300, deadline=None)
@given(mode=st.sampled_from(["ntu", "ambient"]), ua_q=st.integers(-120_000, 120_000),
       du_q=st.integers(-160, 160), transient=st.floats(-5.0, 5.0))
@example(mode="ntu", ua_q=322, du_q=-13, transient=-5.0)  # the increment of p_i nearly cancels
def test_a_step_from_the_last_estimates_linearisation_is_the_fresh_step(
    mode: str, ua_q: int, du_q: int, transient: float
) -> None:
    """predict() given the model at (x, u_a), as the estimator passes it, against predict()
    linearising at (x, u_m) itself: for |u_m − u_a| ≤ _REUSE_MAX_DU_PA x⁻ − x within 1 % (f
    shifted to u_m to first order; the worst case is u crossing zero, where the inflow
    temperature switches) or within 1e-4 σ_i where the increment nearly cancels (u_a = 80.5,
    u_m = 78.9 Pa, a cooling transient: dp_i −0.031 Pa, off by 0.002 Pa against σ 267 Pa),
    and P⁻ within 1 % of σ_i σ_j (A and b at u_a); beyond, the step linearises again and is
    bit for bit the fresh one.

    u in steps of 0.25 Pa (p_d is quantised; a flow of 1e-300 kg/s overflows the tube's NTU)."""
    ua, du = 0.25 * ua_q, 0.25 * du_q
    model = _model(mode)
    fresh, reused = _driven(_core(model)), _driven(_core(model))
    x0 = fresh.x_array()
    p, th, ln_h, _, thb = fresh.x
    fresh.predict(0.001, ua, ua + du, transient)
    reused.predict(0.001, ua, ua + du, transient, model.linearise(p, th, ln_h, thb, ua))
    if abs(0.5 * du) > _REUSE_MAX_DU_PA:
        assert reused.x == fresh.x and reused.P == fresh.P
        return
    d_fresh, d_reused = fresh.x_array() - x0, reused.x_array() - x0
    sd = np.sqrt(np.diag(fresh.p_array()))
    assert np.all(np.abs(d_reused - d_fresh) <= 0.01 * np.abs(d_fresh) + 1e-4 * sd)
    assert np.all(np.abs(reused.p_array() - fresh.p_array()) <= 0.01 * np.outer(sd, sd))


def test_without_a_sensor_the_lag_state_is_left_out_exactly() -> None:
    """sensor=False drops θ_s from P; the other states come out bit for bit the same."""
    model = _model()
    full = _core(model)
    lean = ContainerEKF(model, q_theta=1.0, q_h=0.05, q_b=500.0, var_u=4.0, flow_error=0.002, sensor=False)
    lean.set(full.x, full.P)
    full.set(full.x, lean.P)  # the same start: θ_s uncorrelated
    rng = np.random.default_rng(7)
    keep = [0, 1, 2, 4]
    for k in range(200):
        u0, u1 = 300.0 * math.sin(k / 30), 300.0 * math.sin((k + 1) / 30)
        for core in (full, lean):
            core.predict(0.001, u0, u1, 1.0)
        nu = float(rng.normal(0, 40))
        for core in (full, lean):
            core.update_scalar(0, nu, 1700.0, core.P[0][0] + 1700.0, (2,) if k % 2 else ())
        np.testing.assert_array_equal(lean.x_array()[keep], full.x_array()[keep])
        np.testing.assert_array_equal(lean.p_array()[np.ix_(keep, keep)], full.p_array()[np.ix_(keep, keep)])
    p = lean.p_array()
    assert not p[3, keep].any() and not p[keep, 3].any()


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
