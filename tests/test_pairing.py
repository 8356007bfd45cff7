"""Pairing of asynchronous PD and PI samples (max_skew) and the temperature's freshness."""

from __future__ import annotations

from rtrate.pipeline.pairing import Pairer
from rtrate.values import Quantity, Sample


def pi(t: float, v: float = 2.0e5) -> Sample:
    return Sample(Quantity.P_I, t, v)


def pd(t: float, v: float = 100.0) -> Sample:
    return Sample(Quantity.P_D, t, v)


def test_pd_pairs_with_latest_pi_within_skew() -> None:
    pairer = Pairer(0.002, 0.5)
    assert pairer.add(pi(1.0000, 2.0e5)) is None
    assert pairer.add(pi(1.0010, 2.1e5)) is None
    m = pairer.add(pd(1.0014, 55.0))
    assert m is not None
    assert (m.timestamp_s, m.p_i_pa, m.p_d_pa, m.p_i_timestamp_s) == (1.0014, 2.1e5, 55.0, 1.0010)
    assert m.theta_sensor_k is None


def test_pd_further_than_max_skew_from_pi_is_not_paired() -> None:
    pairer = Pairer(0.002, 0.5)
    pairer.add(pi(1.000))
    assert pairer.add(pd(1.0020)) is not None  # exactly max_skew: paired
    assert pairer.add(pd(1.0021)) is None
    assert pairer.unpaired == 1
    # a PI sample that arrives later than the PD (out of order) still pairs within skew
    pairer.add(pi(1.0050))
    assert pairer.add(pd(1.0040)) is not None


def test_pd_before_any_pi_and_after_reset_is_unpaired() -> None:
    pairer = Pairer(0.002, 0.5)
    assert pairer.add(pd(0.0)) is None
    pairer.add(pi(0.0005))
    pairer.reset()
    assert pairer.add(pd(0.001)) is None
    assert pairer.unpaired == 2


def test_temperature_attached_only_while_fresh() -> None:
    pairer = Pairer(0.002, 0.5)
    pairer.add(Sample(Quantity.THETA_I, 0.0, 300.0))
    pairer.add(pi(0.4))
    m = pairer.add(pd(0.4001))
    assert m is not None and m.theta_sensor_k == 300.0
    pairer.add(pi(0.6))
    m = pairer.add(pd(0.6001))
    assert m is not None and m.theta_sensor_k is None
