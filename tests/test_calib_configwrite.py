"""Writing calibrated values into a config: values change, comments and layout do not."""

from __future__ import annotations

import math

import pytest
import yaml

from rtrate.calib.configwrite import Edit, edit_device_values, format_number, write_config
from rtrate.config.model import BUNDLED_CONFIG_PATH, load_config, parse_config
from rtrate.errors import CalibrationError

EDITS = [Edit("tube_radius_m", 4.0123456e-4, "effective radius for K = 7.51e-3 (run.log)"),
         Edit("heat_transfer_w_k", 1.2345, "h_i·S_i from run.log")]


def test_only_the_values_change_and_comments_stay():
    text = BUNDLED_CONFIG_PATH.read_text()
    out = edit_device_values(text, EDITS)
    before, after = text.splitlines(), out.splitlines()
    notes = [line for line in after if line.lstrip().startswith("# rtrate calibrate:")]
    assert len(notes) == 2
    rest = [line for line in after if line not in notes]
    assert len(rest) == len(before)
    changed = [(a, b) for a, b in zip(before, rest) if a != b]
    assert [b.split(":")[0].strip() for _, b in changed] == ["tube_radius_m", "heat_transfer_w_k"]
    h_line = next(b for _, b in changed if "heat_transfer" in b)
    old_line = next(a for a, _ in changed if "heat_transfer" in a)
    assert h_line.index("#") == old_line.index("#")  # the comment keeps its column
    config = parse_config(out, source=BUNDLED_CONFIG_PATH)
    assert config.device.tube.radius_m == pytest.approx(4.0123456e-4, rel=1e-6)
    assert config.device.heat_transfer_w_k == pytest.approx(1.2345)


def test_editing_twice_replaces_the_note():
    once = edit_device_values(BUNDLED_CONFIG_PATH.read_text(), EDITS)
    twice = edit_device_values(once, [Edit("heat_transfer_w_k", 2.0, "second run")])
    assert twice.count("# rtrate calibrate:") == 2
    assert "second run" in twice and "h_i·S_i from run.log" not in twice


def test_absent_key_and_absent_section_are_added():
    out = edit_device_values("version: 1\ndevice:\n    tube_channels: 54   # n\n\ngas: {}\n", EDITS[:1])
    assert "\n    tube_radius_m: 4.012346e-04\n" in out  # the block's own indentation
    data = yaml.safe_load(out)
    assert data["device"] == {"tube_channels": 54, "tube_radius_m": pytest.approx(4.0123456e-4)}
    assert "# n" in out and data["gas"] == {}
    bare = edit_device_values("version: 1\n", EDITS[:1])
    assert yaml.safe_load(bare)["device"]["tube_radius_m"] == pytest.approx(4.0123456e-4)


def test_crlf_is_kept():
    out = edit_device_values("device:\r\n  heat_transfer_w_k: 1.0  # hS\r\n", EDITS[1:])
    assert out.endswith("\r\n") and "\n" not in out.replace("\r\n", "")
    assert "heat_transfer_w_k: 1.2345 # hS" in out  # the column moves only when it must


def test_flow_style_is_refused():
    with pytest.raises(CalibrationError, match="flow style"):
        edit_device_values("device: {tube_radius_m: 4.0e-4}\n", EDITS)


@pytest.mark.parametrize("value", [4.0123456e-4, 1.0, 1.12543, 2.5e11, 3e-7, 12345678.9])
def test_numbers_are_yaml_floats(value):
    text = format_number(value)
    parsed = yaml.safe_load(f"x: {text}")["x"]  # YAML 1.1 needs a dot and a signed exponent
    assert isinstance(parsed, float) and math.isclose(parsed, value, rel_tol=1e-6)


def test_write_checks_the_round_trip(tmp_path):
    config = load_config(BUNDLED_CONFIG_PATH)
    text = BUNDLED_CONFIG_PATH.read_text()
    k_new = config.rate_coefficient_per_pa_s() * (4.0123456e-4 / 4.0e-4) ** 4
    out = tmp_path / "new.yaml"
    with pytest.raises(CalibrationError, match="not written"):
        write_config(config, text, out, EDITS, k_expected=2.0 * k_new, heat_transfer_expected=1.2345)
    assert not out.exists()
    report = write_config(config, text, out, EDITS, k_expected=k_new, heat_transfer_expected=1.2345)
    assert report.path == out and load_config(out).device.heat_transfer_w_k == pytest.approx(1.2345)
    assert report.warnings  # the relative dbc path now resolves elsewhere
