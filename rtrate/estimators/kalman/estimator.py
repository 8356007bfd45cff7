"""Temperature-corrected rate estimator: an extended Kalman filter on the container.

Filter (filterpy naming; the step is ekf_core.py, the start prior kalman_init.py and the
health bits kalman_health.py)::

    x  (5,)   [p_i Pa, θ K, ln(h_i·S_i / W/K), θ_s K, θ_b K]   state (thermal_model.py)
    P  (5,5)  covariance of x
    F  (5,5)  ∂(step)/∂x: I + Δt A, the stiff θ mode exact      linearised transition
    Q  (5,5)  random walks of θ, ln h, θ_b; p_d noise as input noise; flow-law error
    H  (1,5)  e₀ for a PI sample, e₃ for a TI_SENSOR reading
    R  (1,1)  σ_pi² + Δ_q²/12 + (ṗ_i σ_t)² + (ε Δp_shift)²  (PI);  σ_TI² (TI)

At each PD sample k, with u_k = p_d,k − b (b: the zero offset learned at rest, offset.py)::

    x⁻ = step(x, u_k−1 → u_k),  P⁻ = F P Fᵀ + Q                     ekf_core.py
    ẑ  = x⁻[0] − ∫_{t_PI}^{t_k} ṗ_i dt        the PI sample at its own time (pitime.py)
    ν  = z − ẑ,  S = P⁻₀₀ + R,  rejected when ν² > gate² S
    x  = x⁻ + K ν,  P = (I − K H) P⁻ (I − K H)ᵀ + K R Kᵀ,  K = P⁻ Hᵀ/S   Joseph form
    r_i = f_p(x, u_k) = R/(c_v V) [c_p θ_in G + h (θ_a − θ)]       dp_i/dt (31), (34)
    r_b = r_i + W Δu/Δt + (1 − W) φ/β                              dp_b/dt (lagcomp.py)
    RATE_DpDt = RateSmoother(r_b)   (of r_i with rate_output: dpi_dt)

h is a consider parameter (gain 0) while |θ − θ_a| < ``heat_transfer_excitation_k``: the
heat flux h (θ_a − θ) carries no information on h then, and an EKF lets an unexcited
bilinear parameter drift. Likewise θ_b, the brake chamber's gas temperature, which sets
the temperature, viscosity and density of the gas in the capillaries during inflow (−10 %
of flow at 60 K above ambient), is held when nothing flows in. Several gated p_i samples
in a row are taken as the model being wrong, not the sensor: the thermal states' variance
is opened up and the data followed (DEGRADED, HEALTH_FILTER_RESET, until converged).

Why an EKF and not a UKF: the measurements (p_i, θ_s) are linear in x, so the unscented
transform gains nothing in the update; with p_d an input the process is smooth over a
1 ms step except the container's thermal relaxation, which the step integrates exactly,
so the EKF's linearisation error is small. bench/kalman_step.py runs both on the same
logs: the same RMS and p99 to ±0.05 % of peak, the UKF at about 18× the cost
(interpreted; README.md has the figures).
"""

from __future__ import annotations

import math

import numpy as np

from rtrate.config.model import Config
from rtrate.errors import UsageError
from rtrate.estimators.kalman.core import ContainerEKF
from rtrate.estimators.kalman.health import (
    DEGRADING_BITS,
    FilterGuard,
    HealthRules,
    invalid_estimate,
    measurement_ok,
)
from rtrate.estimators.kalman.model import (
    I_CHAMBER,
    I_H,
    I_P,
    I_SENSOR,
    I_THETA,
    N_STATE,
    ContainerModel,
    Linearisation,
    chamber_drive,
)
from rtrate.estimators.kalman.params import KalmanConfig
from rtrate.estimators.kalman.pitime import RateHistory
from rtrate.estimators.kalman.prior import (
    RestartMemory,
    initial_covariance,
    ln_h_prior_var,
    mismatch_variances,
    restart_prior,
)
from rtrate.estimators.lagcomp import RateSmoother, lag_compensated_rate
from rtrate.estimators.offset import PdOffsetEstimator
from rtrate.values import Estimate, Health, Measurement

_SHIFT_ERROR = 0.05  # relative error of the PI-time shift ∫ṗ dt
_NIS_ALPHA = 0.02  # EMA weight of the normalised innovation squared
_new_estimate = tuple.__new__  # Estimate from a tuple: 0.18 µs, Estimate(11 args) 0.54 µs (values.py)
REFERENCE_CORES = ("filterpy-ekf", "filterpy-ukf")
REFERENCE_EXTRA = "reference"  # the extra of pyproject.toml that brings filterpy


def reference_core(name: str) -> type[ContainerEKF]:
    """The filterpy core ``name`` (rtrate.estimators.kalman.reference), imported on demand.

    filterpy (with scipy and matplotlib) is not installed with rtrate itself: it is the
    ``reference`` extra. Without it this raises a UsageError saying so, instead of a
    ModuleNotFoundError from deep inside the estimator.
    """
    if name not in REFERENCE_CORES:
        raise UsageError(f"unknown Kalman core {name!r} (expected one of: lean, "
                         f"{', '.join(REFERENCE_CORES)})")
    try:
        from rtrate.estimators.kalman.reference import CORES
    except ModuleNotFoundError as err:
        if (err.name or "").partition(".")[0] != "filterpy":
            raise
        raise UsageError(
            f"the Kalman core {name!r} runs on filterpy, which is not installed: it comes with "
            f"rtrate's {REFERENCE_EXTRA!r} extra (pip install 'rtrate[{REFERENCE_EXTRA}]'); "
            f"the lean core needs neither") from None
    core: type[ContainerEKF] = CORES[name]
    return core


class KalmanEstimator:
    """EKF with the container temperature θ and h_i·S_i in the state; see the module doc.

    ``reset()`` forgets the dynamic state (p_i, θ, θ_s, θ_b, time, rate history) but keeps
    the device's calibration — the learned p_d offset and h_i·S_i — which an outage does
    not change, and a prior for θ if the filter restarts within a second (the gas relaxes
    towards θ_a meanwhile); ``forget_calibration()`` clears everything.
    """

    name = "kalman"

    def __init__(self, config: Config, *, core: str = "lean") -> None:
        """``core``: "lean" (plain floats, the default), "filterpy-ekf" or "filterpy-ukf"."""
        kc: KalmanConfig = config.estimator.kalman
        dev = config.device
        self._kc = kc
        self._theta_a = config.ambient.temperature_k
        self._gamma = config.gas.gamma
        self.model = ContainerModel(
            config.gas, dev.tube, dev.volume_m3, self._theta_a,
            sensor_lag_s=kc.theta_sensor_lag_s, chamber_lag_s=kc.chamber_temperature_lag_s,
            compressible=kc.compressible_flow, tube_gas_temperature=kc.tube_gas_temperature,
            tube_nusselt=kc.tube_nusselt, gas_conductivity_w_m_k=kc.tube_gas_conductivity_w_m_k,
        )
        core_class = ContainerEKF if core == "lean" else reference_core(core)
        self._chamber_model = kc.tube_gas_temperature == "ntu"
        self._sensor = config.can.theta_i is not None  # TI_SENSOR configured
        self.ekf = core_class(
            self.model,
            q_theta=kc.theta_process_noise_k2_s,
            q_h=kc.heat_transfer_process_noise_per_s if kc.estimate_heat_transfer else 0.0,
            q_b=kc.chamber_temperature_process_noise_k2_s if self._chamber_model else 0.0,
            var_u=kc.pd_noise_pa**2,
            flow_error=kc.flow_model_error,
            sensor=self._sensor,
        )
        self._dpb_output = (config.estimator.rate_output or "dpb_dt") == "dpb_dt"
        self._health = HealthRules(config)
        self._guard = FilterGuard(config)
        self._min_p_i = max(config.estimator.isothermal.min_p_i_pa, 1.0)
        self._max_skew_s = config.timing.max_skew_s
        self._jitter_s = kc.timestamp_jitter_s
        self._k_ambient = self.model.rate_coefficient(self._theta_a)
        tube = dev.tube
        # the same products as model.reynolds and model.rate_coefficient, precomputed
        self._re_denominator = tube.channels * math.pi * tube.radius_m * self.model.mu_a_pa_s
        self._c_flow_r = self.model.c_flow * self.model.r_gas
        self._ln_h_nominal = math.log(dev.heat_transfer_w_k)
        self._r_pi_base = kc.pi_noise_pa**2 + kc.pi_resolution_pa**2 / 12.0
        self._r_theta = kc.theta_sensor_noise_k**2
        self._var_pd = kc.pd_noise_pa**2
        self._gate2 = kc.gate_sigma**2
        self._flow_seen_pa = kc.pd_offset_limit_pa + 50.0  # |p_d| beyond this is real flow
        self.offset = PdOffsetEstimator(
            window_s=kc.offset_window_s, rate_limit_pa_s=kc.offset_rate_limit_pa_s,
            limit_pa=kc.pd_offset_limit_pa, smoothing=kc.offset_smoothing,
            pd_noise_pa=kc.pd_noise_pa, max_dt_s=0.0025,
        )
        self.smoother = RateSmoother(kc.rate_smoother_jerk_pa_s3, kc.rate_smoother_jump_sigma)
        self._history = RateHistory()
        self.resets = 0  # internal resets (gap, time going backwards, divergence)
        self.mismatches = 0  # runs of gated p_i samples taken as model error
        self.rejections = 0  # gated p_i samples
        self._initialised = False
        self._t = math.nan
        self._memory: RestartMemory | None = None
        self.forget_calibration()

    # -- views for tests and tools --------------------------------------------------------
    @property
    def x(self) -> np.ndarray:
        """State [p_i Pa, θ K, ln h, θ_s K, θ_b K], shape (5,)."""
        return self.ekf.x_array()

    @property
    def P(self) -> np.ndarray:  # filterpy naming
        """Covariance of x, shape (5, 5)."""
        return self.ekf.p_array()

    @property
    def initialised(self) -> bool:
        """True once a measurement has started the filter (False after reset())."""
        return self._initialised

    # -- lifecycle ----------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the dynamic state; the next measurement re-initialises the filter."""
        ekf = self.ekf
        self._memory = None
        if self._initialised:
            x, P = ekf.x, ekf.P
            if ekf.finite():
                self._ln_h_cal, self._ln_h_var_cal = x[I_H], P[I_H][I_H]
                # (t, θ, var θ, θ_b, var θ_b): a prior for a restart shortly after
                self._memory = RestartMemory(self._t, x[I_THETA], P[I_THETA][I_THETA], x[I_CHAMBER],
                                             P[I_CHAMBER][I_CHAMBER])
            self._cold = False
        self._initialised = False
        ekf.set([0.0] * N_STATE, [[0.0] * N_STATE for _ in range(N_STATE)])
        ekf.chamber_drive = ekf.chamber_drive_gain = 0.0
        self._t = math.nan
        self._u = 0.0
        self._lin: Linearisation | None = None  # the model at (x, u) of the last estimate
        self._drift_pa_s = 0.0  # quasi-steady du/dt = φ/β, Pa/s
        self._rate_b = 0.0  # the last published dp_b/dt, Pa/s (drives θ_b)
        self._g = 0.0  # mass flow at the last estimate, kg/s
        self._warm_until = math.inf
        self._sigma_rate = math.inf  # 1 σ of dp_i/dt from P, Pa/s
        self._t_pi_last = math.nan
        self._theta_sensor_last = math.nan
        self._t_theta_used = -math.inf
        self._t_theta_ok = -math.inf
        self._history.restart()
        self._steps = 0
        self._consecutive_rejections = 0
        self._nis = 1.0
        self._reset_pending = False
        self._innovation_k = 0.0
        self.smoother.reset()
        self.offset.restart()

    def forget_calibration(self) -> None:
        """Also forget the learned p_d offset and h_i·S_i (another device, a cold start)."""
        self.reset()
        self.offset.forget()
        self._ln_h_cal = self._ln_h_nominal
        self._ln_h_var_cal = ln_h_prior_var(self._kc)
        self._cold = True
        self._quiet_start = True  # no real flow seen since the cold start
        self._memory = None

    def _start(self, m: Measurement, u: float) -> Estimate:
        kc = self._kc
        self._reset_pending = not self._cold
        theta0, sigma, theta_b0, var_b = restart_prior(
            kc, self.model, self._theta_a, self._ln_h_cal, self._cold, self._memory,
            m.timestamp_s, m.p_i_pa,
        )
        self.ekf.set(
            [m.p_i_pa, theta0, self._ln_h_cal, theta0, theta_b0],
            initial_covariance(self._r_pi_base, sigma * sigma, self._ln_h_var_cal, self._r_theta,
                               var_b),
        )
        self._initialised = True
        self._t = m.timestamp_s
        # INITIALISING for the warm-up after a cold start; after a reset in operation only
        # this first sample (no dp_d/dt yet), then DEGRADED until the filter has converged
        self._warm_until = m.timestamp_s + (kc.warmup_s if self._cold else 1e-9)
        self._u = u
        self._t_pi_last = m.p_i_timestamp_s if m.p_i_timestamp_s is not None else math.nan
        lin = self._lin = self.model.linearise(m.p_i_pa, theta0, self._ln_h_cal, theta_b0, u)
        self._g = lin.mass_flow_kg_s
        self._history.restart(m.timestamp_s, lin.rate_pa_s)
        var_rate = self._var_pd * lin.fp_u**2
        return self._estimate(m, u, self.smoother.update(0.0, lin.rate_pa_s, var_rate))

    def _reset_internal(self) -> None:
        self.resets += 1
        self.reset()

    # -- one measurement ----------------------------------------------------------------
    def update(self, measurement: Measurement) -> Estimate:
        """Consume one paired measurement (timestamp order) and return the estimate."""
        m = measurement
        if not measurement_ok(m, self._min_p_i):
            return self._invalid(m)
        t = m.timestamp_s
        u = m.p_d_pa - self.offset.offset_pa
        if not self._initialised:
            return self._start(m, u)
        dt = t - self._t
        if not 0.0 < dt <= self._kc.max_gap_s:
            # time went backwards or stood still, or a gap too long to bridge
            self._reset_internal()
            return self._start(m, u)
        ekf = self.ekf
        kc = self._kc
        u_prev = self._u
        if self._chamber_model:
            ekf.chamber_drive, ekf.chamber_drive_gain = chamber_drive(
                ekf.x[I_CHAMBER], self._rate_b, m.p_i_pa + u, self._gamma, self._theta_a)
        # the part of Δu beyond the quasi-steady drift φ/β Δt is a transient (lagcomp.py)
        # (the model linearised at (x, u_prev) is that of the last estimate)
        ekf.predict(dt, u_prev, u, (u - u_prev) - self._drift_pa_s * dt, self._lin)
        self._t = t
        self._u = u
        frozen: tuple[int, ...] = ()
        if abs(ekf.x[I_THETA] - self._theta_a) < kc.heat_transfer_excitation_k:
            frozen = (I_H,) if u > 0.0 else (I_H, I_CHAMBER)
        elif u <= 0.0:
            frozen = (I_CHAMBER,)
        self._update_p_i(m, frozen)
        if m.theta_sensor_k is not None and self._sensor:
            self._update_theta_sensor(t, m.theta_sensor_k, frozen)
        if not self._condition():
            return self._start(m, u)  # diverged: restart from this sample
        x = ekf.x
        theta = x[I_THETA]
        # dp_i/dt, its partial derivatives and dθ/dt at the posterior
        lin = self._lin = self.model.linearise(x[I_P], theta, x[I_H], x[I_CHAMBER], u)
        # (unpacked by position: a named tuple's fields by name cost 0.04 µs each)
        rate_i, f_p, f_theta, f_ln_h, f_theta_b, _, _, _, _, beta, _, dtheta, self._g = lin
        self._sigma_rate = ekf.rate_sigma(f_p, f_theta, f_ln_h, f_theta_b)
        self._history.push(t, rate_i)
        # φ = dr_b/dt − (∂f/∂p_i) r_i − (∂f/∂θ) dθ/dt;  r_b = r_i + du/dt|_k
        phi = self.smoother.slope - f_p * rate_i - f_theta * dtheta
        self._drift_pa_s = phi / beta
        if self._dpb_output:
            raw, gain = lag_compensated_rate(rate_i, u - u_prev, dt, beta, phi)
        else:
            raw, gain = rate_i, beta
        rate = self.smoother.update(dt, raw, self._var_pd * gain * gain)
        self._rate_b = rate if self._dpb_output else raw
        if kc.estimate_pd_offset:
            # rest needs thermal equilibrium: before any real flow since a cold start (the
            # filter's θ is then disturbed by the very offset to be learned), or θ near θ_a
            if abs(m.p_d_pa) > self._flow_seen_pa:
                self._quiet_start = False
            near = self._quiet_start or abs(theta - self._theta_a) <= kc.rest_theta_tolerance_k
            self.offset.update(t, m.p_i_pa, m.p_i_timestamp_s, m.p_d_pa, self._k_ambient, near)
        return self._estimate(m, u, rate)

    # -- measurements -------------------------------------------------------------------
    def _update_p_i(self, m: Measurement, frozen: tuple[int, ...]) -> None:
        ekf = self.ekf
        x = ekf.x
        t_pi = m.p_i_timestamp_s
        r_now = ekf.rate_prior
        # R = σ_pi² + Δ_q²/12 + (ṗ_i σ_t)² + ...
        r_var = self._r_pi_base + (r_now * self._jitter_s) ** 2
        if t_pi is None:
            shift = 0.0
            r_var += (r_now * self._max_skew_s) ** 2 / 3.0  # unknown skew, uniform ±max
        else:
            if t_pi == self._t_pi_last:
                return  # the same PI sample again (a PI frame was lost): nothing new
            self._t_pi_last = t_pi
            skew = m.timestamp_s - t_pi
            history = self._history
            shift = history.shift_pa(t_pi, m.timestamp_s, r_now)
            # + (ε Δp_shift)² + (½ (ṗ_i − ṗ_i,last) skew)²: the shift's own error, and a valve
            # switching within it (rate history kinked)
            r_var += (_SHIFT_ERROR * shift) ** 2 + (0.5 * (r_now - history.last_rate) * skew) ** 2
        # ν = z − (x⁻[0] − ∫ṗ dt),  S = P⁻₀₀ + R
        nu = m.p_i_pa - (x[I_P] - shift)
        s = ekf.P[I_P][I_P] + r_var
        nis = nu * nu / s
        self._nis += _NIS_ALPHA * (min(nis, 100.0) - self._nis)
        self._innovation_k = nu * x[I_THETA] / x[I_P]  # as a temperature: δθ = θ ν/p_i
        if nis > self._gate2:
            self.rejections += 1
            self._consecutive_rejections += 1
            if self._consecutive_rejections < self._kc.max_rejections:
                return  # an outlier
            self._model_mismatch()
            frozen = ()
            s = ekf.P[I_P][I_P] + r_var
        self._consecutive_rejections = 0
        ekf.update_scalar(I_P, nu, r_var, s, frozen)

    def _update_theta_sensor(self, t: float, theta_z: float, frozen: tuple[int, ...]) -> None:
        if theta_z == self._theta_sensor_last and t - self._t_theta_used < self._kc.theta_sensor_period_s:
            return  # the same reading attached to another PD sample
        self._theta_sensor_last = theta_z
        self._t_theta_used = t
        ekf = self.ekf
        nu = theta_z - ekf.x[I_SENSOR]
        s = ekf.P[I_SENSOR][I_SENSOR] + self._r_theta
        self._innovation_k = nu
        if nu * nu > self._gate2 * s:
            return
        self._t_theta_ok = t
        ekf.update_scalar(I_SENSOR, nu, self._r_theta, s, frozen)

    def _model_mismatch(self) -> None:
        """p_i has left the gate several samples in a row: the model has gone wrong.

        The variance of θ, ln h and θ_b is raised to its prior (their correlations
        dropped), not that of p_i: the mismatch is then explained by the thermal states,
        which keeps the container's mass balance, rather than by a jump of p_i.
        """
        self.mismatches += 1
        self._reset_pending = True
        self.ekf.open_up(mismatch_variances(self._kc))

    def _condition(self) -> bool:
        """Keep x physical and P positive definite; False (and reset) if the filter diverged."""
        self._steps += 1
        if not self._guard.condition(self.ekf, self._steps):
            self._reset_internal()
            return False
        return True

    # -- output -------------------------------------------------------------------------
    def _estimate(self, m: Measurement, u: float, rate: float) -> Estimate:
        # model.reynolds, model.rate_coefficient, HealthRules.converged and health_of
        # written out, bits() and Estimate() called positionally: 3.6 → 2.6 µs (timeit)
        x = self.ekf.x
        p_i, theta = x[I_P], x[I_THETA]
        t = m.timestamp_s
        # Re = 2|G|/(n π r μ(θ_a))  (eq. 11)
        reynolds = 2.0 * abs(self._g) / self._re_denominator
        rules = self._health
        converged = (self.ekf.P[I_THETA][I_THETA] <= rules.theta_valid_var_k2
                     and self._sigma_rate <= rules.rate_valid_sigma_pa_s)
        if self._reset_pending and converged:
            self._reset_pending = False
        bits = rules.bits(self._reset_pending, converged, self._nis, reynolds, m.p_d_pa,
                          self.offset.at_bound, t - self._t_theta_ok)
        if t < self._warm_until:
            health = Health.INITIALISING
        else:
            health = Health.DEGRADED if bits & DEGRADING_BITS else Health.OK
        return _new_estimate(Estimate, (
            t,
            rate,
            p_i + u,  # p_b = p_i + p_d − b
            theta,
            health,
            reynolds,
            # T = 1/(K p_i),  K = c R θ/V  (eq. 15)
            1.0 / (self._c_flow_r * theta / self.model.volume_m3 * p_i),
            bits,
            self.offset.offset_pa,
            math.exp(x[I_H]),
            self._innovation_k,
        ))

    def _invalid(self, m: Measurement) -> Estimate:
        x = self.ekf.x
        ok = self._initialised
        return invalid_estimate(
            m.timestamp_s, x[I_THETA] if ok else self._theta_a,
            math.exp(x[I_H] if ok else self._ln_h_cal), self.offset.offset_pa,
        )
