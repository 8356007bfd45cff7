"""Golden vectors of the CAN matrix: every line of golden.log decodes to golden.json's values."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import pytest

from rtrate.matrix.decode import FrameDecoder, SensorDecoder, Verdict
from rtrate.matrix.e2e import AliveCounterChecker, CounterVerdict, crc8_sae_j1850, e2e_crc
from rtrate.matrix.encode import BrakeRateEncoder
from rtrate.matrix.layout import MessageLayout, compile_message, load_dbc
from rtrate.values import CanFrame, Quantity, RateStatus

DATA = Path(__file__).parent / "data"
DBC = Path(__file__).parent.parent / "dbc" / "rtrate.dbc"
LINE = re.compile(r"^\((?P<t>[0-9.]+)\) (?P<ch>\S+) (?P<id>[0-9A-F]{3,8})#(?P<data>[0-9A-F]*)$")

# CAN-MATRIX.md: message → (quantity, value signal, E2E data ID)
INPUTS = {
    "PI_SENSOR": (Quantity.P_I, "PI_Pressure", 0xFF50),
    "PD_SENSOR": (Quantity.P_D, "PD_Pressure", 0xFF51),
    "TI_SENSOR": (Quantity.THETA_I, "TI_Temperature", 0xFF52),
}
SI = {"kPa": (1e3, 0.0), "degC": (1.0, 273.15)}


def parse_line(line: str) -> CanFrame:
    """A candump -L line as a frame (29-bit when the identifier has more than 3 digits)."""
    match = LINE.match(line.strip())
    assert match is not None, f"unparsable golden line {line!r}"
    ident = match["id"]
    return CanFrame(
        timestamp_s=float(match["t"]),
        arbitration_id=int(ident, 16),
        data=bytes.fromhex(match["data"]),
        is_extended_id=len(ident) > 3,
        channel=match["ch"],
    )


@pytest.fixture(scope="module")
def golden() -> dict[str, Any]:
    return json.loads((DATA / "golden.json").read_text(encoding="utf-8"))


@pytest.fixture(scope="module")
def log_lines() -> list[str]:
    return [ln for ln in (DATA / "golden.log").read_text(encoding="utf-8").splitlines() if ln]


@pytest.fixture(scope="module")
def layouts() -> dict[str, MessageLayout]:
    db = load_dbc(DBC)
    names = [*INPUTS, "BRAKE_RATE", "RTRATE_DIAG"]
    return {name: compile_message(db, name) for name in names}


def make_frame_decoder(layouts: dict[str, MessageLayout]) -> FrameDecoder:
    decoders = []
    for name, (quantity, signal, data_id) in INPUTS.items():
        prefix = name.split("_")[0]
        decoders.append(
            SensorDecoder(quantity, layouts[name], signal, f"{prefix}_Counter", f"{prefix}_CRC",
                          True, data_id)
        )
    return FrameDecoder(decoders)


def test_log_and_json_list_the_same_lines(golden: dict[str, Any], log_lines: list[str]) -> None:
    assert [f["line"] for f in golden["frames"]] == log_lines


def test_crc_check_value(golden: dict[str, Any]) -> None:
    check = golden["crc8_sae_j1850_check"]
    assert crc8_sae_j1850(check["input_ascii"].encode("ascii")) == int(check["crc"], 16)


def test_e2e_example(golden: dict[str, Any], layouts: dict[str, MessageLayout]) -> None:
    example = golden["e2e_example"]
    data_id = int(example["data_id"], 16)
    crc_input = bytes.fromhex(example["crc_input_hex"])
    assert crc_input[:2] == data_id.to_bytes(2, "little")
    assert crc8_sae_j1850(crc_input) == int(example["crc"], 16)
    assert e2e_crc(data_id, crc_input[2:]) == int(example["crc"], 16)
    assert layouts[example["message"]].e2e_data_id == data_id


def test_dbc_data_ids_match_the_matrix(layouts: dict[str, MessageLayout]) -> None:
    for name, (_, _, data_id) in INPUTS.items():
        assert layouts[name].e2e_data_id == data_id
    assert layouts["BRAKE_RATE"].e2e_data_id == 0xFF60
    assert layouts["RTRATE_DIAG"].e2e_data_id == 0xFF61


def test_every_frame_decodes_to_its_values_and_verdict(
    golden: dict[str, Any], layouts: dict[str, MessageLayout]
) -> None:
    decoder = make_frame_decoder(layouts)
    by_id = {(lay.frame_id, lay.is_extended): lay for lay in layouts.values()}
    rate_checker = AliveCounterChecker()
    seen: dict[str, int] = {}
    for entry in golden["frames"]:
        frame = parse_line(entry["line"])
        layout = by_id[(frame.arbitration_id, frame.is_extended_id)]
        assert layout.name == entry["message"], entry["line"]
        data_id = layout.e2e_data_id
        assert data_id is not None
        assert (e2e_crc(data_id, frame.data) == frame.data[7]) is entry["crc_ok"], entry["line"]
        for name, expected in entry["signals"].items():
            signal = layout.signal(name)
            value = signal.physical(signal.raw(frame.data))
            assert value == pytest.approx(expected, abs=signal.factor / 2), (entry["line"], name)
        result = decoder.decode(frame)
        if layout.name in INPUTS:
            assert result.verdict.value == entry["verdict"], entry["line"]
            quantity, value_signal, _ = INPUTS[layout.name]
            assert result.quantity is quantity
            if result.verdict is Verdict.VALID:
                assert result.sample is not None
                scale, offset = SI[layout.signal(value_signal).unit]
                expected_si = entry["signals"][value_signal] * scale + offset
                assert result.sample.value == pytest.approx(expected_si, abs=1e-9 * scale)
                assert result.sample.timestamp_s == frame.timestamp_s
                assert result.sample.quantity is quantity
            else:
                assert result.sample is None
        else:
            # BRAKE_RATE is an output: the input decoder ignores it; check its E2E here.
            assert result.verdict is Verdict.IGNORED
            verdict = "crc_error"
            if entry["crc_ok"]:
                counter = layout.signal("RATE_Counter").raw(frame.data)
                checked = rate_checker.check(counter)
                verdict = "valid" if checked is CounterVerdict.VALID else checked.value
            assert verdict == entry["verdict"], entry["line"]
        seen[entry["verdict"]] = seen.get(entry["verdict"], 0) + 1
    counts = decoder.counts
    assert counts[Verdict.IGNORED] == 2
    for verdict in ("crc_error", "counter_repeated", "counter_jump", "error_indicator",
                    "not_available"):
        assert counts[Verdict(verdict)] == seen[verdict]
    assert counts[Verdict.VALID] == seen["valid"] - 2  # minus the two BRAKE_RATE frames
    assert decoder.lost_frames == 0
    assert decoder.rejected_frames == 5


def test_brake_rate_encoder_reproduces_the_golden_frames(
    golden: dict[str, Any], layouts: dict[str, MessageLayout]
) -> None:
    frames = [parse_line(f["line"]) for f in golden["frames"] if f["message"] == "BRAKE_RATE"]
    entries = [f["signals"] for f in golden["frames"] if f["message"] == "BRAKE_RATE"]
    assert len(frames) == 2
    encoder = BrakeRateEncoder(layouts["BRAKE_RATE"], 0xFF60, True,
                               counter_start=entries[0]["RATE_Counter"])
    for frame, signals in zip(frames, entries, strict=True):
        data = encoder.encode(
            float(signals["RATE_DpDt"]),
            float(signals["RATE_Pressure"]),
            RateStatus(signals["RATE_Status"]),
            float(signals["RATE_Temperature"]),
        )
        assert data == frame.data, (data.hex(), frame.data.hex())
