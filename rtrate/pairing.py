"""Pairing of asynchronous PD and PI samples into measurements (CAN-MATRIX.md timing)."""

from __future__ import annotations

from rtrate.samples import Measurement, Quantity, Sample


_SLACK_S = 1e-9


class Pairer:
    """Pairs each PD sample with the latest PI sample no more than ``max_skew_s`` apart.

    The pairing is causal: a PD sample is paired on arrival with the PI sample already
    received (PD and PI both run at 1 kHz, so that one is at most about 1 ms old); waiting
    for a later PI sample would add latency to every estimate. The latest temperature
    sample is attached while it is younger than ``temperature_stale_s``.
    """

    __slots__ = ("_max_skew_s", "_theta_stale_s", "_pi", "_theta", "unpaired")

    def __init__(self, max_skew_s: float, temperature_stale_s: float) -> None:
        # 1 ns of slack: log timestamps are decimal microseconds, binary floats are not
        self._max_skew_s = max_skew_s + _SLACK_S
        self._theta_stale_s = temperature_stale_s + _SLACK_S
        self._pi: Sample | None = None
        self._theta: Sample | None = None
        self.unpaired = 0  # PD samples without a PI sample close enough

    def reset(self) -> None:
        """Forget the held PI and temperature samples."""
        self._pi = None
        self._theta = None

    def add(self, sample: Sample) -> Measurement | None:
        """Take one validated sample; return a measurement when a PD sample pairs."""
        quantity = sample.quantity
        if quantity is Quantity.P_I:
            self._pi = sample
            return None
        if quantity is Quantity.THETA_I:
            self._theta = sample
            return None
        pi = self._pi
        t = sample.timestamp_s
        if pi is None or abs(t - pi.timestamp_s) > self._max_skew_s:
            self.unpaired += 1
            return None
        theta = self._theta
        theta_k = None
        if theta is not None and abs(t - theta.timestamp_s) <= self._theta_stale_s:
            theta_k = theta.value
        return Measurement(t, pi.value, sample.value, theta_k, pi.timestamp_s)
