"""The same filter on filterpy's ExtendedKalmanFilter and UnscentedKalmanFilter.

Drop-in replacements for rtrate.estimators.kalman.core.ContainerEKF (same x, P, predict,
update_scalar), used by tests/test_kalman_core.py to check the plain-float step against
filterpy and by bench/kalman_step.py to compare cost and accuracy:
``KalmanEstimator(config, core="filterpy-ekf" | "filterpy-ukf")``. Not for the hot path.

EKF: the model's Jacobian at (x, u_m) gives F = I + Δt A (the θ mode exact, as the lean
core); filterpy's ``predict()`` propagates P = F P Fᵀ + Q, and its ``predict_x`` is this
module's own integration of the mean: classical RK4 on the model's derivatives
(``ContainerModel.derivatives``, not the lean core's closed-form step) with the input
u(t) = u_a + (u_b − u_a − δ) t/Δt + δ (1 − e^(−βt))/(1 − e^(−βΔt)) over the step (δ: the
transient part of Δu, β = ∂f_p/∂u), so that the lean step's mean is checked against an
independent integration. ``update()`` is filterpy's Joseph-form update with H = e_i;
filterpy has no consider parameters, so an update with frozen states is done here with
the same Joseph formula.

UKF: Van der Merwe's scaled sigma points (α = 0.5, β = 2, κ = 0) through the nonlinear
step (explicit midpoint rule on the model's derivatives), the same Q; the measurement is
linear, so its update equals the EKF's up to the prior.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import Any

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter, MerweScaledSigmaPoints, UnscentedKalmanFilter

from rtrate.estimators.kalman.core import MAX_SUBSTEP_S, ContainerEKF, _phis
from rtrate.estimators.kalman.model import N_STATE, ContainerModel, Linearisation

_NOMINAL_DT_S = 0.001
_RK4_STEPS = 4  # per prediction step of at most MAX_SUBSTEP_S (θ relaxes over tens of ms)


def transition(core: ContainerEKF, dt: float, ua: float, ub: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(F (5,5), Q (5,5), b (5,)) of one step from the current core.x, as ContainerEKF builds them."""
    model = core.model
    p, th, h, _, thb = core.x
    um = 0.5 * (ua + ub)
    a = np.zeros((N_STATE, N_STATE))
    b = np.zeros(N_STATE)
    model.jacobians(p, th, h, thb, um, a, b)
    a[4, 4] += core.chamber_drive_gain
    f = np.eye(N_STATE) + dt * a
    # the stiff θ mode exactly, as ContainerEKF._substep
    phi1, phi2, _ = _phis(dt * a[1, 1])
    f[1, :] = dt * phi1 * a[1, :]
    f[1, 1] = 1.0 + dt * a[1, 1] * phi1
    f[0, 1] = a[0, 1] * dt * phi1
    for j in (0, 2, 4):
        f[0, j] += a[0, 1] * dt * dt * phi2 * a[1, j]
    b = b.copy()
    b[1] *= phi1
    q = np.zeros((N_STATE, N_STATE))
    q[1, 1] = dt * core.q_theta
    q[2, 2] = dt * core.q_h
    q[4, 4] = dt * core.q_b
    q += dt * dt * core.var_u * np.outer(b, b)
    qf = dt * core.flow_error * b[0] * um
    qi = dt * core.integration_error * b[0] * (ub - ua)
    q[0, 0] += qf * qf + qi * qi
    if not core.sensor:  # the lean core keeps θ_s out of P without a TI_SENSOR
        f[3, :] = 0.0
        f[3, 3] = 1.0
    return f, q, b


def integrate_mean(core: ContainerEKF, dt: float, ua: float, ub: float, du_transient: float) -> np.ndarray:
    """x⁻: dx/dt = f(x, u(t)) over Δt by classical RK4, u(t) as in the module docstring.

    dθ_b/dt carries the chamber drive linearised at the start, drive + gain (θ_b − θ_b0),
    as the lean core's; d ln h/dt = 0.
    """
    model = core.model
    x0 = np.array(core.x)
    thb0 = x0[4]
    drive, gain = core.chamber_drive, core.chamber_drive_gain
    beta = model.linearise(x0[0], x0[1], x0[2], thb0, 0.5 * (ua + ub)).fp_u
    z = beta * dt
    ramp = (ub - ua - du_transient) / dt

    def u_at(t: float) -> float:
        shape = t / dt if abs(z) < 1e-12 else math.expm1(-beta * t) / math.expm1(-z)
        return ua + ramp * t + du_transient * shape

    def f(x: np.ndarray, t: float) -> np.ndarray:
        dp, dth, dths, dthb = model.derivatives(x[0], x[1], x[2], x[3], x[4], u_at(t))
        return np.array([dp, dth, 0.0, dths, dthb + drive + gain * (x[4] - thb0)])

    h = dt / _RK4_STEPS
    x = x0
    for k in range(_RK4_STEPS):
        t = k * h
        k1 = f(x, t)
        k2 = f(x + 0.5 * h * k1, t + 0.5 * h)
        k3 = f(x + 0.5 * h * k2, t + 0.5 * h)
        k4 = f(x + h * k3, t + h)
        x = x + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


class _NumpyCore(ContainerEKF, ABC):
    """Shared parts: x and P kept as lists (the estimator's interface), numpy inside."""

    def predict(
        self, dt: float, u0: float, u1: float, du_transient: float = 0.0,
        lin_u0: Linearisation | None = None,
    ) -> None:
        """As ContainerEKF.predict; ``lin_u0`` is not used (the model is linearised at u_m)."""
        if dt <= MAX_SUBSTEP_S:  # the lean core's steps, so that the two compare step by step
            self._numpy_step(dt, u0, u1, du_transient)
            return
        n = math.ceil(dt / MAX_SUBSTEP_S)
        for i in range(n):
            self._numpy_step(dt / n, u0 + (u1 - u0) * i / n, u0 + (u1 - u0) * (i + 1) / n, 0.0)

    @abstractmethod
    def _numpy_step(self, dt: float, ua: float, ub: float, du_transient: float) -> None:
        """One prediction of at most the nominal sample step: filterpy's EKF or UKF."""

    def _joseph(self, i: int, nu: float, r_var: float, s: float, frozen: tuple[int, ...]) -> None:
        p = np.array(self.P)
        k = p[:, i] / s
        for j in frozen:
            k[j] = 0.0
        x = np.array(self.x) + k * nu
        ikh = np.eye(N_STATE)
        ikh[:, i] -= k
        p = ikh @ p @ ikh.T + r_var * np.outer(k, k)
        self.set(x, p)


class FilterpyEKFCore(_NumpyCore):
    """ContainerEKF's step on filterpy.kalman.ExtendedKalmanFilter."""

    def __init__(self, model: ContainerModel, **kwargs: Any) -> None:  # ContainerEKF's keywords
        super().__init__(model, **kwargs)
        self.kf = ExtendedKalmanFilter(dim_x=N_STATE, dim_z=1)

    def _numpy_step(self, dt: float, ua: float, ub: float, du_transient: float) -> None:
        f, q, _ = transition(self, dt, ua, ub)
        x_prior = integrate_mean(self, dt, ua, ub, du_transient)
        kf = self.kf
        kf.x = np.array(self.x).reshape(N_STATE, 1)
        kf.P = np.array(self.P)
        kf.F = f
        kf.Q = q

        def predict_x(u: object = 0) -> None:
            kf.x = x_prior.reshape(N_STATE, 1)

        kf.predict_x = predict_x
        # x⁻ = predict_x(),  P⁻ = F P Fᵀ + Q
        kf.predict()
        self.rate_prior = self.model.rate(x_prior[0], x_prior[1], x_prior[2], x_prior[4], ub)
        self.set(kf.x.ravel(), kf.P)

    def update_scalar(self, i: int, nu: float, r_var: float, s: float, frozen: tuple[int, ...] = ()) -> None:
        if frozen:
            self._joseph(i, nu, r_var, s, frozen)
            return
        kf = self.kf
        kf.x = np.array(self.x).reshape(N_STATE, 1)
        kf.P = np.array(self.P)
        h = np.zeros((1, N_STATE))
        h[0, i] = 1.0
        z = np.array([[nu + self.x[i]]])
        # S = H P Hᵀ + R, K = P Hᵀ S⁻¹, x += K ν, P = (I − K H) P (I − K H)ᵀ + K R Kᵀ
        kf.update(z, lambda _x: h, lambda x_: h @ x_, R=np.array([[r_var]]))
        self.set(kf.x.ravel(), kf.P)


class FilterpyUKFCore(_NumpyCore):
    """The filter as an unscented Kalman filter (filterpy.kalman.UnscentedKalmanFilter)."""

    def __init__(self, model: ContainerModel, **kwargs: Any) -> None:  # ContainerEKF's keywords
        super().__init__(model, **kwargs)
        points = MerweScaledSigmaPoints(N_STATE, alpha=0.5, beta=2.0, kappa=0.0)
        self.kf = UnscentedKalmanFilter(dim_x=N_STATE, dim_z=1, dt=_NOMINAL_DT_S,
                                        hx=lambda x: x[:1], fx=self._fx, points=points)

    def _fx(self, x: np.ndarray, dt: float, ua: float = 0.0, ub: float = 0.0) -> np.ndarray:
        model = self.model
        p, th, h, ths, thb = (float(v) for v in x)
        # explicit midpoint rule
        d = model.derivatives(p, th, h, ths, thb, ua)
        um = 0.5 * (ua + ub)
        hd = 0.5 * dt
        d = model.derivatives(p + hd * d[0], th + hd * d[1], h, ths + hd * d[2], thb + hd * d[3], um)
        return np.array([p + dt * d[0], th + dt * d[1], h, ths + dt * d[2],
                         thb + dt * (d[3] + self.chamber_drive)])

    def _numpy_step(self, dt: float, ua: float, ub: float, du_transient: float) -> None:
        _, q, b = transition(self, dt, ua, ub)
        kf = self.kf
        kf.x = np.array(self.x)
        kf.P = np.array(self.P)
        kf.Q = q
        kf.predict(dt=dt, ua=ua, ub=ub)
        if du_transient != 0.0:
            z = b[0] * dt
            cz = z / 12.0 if z < 1e-3 else 1.0 / -math.expm1(-z) - 1.0 / z - 0.5
            kf.x = kf.x + b * (du_transient * dt * cz)
        x = kf.x
        self.rate_prior = self.model.rate(x[0], x[1], x[2], x[4], ub)
        self.set(x, 0.5 * (kf.P + kf.P.T))

    def update_scalar(self, i: int, nu: float, r_var: float, s: float, frozen: tuple[int, ...] = ()) -> None:
        kf = self.kf
        prior = np.array(self.x)
        kf.x = prior.copy()
        kf.P = np.array(self.P)
        kf.sigmas_f = kf.points_fn.sigma_points(kf.x, kf.P)
        kf.update(np.array([nu + prior[i]]), R=r_var, hx=lambda x_: x_[i:i + 1])
        x = kf.x
        for j in frozen:  # no consider parameters in the UKF: keep their prior values
            x[j] = prior[j]
        self.set(x, 0.5 * (kf.P + kf.P.T))


CORES = {"lean": ContainerEKF, "filterpy-ekf": FilterpyEKFCore, "filterpy-ukf": FilterpyUKFCore}
