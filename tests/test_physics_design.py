"""Physics figures and `rtrate design` against the paper (Hu et al. 2022, §2.2)."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest

from rtrate.analysis.design import EXIT_DESIGN_OUT_OF_LIMITS, design_report
from rtrate.cli import main
from rtrate.config.model import BUNDLED_CONFIG_PATH, load_config, parse_config
from rtrate.physics import (
    Gas,
    Tube,
    corrected_rate_pa_s,
    differential_pressure_pa,
    isothermal_rate_pa_s,
    rate_coefficient_direct,
    reynolds_at_rate,
    time_constant_s,
    viscosity_pa_s,
)

GAS = Gas()
FINAL = Tube(54, 0.4e-3, 0.100)
FIRST = Tube(30, 0.3e-3, 0.100)
V = 4.0e-5
P_A = 101325.0


def test_sutherland_viscosity_matches_reference_values() -> None:
    assert viscosity_pa_s(293.15, GAS) == pytest.approx(1.813e-5, rel=1e-3)
    assert viscosity_pa_s(273.15, GAS) == pytest.approx(1.716e-5, rel=1e-12)
    # about +0.26 % per K near room temperature
    slope = viscosity_pa_s(294.15, GAS) / viscosity_pa_s(293.15, GAS) - 1.0
    assert slope == pytest.approx(0.0026, abs=0.0002)


@pytest.mark.parametrize(
    ("tube", "t_max_s", "reynolds"),
    [(FINAL, 0.0013, 1550.0), (FIRST, 0.0076, 3720.0)],
)
def test_paper_time_constant_and_reynolds_within_2_percent(tube: Tube, t_max_s: float, reynolds: float) -> None:
    mu = viscosity_pa_s(293.0, GAS)
    k = rate_coefficient_direct(tube, mu, V)
    assert time_constant_s(P_A, k) == pytest.approx(t_max_s, rel=0.02)
    assert reynolds_at_rate(2.0e6, tube, V, 293.0, GAS) == pytest.approx(reynolds, rel=0.02)


def test_differential_pressure_at_full_rate() -> None:
    k = rate_coefficient_direct(FINAL, viscosity_pa_s(293.0, GAS), V)
    assert differential_pressure_pa(2.0e6, P_A, k) == pytest.approx(2.6e3, rel=0.03)
    assert differential_pressure_pa(2.0e6, 5.0e5, k) == pytest.approx(0.53e3, rel=0.02)
    # round trip with eq. 10
    p_d = differential_pressure_pa(1.234e6, 3.0e5, k)
    assert isothermal_rate_pa_s(3.0e5, p_d, k) == pytest.approx(1.234e6, rel=1e-12)


def test_corrected_rate_reduces_to_isothermal_at_ambient() -> None:
    k = rate_coefficient_direct(FINAL, viscosity_pa_s(293.0, GAS), V)
    iso = isothermal_rate_pa_s(2.0e5, 800.0, k)
    assert corrected_rate_pa_s(2.0e5, 800.0, 293.0, 0.0, 293.0, FINAL, V, GAS) == pytest.approx(iso, rel=1e-12)
    # a warmer container at the same flow rises faster (G R θ/V), plus the dθ/dt term
    warm = corrected_rate_pa_s(2.0e5, 800.0, 313.0, 10.0, 293.0, FINAL, V, GAS)
    assert warm == pytest.approx(iso * 313.0 / 293.0 + 2.0e5 / 313.0 * 10.0, rel=1e-12)


def test_design_report_of_the_bundled_config_is_the_paper_final_design() -> None:
    report = design_report(load_config(BUNDLED_CONFIG_PATH))
    assert report.time_constant_at_pa_s == pytest.approx(0.0013, rel=0.02)
    assert report.reynolds_at_max_rate == pytest.approx(1550.0, rel=0.02)
    assert report.rate_at_laminar_limit_pa_s == pytest.approx(2.6e6, rel=0.02)
    assert report.ok


def test_first_design_is_rejected_with_documented_exit_status(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    text = BUNDLED_CONFIG_PATH.read_text().replace("tube_channels: 54", "tube_channels: 30").replace(
        "tube_radius_m: 0.4e-3", "tube_radius_m: 0.3e-3")
    cfg = tmp_path / "first.yaml"
    cfg.write_text(text.replace("../dbc/rtrate.dbc", str(BUNDLED_CONFIG_PATH.parent.parent / "dbc/rtrate.dbc")))
    code = main(["design", "--config", str(cfg), "--json"])
    data = json.loads(capsys.readouterr().out)
    assert code == EXIT_DESIGN_OUT_OF_LIMITS
    assert data["time_constant_at_pa_s"] == pytest.approx(0.0076, rel=0.02)
    assert data["reynolds_at_max_rate"] == pytest.approx(3720.0, rel=0.02)
    assert data["reynolds_ok"] is False and data["ok"] is False


def test_design_cli_human_output_and_max_rate_override(capsys) -> None:  # type: ignore[no-untyped-def]
    assert main(["design"]) == 0
    out = capsys.readouterr().out
    assert "within limits" in out and "1.318 ms" in out
    # above the laminar limit (about 2.6 MPa/s) the same device is rejected
    assert main(["design", "--max-rate", "3000"]) == EXIT_DESIGN_OUT_OF_LIMITS
    assert "OUTSIDE LIMITS" in capsys.readouterr().out


def test_explicit_ambient_density_is_used_on_purpose() -> None:
    base = load_config(BUNDLED_CONFIG_PATH)
    paper = parse_config(BUNDLED_CONFIG_PATH.read_text().replace("density_kg_m3: null", "density_kg_m3: 1.185"),
                         source=BUNDLED_CONFIG_PATH)
    assert paper.ambient.density_is_explicit and not base.ambient.density_is_explicit
    # mixing ISO 6358's 1.185 kg/m³ with 101325 Pa and 293 K shifts K by 1.7 %
    ratio = paper.rate_coefficient_per_pa_s() / base.rate_coefficient_per_pa_s()
    assert ratio == pytest.approx(1.185 / base.ambient.density_kg_m3, rel=1e-9)
    assert abs(ratio - 1.0) == pytest.approx(0.0166, abs=0.001)
    assert replace(base.ambient).density_kg_m3 == pytest.approx(P_A / (287.0 * 293.0))
