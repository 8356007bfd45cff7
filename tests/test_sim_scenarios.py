"""Scenario loading, overrides and validation errors (key path, value, expectation)."""

from __future__ import annotations

from pathlib import Path

import pytest

from rtrate.config.schema import build, to_plain
from rtrate.errors import ScenarioError
from rtrate.sim.params import Scenario
from rtrate.sim.scenarios import bundled_names, list_scenarios, load_scenario

EXPECTED = {"paper", "emergency", "slow_ramp", "release", "abs", "hs_mismatch", "pd_offset",
            "lost_frames"}


def test_all_bundled_scenarios_load_and_describe_themselves() -> None:
    assert EXPECTED <= set(bundled_names())
    for name, description in list_scenarios():
        assert description, name
        assert load_scenario(name).name == name


def test_paper_defaults() -> None:
    s = load_scenario("paper")
    assert s.supply.pressure_pa == 701325.0  # 0.6 MPa gauge
    assert s.valve.apply.conductance_m3_s_pa == 2.2e-8
    assert s.valve.apply.critical_ratio == 0.38
    assert (s.container.volume_m3, s.tube.channels, s.tube.radius_m, s.tube.length_m) == (
        4.0e-5, 54, 4.0e-4, 0.1)
    assert s.container.hs_w_k == pytest.approx(1.12)
    states = [state for _, state in s.valve.schedule]
    assert "apply" in states and "exhaust" in states


def test_derived_scenarios_inherit_and_override() -> None:
    s = load_scenario("hs_mismatch")
    assert s.container.hs_w_k == pytest.approx(2.24)
    assert s.nominal.hs_w_k == pytest.approx(1.12)
    assert s.valve.schedule == load_scenario("paper").valve.schedule
    assert load_scenario("pd_offset").sensors.pd.offset_pa == 40.0
    assert load_scenario("pd_offset").sensors.pi.adc_max_pa == 1.2e6  # PI's own defaults kept


def test_overrides_set_any_key() -> None:
    s = load_scenario("paper", ["container.hs_w_k=0.56", "tube.channels=30",
                                "integration.step_s=1e-5", "valve.schedule=[[0.1, apply]]",
                                "sensors.pd.outages=[[0.2, 0.01]]"])
    assert s.container.hs_w_k == 0.56
    assert s.tube.channels == 30
    assert s.integration.step_s == 1e-5  # YAML 1.1 reads 1e-5 as a string; taken as a number
    assert s.valve.schedule == ((0.1, "apply"),)
    assert s.sensors.pd.outages == ((0.2, 0.01),)


@pytest.mark.parametrize(("override", "pattern"), [
    ("chamber.slak_m=0.02", r"chamber\.slak_m: unknown key \(expected one of: .*slack_m"),
    ("container.volume_m3=big", r"container\.volume_m3: expected a number .*got str 'big'"),
    ("container.volume_m3=-1", r"container\.volume_m3: expected a number in \(0, 0\.1\] m3"),
    ("tube.channels=0", r"tube\.channels: expected an integer in \[1, 10000\], got int 0"),
    ("tube.channels=2.5", r"tube\.channels: expected an integer"),
    ("tube.gas_temperature=warm", r"tube\.gas_temperature: expected one of upstream, ambient"),
    ("container.isothermal=1", r"container\.isothermal: expected true or false"),
    ("valve.schedule=[[0.1, open]]", r"valve\.schedule\[0\]\[1\]: expected one of hold, apply"),
    ("valve.schedule=[[0.2, apply], [0.1, hold]]", r"valve\.schedule\[1\]\[0\]: expected a time"),
    ("sensors.pd.jitter_s=0.002", r"sensors\.pd\.jitter_s: expected less than"),
    ("sensors.pd.outages=[[0.1]]", r"sensors\.pd\.outages\[0\]: expected a pair"),
    ("background.messages=[[0x0CFF5080, 0.01]]", r"background\.messages\[0\]\[0\]: .*CAN matrix"),
    ("integration.truth_step_s=3e-5", r"integration\.truth_step_s: expected a whole multiple"),
    ("supply.pressure_pa=100000", r"supply\.pressure_pa: expected a number in \[110000"),
    ("duration_s.x=1", r"duration_s is a value, not a section"),
    ("gas=3", r"gas: expected a mapping, got int 3"),
    ("nonsense", r"expected key\.path=value"),
])
def test_bad_values_name_the_key_value_and_expectation(override: str, pattern: str) -> None:
    with pytest.raises(ScenarioError, match=pattern):
        load_scenario("paper", [override])


def test_stiff_step_is_refused() -> None:
    from rtrate.sim.simulation import simulate

    with pytest.raises(ScenarioError, match=r"integration\.step_s: expected at most"):
        simulate(load_scenario("paper", ["container.hs_w_k=20000", "duration_s=0.01"]))


def test_scenario_files(tmp_path: Path) -> None:
    good = tmp_path / "mine.yaml"
    good.write_text("base: paper\ndescription: mine\ncontainer: {volume_m3: 2.0e-5}\n")
    s = load_scenario(str(good))
    assert (s.name, s.container.volume_m3, s.tube.channels) == ("mine", 2.0e-5, 54)
    typo = tmp_path / "typo.yaml"
    typo.write_text("base: paper\ncontainer:\n  volme_m3: 2.0e-5\n")
    with pytest.raises(ScenarioError, match=r"container\.volme_m3: unknown key"):
        load_scenario(str(typo))
    unknown_top = tmp_path / "top.yaml"
    unknown_top.write_text("sensor: {}\n")
    with pytest.raises(ScenarioError, match=r"^sensor: unknown key"):
        load_scenario(str(unknown_top))
    cycle = tmp_path / "cycle.yaml"
    cycle.write_text("base: cycle.yaml\n")
    with pytest.raises(ScenarioError, match="cycle"):
        load_scenario(str(cycle))
    with pytest.raises(ScenarioError, match="no such bundled scenario"):
        load_scenario("papr")
    with pytest.raises(ScenarioError, match="cannot read"):
        load_scenario(str(tmp_path / "missing.yaml"))


def test_round_trip_through_plain_data() -> None:
    s = load_scenario("abs")
    assert build(Scenario, to_plain(s)) == s
