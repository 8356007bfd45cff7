"""`rtrate conductance`: a valve's sonic conductance from a simulated isothermal vent (eq. 27)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from rtrate.calib.conductance import measure_conductance
from rtrate.calib.labsim import LabRig, LabRun, run_lab
from rtrate.cli import main
from rtrate.config.model import BUNDLED_CONFIG_PATH, Config, load_config
from rtrate.errors import CalibrationError
from rtrate.logs.files import CandumpWriter

C_TRUE = 1.1e-8  # the paper's solenoid valve, 1.1 dm³/(s·bar)
B_TRUE = 0.38


def write_log(run: LabRun, path: Path, frames: int | None = None) -> Path:
    with CandumpWriter(path) as writer:
        for frame in run.frames[:frames]:
            writer.write(frame)
    return path


def vent(path: Path, seed: int = 1, **rig: object) -> Path:
    settings: dict[str, object] = {
        "initial_pa": 6.0e5, "schedule": ((0.1, "vent"),), "duration_s": 0.5,
        "vent_conductance_m3_s_pa": C_TRUE, "vent_critical_ratio": B_TRUE, "isothermal": True}
    settings.update(rig)
    return write_log(run_lab(LabRig(**settings), seed=seed), path)  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def config() -> Config:
    return load_config(BUNDLED_CONFIG_PATH)


@pytest.mark.parametrize("seed", [1, 2])
def test_isothermal_vent_recovers_c_and_b(tmp_path, config, seed):
    result = measure_conductance(vent(tmp_path / "vent.log", seed), config)
    assert result.conductance_m3_s_pa.value == pytest.approx(C_TRUE, rel=0.01)
    assert result.conductance_dm3_s_bar.value == pytest.approx(1.1, rel=0.01)
    assert 0.0 < result.conductance_m3_s_pa.rel < 0.01
    assert result.critical_ratio is not None
    assert result.critical_ratio.value == pytest.approx(B_TRUE, abs=0.02)
    # the choked phase ends where p_a/p_i reaches b
    assert result.choked_to_pa == pytest.approx(101325.0 / result.b_assumed, rel=0.02)
    assert result.p_start_pa == pytest.approx(6.0e5, rel=0.005)


def test_well_filled_container_is_isothermal_enough(tmp_path, config):
    # finite but large h_i·S_i (a dense copper filling): θ falls by about 2 K
    result = measure_conductance(vent(tmp_path / "vent.log", isothermal=False,
                                      heat_transfer_w_k=300.0), config)
    assert result.conductance_m3_s_pa.value == pytest.approx(C_TRUE, rel=0.01)


def test_poor_heat_exchange_biases_c_like_table_4(tmp_path, config):
    errors = []
    for hs in (300.0, 30.0, 5.0):
        log = vent(tmp_path / f"vent_{hs:g}.log", isothermal=False, heat_transfer_w_k=hs)
        # the cooling gas spoils b's fit: give the valve's b as the paper does (ISO value)
        result = measure_conductance(log, config, b_given=B_TRUE)
        c = result.conductance_m3_s_pa.value
        errors.append(abs(c / C_TRUE - 1.0))
    assert errors[0] < errors[2] and errors[2] > 0.05
    assert any("not isothermal" in note for note in result.notes)


def test_unknown_b_falls_back_to_a_conservative_bound(tmp_path, config):
    log = vent(tmp_path / "hot.log", isothermal=False, heat_transfer_w_k=5.0)
    with pytest.raises(CalibrationError, match="give --b"):
        measure_conductance(log, config)


def test_vent_from_too_low_a_pressure_has_no_choked_phase(tmp_path, config):
    log = vent(tmp_path / "low.log", initial_pa=1.8e5)
    with pytest.raises(CalibrationError, match="no choked phase"):
        measure_conductance(log, config)


def test_constant_pressure_has_no_vent(tmp_path, config):
    log = vent(tmp_path / "closed.log", schedule=((0.1, "closed"),))
    with pytest.raises(CalibrationError, match="no vent|never falls"):
        measure_conductance(log, config)


def test_too_short_a_log(tmp_path, config):
    log = vent(tmp_path / "vent.log")
    short = write_log(run_lab(LabRig(initial_pa=6e5, schedule=((0.1, "vent"),), duration_s=0.5)),
                      tmp_path / "short.log", frames=120)
    assert log.exists()
    with pytest.raises(CalibrationError, match="expected at least"):
        measure_conductance(short, config)


def test_cli_json_plot_and_error_exit(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    log = vent(tmp_path / "vent.log")
    assert main(["conductance", str(log), "--json", "--plot"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["conductance_dm3_s_bar"]["value"] == pytest.approx(1.1, rel=0.01)
    assert Path(out["plot"]).is_file() and out["plot"].endswith("vent.log.conductance.png")
    low = vent(tmp_path / "low.log", initial_pa=1.8e5)
    assert main(["conductance", str(low)]) == 1
    assert "no choked phase" in capsys.readouterr().err
    assert main(["conductance", str(log), "--volume-m3", "-1"]) == 1
    assert "--volume-m3" in capsys.readouterr().err
