"""The fixed-shape EKF step of the Kalman estimator, in plain floats (the hot path).

State and model: rtrate.estimators.kalman.model (x = [p_i, θ, ln h, θ_s, θ_b], input u).
Shapes are fixed, so the step is written out instead of going through numpy's (or
filterpy's) generic machinery, whose per-call overhead (about 1 µs a call, some 25 calls
a step, plus filterpy's reshaping and copies) would dominate a 5-state filter;
bench/kalman_step.py has the numbers and tests/test_kalman_core.py checks this step
against filterpy's ExtendedKalmanFilter to rounding error.

    A = ∂f/∂x = [[a00 a01 a02 0 a04], [a10 a11 a12 0 a14], [0 0 0 0 0],
                 [0 1/τ_s 0 −1/τ_s 0], [0 0 0 0 g_b − 1/τ_b]]
    F = I + Δt A, but with the (stiff) θ mode exact: F11 = e^(Δt a11), F1j = Δt φ1 a1j,
        F01 = Δt φ1 a01, F0j = δ0j + Δt a0j + Δt² φ2 a01 a1j  (see _substep)
    P⁻ = F P Fᵀ + Q,
    Q  = Δt diag(0, q_θ, q_h, 0, q_b) + Δt² σ_u² b bᵀ + [(Δt ε_G ṗ_G)² + (ε_I Δt β Δu)²] e₀e₀ᵀ
    scalar update of state i (H = e_i), any gain k (Joseph form, valid for every k):
    P⁺_jl = P_jl − k_j P_il − k_l P_ij + k_j k_l (P_ii + R)
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TypeVar

import numpy as np

from rtrate.estimators.kalman.model import I_SENSOR, ContainerModel, Linearisation

# the longest prediction step taken whole: a 500 Hz sensor's period with its jitter (a
# longer gap is cut into the fewest steps no longer than this); bench/README.md has the
# accuracy at 1 kHz and 500 Hz sampling and what a step costs
MAX_SUBSTEP_S = 0.0025
# |u_m − u_a| up to which a linearisation at u_a is reused (5 σ of the default p_d noise)
_REUSE_MAX_DU_PA = 10.0
_CORR_EIG_FLOOR = 1e-9
_DIAG_FLOOR = (1.0, 1e-6, 1e-12, 1e-6, 1e-6)
N = 5
_T = TypeVar("_T")

try:  # read by mypyc only (setup.py, RTRATE_COMPILE=1): an interpreted rtrate needs no mypy
    from mypy_extensions import mypyc_attr
except ModuleNotFoundError:
    def mypyc_attr(*attrs: str, **kwattrs: object) -> Callable[[_T], _T]:
        """No-op stand-in for mypy_extensions.mypyc_attr."""
        return lambda cls: cls


def _phis(z: float) -> tuple[float, float, float]:
    """φ1 = (e^z − 1)/z, φ2 = (e^z − 1 − z)/z², φ3 = (e^z − 1 − z − z²/2)/z³."""
    if abs(z) < 1e-3:
        return 1.0 + z / 2.0 + z * z / 6.0, 0.5 + z / 6.0 + z * z / 24.0, 1.0 / 6.0 + z / 24.0 + z * z / 120.0
    em1 = math.expm1(z)
    return em1 / z, (em1 - z) / (z * z), (em1 - z - 0.5 * z * z) / (z * z * z)


@mypyc_attr(allow_interpreted_subclasses=True)  # the filterpy cores (reference.py)
class ContainerEKF:
    """x (5 floats) and P (5×5 list of lists, symmetric) with predict/update/condition."""

    __slots__ = (
        "P",
        "chamber_drive",
        "chamber_drive_gain",
        "flow_error",
        "integration_error",
        "model",
        "q_b",
        "q_h",
        "q_theta",
        "rate_prior",
        "sensor",
        "var_u",
        "x",
    )

    def __init__(
        self, model: ContainerModel, *, q_theta: float, q_h: float, q_b: float, var_u: float,
        flow_error: float, integration_error: float = 0.2, sensor: bool = True,
    ) -> None:
        """``sensor``: a TI_SENSOR is configured (else θ_s is kept out of P, see _substep)."""
        self.model = model
        self.sensor = sensor
        self.q_theta = q_theta  # K²/s
        self.q_h = q_h  # (ln h)²/s
        self.q_b = q_b  # K²/s, chamber gas temperature
        self.var_u = var_u  # Pa², the p_d noise as input noise
        self.flow_error = flow_error  # relative, 1 σ
        # Heun interpolates u linearly over a step; the container's response is not linear
        # in time after a valve switching: 1 σ error of ∫ṗ_i dt relative to Δt β Δu
        self.integration_error = integration_error
        self.rate_prior = 0.0  # dp_i/dt at x⁻ and u_b (linearised), Pa/s
        self.chamber_drive = 0.0  # K/s added to dθ_b/dt (the chamber's filling or emptying)
        self.chamber_drive_gain = 0.0  # its derivative with respect to θ_b, 1/s
        self.x = [0.0] * N
        self.P = [[0.0] * N for _ in range(N)]

    # -- views --------------------------------------------------------------------------
    def x_array(self) -> np.ndarray:
        """x as a numpy array, shape (5,)."""
        return np.array(self.x)

    def p_array(self) -> np.ndarray:
        """P as a numpy array, shape (5, 5)."""
        return np.array(self.P)

    def set(self, x: list[float] | np.ndarray, p: list[list[float]] | np.ndarray) -> None:
        """Set x (5,) and P (5, 5) (without a TI_SENSOR, θ_s's correlations are dropped)."""
        self.x = [float(v) for v in x]
        self.P = [[float(p[i][j]) for j in range(N)] for i in range(N)]
        if not self.sensor:
            P = self.P
            for j in range(N):
                if j != I_SENSOR:
                    P[I_SENSOR][j] = P[j][I_SENSOR] = 0.0

    # -- predict ------------------------------------------------------------------------
    def predict(
        self, dt: float, u0: float, u1: float, du_transient: float = 0.0,
        lin_u0: Linearisation | None = None,
    ) -> None:
        """Propagate x and P over Δt with the input going from u0 to u1.

        ``du_transient`` is the part of u1 − u0 that is the container's exponential response
        to a step of dp_b/dt (lagcomp.py) rather than a linear drift; over a single step its
        integral differs from the trapezoid's by D = δu Δt [1/(1 − e^(−βΔt)) − 1/(βΔt) − 1/2],
        and x⁻ gets b D (b = ∂f/∂u).

        ``lin_u0``: the model's linearisation at (x, u0), if the caller has it (the estimator
        keeps the one of its last estimate); the step then takes f at the mid-point input to
        first order from it instead of linearising the model again (see _substep).
        """
        if dt <= MAX_SUBSTEP_S:
            self._substep(dt, u0, u1, du_transient, lin_u0)
            return
        n = math.ceil(dt / MAX_SUBSTEP_S)
        hs = dt / n
        for i in range(n):
            ua = u0 + (u1 - u0) * i / n
            ub = u0 + (u1 - u0) * (i + 1) / n
            self._substep(hs, ua, ub, 0.0, lin_u0 if i == 0 else None)

    def _substep(
        self, dt: float, ua: float, ub: float, du_transient: float, lin_ua: Linearisation | None
    ) -> None:
        model = self.model
        p, th, h, ths, thb = self.x
        # one linearisation per step, f, A = ∂f/∂x, b = ∂f/∂u, at (x, u_m) or, given one at
        # (x, u_a) and |u_m − u_a| small, f taken to the mid-point input to first order (A, b
        # stay those at u_a):  f(x, u_m) ≈ f(x, u_a) + b (u_m − u_a)
        um = 0.5 * (ua + ub)
        if lin_ua is None or abs(um - ua) > _REUSE_MAX_DU_PA:
            lin_ua = model.linearise(p, th, h, thb, um)
            to_mid = 0.0
        else:
            to_mid = um - ua
        fp, a00, a01, a02, a04, a10, a11, a12, a14, b0, b1, ft, _ = lin_ua
        fp += b0 * to_mid
        ft += b1 * to_mid
        du = ub - ua
        fs = (th - ths) / model.sensor_lag_s
        # dθ_b/dt = (θ_a − θ_b)/τ_b + chamber drive (charging/discharging, set by the caller)
        gb = self.chamber_drive_gain - 1.0 / model.chamber_lag_s  # ∂(dθ_b/dt)/∂θ_b
        fb = (model.theta_a_k - thb) / model.chamber_lag_s + self.chamber_drive
        # The container temperature relaxes with the rate −a11 = h/(m c_v) (+ flow terms),
        # which is stiff for a well-exchanging container (h·S → ∞: 1/a11 ≪ Δt), so θ is
        # integrated exponentially, with φ_k(z) of z = Δt a11, the rest to second order:
        #   θ⁻ = θ + Δt φ1 (f_θ − b1 Δu/2) + Δt² φ2 c1,   c1 = a10 f_p + a14 f_b + b1 Δu/Δt
        #   p⁻ = p + Δt f_p + Δt²/2 (a00 f_p + a04 f_b) + a01 ∫(θ − θ₀) dt
        #   ∫(θ − θ₀) dt = Δt² φ2 (f_θ − b1 Δu/2) + Δt³ φ3 c1
        phi1, phi2, phi3 = _phis(dt * a11)
        gt = ft - 0.5 * b1 * du
        c1 = a10 * fp + a14 * fb + b1 * du / dt
        dt2 = dt * dt
        dth = dt * phi1 * gt + dt2 * phi2 * c1
        x0 = p + dt * fp + 0.5 * dt2 * (a00 * fp + a04 * fb) + a01 * (dt2 * phi2 * gt + dt2 * dt * phi3 * c1)
        x1 = th + dth
        x4 = thb + dt * fb + 0.5 * dt2 * gb * fb
        if du_transient != 0.0:
            z = b0 * dt
            # c(z) = 1/(1 − e^(−z)) − 1/z − 1/2  (→ z/12 for small z)
            cz = z / 12.0 if z < 1e-3 else 1.0 / -math.expm1(-z) - 1.0 / z - 0.5
            d = du_transient * dt * cz
            x0 += b0 * d
            x1 += b1 * phi1 * d
        self.rate_prior = fp + a00 * (x0 - p) + a01 * (x1 - th) + a04 * (x4 - thb) + 0.5 * b0 * du
        self.x = [x0, x1, h, ths + dt * fs + 0.5 * dt2 * (gt - fs) / model.sensor_lag_s, x4]
        # F: the same exponential treatment of the θ mode; only its non-zero entries enter
        # F P Fᵀ (column 3 is f33 e₃, row 2 is e₂)
        e11 = dt * phi1
        e01 = a01 * dt2 * phi2
        f10 = e11 * a10
        f11 = 1.0 + dt * a11 * phi1  # = e^(Δt a11)
        f12 = e11 * a12
        f14 = e11 * a14
        f00 = 1.0 + dt * a00 + e01 * a10
        f01 = a01 * e11
        f02 = dt * a02 + e01 * a12
        f04 = dt * a04 + e01 * a14
        b1 *= phi1  # the input noise reaches θ through the same relaxation
        f44 = 1.0 + dt * gb
        P = self.P
        p00, p01, p02, p03, p04 = P[0]
        _, p11, p12, p13, p14 = P[1]
        p22, p23, p24 = P[2][2], P[2][3], P[2][4]
        p33, p34 = P[3][3], P[3][4]
        p44 = P[4][4]
        # M = F P (rows 0, 1 and the entries of rows 3, 4 that are needed)
        m00 = f00 * p00 + f01 * p01 + f02 * p02 + f04 * p04
        m01 = f00 * p01 + f01 * p11 + f02 * p12 + f04 * p14
        m02 = f00 * p02 + f01 * p12 + f02 * p22 + f04 * p24
        m04 = f00 * p04 + f01 * p14 + f02 * p24 + f04 * p44
        m10 = f10 * p00 + f11 * p01 + f12 * p02 + f14 * p04
        m11 = f10 * p01 + f11 * p11 + f12 * p12 + f14 * p14
        m12 = f10 * p02 + f11 * p12 + f12 * p22 + f14 * p24
        m14 = f10 * p04 + f11 * p14 + f12 * p24 + f14 * p44
        # Q: input noise Δt² σ_u² b bᵀ, flow-law and integration errors on p_i, random walks
        su = dt * dt * self.var_u
        qf = dt * self.flow_error * b0 * um
        qi = dt * self.integration_error * b0 * du
        # P⁻ = M Fᵀ + Q
        n00 = f00 * m00 + f01 * m01 + f02 * m02 + f04 * m04 + su * b0 * b0 + qf * qf + qi * qi
        n01 = f10 * m00 + f11 * m01 + f12 * m02 + f14 * m04 + su * b0 * b1
        n04 = f44 * m04
        n11 = f10 * m10 + f11 * m11 + f12 * m12 + f14 * m14 + su * b1 * b1 + dt * self.q_theta
        n14 = f44 * m14
        n22 = p22 + dt * self.q_h
        n24 = f44 * p24
        n44 = f44 * f44 * p44 + dt * self.q_b
        if self.sensor:
            # the θ_s row: F₃· = (0, f31, 0, f33, 0)
            f31 = dt / model.sensor_lag_s
            f33 = 1.0 - f31
            m03 = f00 * p03 + f01 * p13 + f02 * p23 + f04 * p34
            m13 = f10 * p03 + f11 * p13 + f12 * p23 + f14 * p34
            m31 = f31 * p11 + f33 * p13
            m33 = f31 * p13 + f33 * p33
            m34 = f31 * p14 + f33 * p34
            n03 = f31 * m01 + f33 * m03
            n13 = f31 * m11 + f33 * m13
            n23 = f31 * p12 + f33 * p23
            n33 = f31 * m31 + f33 * m33
            n34 = f44 * m34
        else:
            # without a TI_SENSOR nothing observes θ_s and it feeds no other state: its
            # row and column of P stay zero (P₃₃ at its start value), x[3] follows θ
            # (predict 8.5 → 7.2 µs, timeit)
            n03 = n13 = n23 = n34 = 0.0
            n33 = p33
        self.P = [
            [n00, n01, m02, n03, n04],
            [n01, n11, m12, n13, n14],
            [m02, m12, n22, n23, n24],
            [n03, n13, n23, n33, n34],
            [n04, n14, n24, n34, n44],
        ]

    # -- update -------------------------------------------------------------------------
    def update_scalar(self, i: int, nu: float, r_var: float, s: float, frozen: tuple[int, ...] = ()) -> None:
        """Measurement of state i (H = e_i) with innovation ν, variance R and S = P_ii + R.

        The states in ``frozen`` get a zero gain (consider parameters: their covariance
        still enters, their values are not pulled around while they are unobservable).
        """
        P = self.P
        r0, r1, r2, r3, r4 = P[i]
        inv_s = 1.0 / s
        k0, k1, k2, k3, k4 = r0 * inv_s, r1 * inv_s, r2 * inv_s, r3 * inv_s, r4 * inv_s
        if frozen:  # (five tests instead of a list: 0.3 µs)
            k0 = 0.0 if 0 in frozen else k0
            k1 = 0.0 if 1 in frozen else k1
            k2 = 0.0 if 2 in frozen else k2
            k3 = 0.0 if 3 in frozen else k3
            k4 = 0.0 if 4 in frozen else k4
        # x = x⁻ + K ν
        x0, x1, x2, x3, x4 = self.x
        self.x = [x0 + k0 * nu, x1 + k1 * nu, x2 + k2 * nu, x3 + k3 * nu, x4 + k4 * nu]
        # P_jl − k_j r_l − k_l r_j + c k_j k_l,  r = P_i·,  c = P_ii + R  (Joseph form)
        c = P[i][i] + r_var
        p0, p1, p2, p3, p4 = P
        c0, c1, c2, c3, c4 = c * k0, c * k1, c * k2, c * k3, c * k4
        n00 = p0[0] - 2.0 * k0 * r0 + c0 * k0
        n01 = p0[1] - k0 * r1 - k1 * r0 + c0 * k1
        n02 = p0[2] - k0 * r2 - k2 * r0 + c0 * k2
        n04 = p0[4] - k0 * r4 - k4 * r0 + c0 * k4
        n11 = p1[1] - 2.0 * k1 * r1 + c1 * k1
        n12 = p1[2] - k1 * r2 - k2 * r1 + c1 * k2
        n14 = p1[4] - k1 * r4 - k4 * r1 + c1 * k4
        n22 = p2[2] - 2.0 * k2 * r2 + c2 * k2
        n24 = p2[4] - k2 * r4 - k4 * r2 + c2 * k4
        n44 = p4[4] - 2.0 * k4 * r4 + c4 * k4
        if self.sensor:
            n03 = p0[3] - k0 * r3 - k3 * r0 + c0 * k3
            n13 = p1[3] - k1 * r3 - k3 * r1 + c1 * k3
            n23 = p2[3] - k2 * r3 - k3 * r2 + c2 * k3
            n33 = p3[3] - 2.0 * k3 * r3 + c3 * k3
            n34 = p3[4] - k3 * r4 - k4 * r3 + c3 * k4
        else:  # θ_s's row is zero (i ≠ 3: k3 = r3 = 0) and stays so (2.5 → 1.8 µs, timeit)
            n03 = n13 = n23 = n34 = 0.0
            n33 = p3[3]
        self.P = [
            [n00, n01, n02, n03, n04],
            [n01, n11, n12, n13, n14],
            [n02, n12, n22, n23, n24],
            [n03, n13, n23, n33, n34],
            [n04, n14, n24, n34, n44],
        ]

    # -- conditioning -------------------------------------------------------------------
    def floor_eigenvalues(self) -> bool:
        """Floor the eigenvalues of P's correlation matrix; True if P had to be repaired."""
        # a healthy P (nearly always) is left as it is: numpy's eigh and its array round
        # trip cost 170 µs here, every 64 samples 2.7 µs per sample; the plain-float test
        # below costs 5 µs (0.1 µs per sample)
        if self._healthy():
            return False
        p = np.array(self.P)
        p = 0.5 * (p + p.T)
        d = np.diagonal(p)
        sd = np.sqrt(np.maximum(d, _DIAG_FLOOR))
        corr = p / np.outer(sd, sd)
        w, v = np.linalg.eigh(corr)
        repaired = bool(w[0] < _CORR_EIG_FLOOR or (d < np.asarray(_DIAG_FLOOR)).any())
        if repaired:
            corr = (v * np.maximum(w, _CORR_EIG_FLOOR)) @ v.T
            p = corr * np.outer(sd, sd)
        self.P = p.tolist()
        return repaired

    def _healthy(self) -> bool:
        """P's diagonal at or above _DIAG_FLOOR and its correlation matrix C with λ_min > ε.

        λ_min(C) > ε  ⇔  C − ε I is positive definite  ⇔  its Cholesky factor L exists:
            L_jj = √(C_jj − ε − Σ_k<j L_jk²),  L_ij = (C_ij − Σ_k<j L_ik L_jk)/L_jj  (i > j)
        """
        P = self.P
        sd = []
        for i in range(N):
            d = P[i][i]
            if not d >= _DIAG_FLOOR[i]:  # also NaN
                return False
            sd.append(math.sqrt(d))
        low: list[list[float]] = []
        for i in range(N):
            row = P[i]
            li: list[float] = []
            for j in range(i):
                lj = low[j]
                acc = row[j] / (sd[i] * sd[j])
                for k in range(j):
                    acc -= li[k] * lj[k]
                li.append(acc / lj[j])
            acc = 1.0 - _CORR_EIG_FLOOR
            for v in li:
                acc -= v * v
            if not acc > 0.0:
                return False
            li.append(math.sqrt(acc))
            low.append(li)
        return True

    def finite(self) -> bool:
        """x and P are finite (a NaN or inf anywhere in P reaches its diagonal within a step)."""
        P = self.P
        return math.isfinite(sum(self.x) + P[0][0] + P[1][1] + P[2][2] + P[3][3] + P[4][4])

    def open_up(self, variances: dict[int, float]) -> bool:
        """Raise the variance of the given states to at least the given values, dropping
        their correlations (the filter's belief in them is reset); True if any changed."""
        P = self.P
        changed = False
        for i, var in variances.items():
            if P[i][i] < var:
                for j in range(N):
                    if j != i:
                        P[i][j] = P[j][i] = 0.0
                P[i][i] = var
                changed = True
        return changed

    def cap_variance(self, i: int, var_max: float) -> None:
        """Scale row and column i of P so that P_ii ≤ var_max (correlations kept)."""
        P = self.P
        if P[i][i] > var_max:
            scale = math.sqrt(var_max / P[i][i])
            for j in range(N):
                P[i][j] *= scale
                P[j][i] *= scale

    def rate_sigma(self, j0: float, j1: float, j2: float, j4: float) -> float:
        """√(J P Jᵀ) for J = (j0, j1, j2, 0, j4): the 1 σ of a function of x (no θ_s term)."""
        p0, p1, p2, _, p4 = self.P
        var = (j0 * (j0 * p0[0] + 2.0 * (j1 * p0[1] + j2 * p0[2] + j4 * p0[4]))
               + j1 * (j1 * p1[1] + 2.0 * (j2 * p1[2] + j4 * p1[4]))
               + j2 * (j2 * p2[2] + 2.0 * j4 * p2[4]) + j4 * j4 * p4[4])
        return math.sqrt(var) if var > 0.0 else 0.0
