"""Sensor frames → validated samples, with the receiver verdicts of CAN-MATRIX.md.

For a frame of a configured input the first rule that applies gives the verdict:

1. remote frame → ``remote_frame``; CAN FD frame → ``fd_frame``
2. payload length differs from the DBC's → ``bad_length``
3. (E2E enabled) CRC in byte 7 wrong → ``crc_error``; discarded, the counter does not advance
4. (E2E enabled) alive counter, :func:`rtrate.matrix.e2e.counter_verdict` → ``counter_repeated``
   or ``counter_jump``, discarded (a gap of 1 to 3 frames is valid, the gap counted lost)
5. J1939 raw value of the measurement → ``reserved``, ``error_indicator`` or
   ``not_available`` (the counter has advanced: the frame itself was intact)
6. raw value outside the DBC's [min|max] → ``out_of_range``
7. value outside the sensor's own range (``sensor_range``, in SI units; the pipeline gives
   the configured ranges with their margin, rtrate.pipeline.setup) → ``beyond_sensor_range``
8. otherwise ``valid``, with a :class:`~rtrate.values.Sample` in Pa or K.

:class:`FrameDecoder` looks the identifier up in a dict; CAN error frames give
``error_frame`` whatever their identifier, frames of other identifiers ``ignored``.
Decoding never raises: any payload of any length gets a verdict.

Per frame, :attr:`SensorDecoder.decode_data` runs a path compiled at start-up for the
matrix's layout (E2E, the value unsigned Intel in bytes 0-1, the alive counter in the low
nibble of byte 6; table-driven CRC); any frame it cannot accept as plainly valid, and every
frame of another layout, goes to the general path, which applies the rules above in order.
The compiled path costs a sixth of the general one (measured 0.8 against 4.8 µs a frame);
tests/test_fast_paths.py pins the two to each other.
"""

from __future__ import annotations

import bisect
import math
import struct
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from enum import Enum
from typing import NamedTuple

from rtrate.errors import DbcError
from rtrate.matrix.e2e import (
    E2E_FIELDS,
    CounterVerdict,
    CrcTables,
    counter_verdict,
    crc_tables,
    e2e_crc,
)
from rtrate.matrix.layout import (
    ByteOrder,
    MessageLayout,
    SignalLayout,
    UnitKind,
    check_alive_counter_signal,
    check_crc_signal,
    si_conversion,
)
from rtrate.values import CanFrame, Quantity, Sample


class Verdict(Enum):
    """What the receiver made of one frame."""

    VALID = "valid"
    CRC_ERROR = "crc_error"
    COUNTER_REPEATED = "counter_repeated"
    COUNTER_JUMP = "counter_jump"
    ERROR_INDICATOR = "error_indicator"
    NOT_AVAILABLE = "not_available"
    RESERVED = "reserved"
    OUT_OF_RANGE = "out_of_range"  # outside the DBC signal's [min|max]
    BEYOND_SENSOR_RANGE = "beyond_sensor_range"  # inside the DBC's, outside the sensor's range
    BAD_LENGTH = "bad_length"
    IGNORED = "ignored"  # not a configured input's identifier
    ERROR_FRAME = "error_frame"  # CAN error frame (any identifier)
    REMOTE_FRAME = "remote_frame"  # remote frame with an input's identifier
    FD_FRAME = "fd_frame"  # CAN FD frame with an input's identifier (the inputs are classic CAN)

    @property
    def is_rejection(self) -> bool:
        """True for a frame of a configured input that gave no sample (DIAG_RxRejected)."""
        return self not in _NOT_REJECTIONS


_NOT_REJECTIONS = frozenset({Verdict.VALID, Verdict.IGNORED, Verdict.ERROR_FRAME})
_VERDICTS = tuple(Verdict)
_INDEX = {verdict: i for i, verdict in enumerate(_VERDICTS)}  # counts are kept in lists

_COUNTER_VERDICTS = {
    CounterVerdict.COUNTER_REPEATED: Verdict.COUNTER_REPEATED,
    CounterVerdict.COUNTER_JUMP: Verdict.COUNTER_JUMP,
}

_UNIT_KIND = {
    Quantity.P_I: UnitKind.PRESSURE,
    Quantity.P_D: UnitKind.PRESSURE,
    Quantity.THETA_I: UnitKind.TEMPERATURE,
}


@dataclass(frozen=True, slots=True)
class DecodeResult:
    """Verdict for one frame; ``sample`` only when valid, ``quantity`` when it was an input's."""

    verdict: Verdict
    sample: Sample | None = None
    quantity: Quantity | None = None


class SteadyForm(NamedTuple):
    """What the compiled path accepts outright, for rtrate.pipeline.runs to check many frames at once.

    A payload of 8 bytes is valid outright when its CRC is ``tables`` of bytes 0-6, byte 6 is
    the expected alive counter (high nibble 0) and ``raw_lo <= bytes 0-1 <= raw_hi``; its
    value is ``raw * scale + offset`` (Pa or K).
    """

    tables: CrcTables
    raw_lo: int
    raw_hi: int
    scale: float
    offset: float


class SensorDecoder:
    """Turns the frames of one input message into samples of one quantity (Pa or K)."""

    __slots__ = (
        "_counter", "_counter_shift", "_data_id", "_e2e", "_expected", "_intel", "_last_rejection",
        "_length", "_lost", "_offset", "_raw_max", "_raw_min", "_rejected", "_reserved_from",
        "_results", "_scale", "_sensor_max", "_sensor_min", "_sign_bit", "_top_shift", "_valid",
        "_value", "_value_mask", "_value_shift", "decode_data", "layout", "quantity", "steady",
    )

    decode_data: Callable[[bytes], float | None]
    """:meth:`decode_value` for the payload of a classic data frame (no remote or FD frame)."""

    def __init__(
        self,
        quantity: Quantity,
        layout: MessageLayout,
        value_signal: str,
        counter_signal: str | None,
        crc_signal: str | None,
        e2e_enabled: bool,
        data_id: int,
        sensor_range: tuple[float, float] | None = None,
    ) -> None:
        """``sensor_range``: the (lowest, highest) value in Pa or K the sensor can report;
        a value inside the DBC's range but outside this one is ``beyond_sensor_range``."""
        where = f"input {quantity.value} (message {layout.name})"
        value = layout.signal(value_signal)
        if value.multiplexer_ids is not None or value.is_multiplexer:
            raise DbcError(f"{where}: signal {value.name} is multiplexed; expected a plain signal")
        # si = raw * scale + offset  (DBC factor and offset composed with the unit's SI map)
        unit_scale, unit_offset = si_conversion(
            value.unit, _UNIT_KIND[quantity], f"{where}, signal {value.name}"
        )
        self._scale = value.factor * unit_scale
        self._offset = value.offset * unit_scale + unit_offset
        self._counter: SignalLayout | None = None
        if e2e_enabled:
            if counter_signal is None or crc_signal is None:
                raise ValueError(
                    f"{where}: E2E is enabled but the counter signal is {counter_signal!r} and "
                    f"the CRC signal {crc_signal!r}; expected both names, or E2E disabled"
                )
            if isinstance(data_id, bool) or not isinstance(data_id, int) or not (
                0 <= data_id <= 0xFFFF
            ):
                raise ValueError(f"{where}: E2E data ID {data_id!r}; expected 0 to 0xFFFF")
            self._counter = layout.signal(counter_signal)
            check_alive_counter_signal(self._counter, where)
            check_crc_signal(layout, layout.signal(crc_signal), where)
        self.quantity = quantity
        self.layout = layout
        self._length = layout.length
        self._value = value
        self._e2e = bool(e2e_enabled)
        self._data_id = data_id
        self._expected = -1  # the alive counter that is valid without loss; -1: accept any
        self._lost = 0
        reserved = value.reserved_from
        self._reserved_from = (1 << 64) if reserved is None else reserved  # never reached
        self._value_shift = value.start_bit
        self._value_mask = (1 << value.length) - 1
        self._sign_bit = 1 << (value.length - 1) if value.is_signed else 0
        counter_layout = self._counter
        self._counter_shift = 0 if counter_layout is None else counter_layout.start_bit
        self._intel = value.byte_order is ByteOrder.LITTLE_ENDIAN and (
            counter_layout is None or counter_layout.byte_order is ByteOrder.LITTLE_ENDIAN
        )
        self._top_shift = max(value.length - 8, 0)
        self._raw_min = value.raw_min
        self._raw_max = value.raw_max
        self._sensor_min, self._sensor_max = self._sensor_raw_bounds(sensor_range, where)
        self._valid = 0
        self._rejected = [0] * len(_VERDICTS)  # frames per verdict index, rejections only
        self._last_rejection = _INDEX[Verdict.IGNORED]
        self._results = tuple(DecodeResult(v, None, quantity) for v in _VERDICTS)
        self.steady: SteadyForm | None = None  # set by _compile for the matrix's layout
        self.decode_data = self._compile()

    @property
    def key(self) -> int:
        """The :func:`rtrate.matrix.layout.frame_key` of this input's identifier."""
        return self.layout.key

    @property
    def lost_frames(self) -> int:
        """Frames counted lost from alive-counter gaps since construction."""
        return self._lost

    @property
    def counts(self) -> Mapping[Verdict, int]:
        """Frames of this input per verdict since construction (a copy)."""
        counts = dict(zip(_VERDICTS, self._rejected))
        counts[Verdict.VALID] = self._valid
        return counts

    def reset_counter(self) -> None:
        """Accept the next frame whatever its counter (after start or an input timeout)."""
        self._expected = -1

    def decodes_as(self, other: SensorDecoder) -> bool:
        """Whether ``other`` reads the same frames into the same values with the same checks
        (message layout, value and counter signals, E2E, data ID, sensor range; the layout
        and the value signal fix the scaling)."""
        return (self.quantity is other.quantity and self.layout == other.layout
                and (self._value, self._counter, self._e2e, self._data_id,
                     self._sensor_min, self._sensor_max)
                == (other._value, other._counter, other._e2e, other._data_id,
                    other._sensor_min, other._sensor_max))

    def continue_counter(self, previous: SensorDecoder) -> None:
        """Check the next frame's alive counter against the last one ``previous`` accepted
        (a reload: the stream goes on, and a frame lost across it is counted)."""
        self._expected = previous._expected

    @property
    def expected_counter(self) -> int:
        """The alive counter the compiled path accepts next; -1 when any is accepted (first frame)."""
        return self._expected

    def accept_steady(self, count: int, last_counter: int) -> None:
        """Count ``count`` frames that :attr:`steady` found valid outright, the last with
        ``last_counter``: the state :attr:`decode_data` leaves after them."""
        self._valid += count
        self._expected = (last_counter + 1) & 0x0F

    def decode_value(self, frame: CanFrame) -> float | None:
        """The value (Pa or K) of a valid frame of this input, else None; counts the verdict."""
        if frame.is_remote_frame:
            return self._reject(Verdict.REMOTE_FRAME)
        if frame.is_fd:
            return self._reject(Verdict.FD_FRAME)
        return self.decode_data(frame.data)

    def decode(self, frame: CanFrame) -> DecodeResult:
        """Verdict, and the sample when valid, for one frame of this input (never raises)."""
        value = self.decode_value(frame)
        if value is None:
            return self._results[self._last_rejection]
        quantity = self.quantity
        return DecodeResult(Verdict.VALID, Sample(quantity, frame.timestamp_s, value), quantity)

    def _reject(self, verdict: Verdict) -> float | None:
        """Count a rejection; None, the value of a rejected frame."""
        index = _INDEX[verdict]
        self._rejected[index] += 1
        self._last_rejection = index
        return None

    def _decode_general(self, data: bytes) -> float | None:
        """The verdict rules 2 to 7 of the module docstring, in order, for any payload."""
        if len(data) != self._length:
            return self._reject(Verdict.BAD_LENGTH)
        intel = self._intel  # then one little-endian word holds the counter and the value
        word = int.from_bytes(data, "little") if intel else 0
        if self._e2e:
            if e2e_crc(self._data_id, data) != data[7]:
                return self._reject(Verdict.CRC_ERROR)
            counter = (
                (word >> self._counter_shift) & 0x0F
                if intel
                else self._counter.raw(data)  # type: ignore[union-attr]
            )
            last = None if self._expected < 0 else (self._expected - 1) & 0x0F
            checked, lost = counter_verdict(last, counter)
            self._expected = (counter + 1) & 0x0F  # resynchronise on any CRC-valid frame
            self._lost += lost
            if checked is not CounterVerdict.VALID:
                return self._reject(_COUNTER_VERDICTS[checked])
        # raw bits (two's complement for a signed signal, sign applied after the J1939 check)
        raw = (word >> self._value_shift if intel else self._value.raw(data)) & self._value_mask
        if raw >= self._reserved_from:
            top = raw >> self._top_shift
            if top == 0xFF:
                return self._reject(Verdict.NOT_AVAILABLE)
            if top == 0xFE:
                return self._reject(Verdict.ERROR_INDICATOR)
            return self._reject(Verdict.RESERVED)
        if raw & self._sign_bit:
            raw -= self._value_mask + 1
        if raw < self._raw_min or raw > self._raw_max:
            return self._reject(Verdict.OUT_OF_RANGE)
        if raw < self._sensor_min or raw > self._sensor_max:
            return self._reject(Verdict.BEYOND_SENSOR_RANGE)
        self._valid += 1
        return raw * self._scale + self._offset

    def _sensor_raw_bounds(self, sensor_range: tuple[float, float] | None,
                           where: str) -> tuple[int, int]:
        """The raw values (within the DBC range) whose value ``raw * scale + offset``, computed
        as decoding computes it, lies in ``sensor_range``: the check costs no conversion."""
        lo, hi = self._raw_min, self._raw_max
        if sensor_range is None:
            return lo, hi
        low_si, high_si = sensor_range
        if math.isnan(low_si) or math.isnan(high_si) or low_si > high_si:
            raise ValueError(f"{where}: sensor range {sensor_range!r}; expected (low, high), "
                             "low <= high")
        scale, offset = self._scale, self._offset
        raws = range(lo, hi + 1)
        if scale > 0.0:  # the value rises with raw (rounding keeps it monotonic)
            first = bisect.bisect_left(raws, low_si, key=lambda r: r * scale + offset)
            end = bisect.bisect_right(raws, high_si, key=lambda r: r * scale + offset)
        elif scale < 0.0:
            first = bisect.bisect_left(raws, -high_si, key=lambda r: -(r * scale + offset))
            end = bisect.bisect_right(raws, -low_si, key=lambda r: -(r * scale + offset))
        else:
            first, end = (0, len(raws)) if low_si <= offset <= high_si else (0, 0)
        # an empty range (first >= end) rejects every value: lo > hi
        return (lo + first, lo + end - 1) if first < end else (hi + 1, lo - 1)

    def _compile(self) -> Callable[[bytes], float | None]:
        """The per-payload path for the matrix's layout (see the module doc), else general."""
        general = self._decode_general
        value, counter = self._value, self._counter
        if (
            not self._e2e
            or not self._intel
            or self._sign_bit
            or (value.start_bit, value.length) != (0, 16)  # the value is bytes 0-1
            or counter is None
            or counter.start_bit != 48  # the alive counter in the low nibble of byte 6
        ):
            return general
        unpack = E2E_FIELDS.unpack
        low, mid, high, tail = crc_tables(self._data_id)
        # raw values that are valid outright: inside the DBC's and the sensor's range and below
        # the J1939 range (the general path gives the verdict of any other)
        raw_lo = max(self._raw_min, self._sensor_min)
        raw_hi = min(self._raw_max, self._sensor_max, self._reserved_from - 1)
        scale, offset = self._scale, self._offset
        self.steady = SteadyForm(crc_tables(self._data_id), raw_lo, raw_hi, scale, offset)

        def decode_data(data: bytes) -> float | None:
            try:
                bytes01, bytes23, bytes45, byte6, crc = unpack(data)
            except struct.error:  # not 8 bytes
                return general(data)
            # CRC of bytes 0..6 (rtrate.matrix.e2e.CrcTables); bytes 2..5 are usually zero
            if bytes23 or bytes45:
                crc ^= mid[bytes23] ^ high[bytes45]
            # a CRC error, or the first frame, a gap, a repeat or a jump of the alive counter
            # (or unused bits set in byte 6): the general path gives the verdict
            if low[bytes01] ^ tail[byte6] != crc or byte6 != self._expected:
                return general(data)
            if not raw_lo <= bytes01 <= raw_hi:
                return general(data)
            self._expected = (byte6 + 1) & 0x0F
            self._valid += 1
            # si = raw * scale + offset
            return bytes01 * scale + offset

        return decode_data


class FrameDecoder:
    """Dispatches frames by identifier to the input decoders and counts every verdict."""

    __slots__ = ("_by_key", "_by_quantity", "_error_frame", "_error_frames", "_ignored",
                 "_ignored_frames")

    def __init__(self, decoders: Iterable[SensorDecoder]) -> None:
        self._by_key: dict[int, SensorDecoder] = {}
        self._by_quantity: dict[Quantity, SensorDecoder] = {}
        for decoder in decoders:
            layout = decoder.layout
            other = self._by_key.get(decoder.key)
            if other is not None:
                raise ValueError(
                    f"inputs {other.quantity.value} and {decoder.quantity.value} both use "
                    f"identifier 0x{layout.frame_id:X} (message {layout.name}); "
                    "expected one input per identifier"
                )
            if decoder.quantity in self._by_quantity:
                raise ValueError(
                    f"input {decoder.quantity.value} has two decoders; expected one per quantity"
                )
            self._by_key[decoder.key] = decoder
            self._by_quantity[decoder.quantity] = decoder
        self._ignored_frames = 0
        self._error_frames = 0
        self._error_frame = DecodeResult(Verdict.ERROR_FRAME)
        self._ignored = DecodeResult(Verdict.IGNORED)

    def decode(self, frame: CanFrame) -> DecodeResult:
        """Verdict, and the sample when valid, for one received frame (never raises)."""
        if frame.is_error_frame:
            self._error_frames += 1
            return self._error_frame
        decoder = self._by_key.get((frame.arbitration_id << 1) | bool(frame.is_extended_id))
        if decoder is None:
            self._ignored_frames += 1
            return self._ignored
        return decoder.decode(frame)

    def reset_counters(self, quantity: Quantity | None = None) -> None:
        """Accept the next frame of ``quantity`` (of every input if None) whatever its counter."""
        if quantity is None:
            for decoder in self._by_quantity.values():
                decoder.reset_counter()
        else:
            self.decoder(quantity).reset_counter()

    def carry_on(self, previous: FrameDecoder) -> tuple[Quantity, ...]:
        """Continue the alive-counter checks of ``previous``'s inputs that decode as this
        one's (:meth:`SensorDecoder.decodes_as`); the quantities continued."""
        kept = []
        for quantity, decoder in self._by_quantity.items():
            before = previous._by_quantity.get(quantity)
            if before is not None and decoder.decodes_as(before):
                decoder.continue_counter(before)
                kept.append(quantity)
        return tuple(kept)

    def decoder(self, quantity: Quantity) -> SensorDecoder:
        """The decoder of ``quantity``; a ValueError lists the configured inputs."""
        decoder = self._by_quantity.get(quantity)
        if decoder is None:
            have = ", ".join(q.value for q in self._by_quantity) or "none"
            raise ValueError(f"no input {quantity.value} is configured; configured: {have}")
        return decoder

    @property
    def quantities(self) -> tuple[Quantity, ...]:
        """The configured inputs, in construction order."""
        return tuple(self._by_quantity)

    @property
    def counts(self) -> Mapping[Verdict, int]:
        """Frames per verdict since construction, every input and the non-input results."""
        total = dict.fromkeys(Verdict, 0)
        for decoder in self._by_quantity.values():
            for verdict, count in decoder.counts.items():
                total[verdict] += count
        total[Verdict.IGNORED] = self._ignored_frames
        total[Verdict.ERROR_FRAME] = self._error_frames
        return total

    @property
    def accepted_frames(self) -> int:
        """Input frames that gave a valid sample."""
        return sum([d._valid for d in self._by_quantity.values()])

    def rejected_as(self, verdict: Verdict) -> int:
        """Input frames rejected with ``verdict``, all inputs (``counts[verdict]`` without
        building the whole mapping)."""
        i = _INDEX[verdict]
        return sum([d._rejected[i] for d in self._by_quantity.values()])

    @property
    def rejected_frames(self) -> int:
        """Input frames that gave no sample, for any reason (DIAG_RxRejected)."""
        return sum([sum(d._rejected) for d in self._by_quantity.values()])

    @property
    def input_frames(self) -> int:
        """Frames of the configured inputs (not error frames), valid or rejected."""
        return self.accepted_frames + self.rejected_frames

    @property
    def error_frames(self) -> int:
        """CAN error frames seen (any identifier)."""
        return self._error_frames

    @property
    def ignored_frames(self) -> int:
        """Frames of identifiers that are no configured input."""
        return self._ignored_frames

    @property
    def lost_frames(self) -> int:
        """Frames counted lost from alive-counter gaps, all inputs."""
        return sum([d._lost for d in self._by_quantity.values()])

    def lost_frames_of(self, quantity: Quantity) -> int:
        """Frames of ``quantity`` counted lost from alive-counter gaps."""
        return self.decoder(quantity).lost_frames

