"""The compiled per-frame paths equal the general paths they are compiled from.

SensorDecoder.decode_data (compiled for the matrix's sensor layout) against
SensorDecoder._decode_general, and BrakeRateEncoder.encode_valid (compiled for the
matrix's BRAKE_RATE layout) against BrakeRateEncoder._encode_valid_general: the same
results, the same verdict counts, lost frames and alive counters, on random payloads and
estimates.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from rtrate.matrix.decode import SensorDecoder
from rtrate.matrix.e2e import e2e_crc
from rtrate.matrix.encode import BrakeRateEncoder
from rtrate.matrix.layout import compile_message, load_dbc
from rtrate.values import Quantity, RateStatus

DBC = Path(__file__).parent.parent / "dbc" / "rtrate.dbc"
DB = load_dbc(DBC)
PROPERTY = settings(derandomize=True, database=None, deadline=None, max_examples=300)
INPUTS = {  # message → (quantity, value signal, data ID)
    "PI_SENSOR": (Quantity.P_I, "PI_Pressure", 0xFF50),
    "PD_SENSOR": (Quantity.P_D, "PD_Pressure", 0xFF51),
    "TI_SENSOR": (Quantity.THETA_I, "TI_Temperature", 0xFF52),
}


# the bundled config's sensor ranges with their margin (rtrate.pipeline.setup), SI units
SENSOR_RANGES = {"PI_SENSOR": (-math.inf, 840e3), "PD_SENSOR": (-5250.0, 5250.0),
                 "TI_SENSOR": (250.0, 350.0)}


def sensor_decoder(name: str, limited: bool = False) -> SensorDecoder:
    quantity, signal, data_id = INPUTS[name]
    prefix = name.split("_")[0]
    return SensorDecoder(quantity, compile_message(DB, name), signal, f"{prefix}_Counter",
                         f"{prefix}_CRC", True, data_id, SENSOR_RANGES[name] if limited else None)


# one frame: (raw value, counter step, bytes 2-5, byte 6 high nibble, corrupt CRC, length)
frame_specs = st.tuples(
    st.one_of(st.integers(0, 0xFFFF), st.sampled_from([0, 0xFAFF, 0xFB00, 0xFE00, 0xFFFF]),
              # the edges of the sensor ranges: PI 42000, PD 26750 and 37250, TI 7996 and 11195
              st.sampled_from([41999, 42000, 42001, 26749, 26750, 37250, 37251, 7995, 7996,
                               11195, 11196])),
    st.sampled_from([1, 1, 1, 1, 0, 2, 4, 5, 9]),
    st.one_of(st.just(0), st.integers(0, 0xFFFF_FFFF)),
    st.sampled_from([0, 0, 0, 0x10]),
    st.sampled_from([False, False, False, True]),
    st.sampled_from([8, 8, 8, 8, 7, 0, 9]),
)


def payloads(specs: list[tuple[int, int, int, int, bool, int]], data_id: int) -> list[bytes]:
    out, counter = [], 0
    for raw, step, filler, high, corrupt, length in specs:
        counter = (counter + step) & 0x0F
        body = (raw | filler << 16 | (counter | high) << 48).to_bytes(8, "little")
        crc = e2e_crc(data_id, body) ^ (0x5A if corrupt else 0)
        out.append((body[:7] + bytes((crc,)) + b"\0")[:length])
    return out


@PROPERTY
@given(st.sampled_from(sorted(INPUTS)), st.booleans(), st.lists(frame_specs, max_size=60),
       st.lists(st.binary(max_size=9), max_size=5))
def test_compiled_decoder_equals_the_general_path(
    name: str, limited: bool, specs: list[tuple[int, int, int, int, bool, int]], noise: list[bytes]
) -> None:
    compiled, general = sensor_decoder(name, limited), sensor_decoder(name, limited)
    for data in payloads(specs, INPUTS[name][2]) + noise:
        assert compiled.decode_data(data) == general._decode_general(data), data.hex()
        assert compiled.counts == general.counts
        assert compiled.lost_frames == general.lost_frames
        assert compiled._expected == general._expected


def test_the_matrix_sensor_decoders_are_compiled() -> None:
    """Else the test above compares the general path with itself."""
    for name in ("PI_SENSOR", "PD_SENSOR"):
        decoder = sensor_decoder(name)
        assert decoder.decode_data != decoder._decode_general


finite_or_not = st.one_of(
    st.floats(-1e6, 1e6), st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, 1e300, -1e300, math.nan, math.inf]),
)
estimates = st.tuples(
    finite_or_not,  # rate kPa/s
    st.one_of(st.floats(-100.0, 2000.0), finite_or_not),  # pressure kPa
    st.sampled_from([RateStatus.VALID, RateStatus.DEGRADED]),
    st.one_of(st.sampled_from([20.0, 20.0, 25.0]), st.floats(-300.0, 400.0), finite_or_not),  # °C
)


def rate_encoder() -> BrakeRateEncoder:
    return BrakeRateEncoder(compile_message(DB, "BRAKE_RATE"), 0xFF53, True, counter_start=3)


@PROPERTY
@given(st.lists(estimates, max_size=40))
def test_compiled_brake_rate_encoder_equals_the_general_path(
    inputs: list[tuple[float, float, RateStatus, float]],
) -> None:
    compiled, general = rate_encoder(), rate_encoder()
    assert compiled.encode_valid != compiled._encode_valid_general  # compiled for the matrix
    for rate, pressure, status, temperature in inputs:
        try:
            expected = general._encode_valid_general(rate, pressure, status, temperature)
        except (ValueError, OverflowError):
            expected = None
        try:
            got = compiled.encode_valid(rate, pressure, status, temperature)
        except (ValueError, OverflowError):
            got = None
        assert got == expected, (rate, pressure, status, temperature)
        assert compiled._e2e.next_counter == general._e2e.next_counter


markers_and_estimates = st.lists(st.one_of(
    st.sampled_from([RateStatus.INITIALISING, RateStatus.INVALID_INPUT, RateStatus.NOT_AVAILABLE]),
    st.tuples(st.floats(-1e5, 1e5), st.floats(-100.0, 2000.0),
              st.sampled_from([RateStatus.VALID, RateStatus.DEGRADED]), st.just(20.0)),
), max_size=60)


@PROPERTY
@given(markers_and_estimates, st.booleans())
def test_keepalive_markers_from_the_table_equal_encoding_them(
        items: list[RateStatus | tuple[float, float, RateStatus, float]], e2e: bool) -> None:
    """encode_marker (payloads kept per status and alive counter) against encode, with
    estimates between them moving the counter on."""
    tabled = BrakeRateEncoder(compile_message(DB, "BRAKE_RATE"), 0xFF53, e2e, counter_start=3)
    plain = BrakeRateEncoder(compile_message(DB, "BRAKE_RATE"), 0xFF53, e2e, counter_start=3)
    for _ in range(2):  # the second time round from the table
        for item in items:
            if isinstance(item, tuple):
                assert tabled.encode_valid(*item) == plain.encode_valid(*item)
            else:
                assert tabled.encode_marker(item) == plain.encode(None, None, item, None)
            assert tabled._e2e.next_counter == plain._e2e.next_counter


@PROPERTY
@given(st.lists(st.tuples(st.floats(-4e4, 4e4), st.floats(-100.0, 1400.0), st.booleans()),
                min_size=1, max_size=50),
       st.one_of(st.just(20.0), st.floats(-300.0, 400.0)), st.integers(0, 15))
def test_many_brake_rate_payloads_at_once_equal_encode_valid_one_by_one(
        estimates_: list[tuple[float, float, bool]], temperature_c: float, counter: int) -> None:
    """encode_valid_many (numpy, rtrate.pipeline.runs) against encode_valid in order,
    saturated values included: the payloads, the statuses sent, the alive counter after."""
    many = BrakeRateEncoder(compile_message(DB, "BRAKE_RATE"), 0xFF53, True, counter)
    one = BrakeRateEncoder(compile_message(DB, "BRAKE_RATE"), 0xFF53, True, counter)
    assert many.encode_valid_many is not None
    rates, pressures, degraded = (np.array(column) for column in zip(*estimates_))
    batch = many.encode_valid_many(rates, pressures, degraded, temperature_c)
    cut = len(estimates_) // 2  # stamped in two runs, as a batch's runs are
    payloads = batch.stamp(0, cut) + batch.stamp(cut, len(estimates_))
    expected = [one.encode_valid(r, p, RateStatus.DEGRADED if d else RateStatus.VALID,
                                 temperature_c) for r, p, d in estimates_]
    assert payloads == [data for data, _ in expected]
    assert batch.status.tolist() == [int(status) for _, status in expected]
    assert many._e2e.next_counter == one._e2e.next_counter
