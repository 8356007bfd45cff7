"""`rtrate calibrate` on simulated runs with known truth (the brake simulator is the judge)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from rtrate.calib.calibrate import calibrate
from rtrate.calib.fit import FitOptions
from rtrate.calib.logdata import read_reference
from rtrate.cli import main
from rtrate.config.model import BUNDLED_CONFIG_PATH, Config, load_config
from rtrate.errors import CalibrationError
from rtrate.logs.files import CandumpWriter
from rtrate.physics import Gas, Tube, rate_coefficient_direct, viscosity_pa_s
from rtrate.sim.scenarios import load_scenario
from rtrate.sim.simulation import SimResult, simulate
from rtrate.values import CanFrame

# A calibration rig: the brake chamber replaced by a rigid, well heat-exchanged volume
# (the rod cannot move, h_b S_b = 1000 W/K) filled from the supply through a throttle,
# 0.2 s of rest first, then a hold long enough for the container gas to cool back.
RIG_FILL = [
    "chamber.piston_area_m2=1e-6", "chamber.h_w_m2_k=1000", "chamber.area_m2=1.0",
    "valve.apply.conductance_m3_s_pa=3e-9", "valve.schedule=[[0.2, apply], [0.95, hold]]",
    "duration_s=2.6", "background.enabled=false",
]


def true_k(result: SimResult) -> float:
    """K = π n r⁴/(8 μ(θ_a) L V) of the simulated device, 1/(Pa·s)."""
    s = result.scenario
    tube = Tube(s.tube.channels, s.tube.radius_m, s.tube.length_m)
    mu = viscosity_pa_s(s.ambient.temperature_k, Gas())
    return rate_coefficient_direct(tube, mu, s.container.volume_m3)


def write_log(result: SimResult, path: Path, frames: int | None = None) -> Path:
    with CandumpWriter(path) as writer:
        for frame in result.frames[:frames]:
            writer.write(frame)
    return path


@pytest.fixture(scope="module")
def config() -> Config:
    return load_config(BUNDLED_CONFIG_PATH)


@pytest.fixture(scope="module")
def paper(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, SimResult]:
    result = simulate(load_scenario("paper"), seed=1)
    return write_log(result, tmp_path_factory.mktemp("paper") / "paper.log"), result


@pytest.fixture(scope="module")
def rig_fill(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, SimResult]:
    result = simulate(load_scenario("paper", RIG_FILL), seed=2)
    return write_log(result, tmp_path_factory.mktemp("fill") / "fill.log"), result


def test_dynamic_fit_of_a_brake_cycle_recovers_k_and_heat_transfer(paper, config):
    log, sim = paper
    result = calibrate(log, config)
    assert result.k.value == pytest.approx(true_k(sim), rel=0.01)
    assert result.heat_transfer.value == pytest.approx(sim.scenario.container.hs_w_k, rel=0.10)
    assert result.heat_transfer_fitted
    assert result.inflow == "excluded"  # ε-NTU tube: the hot chamber gas is not modelled
    assert result.r_squared > 0.999 and result.condition < 100.0
    assert 0.0 < result.k.rel < 0.01
    # r_s of eq. 8 and the effective radius describe the same K
    r_gas, theta_a, volume = 287.0, 293.0, 4.0e-5
    assert result.flow_resistance.value == pytest.approx(r_gas * theta_a / (result.k.value * volume))
    assert result.effective_radius_m.value == pytest.approx(4.0e-4, rel=0.0025)


def test_heat_transfer_that_differs_from_the_config_is_found(tmp_path, config):
    # true 2.24 W/K, config 1.12; most of the release is over by 1.5 s
    sim = simulate(load_scenario("hs_mismatch", ["duration_s=1.5"]), seed=2)
    result = calibrate(write_log(sim, tmp_path / "hs.log"), config)
    assert result.heat_transfer.value == pytest.approx(2.24, rel=0.10)
    assert result.k.value == pytest.approx(true_k(sim), rel=0.01)


def test_fill_of_a_rigid_volume_mass_balance(rig_fill, config):
    log, sim = rig_fill
    result = calibrate(log, config, FitOptions(method="fill"))
    assert result.method == "fill" and result.inflow == "included"
    assert result.mass_balance is not None
    assert result.mass_balance.delta_p_pa.value > 5e5
    assert result.k.value == pytest.approx(true_k(sim), rel=0.01)
    assert result.heat_transfer.value == pytest.approx(sim.scenario.container.hs_w_k, rel=0.10)
    assert result.dynamic_k is not None
    assert result.dynamic_k.value == pytest.approx(result.k.value, rel=0.01)
    assert len(result.pd_zero) == 2  # zero from the rest before and after


def test_reference_sensor_csv(paper, config, tmp_path):
    log, sim = paper
    rng = np.random.default_rng(7)
    truth = sim.truth
    t_k = truth.t_s[0] + 0.0004 + np.arange(0.0, 1.995, 1e-3)
    p_b = np.interp(t_k, truth.t_s, truth.p_b_pa) + 50.0 * rng.standard_normal(t_k.size)
    csv = tmp_path / "reference.csv"
    rows = "".join(f"{t + 0.0015:.6f},{p:.2f}\n" for t, p in zip(t_k, p_b))  # 1.5 ms late
    csv.write_text("t_s,p_b_pa\n" + rows)
    result = calibrate(log, config, reference=read_reference(csv, config),
                       reference_name=str(csv))
    assert result.target == str(csv)
    assert result.k.value == pytest.approx(true_k(sim), rel=0.01)
    assert result.heat_transfer.value == pytest.approx(1.12, rel=0.10)
    assert result.reference_lag_s == pytest.approx(0.0013, abs=0.0006)


REF_DBC = """VERSION ""

NS_ :

BS_:

BU_: REF

BO_ 2566877344 REF_SENSOR: 8 REF
 SG_ REF_Pressure : 0|32@1+ (0.01,0) [0|2000000] "Pa" Vector__XXX
"""


def test_reference_sensor_in_the_can_log(paper, tmp_path, capsys):
    _, sim = paper
    dbc = tmp_path / "ref.dbc"
    dbc.write_text(REF_DBC)
    truth = sim.truth
    t_k = truth.t_s[0] + 0.0007 + np.arange(0.0, 1.99, 1e-3)
    p_b = np.interp(t_k, truth.t_s, truth.p_b_pa)
    with_ref = tmp_path / "with_ref.log"
    ref_frames = [CanFrame(float(t), 0x18FF70A0, round(p / 0.01).to_bytes(4, "little") + bytes(4))
                  for t, p in zip(t_k, p_b)]
    frames = sorted([*sim.frames, *ref_frames], key=lambda f: f.timestamp_s)
    with CandumpWriter(with_ref) as writer:
        for frame in frames:
            writer.write(frame)
    rc = main(["calibrate", str(with_ref), "--config", str(BUNDLED_CONFIG_PATH), "--json",
               "--reference", str(with_ref), "--reference-signal", "REF_SENSOR.REF_Pressure",
               "--reference-dbc", str(dbc)])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0
    assert out["k_per_pa_s"]["value"] == pytest.approx(true_k(sim), rel=0.01)
    assert abs(out["reference_lag_s"]) < 0.001


def test_brake_cycle_is_no_fill(paper, config):
    log, _ = paper
    with pytest.raises(CalibrationError, match="goes both ways"):
        calibrate(log, config, FitOptions(method="fill"))


def test_constant_pressure_is_refused(tmp_path, config, capsys):
    sim = simulate(load_scenario("paper", ["valve.schedule=[[0.01, hold]]", "duration_s=0.5"]), seed=3)
    log = write_log(sim, tmp_path / "rest.log")
    with pytest.raises(CalibrationError, match="no excitation"):
        calibrate(log, config)
    assert main(["calibrate", str(log)]) == 1
    assert "no excitation" in capsys.readouterr().err


def test_too_short_a_log_is_refused(paper, tmp_path, config):
    _, sim = paper
    log = write_log(sim, tmp_path / "short.log", frames=150)
    with pytest.raises(CalibrationError, match="expected at least"):
        calibrate(log, config)


def test_release_only_outflow_without_inflow_is_ill_determined(rig_fill, config):
    log, _ = rig_fill
    # the rig run is a fill: without its inflow windows nothing determines K
    with pytest.raises(CalibrationError, match="ill-determined|usable samples"):
        calibrate(log, config, FitOptions(inflow="exclude"))


def test_cli_writes_the_calibrated_config_and_a_plot(paper, tmp_path, capsys):
    pytest.importorskip("matplotlib")
    log, _ = paper
    new = tmp_path / "cfg" / "calibrated.yaml"
    png = tmp_path / "calibration.png"
    rc = main(["calibrate", str(log), "--config", str(BUNDLED_CONFIG_PATH), "--json",
               "--write", str(new), "--plot", str(png)])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and png.stat().st_size > 10_000
    cal = load_config(new)
    assert cal.rate_coefficient_per_pa_s() == pytest.approx(out["k_per_pa_s"]["value"], rel=1e-5)
    assert cal.device.heat_transfer_w_k == pytest.approx(out["heat_transfer_w_k"]["value"], rel=1e-6)
    text = new.read_text()
    assert "# h_i·S_i = 10 W/(m²·K) × 0.112 m² (copper wire 300 kg/m³)" in text
    assert text.count("# rtrate calibrate:") == 2
    original = BUNDLED_CONFIG_PATH.read_text().splitlines()
    edited = [line for line in text.splitlines() if "rtrate calibrate" not in line]
    changed = [a for a, b in zip(original, edited) if a != b]
    assert len(edited) == len(original) and len(changed) == 2
    assert any("dbc" in w for w in out["written"])  # relative can.dbc moved with the file


def test_unidentifiable_heat_transfer_is_held_not_reported(paper, config):
    log, sim = paper
    strict = FitOptions(max_hs_rel_stderr=1e-6)  # no run determines h_i·S_i this well
    result = calibrate(log, config, strict)
    assert not result.heat_transfer_fitted
    assert result.heat_transfer.value == config.device.heat_transfer_w_k
    assert any("not identifiable" in note for note in result.notes)
    assert result.k.value == pytest.approx(true_k(sim), rel=0.01)


def test_ill_conditioned_two_parameter_fit_falls_back(paper, config):
    log, _ = paper
    result = calibrate(log, config, FitOptions(max_condition=1.0))
    assert not result.heat_transfer_fitted
    assert any("condition number" in note for note in result.notes)


def test_zero_offset_and_drift_are_removed_between_rests(tmp_path, config):
    # +40 Pa offset drifting +5 Pa/s; the run ends with over a second at rest
    sim = simulate(load_scenario("pd_offset", ["duration_s=3.2"]), seed=1)
    result = calibrate(write_log(sim, tmp_path / "offset.log"), config)
    assert result.pd_zero[0]["p_d_offset_pa"] == pytest.approx(40.0, abs=2.0)
    assert len(result.pd_zero) == 2 and result.pd_zero[1]["p_d_offset_pa"] > 45.0
    assert result.k.value == pytest.approx(true_k(sim), rel=0.01)
    assert result.heat_transfer.value == pytest.approx(1.12, rel=0.10)
