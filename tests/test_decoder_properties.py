"""Properties of the decoder: it never raises, and never calls a damaged frame valid."""

from __future__ import annotations

from pathlib import Path

from cantools.database.can import Database
from hypothesis import given, settings
from hypothesis import strategies as st

from rtrate.matrix.decode import FrameDecoder, SensorDecoder, Verdict
from rtrate.matrix.e2e import e2e_crc
from rtrate.matrix.encode import BrakeRateEncoder
from rtrate.matrix.layout import compile_message, load_dbc
from rtrate.values import CanFrame, Quantity, RateStatus

DBC = Path(__file__).parent.parent / "dbc" / "rtrate.dbc"
INPUTS = {  # message → (quantity, value signal, data ID, identifier)
    "PI_SENSOR": (Quantity.P_I, "PI_Pressure", 0xFF50, 0x0CFF5080),
    "PD_SENSOR": (Quantity.P_D, "PD_Pressure", 0xFF51, 0x0CFF5181),
    "TI_SENSOR": (Quantity.THETA_I, "TI_Temperature", 0xFF52, 0x18FF5282),
}
SI_PER_DBC_UNIT = {"PI_SENSOR": (1e3, 0.0), "PD_SENSOR": (1e3, 0.0), "TI_SENSOR": (1.0, 273.15)}
PROPERTY = settings(derandomize=True, database=None, deadline=None, max_examples=400)
DB: Database = load_dbc(DBC)


def make_decoder(e2e: bool = True) -> FrameDecoder:
    decoders = []
    for name, (quantity, signal, data_id, _) in INPUTS.items():
        prefix = name.split("_")[0]
        decoders.append(SensorDecoder(quantity, compile_message(DB, name), signal,
                                      f"{prefix}_Counter", f"{prefix}_CRC", e2e, data_id))
    return FrameDecoder(decoders)


def sensor_payload(value_raw: int, counter: int, filler: int, data_id: int) -> bytes:
    """An input payload with the given raw value and counter and a correct CRC."""
    body = (value_raw | (filler & 0xFFFF_FFFF) << 16 | counter << 48).to_bytes(8, "little")
    return body[:7] + bytes((e2e_crc(data_id, body),))


identifiers = st.one_of(
    st.sampled_from([ident for *_, ident in INPUTS.values()]),
    st.integers(min_value=0, max_value=(1 << 29) - 1),
    st.integers(min_value=-(1 << 40), max_value=1 << 40),
)
frames = st.builds(
    CanFrame,
    timestamp_s=st.floats(allow_nan=True, allow_infinity=True),
    arbitration_id=identifiers,
    data=st.one_of(st.binary(max_size=72), st.binary(min_size=8, max_size=8)),
    is_extended_id=st.booleans(),
    channel=st.just("can0"),
    is_error_frame=st.booleans(),
    is_remote_frame=st.booleans(),
    is_fd=st.booleans(),
)


@PROPERTY
@given(st.lists(frames, max_size=40), st.booleans())
def test_any_frame_gets_a_verdict(batch: list[CanFrame], e2e: bool) -> None:
    decoder = make_decoder(e2e)
    for frame in batch:
        result = decoder.decode(frame)
        assert isinstance(result.verdict, Verdict)
        assert (result.sample is not None) is (result.verdict is Verdict.VALID)
        if result.verdict is Verdict.VALID:
            assert len(frame.data) == 8 and not frame.is_fd and not frame.is_remote_frame
    assert sum(decoder.counts.values()) == len(batch)


messages = st.sampled_from(sorted(INPUTS))


@PROPERTY
@given(messages, st.integers(0, 0xFFFF), st.integers(0, 15), st.integers(0, 2**32 - 1),
       st.integers(1, 255), st.integers(0, 15))
def test_a_wrong_crc_is_never_valid(name: str, raw: int, counter: int, filler: int,
                                    damage: int, previous: int) -> None:
    _, _, data_id, ident = INPUTS[name]
    decoder = make_decoder()
    decoder.decode(CanFrame(0.0, ident, sensor_payload(0, previous, 0, data_id)))
    good = sensor_payload(raw, counter, filler, data_id)
    bad = good[:7] + bytes((good[7] ^ damage,))
    assert decoder.decode(CanFrame(1e-3, ident, bad)).verdict is Verdict.CRC_ERROR


@PROPERTY
@given(messages, st.integers(0xFB00, 0xFFFF), st.integers(0, 15), st.integers(0, 2**32 - 1))
def test_a_reserved_value_is_never_valid(name: str, raw: int, counter: int, filler: int) -> None:
    _, _, data_id, ident = INPUTS[name]
    result = make_decoder().decode(CanFrame(0.0, ident, sensor_payload(raw, counter, filler,
                                                                       data_id)))
    expected = (Verdict.NOT_AVAILABLE if raw >= 0xFF00 else
                Verdict.ERROR_INDICATOR if raw >= 0xFE00 else Verdict.RESERVED)
    assert result.verdict is expected and result.sample is None


@PROPERTY
@given(messages, st.integers(0, 0xFAFF), st.integers(0, 15), st.integers(0, 2**32 - 1))
def test_a_valid_value_reencoded_decodes_to_the_same_value(
    name: str, raw: int, counter: int, filler: int
) -> None:
    quantity, signal_name, data_id, ident = INPUTS[name]
    first = make_decoder().decode(CanFrame(0.0, ident, sensor_payload(raw, counter, filler,
                                                                      data_id)))
    assert first.verdict is Verdict.VALID and first.sample is not None
    assert first.sample.quantity is quantity
    # SI → DBC unit, re-encoded by cantools with the next counter and its CRC
    scale, offset = SI_PER_DBC_UNIT[name]
    message = DB.get_message_by_name(name)
    prefix = name.split("_")[0]
    values = {signal_name: (first.sample.value - offset) / scale,
              f"{prefix}_Counter": (counter + 1) % 16, f"{prefix}_CRC": 0}
    values[f"{prefix}_CRC"] = e2e_crc(data_id, message.encode(values))
    again = make_decoder().decode(CanFrame(1e-3, ident, message.encode(values)))
    assert again.verdict is Verdict.VALID and again.sample is not None
    resolution_si = compile_message(DB, name).signal(signal_name).factor * scale
    assert abs(again.sample.value - first.sample.value) <= resolution_si / 2


@PROPERTY
@given(st.floats(-40000, 40000), st.floats(-100, 1400), st.one_of(st.none(), st.floats(-60, 250)),
       st.sampled_from([RateStatus.VALID, RateStatus.DEGRADED]))
def test_brake_rate_round_trip_within_resolution(
    rate: float, pressure: float, temperature: float | None, status: RateStatus
) -> None:
    encoder = BrakeRateEncoder(compile_message(DB, "BRAKE_RATE"), 0xFF60, True)
    data, saturated = encoder.encode_checked(rate, pressure, status, temperature)
    decoded = DB.get_message_by_name("BRAKE_RATE").decode(data, decode_choices=False)
    for name, value, lo, hi, resolution in (
        ("RATE_DpDt", rate, -32000.0, 32255.0, 1.0),
        ("RATE_Pressure", pressure, 0.0, 1285.1, 0.02),
        ("RATE_Temperature", temperature, -40.0, 210.0, 1.0),
    ):
        if value is None:
            assert data[5] == 0xFF
            continue
        clipped = min(max(value, lo), hi)
        assert abs(decoded[name] - clipped) <= resolution / 2 + 1e-9
        if abs(decoded[name] - value) > resolution / 2 + 1e-6:
            assert name in saturated
        if lo <= value <= hi:
            assert name not in saturated
    assert decoded["RATE_Status"] == status and decoded["RATE_CRC"] == e2e_crc(0xFF60, data)
