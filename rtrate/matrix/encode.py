"""Estimates → BRAKE_RATE payloads (CAN-MATRIX.md); RTRATE_DIAG is diag.py.

Values are rounded to the signal resolution (halves up) and saturated inside the DBC's
valid range, which never reaches a J1939 reserved raw value; saturation is reported so the
caller can mark the frame. Markers: RATE_DpDt and RATE_Pressure carry 0xFFFF ("not
available") for RATE_Status NOT_AVAILABLE and INITIALISING and 0xFE00 ("error indicator")
for INVALID_INPUT; RATE_Temperature carries 0xFF when there is no temperature. With E2E
enabled each frame gets the next alive counter and the CRC of its data ID and bytes 0..6
in byte 7; with E2E disabled both are 0. Bits no signal uses are 0.

:attr:`BrakeRateEncoder.encode_valid` is the per-frame path for estimates (VALID or
DEGRADED), compiled at start-up for the matrix's layout (other layouts take the general
path); it gives the same bytes as :meth:`~BrakeRateEncoder.encode_checked` followed by the
pipeline's rule that a saturated VALID frame is sent as DEGRADED, at an eighth of the cost
(measured 1.0 against 8.4 µs); tests/test_fast_paths.py pins the two to each other.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from rtrate.errors import DbcError
from rtrate.matrix.e2e import E2E_FIELDS, crc_tables
from rtrate.matrix.layout import ByteOrder, MessageLayout, SignalLayout, UnitKind
from rtrate.matrix.signals import E2EStamp, scaled_signal
from rtrate.values import RateStatus

_KPA_PA = 1e3
_ZERO_C_K = 273.15
_NO_ESTIMATE = frozenset({RateStatus.NOT_AVAILABLE, RateStatus.INITIALISING})
_MARKER_STATUSES = _NO_ESTIMATE | {RateStatus.INVALID_INPUT}
_EncodeValid = Callable[[float, float, RateStatus, float], tuple[bytes, RateStatus]]
_EncodeValidMany = Callable[[np.ndarray, np.ndarray, np.ndarray, float], "EncodedBatch"]
# an 8-byte BRAKE_RATE payload of the matrix's layout as E2E_FIELDS' fields (little endian)
_PAYLOAD = np.dtype([("rate", "<u2"), ("pressure", "<u2"), ("bytes45", "<u2"), ("counter", "u1"),
                     ("crc", "u1")])


def _marker_raws(signal: SignalLayout, where: str) -> tuple[int, int]:
    """(not available, error indicator) raw markers of an unsigned signal of 8 bits or more."""
    if signal.reserved_from is None:
        raise DbcError(
            f"{where}: signal {signal.name} is {signal.length} bit"
            f"{' signed' if signal.is_signed else ''}; J1939 markers need an unsigned signal "
            "of 8 bits or more"
        )
    return (1 << signal.length) - 1, 0xFE << (signal.length - 8)


class BrakeRateEncoder:
    """Encodes BRAKE_RATE: rate in kPa/s, pressure in kPa, temperature in °C (see module doc)."""

    __slots__ = (
        "_e2e", "_markers", "_pressure", "_pressure_markers", "_rate", "_rate_markers", "_status",
        "_temp_na",
        "_temperature", "_value_mask", "encode_valid", "encode_valid_many", "layout",
    )

    encode_valid: _EncodeValid
    """(payload, status sent) of an estimate (kPa/s, kPa, VALID or DEGRADED, °C); see below."""

    encode_valid_many: _EncodeValidMany | None
    """:attr:`encode_valid` of many estimates at once with numpy, for the matrix's layout (else
    None): arrays of rates (kPa/s), pressures (kPa) and DEGRADED flags, all finite, and one
    temperature (°C) give an :class:`EncodedBatch`, whose payloads are those calls of
    encode_valid in order would give once they are stamped with their alive counters."""

    def __init__(
        self, layout: MessageLayout, data_id: int, e2e_enabled: bool, counter_start: int = 0
    ) -> None:
        where = f"message {layout.name}"
        rate = layout.signal("RATE_DpDt")
        pressure = layout.signal("RATE_Pressure")
        temperature = layout.signal("RATE_Temperature")
        self._status = layout.signal("RATE_Status")
        if self._status.is_signed or self._status.length < 4:
            raise DbcError(f"{where}: RATE_Status is {self._status.length} bit; expected an "
                           "unsigned signal of 4 bits or more (values 0 to 15)")
        self._rate = scaled_signal(rate, UnitKind.PRESSURE_RATE, _KPA_PA, 0.0, where)
        self._pressure = scaled_signal(pressure, UnitKind.PRESSURE, _KPA_PA, 0.0, where)
        self._temperature = scaled_signal(temperature, UnitKind.TEMPERATURE, 1.0, _ZERO_C_K, where)
        self._rate_markers = _marker_raws(rate, where)
        self._pressure_markers = _marker_raws(pressure, where)
        self._temp_na = _marker_raws(temperature, where)[0]
        self._value_mask = rate.pack((1 << rate.length) - 1) | pressure.pack(
            (1 << pressure.length) - 1
        ) | self._status.pack((1 << self._status.length) - 1)
        self._e2e = E2EStamp(layout, "RATE", data_id, e2e_enabled, counter_start)
        self.layout = layout
        self.encode_valid_many = None  # _compile_valid sets it for the matrix's layout
        self._markers: dict[tuple[RateStatus, int], bytes] = {}  # encode_marker's payloads
        self.encode_valid = self._compile_valid()

    def continue_counter(self, previous: BrakeRateEncoder) -> None:
        """Give the next frame the alive counter ``previous`` would have given it."""
        self._e2e.next_counter = previous._e2e.next_counter

    def encode(
        self,
        rate_kpa_s: float | None,
        pressure_kpa: float | None,
        status: RateStatus,
        temperature_c: float | None,
    ) -> bytes:
        """Payload of one BRAKE_RATE frame (advances the alive counter)."""
        return self.encode_checked(rate_kpa_s, pressure_kpa, status, temperature_c)[0]

    def encode_marker(self, status: RateStatus) -> bytes:
        """:meth:`encode` of no estimate with ``status`` (NOT_AVAILABLE, INITIALISING or
        INVALID_INPUT: a keep-alive's markers), from the payloads made so far: there is one
        per status and alive counter, and a keep-alive goes out every 10 ms."""
        stamp = self._e2e
        key = (status, stamp.next_counter)
        data = self._markers.get(key)
        if data is None:
            data = self._markers[key] = self.encode(None, None, status, None)
        elif stamp.enabled:
            stamp.next_counter = (key[1] + 1) & 0x0F
        return data

    def peek_markers(self, status: RateStatus, count: int) -> list[bytes]:
        """The payloads the next ``count`` calls of :meth:`encode_marker` with ``status`` will
        give, without advancing the alive counter (what the kernel is handed to send ahead,
        rtrate.daemon.bcm)."""
        stamp = self._e2e
        start = stamp.next_counter
        try:
            return [self.encode_marker(status) for _ in range(count)]
        finally:
            stamp.next_counter = start

    def encode_checked(
        self,
        rate_kpa_s: float | None,
        pressure_kpa: float | None,
        status: RateStatus,
        temperature_c: float | None,
    ) -> tuple[bytes, tuple[str, ...]]:
        """Payload and the names of the signals that were saturated (advances the counter).

        For VALID and DEGRADED the rate (kPa/s) and pressure (kPa) are required; for the other
        statuses they are ignored and the matrix's markers are sent. ``temperature_c`` (°C) may
        be None for "not available".
        """
        status = _rate_status(status)
        saturated: list[str] = []
        if status in _MARKER_STATUSES:
            index = 0 if status in _NO_ESTIMATE else 1
            rate_raw, pressure_raw = self._rate_markers[index], self._pressure_markers[index]
        else:
            if rate_kpa_s is None or pressure_kpa is None:
                raise ValueError(
                    f"BRAKE_RATE with status {status.name} needs a rate and a pressure; got "
                    f"rate {rate_kpa_s!r} kPa/s, pressure {pressure_kpa!r} kPa"
                )
            rate_raw, clipped = self._rate.raw(rate_kpa_s, "rate (kPa/s)")
            if clipped:
                saturated.append(self._rate.signal.name)
            pressure_raw, clipped = self._pressure.raw(pressure_kpa, "pressure (kPa)")
            if clipped:
                saturated.append(self._pressure.signal.name)
        if temperature_c is None:
            temperature_raw = self._temp_na
        else:
            temperature_raw, clipped = self._temperature.raw(temperature_c, "temperature (°C)")
            if clipped:
                saturated.append(self._temperature.signal.name)
        word = (
            self._rate.signal.pack(rate_raw)
            | self._pressure.signal.pack(pressure_raw)
            | self._status.pack(int(status))
            | self._temperature.signal.pack(temperature_raw)
        )
        return self._e2e.stamp(word), tuple(saturated)

    def reencode_status(self, data: bytes, status: RateStatus) -> bytes:
        """``data`` (a payload of this encoder) with another status, same counter, new CRC."""
        status = _rate_status(status)
        if len(data) != self.layout.length:
            raise ValueError(f"BRAKE_RATE payload of {len(data)} bytes; expected "
                             f"{self.layout.length}")
        word = int.from_bytes(data, "little")
        rate_raw = self._rate.signal.raw(data)
        pressure_raw = self._pressure.signal.raw(data)
        if status in _MARKER_STATUSES:
            index = 0 if status in _NO_ESTIMATE else 1
            rate_raw, pressure_raw = self._rate_markers[index], self._pressure_markers[index]
        elif rate_raw > self._rate.raw_hi or pressure_raw > self._pressure.raw_hi:
            raise ValueError(f"BRAKE_RATE payload {data.hex()} carries a marker; it cannot get "
                             f"status {status.name}")
        word &= ~self._value_mask
        word |= (
            self._rate.signal.pack(rate_raw)
            | self._pressure.signal.pack(pressure_raw)
            | self._status.pack(int(status))
        )
        return self._e2e.restamp(word)

    def _encode_valid_general(
        self, rate_kpa_s: float, pressure_kpa: float, status: RateStatus, temperature_c: float
    ) -> tuple[bytes, RateStatus]:
        """:attr:`encode_valid` for any layout, by way of :meth:`encode_checked`."""
        data, saturated = self.encode_checked(rate_kpa_s, pressure_kpa, status, temperature_c)
        if saturated and status is RateStatus.VALID:
            status = RateStatus.DEGRADED
            data = self.reencode_status(data, status)
        return data, status

    def _compile_valid(self) -> _EncodeValid:
        """:attr:`encode_valid`: compiled for the matrix's layout, else the general path.

        It encodes an estimate (rate kPa/s, pressure kPa, VALID or DEGRADED, temperature °C),
        advances the alive counter and sends a VALID frame with a saturated value DEGRADED.
        For a value that is not finite, or overflows once scaled, it raises ValueError or
        OverflowError before any change. The matrix's layout (CAN-MATRIX.md), E2E enabled:
        Intel unsigned RATE_DpDt in bytes 0-1, RATE_Pressure in bytes 2-3, RATE_Temperature
        in byte 5, RATE_Status from bit 32 and the alive counter from bit 48.
        """
        rate, pressure, temperature = self._rate, self._pressure, self._temperature
        stamp = self._e2e
        places = (  # (signal, start bit, length; None: up to 8 bits)
            (rate.signal, 0, 16), (pressure.signal, 16, 16), (temperature.signal, 40, 8),
            (self._status, 32, None), (stamp.counter_signal, 48, None),
        )
        if not stamp.enabled or self.layout.length != 8 or not all(
            sig.byte_order is ByteOrder.LITTLE_ENDIAN and not sig.is_signed
            and sig.start_bit == start and (sig.length == length if length else sig.length <= 8)
            for sig, start, length in places
        ):
            return self._encode_valid_general
        floor, pack = math.floor, E2E_FIELDS.pack
        rate_gain, rate_bias, rate_lo, rate_hi = rate.gain, rate.bias, rate.raw_lo, rate.raw_hi
        p_gain, p_bias, p_lo, p_hi = pressure.gain, pressure.bias, pressure.raw_lo, pressure.raw_hi
        t_gain, t_bias = temperature.gain, temperature.bias
        t_lo, t_hi = temperature.raw_lo, temperature.raw_hi
        valid, degraded = RateStatus.VALID, RateStatus.DEGRADED
        low, mid, high, tail = crc_tables(stamp.data_id)
        # the last temperature encoded (°C), its bits in bytes 4-5, whether it was saturated
        last_c, last_bits, last_clipped = math.nan, 0, False

        def encode_valid(
            rate_kpa_s: float, pressure_kpa: float, status: RateStatus, temperature_c: float
        ) -> tuple[bytes, RateStatus]:
            nonlocal last_c, last_bits, last_clipped
            # raw = floor(value * gain + bias + 0.5), saturated into [raw_lo, raw_hi]
            rate_raw = floor(rate_kpa_s * rate_gain + rate_bias + 0.5)
            pressure_raw = floor(pressure_kpa * p_gain + p_bias + 0.5)
            if temperature_c != last_c:  # usually it is constant
                temperature_raw = floor(temperature_c * t_gain + t_bias + 0.5)
                last_clipped = not t_lo <= temperature_raw <= t_hi
                if last_clipped:
                    temperature_raw = t_lo if temperature_raw < t_lo else t_hi
                last_c, last_bits = temperature_c, temperature_raw << 8
            if last_clipped or not (
                rate_lo <= rate_raw <= rate_hi and p_lo <= pressure_raw <= p_hi
            ):
                if not rate_lo <= rate_raw <= rate_hi:
                    rate_raw = rate_lo if rate_raw < rate_lo else rate_hi
                if not p_lo <= pressure_raw <= p_hi:
                    pressure_raw = p_lo if pressure_raw < p_lo else p_hi
                if status is valid:
                    status = degraded  # a saturated value is not VALID
            bytes45 = status | last_bits
            counter = stamp.next_counter
            stamp.next_counter = (counter + 1) & 0x0F
            # CRC of bytes 0..6 (rtrate.matrix.e2e.CrcTables) into byte 7
            crc = low[rate_raw] ^ mid[pressure_raw] ^ high[bytes45] ^ tail[counter]
            return pack(rate_raw, pressure_raw, bytes45, counter, crc), status

        tables = [np.array(table, np.uint8) for table in (low, mid, high, tail)]

        def encode_valid_many(rate_kpa_s: np.ndarray, pressure_kpa: np.ndarray,
                              degraded: np.ndarray, temperature_c: float) -> EncodedBatch:
            # raw = floor(value * gain + bias + 0.5), as encode_valid computes it (IEEE doubles)
            rate_raw = np.floor(rate_kpa_s * rate_gain + rate_bias + 0.5)
            pressure_raw = np.floor(pressure_kpa * p_gain + p_bias + 0.5)
            temperature_raw = floor(temperature_c * t_gain + t_bias + 0.5)
            # a saturated value is not VALID
            clipped = (rate_raw < rate_lo) | (rate_raw > rate_hi) | (pressure_raw < p_lo)
            clipped |= pressure_raw > p_hi
            if not t_lo <= temperature_raw <= t_hi:
                clipped[:] = True
                temperature_raw = t_lo if temperature_raw < t_lo else t_hi
            if clipped.any():
                rate_raw = np.clip(rate_raw, rate_lo, rate_hi)
                pressure_raw = np.clip(pressure_raw, p_lo, p_hi)
            status = (degraded | clipped).astype(np.uint16)  # VALID 0, DEGRADED 1
            payload = np.empty(rate_raw.size, _PAYLOAD)
            payload["rate"] = rate_raw
            payload["pressure"] = pressure_raw
            payload["bytes45"] = status | (temperature_raw << 8)
            # CRC of bytes 0..5 (rtrate.matrix.e2e.CrcTables); byte 6's part comes with the counter
            crc = tables[0][payload["rate"]] ^ tables[1][payload["pressure"]]
            crc ^= tables[2][payload["bytes45"]]
            return EncodedBatch(payload, crc, status, stamp, tables[3])

        self.encode_valid_many = encode_valid_many
        return encode_valid


class EncodedBatch:
    """Many BRAKE_RATE payloads, all but the alive counter (:attr:`BrakeRateEncoder.encode_valid_many`).

    ``status[k]`` is what encode_valid would send for estimate k (0 VALID, 1 DEGRADED);
    :meth:`stamp` takes the payloads of estimates a to b − 1 with the encoder's next alive
    counters, as that many calls of encode_valid would at this point of the output.
    """

    __slots__ = ("_crc", "_encoder_stamp", "_payload", "_tail", "status")

    def __init__(self, payload: np.ndarray, crc: np.ndarray, status: np.ndarray,
                 encoder_stamp: E2EStamp, tail: np.ndarray) -> None:
        self._payload, self._crc, self.status = payload, crc, status
        self._encoder_stamp, self._tail = encoder_stamp, tail

    def stamp(self, a: int, b: int) -> list[bytes]:
        """The payloads of estimates a to b − 1, with the next b − a alive counters."""
        stamp = self._encoder_stamp
        counter = stamp.next_counter
        stamp.next_counter = (counter + b - a) & 0x0F
        part = self._payload[a:b]
        counters = (np.arange(counter, counter + b - a)) & 0x0F
        part["counter"] = counters
        # crc ^= K ^ L6[counter]  (rtrate.matrix.e2e.CrcTables.tail)
        part["crc"] = self._crc[a:b] ^ self._tail[counters]
        return part.view("V8").tolist()


def _rate_status(status: RateStatus) -> RateStatus:
    """``status`` as a RateStatus; ValueError naming the allowed values otherwise."""
    if status.__class__ is RateStatus:  # the usual case: RateStatus(status) costs 1.5 µs
        return status
    try:
        return RateStatus(status)
    except ValueError:
        allowed = ", ".join(f"{s.value} {s.name}" for s in RateStatus)
        raise ValueError(f"RATE_Status {status!r}; expected one of {allowed}") from None
