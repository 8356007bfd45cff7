"""Lag compensation (dp_b/dt from dp_i/dt and p_d) and the output rate smoother.

The container follows the brake chamber with a first-order lag (eqs. 13–15). Because
p_b = p_i + p_d exactly, dp_b/dt = dp_i/dt + du/dt (u = p_d − b). But a finite difference
of u is the *average* of du/dt over the sample interval while r_i = dp_i/dt = f(x, u_k) is
the value at its end; their plain sum overshoots a rate step by about 25 % (at 1 atm, one
sample after a valve opens). The end-of-interval du/dt follows from the container's own
response instead. Differentiating du/dt = r_b − f(p_i, θ, h, u):

    d(du/dt)/dt = −β du/dt + φ,   β = ∂f/∂u ≈ γ K p_i (1/s),
    φ = dr_b/dt − (∂f/∂p_i) r_i − (∂f/∂θ) dθ/dt   (Pa/s²)

With φ constant over [t_k−1, t_k], du/dt relaxes exponentially towards φ/β, and its value
at t_k follows from its interval average Δu/Δt:

    du/dt|_k = W Δu/Δt + (1 − W) φ/β,   W = βΔt/(e^(βΔt) − 1)
    r_b,k    = r_i,k + du/dt|_k

exact for a dp_b/dt that steps and then stays (a valve switching) and for the slow drift
of p_d as p_i rises. W → 1 (a finite difference) when βΔt ≪ 1 (low p_i, long lag) and
W → 0 (the quasi-steady φ/β) when βΔt ≫ 1 (high p_i, no lag left). The noise of r_b is
σ_pd √((β + W/Δt)² + (W/Δt)²); dr_b/dt comes from the smoother's slope.

RateSmoother then filters r_b with a local-linear-trend Kalman filter (x = [r Pa/s,
ṙ Pa/s²], white ṙ-increments of intensity q = J² Δt_0), which follows ramps without lag,
and restarts from the raw value when an innovation exceeds ``jump_sigma`` (a valve
switching steps dp_b/dt by far more than the noise): quiet parts are smoothed, steps are
followed within one sample.
"""

from __future__ import annotations

import math

_NOMINAL_DT_S = 0.001
# The shortest interval a difference quotient Δu/Δt is taken over: half the CAN matrix's
# 1 ms PD period. Receive stamps bunch when a sender or the gateway's driver catches up
# (two PD frames sampled 1 ms apart, stamped 20 µs apart: seen in the demo's virtual bus),
# and Δu/Δt over the stamps' Δt then multiplies Δu by 50. A PD sample is never less than
# a sampling period after the one before it, whatever its stamp.
MIN_QUOTIENT_DT_S = 0.0005


def lag_weights(beta_per_s: float, dt_s: float) -> tuple[float, float]:
    """(W, (1 − W)/β) of the discrete lag compensation; W dimensionless, (1 − W)/β in s."""
    z = beta_per_s * dt_s
    if z < 1e-4:
        # W = z/(e^z − 1) → 1 − z/2,  (1 − W)/β → Δt (1/2 − z/12)
        return 1.0 - 0.5 * z, dt_s * (0.5 - z / 12.0)
    if z > 50.0:
        return 0.0, 1.0 / beta_per_s
    w = z / math.expm1(z)
    return w, (1.0 - w) / beta_per_s


def lag_compensated_rate(
    rate_i_pa_s: float, du_pa: float, dt_s: float, beta_per_s: float, phi_pa_s2: float
) -> tuple[float, float]:
    """(r_b Pa/s, noise gain (Pa/s)/Pa): dp_b/dt at the end of the interval, see the module doc.

    The noise gain n gives var(r_b) = σ_pd² n². An interval shorter than
    MIN_QUOTIENT_DT_S is taken to be that long (bunched receive stamps).
    """
    dt_s = max(dt_s, MIN_QUOTIENT_DT_S)
    w, g = lag_weights(beta_per_s, dt_s)
    # du/dt|_k = W Δu/Δt + (1 − W) φ/β
    w_dt = w / dt_s
    r_b = rate_i_pa_s + w_dt * du_pa + g * phi_pa_s2
    return r_b, math.sqrt((beta_per_s + w_dt) ** 2 + w_dt * w_dt)


class RateSmoother:
    """Local-linear-trend Kalman filter on the raw rate, with restarts on steps."""

    __slots__ = ("_jump2", "_p00", "_p01", "_p11", "_q", "_r", "_ready", "_s", "restarts")

    @property
    def slope(self) -> float:
        """The smoothed d(rate)/dt, Pa/s² (0 right after a restart)."""
        return self._s

    def __init__(self, jerk_pa_s3: float, jump_sigma: float) -> None:
        # q = J² Δt_0: the ṙ-increment per nominal sample has the size J Δt_0
        self._q = jerk_pa_s3 * jerk_pa_s3 * _NOMINAL_DT_S
        self._jump2 = jump_sigma * jump_sigma
        self.restarts = 0
        self.reset()

    def reset(self) -> None:
        """Forget the state."""
        self._r = 0.0
        self._s = 0.0
        self._p00 = self._p01 = self._p11 = 0.0
        self._ready = False

    def update(self, dt_s: float, z_pa_s: float, var_pa2_s2: float) -> float:
        """Take the raw rate z (variance var) Δt after the previous one; return the smoothed rate."""
        if self._q <= 0.0:
            return z_pa_s  # J = 0: smoothing off
        if not self._ready:
            return self._restart(z_pa_s, var_pa2_s2)
        q = self._q
        dt = dt_s
        # x⁻ = F x, F = [[1, Δt], [0, 1]]
        r = self._r + dt * self._s
        s = self._s
        # P⁻ = F P Fᵀ + q [[Δt³/3, Δt²/2], [Δt²/2, Δt]]
        p00 = self._p00 + 2.0 * dt * self._p01 + dt * dt * self._p11 + q * dt * dt * dt / 3.0
        p01 = self._p01 + dt * self._p11 + 0.5 * q * dt * dt
        p11 = self._p11 + q * dt
        nu = z_pa_s - r
        sv = p00 + var_pa2_s2
        if nu * nu > self._jump2 * sv:
            self.restarts += 1
            return self._restart(z_pa_s, var_pa2_s2)
        # K = P⁻ Hᵀ/S, H = [1, 0]
        k0 = p00 / sv
        k1 = p01 / sv
        self._r = r + k0 * nu
        self._s = s + k1 * nu
        # P = (I − K H) P⁻ (I − K H)ᵀ + K R Kᵀ  (Joseph form, 2×2)
        self._p00 = (1.0 - k0) * (1.0 - k0) * p00 + k0 * k0 * var_pa2_s2
        self._p01 = (1.0 - k0) * (p01 - k1 * p00) + k0 * k1 * var_pa2_s2
        self._p11 = p11 - 2.0 * k1 * p01 + k1 * k1 * p00 + k1 * k1 * var_pa2_s2
        return self._r

    def _restart(self, z: float, var: float) -> float:
        self._r = z
        self._s = 0.0
        self._p00 = var
        self._p01 = 0.0
        # ṙ unknown: as uncertain as a change of the whole rate within 10 ms
        self._p11 = 2.0 * var / (0.01 * 0.01) + 1e16
        self._ready = True
        return z
