"""Signal scaling and E2E stamping shared by the BRAKE_RATE and RTRATE_DIAG encoders.

A physical signal is compiled once for its input unit (:func:`scaled_signal`)::

    si  = value · in_scale + in_offset            the caller's unit → SI
    raw = ⌊value · gain + bias + 0.5⌋             halves up, saturated into [raw_lo, raw_hi]

where [raw_lo, raw_hi] is the DBC's range below any J1939 reserved raw value.
:class:`E2EStamp` puts the next alive counter and the CRC of the data ID and bytes 0..6
into a payload (rtrate.matrix.e2e), or leaves both 0 when E2E is disabled.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from rtrate.errors import DbcError
from rtrate.matrix.e2e import crc_tables
from rtrate.matrix.layout import (
    ByteOrder,
    MessageLayout,
    SignalLayout,
    UnitKind,
    check_alive_counter_signal,
    check_crc_signal,
    si_conversion,
)

_PAYLOAD_MASK = (1 << 56) - 1  # bytes 0..6


@dataclass(frozen=True, slots=True)
class ScaledSignal:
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


def scaled_signal(
    signal: SignalLayout, kind: UnitKind, in_scale: float, in_offset: float, where: str
) -> ScaledSignal:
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
    return ScaledSignal(signal, gain, bias, signal.raw_min, hi)


class E2EStamp:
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
        # CRC of bytes 0..6 (rtrate.matrix.e2e.CrcTables) into byte 7
        crc = (low[word & 0xFFFF] ^ mid[(word >> 16) & 0xFFFF] ^ high[(word >> 32) & 0xFFFF]
               ^ tail[(word >> 48) & 0xFF])
        return ((word & _PAYLOAD_MASK) | crc << 56).to_bytes(8, "little")
