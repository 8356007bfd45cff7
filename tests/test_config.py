"""The config loader: defaults, every error path names key, value and expectation."""

from __future__ import annotations

from pathlib import Path

import pytest

from rtrate.cli import EXIT_CONFIG, main
from rtrate.config.model import BUNDLED_CONFIG_PATH, load_config, parse_config
from rtrate.errors import ConfigError

BUNDLED = BUNDLED_CONFIG_PATH.read_text()


def test_bundled_config_loads_with_the_paper_design() -> None:
    config = load_config(BUNDLED_CONFIG_PATH)
    assert config.device.volume_m3 == 4.0e-5
    assert config.device.tube.channels == 54
    assert config.device.heat_transfer_w_k == pytest.approx(1.12)
    assert config.can.dbc_path == (BUNDLED_CONFIG_PATH.parent.parent / "dbc" / "rtrate.dbc").resolve()
    assert config.can.p_d.data_id == 0xFF51
    assert config.can.theta_i is None
    assert config.timing.max_skew_s == 0.002
    assert config.estimator.kind == "isothermal"


def test_a_minimal_document_gives_the_defaults() -> None:
    config = parse_config("version: 1")
    assert config.device.tube.radius_m == 0.4e-3
    assert config.ambient.density_kg_m3 == pytest.approx(101325.0 / (287.0 * 293.0))


@pytest.mark.parametrize("text", ["", "# only a comment\n", "null\n", "---\n...\n"])
def test_an_empty_document_is_an_error_not_all_defaults(text: str) -> None:
    with pytest.raises(ConfigError, match=r"^the config is empty \(expected a mapping"):
        parse_config(text)


def test_config_objects_are_frozen() -> None:
    config = parse_config("version: 1")
    with pytest.raises(AttributeError):
        config.device.volume_m3 = 1.0  # type: ignore[misc]


def test_relative_dbc_path_resolves_against_the_config_file(tmp_path: Path) -> None:
    cfg = tmp_path / "sub" / "vehicle.yaml"
    cfg.parent.mkdir()
    cfg.write_text("can: {dbc: matrix/my.dbc}\n")
    assert load_config(cfg).can.dbc_path == (tmp_path / "sub" / "matrix" / "my.dbc").resolve()


@pytest.mark.parametrize(
    ("text", "key_path", "fragment"),
    [
        ("device: {tube_radus_m: 0.4e-3}", "device.tube_radus_m", "unknown key"),
        ("devise: {}", "devise", "unknown key"),
        ("device: {container_volume_m3: big}", "device.container_volume_m3", "expected a number in m³, got str 'big'"),
        ("device: {container_volume_m3: -1.0}", "device.container_volume_m3", "expected a value >= 1e-07"),
        ("device: {tube_channels: 5.5}", "device.tube_channels", "expected an integer, got float 5.5"),
        ("device: {tube_channels: true}", "device.tube_channels", "expected an integer, got bool True"),
        ("device: {heat_transfer_w_k: .nan}", "device.heat_transfer_w_k", "expected a finite number"),
        ("device: 3", "device", "expected a mapping, got int 3"),
        ("ambient: {temperature_k: 20}", "ambient.temperature_k", "expected a value >= 223"),
        ("ambient: {density_kg_m3: 12}", "ambient.density_kg_m3", "expected a value <= 2"),
        ("gas: {cv_j_kg_k: 0}", "gas.cv_j_kg_k", "expected a value >= 1"),
        ("can: {bitrate: 5}", "can.bitrate", "expected an integer bit/s"),
        ("can: {interface: ''}", "can.interface", "expected a non-empty string"),
        ("can: {inputs: {p_d: {data_id: 0x1FFFF}}}", "can.inputs.p_d.data_id", "expected an integer <= 65535"),
        ("can: {inputs: {p_d: {e2e: yes please}}}", "can.inputs.p_d.e2e", "expected true or false"),
        ("can: {kernel_keepalives: 1}", "can.kernel_keepalives", "expected true or false"),
        ("can: {inputs: {p_x: {}}}", "can.inputs.p_x", "unknown key"),
        ("can: {inputs: {theta_i: {enabled: false, mesage: X}}}", "can.inputs.theta_i.mesage", "unknown key"),
        ("can: {outputs: {brake_rate: {period_s: 1}}}", "can.outputs.brake_rate.period_s", "unknown key"),
        ("timing: {max_skew_s: 0}", "timing.max_skew_s", "expected a value > 0"),
        ("timing: {max_skew_s: 0.01}", "timing.max_skew_s", "expected less than timing.stale_timeout_s"),
        ("timing: {shed_after_s: 0.004}", "timing.shed_after_s", "expected more than timing.stale_timeout_s"),
        ("timing: {shed_after_s: 2.0}", "timing.shed_after_s", "and less than timing.timestamp_jump_s"),
        ("estimator: {kind: magic}", "estimator.kind", "expected one of isothermal, kalman, got 'magic'"),
        ("estimator: {rate_output: dpx_dt}", "estimator.rate_output", "expected one of dpi_dt, dpb_dt"),
        ("estimator: {kalman: {gate_sigma: 0.1}}", "estimator.kalman.gate_sigma", "expected a value >= 1"),
        ("log_level: loud", "log_level", "expected one of debug, info, warning, error"),
        ("version: 2", "version", "expected an integer <= 1"),
        ("- a list", "", "expected a mapping, got list"),
    ],
)
def test_every_error_names_the_key_path_value_and_expectation(text: str, key_path: str, fragment: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse_config(text)
    assert info.value.key_path == key_path
    assert fragment in str(info.value)


def test_yaml_syntax_error_names_line_and_column() -> None:
    with pytest.raises(ConfigError, match=r"not valid YAML at line 3, column 1"):
        parse_config("device:\n  tube_channels: [54\n")


def test_unreadable_file_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read config file"):
        load_config(tmp_path / "missing.yaml")


def test_exponent_floats_without_sign_are_numbers() -> None:
    config = parse_config("device: {pi_max_pa: 8e5, max_rate_pa_s: 2.5E6}")
    assert config.device.pi_max_pa == 8e5 and config.device.max_rate_pa_s == 2.5e6


def test_cli_config_error_exits_78_with_the_key_path(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "bad.yaml"
    cfg.write_text(BUNDLED.replace("tube_length_m: 0.100", "tube_lenght_m: 0.100"))
    assert main(["design", "--config", str(cfg)]) == EXIT_CONFIG
    err = capsys.readouterr().err
    assert "device.tube_lenght_m: unknown key" in err and str(cfg) in err
