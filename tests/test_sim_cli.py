"""``rtrate simulate`` and ``rtrate study`` from the command line: files, determinism."""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import numpy as np
import pytest

from rtrate.errors import ScenarioError
from rtrate.logs.files import iter_log
from rtrate.sim import cli
from rtrate.values import CanFrame

REQUIRED = ["t_s", "p_b_pa", "p_i_pa", "p_d_pa", "dpb_dt_pa_s", "dpi_dt_pa_s", "theta_i_k"]
SHORT = ["--scenario", "paper", "--set", "duration_s=0.4"]


def _run(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    return cli.run(parser.parse_args(argv))


def _simulate(out: Path, seed: int, *extra: str) -> tuple[Path, Path]:
    out.mkdir(parents=True, exist_ok=True)
    log, truth = out / "sim.log", out / "truth.csv"
    assert _run([*SHORT, "--seed", str(seed), "--output", str(log), "--truth", str(truth),
                 *extra]) == 0
    return log, truth


def test_same_seed_same_bytes(tmp_path: Path) -> None:
    a = _simulate(tmp_path / "a", 7)
    b = _simulate(tmp_path / "b", 7)
    c = _simulate(tmp_path / "c", 8)
    for x, y in zip(a, b):
        assert x.read_bytes() == y.read_bytes()
    assert (tmp_path / "a" / "truth.meta.json").read_bytes() == (
        tmp_path / "b" / "truth.meta.json").read_bytes()
    assert a[0].read_bytes() != c[0].read_bytes()  # the noise depends on the seed...
    assert a[1].read_bytes() == c[1].read_bytes()  # ...the physics does not


def test_truth_csv_and_sidecar(tmp_path: Path) -> None:
    log, truth = _simulate(tmp_path, 1, "--t0", "1000.0")
    with truth.open() as fh:
        rows = list(csv.DictReader(fh))
    assert set(REQUIRED) <= set(rows[0])
    assert "valve_state" in rows[0]
    t = np.array([float(r["t_s"]) for r in rows])
    assert t[0] == 1000.0 and np.allclose(np.diff(t), 1e-4)  # 0.1 ms, on the log's clock
    assert len(rows) == 4001
    p_b = np.array([float(r["p_b_pa"]) for r in rows])
    p_i = np.array([float(r["p_i_pa"]) for r in rows])
    p_d = np.array([float(r["p_d_pa"]) for r in rows])
    assert np.allclose(p_b - p_i, p_d, atol=2e-4)
    meta = json.loads((tmp_path / "truth.meta.json").read_text())
    switches = meta["valve_switches"]
    assert [s["state"] for s in switches] == ["apply"]  # 0.05 s; hold/exhaust after 0.4 s
    assert switches[0]["t_s"] == pytest.approx(1000.05)
    states = np.array([int(r["valve_state"]) for r in rows])
    assert t[np.argmax(states == 1)] == pytest.approx(switches[0]["t_s"])
    assert meta["nominal_device"]["hs_w_k"] == pytest.approx(1.12)
    frames = [item for item in iter_log(log) if isinstance(item, CanFrame)]
    assert len(frames) == meta["frames"]
    assert frames[0].timestamp_s >= 1000.0
    assert log.read_text().splitlines()[0].startswith("(0000001000.")


def test_plot_option_writes_png(tmp_path: Path) -> None:
    _simulate(tmp_path, 1, "--plot", str(tmp_path / "overview.png"))
    assert (tmp_path / "overview.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_list_and_dump(capsys: pytest.CaptureFixture[str]) -> None:
    assert _run(["--list-scenarios"]) == 0
    listed = capsys.readouterr().out
    for name in ("paper", "emergency", "slow_ramp", "release", "abs", "hs_mismatch",
                 "pd_offset", "lost_frames"):
        assert name in listed
    assert _run(["--scenario", "hs_mismatch", "--dump-scenario"]) == 0
    assert "hs_w_k: 2.24" in capsys.readouterr().out


def test_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(ScenarioError, match="--output"):
        _run(["--scenario", "paper"])
    with pytest.raises(ScenarioError, match=r"tube\.radius_m"):
        _run([*SHORT, "--set", "tube.radius_m=-1", "--output", str(tmp_path / "x.log"),
              "--truth", str(tmp_path / "x.csv")])
    assert cli.main(["--scenario", "nope", "--dump-scenario"]) == 2
    assert "no such bundled scenario" in capsys.readouterr().err


def test_study_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                   monkeypatch: pytest.MonkeyPatch) -> None:
    from rtrate.sim import studies

    monkeypatch.setattr(studies, "STUDY_DURATION_S", 0.1)
    parser = argparse.ArgumentParser()
    cli.add_study_arguments(parser)
    assert cli.run_study_cli(parser.parse_args(["length", "--out", str(tmp_path)])) == 0
    png = tmp_path / "study_length.png"
    assert str(png) in capsys.readouterr().out
    assert png.read_bytes()[:4] == b"\x89PNG"
