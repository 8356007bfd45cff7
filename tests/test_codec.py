"""Compiled layouts, decoder and encoder against cantools and the CAN matrix."""

from __future__ import annotations

import math
import random
from pathlib import Path

import pytest
from cantools.database.can import Database

from rtrate.errors import DbcError
from rtrate.matrix.decode import FrameDecoder, SensorDecoder, Verdict
from rtrate.matrix.diag import DiagEncoder, DiagSnapshot
from rtrate.matrix.e2e import e2e_crc
from rtrate.matrix.encode import BrakeRateEncoder
from rtrate.matrix.layout import ByteOrder, MessageLayout, compile_message, load_dbc
from rtrate.values import CanFrame, Quantity, RateStatus

DBC = Path(__file__).parent.parent / "dbc" / "rtrate.dbc"
PD_ID, PD_DATA_ID = 0x0CFF5181, 0xFF51
HEADER = 'VERSION ""\n\nNS_ :\n\nBS_:\n\nBU_: A\n\n'


@pytest.fixture(scope="module")
def db() -> Database:
    return load_dbc(DBC)


def write_dbc(tmp_path: Path, body: str) -> Database:
    path = tmp_path / "test.dbc"
    path.write_text(HEADER + body, encoding="utf-8")
    return load_dbc(path)


def pd_decoder(db: Database, e2e: bool = True) -> SensorDecoder:
    return SensorDecoder(Quantity.P_D, compile_message(db, "PD_SENSOR"), "PD_Pressure",
                         "PD_Counter", "PD_CRC", e2e, PD_DATA_ID)


def pd_frame(raw: int, counter: int, crc_ok: bool = True, t: float = 0.0) -> CanFrame:
    body = (raw | counter << 48).to_bytes(8, "little")
    crc = e2e_crc(PD_DATA_ID, body) ^ (0 if crc_ok else 0x5A)
    return CanFrame(t, PD_ID, body[:7] + bytes((crc,)))


# -- loading and compiling -----------------------------------------------------------------
def test_load_dbc_errors_name_the_path(tmp_path: Path) -> None:
    with pytest.raises(DbcError, match="missing.dbc"):
        load_dbc(tmp_path / "missing.dbc")
    bad = tmp_path / "bad.dbc"
    bad.write_text("this is not a DBC\n", encoding="utf-8")
    with pytest.raises(DbcError, match="bad.dbc.*not a valid DBC"):
        load_dbc(bad)
    with pytest.raises(DbcError, match="cannot read"):
        load_dbc(tmp_path)


def test_missing_message_and_signal_list_what_exists(db: Database) -> None:
    with pytest.raises(DbcError, match="no message 'NOPE'.*BRAKE_RATE, PD_SENSOR, PI_SENSOR"):
        compile_message(db, "NOPE")
    layout = compile_message(db, "PI_SENSOR")
    with pytest.raises(DbcError, match="no signal 'PI_Nope'.*PI_Pressure, PI_Counter, PI_CRC"):
        layout.signal("PI_Nope")


def test_compiled_layout_matches_the_matrix(db: Database) -> None:
    pi = compile_message(db, "PI_SENSOR")
    assert (pi.frame_id, pi.is_extended, pi.length, pi.e2e_data_id) == (0x0CFF5080, True, 8, 0xFF50)
    pressure = pi.signal("PI_Pressure")
    assert (pressure.start_bit, pressure.length, pressure.factor, pressure.offset) == (0, 16, 0.02, 0)
    assert pressure.byte_order is ByteOrder.LITTLE_ENDIAN and pressure.unit == "kPa"
    assert (pressure.raw_min, pressure.raw_max, pressure.reserved_from) == (0, 0xFAFF, 0xFB00)
    assert compile_message(db, "RTRATE_DIAG").signal("DIAG_Reynolds").multiplexer_ids == (0,)


def test_raw_agrees_with_cantools_on_every_matrix_signal(db: Database) -> None:
    rng = random.Random(1)
    for message in db.messages:
        layout = compile_message(db, message.name)
        for _ in range(200):
            data = rng.randbytes(message.length)
            if message.name == "RTRATE_DIAG":
                data = bytes([data[0] & 0xF3]) + data[1:]  # a defined page, 0 to 3
            expected = message.decode(data, decode_choices=False, scaling=False)
            for name, raw in expected.items():
                assert layout.signal(name).raw(data) == raw, (message.name, name, data.hex())


MOTOROLA = """BO_ 291 MIXED: 8 A
 SG_ BeU12 : 7|12@0+ (0.5,-10) [-10|2037.5] "kPa" A
 SG_ BeS9 : 19|9@0- (1,0) [-256|255] "Pa" A
 SG_ BeU16 : 47|16@0+ (1,0) [0|65535] "" A
 SG_ LeS7 : 33|7@1- (2,1) [-127|127] "" A
 SG_ LeU3 : 61|3@1+ (1,0) [0|7] "" A
"""


def test_motorola_and_signed_signals_agree_with_cantools(tmp_path: Path) -> None:
    db = write_dbc(tmp_path, MOTOROLA)
    message = db.get_message_by_name("MIXED")
    layout = compile_message(db, "MIXED")
    assert layout.signal("BeU12").byte_order is ByteOrder.BIG_ENDIAN
    rng = random.Random(2)
    for _ in range(500):
        data = rng.randbytes(8)
        for name, raw in message.decode(data, decode_choices=False, scaling=False).items():
            assert layout.signal(name).raw(data) == raw, (name, data.hex())
        raws = {}
        for sig in message.signals:
            lo, hi = (-(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1) if sig.is_signed \
                else (0, (1 << sig.length) - 1)
            raws[sig.name] = rng.randint(lo, hi)
        assert layout.pack(raws) == message.encode(raws, scaling=False, strict=False)
    with pytest.raises(ValueError, match="BeS9: raw value 256 does not fit 9 bits"):
        layout.signal("BeS9").pack(256)


def test_motorola_and_signed_values_decode_to_samples(tmp_path: Path) -> None:
    db = write_dbc(tmp_path, MOTOROLA)
    message = db.get_message_by_name("MIXED")
    layout = compile_message(db, "MIXED")
    decoders = {name: SensorDecoder(Quantity.P_I, layout, name, None, None, False, 0)
                for name in ("BeU12", "BeS9")}
    rng = random.Random(5)
    for _ in range(300):
        data = rng.randbytes(8)
        raws = message.decode(data, decode_choices=False, scaling=False)
        phys = message.decode(data, decode_choices=False)
        for name, decoder in decoders.items():
            result = decoder.decode(CanFrame(0.0, 291, data, is_extended_id=False))
            scale = 1e3 if name == "BeU12" else 1.0
            if name == "BeU12" and raws[name] >= 0xFB0:
                assert result.verdict is not Verdict.VALID
            else:
                assert result.verdict is Verdict.VALID, (name, data.hex())
                assert result.sample is not None
                assert result.sample.value == pytest.approx(phys[name] * scale)


def test_float_signal_is_rejected(tmp_path: Path) -> None:
    db = write_dbc(tmp_path, 'BO_ 292 F: 8 A\n SG_ Fl : 0|32@1- (1,0) [0|0] "" A\n\n'
                   "SIG_VALTYPE_ 292 Fl : 1;\n")
    with pytest.raises(DbcError, match="Fl is an IEEE float signal"):
        compile_message(db, "F")


# -- decoder -------------------------------------------------------------------------------
def test_cantools_encoded_pd_frames_decode_across_the_range(db: Database) -> None:
    message = db.get_message_by_name("PD_SENSOR")
    decoder = FrameDecoder([pd_decoder(db)])
    for i, kpa in enumerate(x * 0.001 - 32.0 for x in range(0, 0xFB00, 97)):
        values = {"PD_Pressure": kpa, "PD_Counter": i % 16, "PD_CRC": 0}
        body = message.encode(values)
        values["PD_CRC"] = e2e_crc(PD_DATA_ID, body)
        result = decoder.decode(CanFrame(i * 1e-3, PD_ID, message.encode(values)))
        assert result.verdict is Verdict.VALID, kpa
        assert result.sample is not None and result.quantity is Quantity.P_D
        assert result.sample.value == pytest.approx(kpa * 1e3, abs=0.5)
        assert result.sample.timestamp_s == i * 1e-3


@pytest.mark.parametrize(("raw", "verdict"), [
    (0xFAFF, Verdict.VALID), (0xFB00, Verdict.RESERVED), (0xFDFF, Verdict.RESERVED),
    (0xFE00, Verdict.ERROR_INDICATOR), (0xFEFF, Verdict.ERROR_INDICATOR),
    (0xFF00, Verdict.NOT_AVAILABLE), (0xFFFF, Verdict.NOT_AVAILABLE),
])
def test_j1939_raw_values_16_bit(db: Database, raw: int, verdict: Verdict) -> None:
    assert pd_decoder(db).decode(pd_frame(raw, 0)).verdict is verdict


EIGHT_BIT = """BO_ 2365542785 P8: 8 A
 SG_ P8_Pressure : 8|8@1+ (4,0) [100|900] "kPa" A
 SG_ P8_Counter : 48|4@1+ (1,0) [0|15] "" A
 SG_ P8_CRC : 56|8@1+ (1,0) [0|255] "" A
"""


@pytest.mark.parametrize(("raw", "verdict"), [
    (0x18, Verdict.OUT_OF_RANGE), (0x19, Verdict.VALID), (0xE1, Verdict.VALID),
    (0xE2, Verdict.OUT_OF_RANGE), (0xFB, Verdict.RESERVED), (0xFD, Verdict.RESERVED),
    (0xFE, Verdict.ERROR_INDICATOR), (0xFF, Verdict.NOT_AVAILABLE),
])
def test_j1939_raw_values_8_bit_and_dbc_range(tmp_path: Path, raw: int, verdict: Verdict) -> None:
    layout = compile_message(write_dbc(tmp_path, EIGHT_BIT), "P8")
    decoder = SensorDecoder(Quantity.P_I, layout, "P8_Pressure", None, None, False, 0)
    result = decoder.decode(CanFrame(0.0, PD_ID, bytes([0, raw, 0, 0, 0, 0, 0, 0])))
    assert result.verdict is verdict
    assert (result.sample is not None) is (verdict is Verdict.VALID)
    if result.sample is not None:
        assert result.sample.value == raw * 4e3


@pytest.mark.parametrize("e2e", [True, False])  # the compiled path, and the general one alone
def test_a_value_beyond_the_sensor_range_is_its_own_verdict_to_the_bit(db: Database, e2e: bool) -> None:
    """PD_Pressure is 1 Pa per bit, raw 32000 = 0 Pa: a ±5.25 kPa sensor range keeps
    raw 26750..37250; J1939 values keep their verdicts (the DBC range: the 8-bit test below)."""
    decoder = SensorDecoder(Quantity.P_D, compile_message(db, "PD_SENSOR"), "PD_Pressure",
                            "PD_Counter", "PD_CRC", e2e, PD_DATA_ID, (-5250.0, 5250.0))
    raws = [26749, 26750, 32000, 37250, 37251, 64255, 0xFB00, 0xFE00]
    verdicts = [decoder.decode(pd_frame(raw, k)).verdict for k, raw in enumerate(raws)]
    assert verdicts == [Verdict.BEYOND_SENSOR_RANGE, Verdict.VALID, Verdict.VALID, Verdict.VALID,
                        Verdict.BEYOND_SENSOR_RANGE, Verdict.BEYOND_SENSOR_RANGE,
                        Verdict.RESERVED, Verdict.ERROR_INDICATOR]
    assert Verdict.BEYOND_SENSOR_RANGE.is_rejection
    assert decoder.decode_value(pd_frame(37250, 8)) == 5250.0


def test_a_sensor_range_that_is_no_range_is_refused(db: Database) -> None:
    with pytest.raises(ValueError, match="sensor range"):
        SensorDecoder(Quantity.P_D, compile_message(db, "PD_SENSOR"), "PD_Pressure",
                      "PD_Counter", "PD_CRC", True, PD_DATA_ID, (10.0, -10.0))


def test_a_sensor_range_applies_to_a_scale_going_down(tmp_path: Path) -> None:
    layout = compile_message(write_dbc(tmp_path, EIGHT_BIT.replace("(4,0) [100|900]",
                                                                   "(-4,1000) [100|900]")), "P8")
    decoder = SensorDecoder(Quantity.P_I, layout, "P8_Pressure", None, None, False, 0,
                            (500e3, 700e3))
    # value = 1000 − 4·raw kPa: 700..500 kPa is raw 75..125; the DBC's [100|900] raw 25..225
    for raw, verdict in ((24, Verdict.OUT_OF_RANGE), (74, Verdict.BEYOND_SENSOR_RANGE),
                         (75, Verdict.VALID), (125, Verdict.VALID),
                         (126, Verdict.BEYOND_SENSOR_RANGE), (226, Verdict.OUT_OF_RANGE)):
        result = decoder.decode(CanFrame(0.0, PD_ID, bytes([0, raw, 0, 0, 0, 0, 0, 0])))
        assert result.verdict is verdict, raw


def test_crc_error_does_not_advance_the_counter_but_an_na_value_does(db: Database) -> None:
    decoder = pd_decoder(db)
    verdicts = [decoder.decode(f).verdict for f in (
        pd_frame(32000, 0), pd_frame(32000, 1, crc_ok=False), pd_frame(32000, 1),
        pd_frame(0xFFFF, 2), pd_frame(32000, 2), pd_frame(32000, 3))]
    assert verdicts == [Verdict.VALID, Verdict.CRC_ERROR, Verdict.VALID, Verdict.NOT_AVAILABLE,
                        Verdict.COUNTER_REPEATED, Verdict.VALID]


def test_lost_frames_jumps_and_reset(db: Database) -> None:
    decoder = FrameDecoder([pd_decoder(db)])
    counters = [0, 2, 6, 7, 12, 13, 13, 1]
    verdicts = [decoder.decode(pd_frame(32000, c)).verdict for c in counters]
    assert verdicts == [Verdict.VALID, Verdict.VALID, Verdict.VALID, Verdict.VALID,
                        Verdict.COUNTER_JUMP, Verdict.VALID, Verdict.COUNTER_REPEATED,
                        Verdict.VALID]
    assert decoder.lost_frames == 1 + 3 + 3  # gaps 0→2, 2→6, 13→1
    assert decoder.lost_frames_of(Quantity.P_D) == 7
    decoder.reset_counters(Quantity.P_D)
    assert decoder.decode(pd_frame(32000, 1)).verdict is Verdict.VALID  # a repeat, yet accepted
    assert decoder.decode(pd_frame(32000, 1)).verdict is Verdict.COUNTER_REPEATED
    decoder.reset_counters()
    assert decoder.decode(pd_frame(32000, 9)).verdict is Verdict.VALID
    assert decoder.lost_frames == 7
    with pytest.raises(ValueError, match="no input p_i is configured; configured: p_d"):
        decoder.reset_counters(Quantity.P_I)


def test_frame_level_verdicts_and_counts(db: Database) -> None:
    decoder = FrameDecoder([pd_decoder(db)])
    good = pd_frame(32000, 0)
    frames = [
        CanFrame(0.0, PD_ID, good.data[:7]), CanFrame(0.0, PD_ID, good.data + b"\0"),
        CanFrame(0.0, PD_ID, b""), CanFrame(0.0, PD_ID, b"", is_remote_frame=True),
        CanFrame(0.0, PD_ID, good.data, is_fd=True), CanFrame(0.0, 0x123, good.data),
        CanFrame(0.0, PD_ID, good.data, is_extended_id=False),
        CanFrame(0.0, PD_ID, good.data, is_error_frame=True), good,
    ]
    verdicts = [decoder.decode(f).verdict for f in frames]
    assert verdicts == [Verdict.BAD_LENGTH, Verdict.BAD_LENGTH, Verdict.BAD_LENGTH,
                        Verdict.REMOTE_FRAME, Verdict.FD_FRAME, Verdict.IGNORED, Verdict.IGNORED,
                        Verdict.ERROR_FRAME, Verdict.VALID]
    counts = decoder.counts
    assert counts[Verdict.BAD_LENGTH] == 3 and counts[Verdict.IGNORED] == 2
    assert counts[Verdict.VALID] == decoder.accepted_frames == 1
    assert decoder.rejected_frames == 5  # 3 bad length, remote, FD


def test_e2e_disabled_accepts_any_counter_and_crc(db: Database) -> None:
    layout = compile_message(db, "PD_SENSOR")
    decoder = SensorDecoder(Quantity.P_D, layout, "PD_Pressure", None, None, False, 0)
    for counter in (5, 5, 0, 9):
        result = decoder.decode(pd_frame(33000, counter, crc_ok=False))
        assert result.verdict is Verdict.VALID
        assert result.sample is not None and result.sample.value == 1000.0


UNITS = """BO_ 2365542528 U: 8 A
 SG_ U_Bar : 0|16@1+ (0.0001,0) [0|6.4255] "bar" A
 SG_ U_MPa : 16|16@1+ (0.00002,0) [0|1.2851] "MPa" A
 SG_ U_K : 32|16@1+ (0.03125,0) [0|2007.96875] "K" A
 SG_ U_Volt : 48|8@1+ (1,0) [0|250] "V" A
 SG_ U_Mux M : 56|8@1+ (1,0) [0|250] "" A
"""


def test_units_are_converted_to_si_or_rejected(tmp_path: Path) -> None:
    layout = compile_message(write_dbc(tmp_path, UNITS), "U")
    data = (10000 | 5000 << 16 | 9424 << 32).to_bytes(8, "little")
    expected = {"U_Bar": (Quantity.P_I, 1e5), "U_MPa": (Quantity.P_I, 1e5),
                "U_K": (Quantity.THETA_I, 294.5)}
    for signal, (quantity, value) in expected.items():
        result = SensorDecoder(quantity, layout, signal, None, None, False, 0).decode(
            CanFrame(0.0, 0x0CFF5080, data))
        assert result.sample is not None and result.sample.value == pytest.approx(value)
    with pytest.raises(DbcError, match="unit 'V' is not a supported pressure unit.*'kPa'"):
        SensorDecoder(Quantity.P_D, layout, "U_Volt", None, None, False, 0)
    with pytest.raises(DbcError, match="unit 'bar' is not a supported temperature unit"):
        SensorDecoder(Quantity.THETA_I, layout, "U_Bar", None, None, False, 0)
    with pytest.raises(DbcError, match="U_Mux is multiplexed"):
        SensorDecoder(Quantity.P_I, layout, "U_Mux", None, None, False, 0)


def test_decoder_configuration_errors(db: Database) -> None:
    layout = compile_message(db, "PD_SENSOR")
    with pytest.raises(DbcError, match="no signal 'PD_Nope'"):
        SensorDecoder(Quantity.P_D, layout, "PD_Nope", None, None, False, 0)
    with pytest.raises(DbcError, match="counter signal PD_CRC is 8 bit"):
        SensorDecoder(Quantity.P_D, layout, "PD_Pressure", "PD_CRC", "PD_CRC", True, 1)
    with pytest.raises(DbcError, match="CRC signal PD_Pressure is 16 bit at start bit 0"):
        SensorDecoder(Quantity.P_D, layout, "PD_Pressure", "PD_Counter", "PD_Pressure", True, 1)
    with pytest.raises(ValueError, match="E2E is enabled but the counter signal is None"):
        SensorDecoder(Quantity.P_D, layout, "PD_Pressure", None, "PD_CRC", True, 1)
    with pytest.raises(ValueError, match="data ID 65536; expected 0 to 0xFFFF"):
        SensorDecoder(Quantity.P_D, layout, "PD_Pressure", "PD_Counter", "PD_CRC", True, 0x10000)
    with pytest.raises(ValueError, match="both use identifier 0xCFF5181"):
        FrameDecoder([pd_decoder(db), SensorDecoder(Quantity.P_I, layout, "PD_Pressure", None,
                                                    None, False, 0)])
    with pytest.raises(ValueError, match="input p_d has two decoders"):
        FrameDecoder([pd_decoder(db), SensorDecoder(Quantity.P_D, compile_message(
            db, "PI_SENSOR"), "PI_Pressure", None, None, False, 0)])


# -- BRAKE_RATE encoder --------------------------------------------------------------------
def rate_encoder(db: Database, e2e: bool = True, start: int = 0) -> BrakeRateEncoder:
    return BrakeRateEncoder(compile_message(db, "BRAKE_RATE"), 0xFF60, e2e, counter_start=start)


def test_encoder_round_trips_through_cantools_across_the_range(db: Database) -> None:
    message = db.get_message_by_name("BRAKE_RATE")
    encoder = rate_encoder(db, start=14)
    rng = random.Random(3)
    for i in range(2000):
        rate, pressure = rng.uniform(-32000, 32255), rng.uniform(0, 1285.1)
        temperature = rng.uniform(-40, 210)
        status = rng.choice([RateStatus.VALID, RateStatus.DEGRADED])
        data, saturated = encoder.encode_checked(rate, pressure, status, temperature)
        assert saturated == ()
        decoded = message.decode(data, decode_choices=False)
        assert decoded["RATE_DpDt"] == pytest.approx(rate, abs=0.5)
        assert decoded["RATE_Pressure"] == pytest.approx(pressure, abs=0.01 + 1e-9)
        assert decoded["RATE_Temperature"] == pytest.approx(temperature, abs=0.5)
        assert decoded["RATE_Status"] == status
        assert decoded["RATE_Counter"] == (14 + i) % 16
        assert decoded["RATE_CRC"] == e2e_crc(0xFF60, data)
        assert data[4] & 0xF0 == 0  # unused bits 36..39


@pytest.mark.parametrize(("status", "marker"), [
    (RateStatus.NOT_AVAILABLE, 0xFFFF), (RateStatus.INITIALISING, 0xFFFF),
    (RateStatus.INVALID_INPUT, 0xFE00),
])
def test_markers(db: Database, status: RateStatus, marker: int) -> None:
    layout = compile_message(db, "BRAKE_RATE")
    data = rate_encoder(db).encode(123.0, 456.0, status, None)
    for name, raw in (("RATE_DpDt", marker), ("RATE_Pressure", marker),
                      ("RATE_Status", int(status)), ("RATE_Temperature", 0xFF)):
        assert layout.signal(name).raw(data) == raw


@pytest.mark.parametrize(("status", "marker_name"), [
    (RateStatus.NOT_AVAILABLE, "NO_ESTIMATE"), (RateStatus.INITIALISING, "NO_ESTIMATE"),
    (RateStatus.INVALID_INPUT, "INVALID"),
])
def test_the_dbc_names_the_markers_so_cantools_shows_them(
        db: Database, status: RateStatus, marker_name: str) -> None:
    message = db.get_message_by_name("BRAKE_RATE")
    decoded = message.decode(rate_encoder(db).encode(123.0, 456.0, status, None))
    assert str(decoded["RATE_DpDt"]) == str(decoded["RATE_Pressure"]) == marker_name
    assert str(decoded["RATE_Temperature"]) == "NOT_AVAILABLE"
    assert str(decoded["RATE_Status"]) == status.name
    # the value tables hold exactly the J1939 markers (CAN-MATRIX.md), nothing in the range
    def table(name: str) -> dict[int, str]:
        return {raw: str(label) for raw, label in message.get_signal_by_name(name).choices.items()}
    assert table("RATE_DpDt") == table("RATE_Pressure") == {0xFFFF: "NO_ESTIMATE", 0xFE00: "INVALID"}
    assert table("RATE_Temperature") == {0xFF: "NOT_AVAILABLE", 0xFE: "ERROR"}
    for name in ("RATE_DpDt", "RATE_Pressure", "RATE_Temperature"):
        signal = compile_message(db, "BRAKE_RATE").signal(name)
        assert all(raw > signal.raw_max for raw in message.get_signal_by_name(name).choices)
    valid = message.decode(rate_encoder(db).encode(-32000.0, 1285.1, RateStatus.VALID, 210.0))
    assert (valid["RATE_DpDt"], valid["RATE_Pressure"], valid["RATE_Temperature"]) == (
        -32000, pytest.approx(1285.1), 210)


def test_saturation_is_reported(db: Database) -> None:
    message = db.get_message_by_name("BRAKE_RATE")
    encoder = rate_encoder(db)
    cases = [((40000.0, 100.0, 25.0), {"RATE_DpDt": 32255}, ("RATE_DpDt",)),
             ((-40000.0, -5.0, 25.0), {"RATE_DpDt": -32000, "RATE_Pressure": 0},
              ("RATE_DpDt", "RATE_Pressure")),
             ((0.0, 5000.0, 300.0), {"RATE_Pressure": 1285.1, "RATE_Temperature": 210},
              ("RATE_Pressure", "RATE_Temperature")),
             ((0.0, 100.0, -100.0), {"RATE_Temperature": -40}, ("RATE_Temperature",))]
    for (rate, pressure, temperature), expected, names in cases:
        data, saturated = encoder.encode_checked(rate, pressure, RateStatus.VALID, temperature)
        assert saturated == names
        decoded = message.decode(data, decode_choices=False)
        for name, value in expected.items():
            assert decoded[name] == pytest.approx(value)


def test_e2e_disabled_sends_zero_counter_and_crc(db: Database) -> None:
    encoder = rate_encoder(db, e2e=False)
    for _ in range(3):
        assert encoder.encode(10.0, 200.0, RateStatus.VALID, 20.0)[6:] == b"\0\0"


def test_reencode_status_keeps_the_counter(db: Database) -> None:
    layout = compile_message(db, "BRAKE_RATE")
    encoder = rate_encoder(db, start=7)
    data = encoder.encode(1850.0, 251.7, RateStatus.VALID, 31.0)
    degraded = encoder.reencode_status(data, RateStatus.DEGRADED)
    assert degraded[:4] == data[:4] and degraded[5:7] == data[5:7]
    assert layout.signal("RATE_Status").raw(degraded) == 1
    assert degraded[7] == e2e_crc(0xFF60, degraded) and layout.signal("RATE_Counter").raw(
        degraded) == 7
    invalid = encoder.reencode_status(data, RateStatus.INVALID_INPUT)
    assert layout.signal("RATE_DpDt").raw(invalid) == 0xFE00
    with pytest.raises(ValueError, match="carries a marker"):
        encoder.reencode_status(invalid, RateStatus.VALID)


def test_encoder_input_errors(db: Database) -> None:
    encoder = rate_encoder(db)
    with pytest.raises(ValueError, match="status VALID needs a rate and a pressure"):
        encoder.encode(None, 100.0, RateStatus.VALID, None)
    with pytest.raises(ValueError, match="RATE_DpDt: rate .kPa/s. is nan"):
        encoder.encode(math.nan, 100.0, RateStatus.DEGRADED, None)
    with pytest.raises(ValueError, match="RATE_Status 7; expected one of 0 VALID"):
        encoder.encode(1.0, 1.0, 7, None)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="counter start 16"):
        rate_encoder(db, start=16)
    with pytest.raises(DbcError, match="no signal 'RATE_DpDt'"):
        BrakeRateEncoder(compile_message(db, "PD_SENSOR"), 1, True)


# -- RTRATE_DIAG encoder -------------------------------------------------------------------
def test_diag_pages_agree_with_cantools(db: Database) -> None:
    message = db.get_message_by_name("RTRATE_DIAG")
    encoder = DiagEncoder(compile_message(db, "RTRATE_DIAG"), 0xFF61, True)
    rng = random.Random(4)
    for cycle in range(300):
        snap = DiagSnapshot(
            estimator_kind=rng.randint(0, 1), health_bits=rng.randint(0, 255),
            reynolds=rng.uniform(0, 6425.5), time_constant_s=rng.uniform(0, 0.064),
            rx_sensor_frames=rng.randint(0, 10**7), rx_rejected=rng.randint(0, 10**6),
            lost_frames=rng.randint(0, 10**4), bus_errors=rng.randint(0, 10**6),
            tx_dropped=rng.randint(0, 10**6), bus_reopens=rng.randint(0, 1000),
            pd_offset_pa=rng.uniform(-3200, 3225), heat_transfer_w_k=rng.uniform(0, 6.4),
            temp_innovation_k=rng.uniform(-12.5, 12.5), rx_overflow=rng.randint(0, 10**6),
            rx_shed=rng.randint(0, 10**6), tx_late=rng.randint(0, 10**4))
        pages = encoder.encode(snap)
        decoded = [message.decode(p, decode_choices=False) for p in pages]
        assert [d["DIAG_Page"] for d in decoded] == [0, 1, 2, 3, 4]
        assert [d["DIAG_Counter"] for d in decoded] == [(5 * cycle + k) % 16 for k in range(5)]
        assert all(p[7] == e2e_crc(0xFF61, p) for p in pages)
        merged = {k: v for d in decoded for k, v in d.items()}
        assert merged["DIAG_Estimator"] == snap.estimator_kind
        assert merged["DIAG_Health"] == snap.health_bits
        assert merged["DIAG_Reynolds"] == pytest.approx(snap.reynolds, abs=0.05 + 1e-9)
        assert merged["DIAG_TimeConstant"] == pytest.approx(snap.time_constant_s * 1e3,
                                                            abs=0.0005 + 1e-9)
        assert merged["DIAG_RxSensorFrames"] == snap.rx_sensor_frames % 64000
        assert merged["DIAG_RxRejected"] == snap.rx_rejected % 64000
        assert merged["DIAG_LostFrames"] == snap.lost_frames % 250
        assert merged["DIAG_BusErrors"] == snap.bus_errors % 64000
        assert merged["DIAG_TxDropped"] == snap.tx_dropped % 64000
        assert merged["DIAG_BusReopens"] == snap.bus_reopens % 250
        assert merged["DIAG_PdOffset"] == pytest.approx(snap.pd_offset_pa, abs=0.05 + 1e-9)
        assert merged["DIAG_HeatTransfer"] == pytest.approx(snap.heat_transfer_w_k,
                                                            abs=0.00005 + 1e-9)
        assert merged["DIAG_TempInnovation"] == pytest.approx(snap.temp_innovation_k,
                                                              abs=0.05 + 1e-9)
        assert merged["DIAG_RxOverflow"] == snap.rx_overflow % 64000
        assert merged["DIAG_RxShed"] == snap.rx_shed % 64000
        assert merged["DIAG_TxLate"] == snap.tx_late % 250


def test_diag_pages_of_a_repeated_snapshot_are_those_of_a_fresh_encoder(db: Database) -> None:
    # idle, each period reports the last period's snapshot: the encoder keeps its words
    layout = compile_message(db, "RTRATE_DIAG")
    encoder = DiagEncoder(layout, 0xFF61, True)
    a = DiagSnapshot(0, 3, 12.5, 0.01, 100, 2, 1, 0, 0, 0, 4.0, 1.1, 0.2)
    b = a._replace(rx_sensor_frames=101, reynolds=math.nan)
    for k, snap in enumerate((a, a, a, b, b, a, b)):
        fresh = DiagEncoder(layout, 0xFF61, True)
        fresh._e2e.next_counter = (5 * k) % 16
        assert encoder.encode(snap) == fresh.encode(snap), k


def test_diag_saturation_markers_and_errors(db: Database) -> None:
    message = db.get_message_by_name("RTRATE_DIAG")
    layout = compile_message(db, "RTRATE_DIAG")
    snap = DiagSnapshot(0, 0, 1e9, -1.0, 0, 0, 0, 0, 0, 0, -1e6, math.inf, 99.0)
    pages = DiagEncoder(layout, 0xFF61, False).encode(snap)
    merged = {k: v for p in pages for k, v in message.decode(p, decode_choices=False).items()}
    assert merged["DIAG_Reynolds"] == pytest.approx(6425.5)
    assert merged["DIAG_TimeConstant"] == 0.0
    assert merged["DIAG_PdOffset"] == pytest.approx(-3200.0)
    assert layout.signal("DIAG_HeatTransfer").raw(pages[3]) == 0xFFFF  # not available
    assert merged["DIAG_TempInnovation"] == pytest.approx(12.5)
    assert all(p[6:] == b"\0\0" for p in pages)
    with pytest.raises(ValueError, match="health_bits is 256; expected 0 to 255"):
        DiagEncoder(layout, 1, True).encode(DiagSnapshot(0, 256, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0))
    with pytest.raises(ValueError, match="lost_frames is -1; expected a count"):
        DiagEncoder(layout, 1, True).encode(DiagSnapshot(0, 0, 0, 0, 0, 0, -1, 0, 0, 0, 0, 0, 0))
    with pytest.raises(DbcError, match="no signal 'DIAG_Page'"):
        DiagEncoder(compile_message(db, "BRAKE_RATE"), 1, True)


def test_layout_pack_refuses_unknown_signal(db: Database) -> None:
    layout: MessageLayout = compile_message(db, "PD_SENSOR")
    assert layout.pack({"PD_Pressure": 0x1234, "PD_Counter": 3}) == bytes.fromhex(
        "3412000000000300")
    with pytest.raises(DbcError, match="no signal 'X'"):
        layout.pack({"X": 1})
