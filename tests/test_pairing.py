"""Pairing of asynchronous PD and PI samples (max_skew) and the temperature's freshness.

These call what the pipeline calls: add_p_i, add_theta, pair and reset.
"""

from __future__ import annotations

from rtrate.pipeline.pairing import Pairer
from rtrate.values import Measurement


def test_pd_pairs_with_latest_pi_within_skew() -> None:
    pairer = Pairer(0.002, 0.5)
    pairer.add_p_i(1.0000, 2.0e5)
    pairer.add_p_i(1.0010, 2.1e5)
    m = pairer.pair(1.0014, 55.0)
    assert m == (1.0014, 2.1e5, 55.0, None, 1.0010)
    # the fields are a Measurement's, in order
    assert Measurement(*m) == Measurement(1.0014, 2.1e5, 55.0, None, 1.0010)
    assert pairer.unpaired == 0


def test_pd_further_than_max_skew_from_pi_is_not_paired() -> None:
    pairer = Pairer(0.002, 0.5)
    pairer.add_p_i(1.000, 2.0e5)
    assert pairer.pair(1.0020, 100.0) is not None  # exactly max_skew: paired
    assert pairer.pair(1.0021, 100.0) is None
    assert pairer.unpaired == 1
    # a PI sample that arrives later than the PD (out of order) still pairs within skew
    pairer.add_p_i(1.0050, 2.0e5)
    m = pairer.pair(1.0040, 100.0)
    assert m is not None and m[4] == 1.0050
    assert pairer.pair(1.0029, 100.0) is None  # 2.1 ms before the PI sample
    assert pairer.unpaired == 2


def test_pd_before_any_pi_and_after_reset_is_unpaired() -> None:
    pairer = Pairer(0.002, 0.5)
    assert pairer.pair(0.0, 100.0) is None
    pairer.add_p_i(0.0005, 2.0e5)
    pairer.reset()
    assert pairer.pair(0.001, 100.0) is None
    assert pairer.unpaired == 2


def test_temperature_attached_only_while_fresh() -> None:
    pairer = Pairer(0.002, 0.5)
    pairer.add_theta(0.0, 300.0)
    pairer.add_p_i(0.4, 2.0e5)
    m = pairer.pair(0.4001, 100.0)
    assert m is not None and m[3] == 300.0
    pairer.add_p_i(0.5, 2.0e5)
    m = pairer.pair(0.5, 100.0)  # exactly temperature_stale: still fresh
    assert m is not None and m[3] == 300.0
    pairer.add_p_i(0.6, 2.0e5)
    m = pairer.pair(0.6001, 100.0)
    assert m is not None and m[3] is None


def test_reset_forgets_the_temperature_too() -> None:
    pairer = Pairer(0.002, 0.5)
    pairer.add_theta(0.0, 300.0)
    pairer.reset()
    pairer.add_p_i(0.1, 2.0e5)
    m = pairer.pair(0.1, 100.0)
    assert m is not None and m[3] is None
