"""Where the Kalman estimator starts: the prior of x and P at a (re)start (kalman.py).

State x = [p_i Pa, θ K, ln h, θ_s K, θ_b K]; at a start from a measurement z = p_i::

    x₀ = [z, θ₀, ln h_cal, θ₀, θ_b0]
    P₀ = diag(R_pi, σ², var ln h_cal, R_θ + σ², var θ_b),  P₀[θ, θ_s] = σ²/2

θ₀, σ and θ_b0 are ambient after a cold start or a long gap; after a gap Δ < 1 s the
gas has relaxed towards θ_a from where the filter left it (:func:`restart_prior`). After
a model mismatch the thermal states' variances go back to their priors
(:func:`mismatch_variances`); var ln h = ln(1 + σ_rel)², a relative uncertainty.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from rtrate.estimators.kalman.model import I_CHAMBER, I_H, I_THETA, ContainerModel
from rtrate.estimators.kalman.params import KalmanConfig

_GAP_HEATING_K_S = 200.0  # how fast unknown flow may heat or cool θ during a gap


class RestartMemory(NamedTuple):
    """What a reset keeps of the thermal state, as a prior for a restart shortly after."""

    t_s: float
    theta_k: float
    var_theta_k2: float
    theta_b_k: float
    var_theta_b_k2: float


def ln_h_prior_var(kc: KalmanConfig) -> float:
    """The prior variance of ln h (0 when h is not estimated)."""
    return math.log1p(kc.heat_transfer_sigma_rel) ** 2 if kc.estimate_heat_transfer else 0.0


def mismatch_variances(kc: KalmanConfig) -> dict[int, float]:
    """State index → prior variance of θ, ln h and θ_b, to open P up to after a mismatch."""
    return {
        I_THETA: kc.theta_reset_sigma_k**2,
        I_H: max(ln_h_prior_var(kc), 1e-12),
        I_CHAMBER: kc.chamber_temperature_sigma_k**2,
    }


def restart_prior(
    kc: KalmanConfig, model: ContainerModel, theta_a_k: float, ln_h: float, cold: bool,
    memory: RestartMemory | None, t_s: float, p_i_pa: float,
) -> tuple[float, float, float, float]:
    """(θ, σ_θ, θ_b, var θ_b) to start from: ambient, or relaxed from before a short gap.

    Over a gap Δ the container gas relaxes towards θ_a with its thermal time constant
    τ = m c_v/h = p_i V c_v/(R θ h), and unknown flow may have heated or cooled it by up
    to about 200 K/s·Δ, which sets the prior's uncertainty (at most theta_reset_sigma_k).
    """
    theta_a = theta_a_k
    var_b = kc.chamber_temperature_sigma_k**2
    if cold:
        return theta_a, kc.theta_init_sigma_k, theta_a, var_b
    gap = t_s - memory.t_s if memory is not None else math.nan
    if memory is None or not 0.0 < gap < 1.0:
        return theta_a, kc.theta_reset_sigma_k, theta_a, var_b
    _, theta, var_theta, theta_b, var_theta_b = memory
    tau = p_i_pa * model.volume_m3 * model.cv / (model.r_gas * theta * math.exp(ln_h))
    theta0 = theta_a + (theta - theta_a) * math.exp(-gap / tau)
    sigma = min(kc.theta_reset_sigma_k,
                math.sqrt(var_theta + (_GAP_HEATING_K_S * gap) ** 2 + kc.theta_init_sigma_k**2))
    theta_b0 = theta_a + (theta_b - theta_a) * math.exp(-gap / model.chamber_lag_s)
    return theta0, sigma, theta_b0, max(var_theta_b, var_b)


def initial_covariance(
    r_pi_pa2: float, var_theta_k2: float, var_ln_h: float, r_theta_k2: float, var_theta_b_k2: float
) -> list[list[float]]:
    """P₀ (5, 5) of the module docstring; var ln h is floored at 1e-12."""
    var = var_theta_k2
    return [
        [r_pi_pa2, 0.0, 0.0, 0.0, 0.0],
        [0.0, var, 0.0, 0.5 * var, 0.0],
        [0.0, 0.0, max(var_ln_h, 1e-12), 0.0, 0.0],
        [0.0, 0.5 * var, 0.0, r_theta_k2 + var, 0.0],
        [0.0, 0.0, 0.0, 0.0, var_theta_b_k2],
    ]
