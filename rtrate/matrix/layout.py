"""Compiled CAN layouts: parse the DBC once, then read and write signals with shifts and masks.

cantools parses the DBC at start-up (:func:`load_dbc`); :func:`compile_message` turns one
of its messages into a :class:`MessageLayout` of :class:`SignalLayout` values, whose
:meth:`SignalLayout.raw` and :meth:`SignalLayout.pack` are a few integer operations. The
per-frame path never calls cantools' ``Message.decode`` or ``Message.encode``.

Bit numbering (DBC conventions, as cantools reports them):

* Intel (little endian, ``@1``): the start bit is the signal's least significant bit, counted
  from bit 0 of byte 0 upwards, so ``raw = (int.from_bytes(data, "little") >> start) & mask``.
* Motorola (big endian, ``@0``): the start bit is the signal's most significant bit in the
  sawtooth numbering (byte ``k`` holds bits ``8k + 7`` down to ``8k``). Counted from the most
  significant bit of byte 0 that bit is ``m = 8 * (start // 8) + 7 - start % 8``, and
  ``raw = (int.from_bytes(data, "big") >> (8 * len(data) - m - length)) & mask``.

Physical value in DBC units: ``phys = raw * factor + offset``. The unit tables below turn a
DBC unit into SI: ``si = phys * scale + offset_si``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from types import MappingProxyType

import cantools.database
import cantools.errors
from cantools.database.can import Database, Message, Signal

from rtrate.errors import DbcError
from rtrate.textfiles import DBC_MAX_BYTES, read_bounded

#: Bit 31 marks an extended identifier in a DBC file (``BO_ 2365542528`` is 0x0CFF5080).
DBC_EXTENDED_FLAG = 0x8000_0000

_RAW_TOLERANCE = 1e-6  # raw bits; absorbs float error when DBC min/max are converted to raw


class ByteOrder(Enum):
    """Signal byte order, named as cantools names it."""

    LITTLE_ENDIAN = "little_endian"  # Intel
    BIG_ENDIAN = "big_endian"  # Motorola


class UnitKind(Enum):
    """Physical dimension a DBC unit must have where rtrate uses a signal."""

    PRESSURE = "pressure"
    PRESSURE_RATE = "pressure rate"
    TEMPERATURE = "temperature"
    TEMPERATURE_DIFFERENCE = "temperature difference"
    TIME = "time"
    HEAT_TRANSFER = "heat transfer coefficient"
    DIMENSIONLESS = "dimensionless"


_PRESSURE_PA = (("Pa", 1.0), ("hPa", 1e2), ("kPa", 1e3), ("MPa", 1e6), ("mbar", 1e2), ("bar", 1e5))

# unit -> (scale, offset): si = value * scale + offset
_UNITS: Mapping[UnitKind, Mapping[str, tuple[float, float]]] = MappingProxyType(
    {
        UnitKind.PRESSURE: MappingProxyType({u: (s, 0.0) for u, s in _PRESSURE_PA}),
        UnitKind.PRESSURE_RATE: MappingProxyType(
            {f"{u}/s": (s, 0.0) for u, s in _PRESSURE_PA}
        ),
        UnitKind.TEMPERATURE: MappingProxyType(
            {"K": (1.0, 0.0), "degC": (1.0, 273.15), "°C": (1.0, 273.15)}
        ),
        UnitKind.TEMPERATURE_DIFFERENCE: MappingProxyType(
            {"K": (1.0, 0.0), "degC": (1.0, 0.0), "°C": (1.0, 0.0)}
        ),
        UnitKind.TIME: MappingProxyType({"s": (1.0, 0.0), "ms": (1e-3, 0.0), "us": (1e-6, 0.0)}),
        UnitKind.HEAT_TRANSFER: MappingProxyType({"W/K": (1.0, 0.0), "mW/K": (1e-3, 0.0)}),
        UnitKind.DIMENSIONLESS: MappingProxyType({"": (1.0, 0.0), "1": (1.0, 0.0)}),
    }
)

def si_conversion(unit: str, kind: UnitKind, where: str) -> tuple[float, float]:
    """(scale, offset) turning a value in ``unit`` into SI: ``si = value * scale + offset``."""
    table = _UNITS[kind]
    try:
        return table[unit]
    except KeyError:
        known = ", ".join(repr(u) for u in table)
        raise DbcError(
            f"{where}: unit {unit!r} is not a supported {kind.value} unit; expected one of {known}"
        ) from None


def frame_key(arbitration_id: int, is_extended: bool) -> int:
    """Dictionary key of an identifier that keeps 11-bit and 29-bit identifiers apart."""
    return (arbitration_id << 1) | bool(is_extended)


def load_dbc(path: Path, key: str = "can.dbc") -> Database:
    """Parse the DBC file at ``path`` (once, at start-up); errors become :class:`DbcError`.

    ``key`` is the config key or option that named the file; every message starts with it
    and the path. The file is read with a bounded read (at most
    :data:`~rtrate.textfiles.DBC_MAX_BYTES`) and decoded as cantools decodes DBC files
    (cp1252, undecodable bytes replaced).
    """
    where = f"{key}: {path}"
    try:
        data = read_bounded(path, DBC_MAX_BYTES, "a DBC file")
    except OSError as err:
        raise DbcError(f"{where}: cannot read the DBC file: {err.strerror or err}") from err
    except ValueError as err:  # a NUL in the path
        raise DbcError(f"{where}: cannot read the DBC file: {err}") from err
    if not data.strip():
        raise DbcError(f"{where}: not a valid DBC file: it is empty")
    try:
        db = cantools.database.load_string(data.decode("cp1252", errors="replace"),
                                           database_format="dbc", strict=True)
    except (cantools.errors.Error, ValueError, KeyError, IndexError, TypeError,
            AttributeError, RecursionError) as err:
        raise DbcError(f"{where}: not a valid DBC file: {_short(str(err))}") from err
    if not isinstance(db, Database):
        raise DbcError(f"{where}: expected a CAN database, got {type(db).__name__}")
    return db


def _short(text: str, limit: int = 300) -> str:
    """A parser's message fit for a log line: control characters escaped, cut to ``limit``."""
    text = "".join(ch if ch.isprintable() else f"\\x{ord(ch):02x}" for ch in text[: limit + 1])
    return text if len(text) <= limit else text[:limit] + "..."


@dataclass(frozen=True, slots=True)
class SignalLayout:
    """One signal's bits and scaling; ``raw * factor + offset`` is the value in ``unit``."""

    name: str
    start_bit: int
    length: int
    factor: float
    offset: float
    is_signed: bool
    byte_order: ByteOrder
    unit: str
    minimum: float | None
    maximum: float | None
    frame_length: int
    multiplexer_ids: tuple[int, ...] | None = None
    is_multiplexer: bool = False
    raw_min: int = field(init=False)
    raw_max: int = field(init=False)
    _mask: int = field(init=False, repr=False, compare=False)
    _sign_bit: int = field(init=False, repr=False, compare=False)
    _big: bool = field(init=False, repr=False, compare=False)
    _msb_end: int = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        where = f"signal {self.name}"
        if not 1 <= self.length <= 64:
            raise DbcError(f"{where}: length {self.length} bits, expected 1 to 64")
        if not (math.isfinite(self.factor) and self.factor != 0.0):
            raise DbcError(f"{where}: factor {self.factor}, expected a finite non-zero number")
        if not math.isfinite(self.offset):
            raise DbcError(f"{where}: offset {self.offset}, expected a finite number")
        big = self.byte_order is ByteOrder.BIG_ENDIAN
        # Motorola: index of the most significant bit, counted from the MSB of byte 0
        msb = 8 * (self.start_bit // 8) + 7 - self.start_bit % 8 if big else 0
        first, end = (msb, msb + self.length) if big else (self.start_bit,
                                                           self.start_bit + self.length)
        if first < 0 or end > 8 * self.frame_length:
            raise DbcError(
                f"{where}: bits start {self.start_bit}, length {self.length} "
                f"({self.byte_order.value}) do not fit in a {self.frame_length}-byte frame"
            )
        raw_min, raw_max = self._raw_bounds(where)
        object.__setattr__(self, "raw_min", raw_min)
        object.__setattr__(self, "raw_max", raw_max)
        object.__setattr__(self, "_mask", (1 << self.length) - 1)
        object.__setattr__(self, "_sign_bit", 1 << (self.length - 1) if self.is_signed else 0)
        object.__setattr__(self, "_big", big)
        object.__setattr__(self, "_msb_end", msb + self.length)

    def _raw_bounds(self, where: str) -> tuple[int, int]:
        """Raw integers inside the DBC's [minimum|maximum] and the signal's bit width."""
        if self.is_signed:
            raw_min, raw_max = -(1 << (self.length - 1)), (1 << (self.length - 1)) - 1
        else:
            raw_min, raw_max = 0, (1 << self.length) - 1
        lo, hi = self.minimum, self.maximum
        if lo is not None and hi is not None and lo > hi:
            raise DbcError(f"{where}: minimum {lo} is above maximum {hi}")
        if self.factor < 0:
            lo, hi = hi, lo
        if lo is not None:
            raw_min = max(raw_min, math.ceil((lo - self.offset) / self.factor - _RAW_TOLERANCE))
        if hi is not None:
            raw_max = min(raw_max, math.floor((hi - self.offset) / self.factor + _RAW_TOLERANCE))
        if raw_min > raw_max:
            raise DbcError(
                f"{where}: range [{self.minimum}|{self.maximum}] {self.unit} holds no raw value "
                f"of a {self.length}-bit {'signed' if self.is_signed else 'unsigned'} signal"
            )
        return raw_min, raw_max

    @property
    def reserved_from(self) -> int | None:
        """First J1939 reserved raw value (top byte 0xFB), or None (signed or under 8 bits)."""
        if self.is_signed or self.length < 8:
            return None
        return 0xFB << (self.length - 8)

    def raw(self, data: bytes) -> int:
        """Raw integer of this signal in ``data`` (which must cover the signal's bytes)."""
        if self._big:
            value = (int.from_bytes(data, "big") >> (8 * len(data) - self._msb_end)) & self._mask
        else:
            value = (int.from_bytes(data, "little") >> self.start_bit) & self._mask
        if value & self._sign_bit:
            value -= self._mask + 1
        return value

    def physical(self, raw: int) -> float:
        """Value in the DBC unit of ``raw``."""
        return raw * self.factor + self.offset

    def to_raw(self, physical: float) -> int:
        """Nearest raw integer to ``physical`` (DBC unit), not saturated, halves rounded up."""
        if not math.isfinite(physical):
            raise ValueError(f"signal {self.name}: value {physical} is not a finite number")
        return math.floor((physical - self.offset) / self.factor + 0.5)

    def pack(self, raw: int) -> int:
        """``raw`` placed at this signal's bits, as a little-endian integer of the frame bytes."""
        lo = -(1 << (self.length - 1)) if self.is_signed else 0
        hi = self._mask >> 1 if self.is_signed else self._mask
        if not lo <= raw <= hi:
            raise ValueError(
                f"signal {self.name}: raw value {raw} does not fit {self.length} bits "
                f"({'signed' if self.is_signed else 'unsigned'}), expected {lo} to {hi}"
            )
        bits = raw & self._mask
        if not self._big:
            return bits << self.start_bit
        big = bits << (8 * self.frame_length - self._msb_end)
        return int.from_bytes(big.to_bytes(self.frame_length, "big"), "little")


@dataclass(frozen=True, slots=True)
class MessageLayout:
    """One message: ``frame_id`` is the bare identifier (no DBC bit 31), ``length`` in bytes."""

    name: str
    frame_id: int
    is_extended: bool
    length: int
    signals: Mapping[str, SignalLayout]
    e2e_data_id: int | None = None

    @property
    def key(self) -> int:
        """This message's :func:`frame_key`."""
        return frame_key(self.frame_id, self.is_extended)

    def signal(self, name: str) -> SignalLayout:
        """The signal called ``name``; a :class:`DbcError` lists the signals there are."""
        try:
            return self.signals[name]
        except KeyError:
            have = ", ".join(self.signals) or "none"
            raise DbcError(
                f"message {self.name} has no signal {name!r}; its signals are: {have}"
            ) from None

    def pack(self, raw_values: Mapping[str, int]) -> bytes:
        """Payload with each named signal set to its raw value and all other bits zero."""
        word = 0
        for name, raw in raw_values.items():
            word |= self.signal(name).pack(raw)
        return word.to_bytes(self.length, "little")


def _signal_layout(message: Message, signal: Signal, where: str) -> SignalLayout:
    """Compile one cantools signal of ``message``."""
    if signal.is_float:
        raise DbcError(
            f"{where}: signal {signal.name} is an IEEE float signal; rtrate reads integers"
        )
    try:
        byte_order = ByteOrder(signal.byte_order)
    except ValueError:
        raise DbcError(
            f"{where}: signal {signal.name} has byte order {signal.byte_order!r}, "
            "expected little_endian or big_endian"
        ) from None
    mux_ids = signal.multiplexer_ids
    return SignalLayout(
        name=signal.name,
        start_bit=int(signal.start),
        length=int(signal.length),
        factor=float(signal.scale),
        offset=float(signal.offset),
        is_signed=bool(signal.is_signed),
        byte_order=byte_order,
        unit=signal.unit or "",
        minimum=None if signal.minimum is None else float(signal.minimum),
        maximum=None if signal.maximum is None else float(signal.maximum),
        frame_length=message.length,
        multiplexer_ids=None if mux_ids is None else tuple(int(i) for i in mux_ids),
        is_multiplexer=bool(signal.is_multiplexer),
    )


def _e2e_data_id(message: Message) -> int | None:
    """The message's ``E2EDataID`` DBC attribute, or None when it has none."""
    dbc = getattr(message, "dbc", None)
    attributes = getattr(dbc, "attributes", None) or {}
    attribute = attributes.get("E2EDataID")
    if attribute is None:
        return None
    value = getattr(attribute, "value", None)
    if not isinstance(value, int) or not 0 <= value <= 0xFFFF:
        raise DbcError(f"message {message.name}: E2EDataID {value!r}, expected 0 to 0xFFFF")
    return value


def compile_message(db: Database, name: str) -> MessageLayout:
    """Compile message ``name`` of ``db`` into a :class:`MessageLayout` (at start-up)."""
    try:
        message = db.get_message_by_name(name)
    except KeyError:
        have = ", ".join(sorted(m.name for m in db.messages)) or "none"
        raise DbcError(f"the DBC has no message {name!r}; its messages are: {have}") from None
    where = f"message {name}"
    signals = {s.name: _signal_layout(message, s, where) for s in message.signals}
    return MessageLayout(
        name=message.name,
        frame_id=message.frame_id & ~DBC_EXTENDED_FLAG,
        is_extended=bool(message.is_extended_frame),
        length=message.length,
        signals=MappingProxyType(signals),
        e2e_data_id=_e2e_data_id(message),
    )


def check_alive_counter_signal(signal: SignalLayout, where: str) -> None:
    """DbcError unless ``signal`` is a plain unsigned 4-bit alive counter."""
    if signal.length != 4 or signal.is_signed or signal.multiplexer_ids is not None:
        raise DbcError(
            f"{where}: counter signal {signal.name} is {signal.length} bit"
            f"{' signed' if signal.is_signed else ''}"
            f"{' multiplexed' if signal.multiplexer_ids is not None else ''}; "
            "expected a plain unsigned 4-bit alive counter"
        )


def check_crc_signal(layout: MessageLayout, signal: SignalLayout, where: str) -> None:
    """DbcError unless ``signal`` is the 8-bit byte 7 of an 8-byte frame (CAN-MATRIX.md E2E)."""
    in_byte_7 = (
        signal.length == 8
        and not signal.is_signed
        and signal.multiplexer_ids is None
        and (
            (signal.byte_order is ByteOrder.LITTLE_ENDIAN and signal.start_bit == 56)
            or (signal.byte_order is ByteOrder.BIG_ENDIAN and signal.start_bit == 63)
        )
    )
    if layout.length != 8 or not in_byte_7:
        raise DbcError(
            f"{where}: CRC signal {signal.name} is {signal.length} bit at start bit "
            f"{signal.start_bit} ({signal.byte_order.value}) of a {layout.length}-byte frame; "
            "expected the unsigned 8-bit byte 7 of an 8-byte frame"
        )
