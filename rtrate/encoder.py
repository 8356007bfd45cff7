"""Estimates → BRAKE_RATE payloads and diagnostics → RTRATE_DIAG payloads (CAN-MATRIX.md).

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
pipeline's rule that a saturated VALID frame is sent as DEGRADED.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

from rtrate.codec import (
    ByteOrder,
    MessageLayout,
    SignalLayout,
    UnitKind,
    check_alive_counter_signal,
    check_crc_signal,
    si_conversion,
)
from rtrate.e2e import E2E_FIELDS, crc_tables
from rtrate.errors import DbcError
from rtrate.samples import RateStatus

_KPA_PA = 1e3
_PAYLOAD_MASK = (1 << 56) - 1  # bytes 0..6
_ZERO_C_K = 273.15
_NO_ESTIMATE = frozenset({RateStatus.NOT_AVAILABLE, RateStatus.INITIALISING})
_MARKER_STATUSES = _NO_ESTIMATE | {RateStatus.INVALID_INPUT}
_EncodeValid = Callable[[float, float, RateStatus, float], tuple[bytes, RateStatus]]


def _marker_raws(signal: SignalLayout, where: str) -> tuple[int, int]:
    """(not available, error indicator) raw markers of an unsigned signal of 8 bits or more."""
    if signal.reserved_from is None:
        raise DbcError(
            f"{where}: signal {signal.name} is {signal.length} bit"
            f"{' signed' if signal.is_signed else ''}; J1939 markers need an unsigned signal "
            "of 8 bits or more"
        )
    return (1 << signal.length) - 1, 0xFE << (signal.length - 8)


@dataclass(frozen=True, slots=True)
class _Scaled:
    """A physical signal compiled for encoding: ``raw = floor(value * gain + bias + 0.5)``."""

    signal: SignalLayout
    gain: float
    bias: float
    raw_lo: int
    raw_hi: int

    def raw(self, value: float, what: str) -> tuple[int, bool]:
        """Saturated raw value of ``value`` (input unit) and whether it was saturated."""
        try:
            number = float(value)
        except (TypeError, ValueError):
            number = math.nan
        if not math.isfinite(number):
            raise ValueError(f"{self.signal.name}: {what} is {value!r}; expected a finite number")
        raw = math.floor(number * self.gain + self.bias + 0.5)
        if raw < self.raw_lo:
            return self.raw_lo, True
        if raw > self.raw_hi:
            return self.raw_hi, True
        return raw, False


def _scaled(
    signal: SignalLayout, kind: UnitKind, in_scale: float, in_offset: float, where: str
) -> _Scaled:
    """Compile ``signal`` for inputs with ``si = value * in_scale + in_offset``."""
    dbc_scale, dbc_offset = si_conversion(signal.unit, kind, f"{where}, signal {signal.name}")
    # value → SI → DBC unit: (si - dbc_offset) / dbc_scale → raw: (dbc - offset) / factor
    gain = in_scale / dbc_scale / signal.factor
    bias = ((in_offset - dbc_offset) / dbc_scale - signal.offset) / signal.factor
    hi = signal.raw_max
    if signal.reserved_from is not None:
        hi = min(hi, signal.reserved_from - 1)
    if hi < signal.raw_min:
        raise DbcError(f"{where}: signal {signal.name} has no valid raw value below the J1939 "
                       "reserved range")
    return _Scaled(signal, gain, bias, signal.raw_min, hi)


class _E2EStamp:
    """Alive counter and CRC of one output message (or zeros when E2E is disabled)."""

    __slots__ = ("_counter_shift", "_crc", "_length", "counter_signal", "data_id", "enabled",
                 "next_counter")

    def __init__(
        self, layout: MessageLayout, prefix: str, data_id: int, enabled: bool, counter_start: int
    ) -> None:
        where = f"message {layout.name}"
        self.counter_signal = layout.signal(f"{prefix}_Counter")
        check_alive_counter_signal(self.counter_signal, where)
        check_crc_signal(layout, layout.signal(f"{prefix}_CRC"), where)
        if isinstance(data_id, bool) or not isinstance(data_id, int) or not 0 <= data_id <= 0xFFFF:
            raise ValueError(f"{where}: E2E data ID {data_id!r}; expected 0 to 0xFFFF")
        if isinstance(counter_start, bool) or not isinstance(counter_start, int) or not (
            0 <= counter_start <= 15
        ):
            raise ValueError(f"{where}: counter start {counter_start!r}; expected 0 to 15")
        self.enabled = bool(enabled)
        self.data_id = data_id
        self.next_counter = counter_start  # the alive counter of the next frame (sender side)
        self._length = layout.length  # 8 (check_crc_signal)
        self._crc = crc_tables(data_id)
        intel = self.counter_signal.byte_order is ByteOrder.LITTLE_ENDIAN
        self._counter_shift = self.counter_signal.start_bit if intel else None  # pack is a shift

    def stamp(self, word: int) -> bytes:
        """Payload of ``word`` (little-endian frame integer) with the next counter and the CRC."""
        if not self.enabled:
            return word.to_bytes(self._length, "little")
        counter = self.next_counter
        self.next_counter = (counter + 1) & 0x0F
        shift = self._counter_shift
        return self.restamp(word | (self.counter_signal.pack(counter) if shift is None
                                    else counter << shift))

    def restamp(self, word: int) -> bytes:
        """Payload of ``word`` (counter already in it) with its CRC in byte 7."""
        if not self.enabled:
            return word.to_bytes(self._length, "little")
        low, mid, high, tail = self._crc
        # CRC of bytes 0..6 (rtrate.e2e.CrcTables) into byte 7
        crc = (low[word & 0xFFFF] ^ mid[(word >> 16) & 0xFFFF] ^ high[(word >> 32) & 0xFFFF]
               ^ tail[(word >> 48) & 0xFF])
        return ((word & _PAYLOAD_MASK) | crc << 56).to_bytes(8, "little")


class BrakeRateEncoder:
    """Encodes BRAKE_RATE: rate in kPa/s, pressure in kPa, temperature in °C (see module doc)."""

    __slots__ = (
        "_e2e", "_pressure", "_pressure_markers", "_rate", "_rate_markers", "_status", "_temp_na",
        "_temperature", "_value_mask", "encode_valid", "layout",
    )

    encode_valid: _EncodeValid
    """(payload, status sent) of an estimate (kPa/s, kPa, VALID or DEGRADED, °C); see below."""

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
        self._rate = _scaled(rate, UnitKind.PRESSURE_RATE, _KPA_PA, 0.0, where)
        self._pressure = _scaled(pressure, UnitKind.PRESSURE, _KPA_PA, 0.0, where)
        self._temperature = _scaled(temperature, UnitKind.TEMPERATURE, 1.0, _ZERO_C_K, where)
        self._rate_markers = _marker_raws(rate, where)
        self._pressure_markers = _marker_raws(pressure, where)
        self._temp_na = _marker_raws(temperature, where)[0]
        self._value_mask = rate.pack((1 << rate.length) - 1) | pressure.pack(
            (1 << pressure.length) - 1
        ) | self._status.pack((1 << self._status.length) - 1)
        self._e2e = _E2EStamp(layout, "RATE", data_id, e2e_enabled, counter_start)
        self.layout = layout
        self.encode_valid = self._compile_valid()

    def encode(
        self,
        rate_kpa_s: float | None,
        pressure_kpa: float | None,
        status: RateStatus,
        temperature_c: float | None,
    ) -> bytes:
        """Payload of one BRAKE_RATE frame (advances the alive counter)."""
        return self.encode_checked(rate_kpa_s, pressure_kpa, status, temperature_c)[0]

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
            # CRC of bytes 0..6 (rtrate.e2e.CrcTables) into byte 7
            crc = low[rate_raw] ^ mid[pressure_raw] ^ high[bytes45] ^ tail[counter]
            return pack(rate_raw, pressure_raw, bytes45, counter, crc), status

        return encode_valid


def _rate_status(status: RateStatus) -> RateStatus:
    """``status`` as a RateStatus; ValueError naming the allowed values otherwise."""
    try:
        return RateStatus(status)
    except ValueError:
        allowed = ", ".join(f"{s.value} {s.name}" for s in RateStatus)
        raise ValueError(f"RATE_Status {status!r}; expected one of {allowed}") from None


class DiagSnapshot(NamedTuple):
    """What one RTRATE_DIAG cycle reports (SI units; counters are running totals)."""

    estimator_kind: int
    health_bits: int
    reynolds: float
    time_constant_s: float
    rx_sensor_frames: int
    rx_rejected: int
    lost_frames: int
    bus_errors: int
    tx_dropped: int
    bus_reopens: int
    pd_offset_pa: float
    heat_transfer_w_k: float
    temp_innovation_k: float


_CODE = "code"  # small integer that must fit (estimator kind, health bits)
_COUNTER = "counter"  # running total, wrapped modulo DBC max + 1

# page → (DiagSnapshot field, signal, kind); physical fields are given in SI units
_DIAG_PAGES: tuple[tuple[int, tuple[tuple[str, str, str | UnitKind], ...]], ...] = (
    (0, (("estimator_kind", "DIAG_Estimator", _CODE),
         ("health_bits", "DIAG_Health", _CODE),
         ("reynolds", "DIAG_Reynolds", UnitKind.DIMENSIONLESS),
         ("time_constant_s", "DIAG_TimeConstant", UnitKind.TIME))),
    (1, (("rx_sensor_frames", "DIAG_RxSensorFrames", _COUNTER),
         ("rx_rejected", "DIAG_RxRejected", _COUNTER),
         ("lost_frames", "DIAG_LostFrames", _COUNTER))),
    (2, (("bus_errors", "DIAG_BusErrors", _COUNTER),
         ("tx_dropped", "DIAG_TxDropped", _COUNTER),
         ("bus_reopens", "DIAG_BusReopens", _COUNTER))),
    (3, (("pd_offset_pa", "DIAG_PdOffset", UnitKind.PRESSURE),
         ("heat_transfer_w_k", "DIAG_HeatTransfer", UnitKind.HEAT_TRANSFER),
         ("temp_innovation_k", "DIAG_TempInnovation", UnitKind.TEMPERATURE_DIFFERENCE))),
)


# DiagSnapshot field index, kind, the scaling of a physical field, the signal, its start bit
# when Intel unsigned (raw << start is then its pack: every raw value below fits), its name
_DiagField = tuple[int, str | UnitKind, _Scaled | None, SignalLayout, int | None, str]


class DiagEncoder:
    """Encodes a :class:`DiagSnapshot` as the four multiplexed RTRATE_DIAG pages, in page order.

    Counters wrap modulo the DBC maximum + 1 (64000 or 250), so they never take a J1939
    reserved value; physical values are saturated into the DBC range, and a non-finite one
    is sent as "not available" (all ones). Each page frame advances the alive counter.
    """

    __slots__ = ("_e2e", "_pages", "layout")

    def __init__(self, layout: MessageLayout, data_id: int, e2e_enabled: bool) -> None:
        where = f"message {layout.name}"
        page_signal = layout.signal("DIAG_Page")
        if not page_signal.is_multiplexer:
            raise DbcError(f"{where}: DIAG_Page is not the multiplexer; expected 'DIAG_Page M'")
        pages = []
        for page, fields in _DIAG_PAGES:
            compiled: list[_DiagField] = []
            for field_name, signal_name, kind in fields:
                signal = layout.signal(signal_name)
                if signal.multiplexer_ids is None or page not in signal.multiplexer_ids:
                    raise DbcError(f"{where}: signal {signal_name} is not on DIAG_Page {page} "
                                   f"(multiplexer ids {signal.multiplexer_ids}); expected m{page}")
                scaled = (_scaled(signal, kind, 1.0, 0.0, where)
                          if isinstance(kind, UnitKind) else None)
                shifts = signal.byte_order is ByteOrder.LITTLE_ENDIAN and not signal.is_signed
                index = DiagSnapshot._fields.index(field_name)
                compiled.append((index, kind, scaled, signal, signal.start_bit if shifts else None,
                                 f"DiagSnapshot.{field_name}"))
            pages.append((page_signal.pack(page), tuple(compiled)))
        self._pages = tuple(pages)
        self._e2e = _E2EStamp(layout, "DIAG", data_id, e2e_enabled, 0)
        self.layout = layout

    def encode(self, snapshot: DiagSnapshot) -> list[bytes]:
        """The four page payloads for ``snapshot`` (advances the alive counter four times)."""
        words = [self._page_word(base, fields, snapshot) for base, fields in self._pages]
        return [self._e2e.stamp(word) for word in words]

    @staticmethod
    def _page_word(base: int, fields: tuple[_DiagField, ...], snapshot: DiagSnapshot) -> int:
        """Little-endian frame integer of one page (page number and its fields)."""
        word = base
        for index, kind, scaled, signal, start, what in fields:
            value = snapshot[index]
            if scaled is not None:
                if type(value) is float and value - value == 0.0:  # finite: _Scaled.raw, inline
                    raw = math.floor(value * scaled.gain + scaled.bias + 0.5)
                    raw = scaled.raw_lo if raw < scaled.raw_lo else min(raw, scaled.raw_hi)
                elif isinstance(value, float) and not math.isfinite(value):
                    raw = (1 << signal.length) - 1  # J1939 "not available"
                else:
                    raw = scaled.raw(value, what)[0]
            elif type(value) is int and kind == _COUNTER and value >= 0:
                raw = value % (signal.raw_max + 1)
            else:
                if isinstance(value, bool) or not isinstance(value, int):
                    raise TypeError(f"{what} is {value!r}; expected an int")
                if kind == _COUNTER:
                    if value < 0:
                        raise ValueError(f"{what} is {value}; expected a count of 0 or more")
                    raw = value % (signal.raw_max + 1)
                elif not signal.raw_min <= value <= signal.raw_max:
                    raise ValueError(f"{what} is {value}; expected "
                                     f"{signal.raw_min} to {signal.raw_max} ({signal.name})")
                else:
                    raw = value
            word |= signal.pack(raw) if start is None else raw << start
        return word
