"""Pairing of asynchronous PD and PI samples into measurements (CAN-MATRIX.md timing).

    PD sample at t pairs  ⇔  a PI sample is held and |t − t_PI| ≤ max_skew (+ 1 ns)
    θ attached            ⇔  a θ sample is held and |t − t_θ| ≤ temperature_stale (+ 1 ns)
"""

from __future__ import annotations

from rtrate.estimators.base import MeasurementValues

_SLACK_S = 1e-9


class Pairer:
    """Pairs each PD sample with the latest PI sample no more than ``max_skew_s`` apart.

    The pairing is causal: a PD sample is paired on arrival with the PI sample already
    received (PD and PI both run at 1 kHz, so that one is at most about 1 ms old); waiting
    for a later PI sample would add latency to every estimate. The latest temperature
    sample is attached while it is younger than ``temperature_stale_s``. The samples come
    as floats (Pa, K, s): the pipeline builds no Sample per frame.
    """

    __slots__ = ("_max_skew_s", "_p_i_pa", "_p_i_t", "_theta_k", "_theta_stale_s", "_theta_t",
                 "unpaired")

    def __init__(self, max_skew_s: float, temperature_stale_s: float) -> None:
        # 1 ns of slack: log timestamps are decimal microseconds, binary floats are not
        self._max_skew_s = max_skew_s + _SLACK_S
        self._theta_stale_s = temperature_stale_s + _SLACK_S
        self._p_i_t: float | None = None  # the held PI sample; None: none held
        self._p_i_pa = 0.0
        self._theta_t: float | None = None  # the held temperature sample; None: none held
        self._theta_k = 0.0
        self.unpaired = 0  # PD samples without a PI sample close enough

    def reset(self) -> None:
        """Forget the held PI and temperature samples."""
        self._p_i_t = None
        self._theta_t = None

    def carry_on(self, previous: Pairer, *, p_i: bool, theta: bool) -> None:
        """Hold ``previous``'s PI sample (``p_i``) and temperature sample (``theta``), if it
        holds them: a reload, whose first PD sample then pairs as it would have before."""
        if p_i:
            self._p_i_t, self._p_i_pa = previous._p_i_t, previous._p_i_pa
        if theta:
            self._theta_t, self._theta_k = previous._theta_t, previous._theta_k

    @property
    def max_skew_s(self) -> float:
        """The pairing bound on |t_PD − t_PI|, with its slack (s)."""
        return self._max_skew_s

    def add_p_i(self, t_s: float, p_i_pa: float) -> None:
        """Hold a validated PI sample (Pa) for the PD samples that follow."""
        self._p_i_t = t_s
        self._p_i_pa = p_i_pa

    def add_theta(self, t_s: float, theta_k: float) -> None:
        """Hold a validated container temperature sample (K)."""
        self._theta_t = t_s
        self._theta_k = theta_k

    def pair(self, t_s: float, p_d_pa: float) -> MeasurementValues | None:
        """The measurement of a PD sample (s, Pa) with the held PI sample, else None (unpaired).

        Its fields are a Measurement's: (t_s, p_i_pa, p_d_pa, theta_sensor_k, p_i_timestamp_s).
        """
        p_i_t = self._p_i_t
        if p_i_t is None or abs(t_s - p_i_t) > self._max_skew_s:
            self.unpaired += 1
            return None
        theta_t = self._theta_t
        if theta_t is not None and abs(t_s - theta_t) <= self._theta_stale_s:
            return (t_s, self._p_i_pa, p_d_pa, self._theta_k, p_i_t)
        return (t_s, self._p_i_pa, p_d_pa, None, p_i_t)
