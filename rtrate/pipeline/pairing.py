"""Pairing of asynchronous PD and PI samples into measurements (CAN-MATRIX.md timing)."""

from __future__ import annotations

from rtrate.values import Measurement, Quantity, Sample

_SLACK_S = 1e-9


class Pairer:
    """Pairs each PD sample with the latest PI sample no more than ``max_skew_s`` apart.

    The pairing is causal: a PD sample is paired on arrival with the PI sample already
    received (PD and PI both run at 1 kHz, so that one is at most about 1 ms old); waiting
    for a later PI sample would add latency to every estimate. The latest temperature
    sample is attached while it is younger than ``temperature_stale_s``.

    The held samples are kept as floats (``p_i_pa``, ``p_i_timestamp_s``) for the per-frame
    path (:meth:`add_p_i`, :meth:`pair`, :meth:`theta_at`); :meth:`add` does the same on
    samples. ``max_skew_s`` is the pairing limit with the slack included.
    """

    __slots__ = (
        "_theta_k",
        "_theta_stale_s",
        "_theta_t",
        "max_skew_s",
        "p_i_pa",
        "p_i_timestamp_s",
        "unpaired",
    )

    def __init__(self, max_skew_s: float, temperature_stale_s: float) -> None:
        # 1 ns of slack: log timestamps are decimal microseconds, binary floats are not
        self.max_skew_s = max_skew_s + _SLACK_S
        self._theta_stale_s = temperature_stale_s + _SLACK_S
        self.p_i_timestamp_s: float | None = None  # the held PI sample; None: none held
        self.p_i_pa = 0.0
        self._theta_t: float | None = None
        self._theta_k = 0.0
        self.unpaired = 0  # PD samples without a PI sample close enough

    def reset(self) -> None:
        """Forget the held PI and temperature samples."""
        self.p_i_timestamp_s = None
        self._theta_t = None

    def add_p_i(self, t_s: float, p_i_pa: float) -> None:
        """Hold a validated PI sample (Pa) for the PD samples that follow."""
        self.p_i_timestamp_s = t_s
        self.p_i_pa = p_i_pa

    def add_theta(self, t_s: float, theta_k: float) -> None:
        """Hold a validated container temperature sample (K)."""
        self._theta_t = t_s
        self._theta_k = theta_k

    def pair(self, t_s: float) -> bool:
        """Whether a PD sample at ``t_s`` pairs with the held PI sample (else counted unpaired).

        When it does, ``p_i_pa`` and ``p_i_timestamp_s`` are its partner's.
        """
        pi_t = self.p_i_timestamp_s
        if pi_t is None or abs(t_s - pi_t) > self.max_skew_s:
            self.unpaired += 1
            return False
        return True

    def theta_at(self, t_s: float) -> float | None:
        """The held temperature (K) while it is fresh at ``t_s``, else None."""
        theta_t = self._theta_t
        if theta_t is not None and abs(t_s - theta_t) <= self._theta_stale_s:
            return self._theta_k
        return None

    def add(self, sample: Sample) -> Measurement | None:
        """Take one validated sample; return a measurement when a PD sample pairs."""
        quantity = sample.quantity
        if quantity is Quantity.P_I:
            self.add_p_i(sample.timestamp_s, sample.value)
            return None
        if quantity is Quantity.THETA_I:
            self.add_theta(sample.timestamp_s, sample.value)
            return None
        t = sample.timestamp_s
        if not self.pair(t):
            return None
        return Measurement(t, self.p_i_pa, sample.value, self.theta_at(t), self.p_i_timestamp_s)
