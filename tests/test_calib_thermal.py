"""`rtrate thermal`: temperature at valve closures (eq. 26) and h_i·S_i from the recoveries."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from rtrate.calib.labsim import LabRig, LabRun, run_lab, truth_at
from rtrate.calib.thermal import measure_thermal
from rtrate.cli import main
from rtrate.config.model import BUNDLED_CONFIG_PATH, Config, load_config
from rtrate.errors import CalibrationError
from rtrate.logs.files import CandumpWriter

# fill in two steps, then vent in two steps, holding ~0.85 s after each closure
STAIRS = ((0.1, "fill"), (0.14, "closed"), (1.0, "fill"), (1.04, "closed"),
          (2.0, "vent"), (2.012, "closed"), (3.0, "vent"), (3.02, "closed"))
CLOSURES = tuple(t for t, state in STAIRS if state == "closed")


def write_log(run: LabRun, path: Path) -> Path:
    with CandumpWriter(path) as writer:
        for frame in run.frames:
            writer.write(frame)
    return path


@pytest.fixture(scope="module")
def config() -> Config:
    return load_config(BUNDLED_CONFIG_PATH)


@pytest.mark.parametrize(("hs", "seed"), [(1.12, 1), (2.5, 2)])
def test_closures_give_temperature_and_heat_transfer(tmp_path, config, hs, seed):
    run = run_lab(LabRig(heat_transfer_w_k=hs, schedule=STAIRS, duration_s=3.85), seed=seed)
    result = measure_thermal(write_log(run, tmp_path / "stairs.log"), config)
    assert len(result.closures) == len(CLOSURES)
    for closure, t_close in zip(result.closures, CLOSURES):
        assert closure.t_close_s == pytest.approx(t_close, abs=0.002)
        _, theta_true = truth_at(run, t_close)
        assert abs(theta_true - 293.0) > 20.0  # a real excursion
        assert closure.theta_close_k.value == pytest.approx(theta_true, abs=0.5)
        assert closure.heat_transfer_w_k is not None
        assert closure.heat_transfer_w_k.value == pytest.approx(hs, rel=0.10)
    kinds = [c.kind for c in result.closures]
    assert kinds == ["after inflow"] * 2 + ["after outflow"] * 2
    assert result.heat_transfer_w_k is not None
    assert result.heat_transfer_w_k.value == pytest.approx(hs, rel=0.10)


def test_no_closure_in_a_steady_record(tmp_path, config):
    run = run_lab(LabRig(initial_pa=3e5, schedule=((0.1, "closed"),), duration_s=1.0), seed=3)
    with pytest.raises(CalibrationError, match="no valve closure"):
        measure_thermal(write_log(run, tmp_path / "steady.log"), config)


def test_a_vent_that_never_closes_has_no_closure(tmp_path, config):
    run = run_lab(LabRig(initial_pa=5e5, schedule=((0.1, "vent"),), duration_s=1.0), seed=4)
    with pytest.raises(CalibrationError, match="no valve closure"):
        measure_thermal(write_log(run, tmp_path / "vent.log"), config)


def test_cli_json_and_error_exit(tmp_path, capsys):
    run = run_lab(LabRig(schedule=STAIRS[:2], duration_s=1.0), seed=5)
    log = write_log(run, tmp_path / "one.log")
    assert main(["thermal", str(log), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert len(out["closures"]) == 1
    assert out["heat_transfer_w_k"]["value"] == pytest.approx(1.12, rel=0.10)
    steady = write_log(run_lab(LabRig(schedule=((0.1, "closed"),), duration_s=0.5), seed=6),
                       tmp_path / "steady.log")
    assert main(["thermal", str(steady)]) == 1
    assert "no valve closure" in capsys.readouterr().err
