"""End-to-end protection of the CAN matrix: CRC-8/SAE-J1850 and the 4-bit alive counter.

CRC-8/SAE-J1850: polynomial 0x1D, initial value 0xFF, no reflection, final XOR 0xFF
(check value 0x4B for ASCII "123456789"). rtrate's frames carry it in byte 7, computed
over the two data-ID bytes (low byte first) followed by data bytes 0..6.
"""

from __future__ import annotations

from enum import Enum


def _make_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_TABLE = _make_table()


def crc8_sae_j1850(data: bytes) -> int:
    """CRC-8/SAE-J1850 of ``data``."""
    crc = 0xFF
    table = _TABLE
    for byte in data:
        crc = table[crc ^ byte]
    return crc ^ 0xFF


def e2e_crc(data_id: int, payload: bytes) -> int:
    """The matrix's E2E CRC: over data-ID low byte, data-ID high byte, then ``payload[0:7]``."""
    crc = 0xFF
    table = _TABLE
    crc = table[crc ^ (data_id & 0xFF)]
    crc = table[crc ^ ((data_id >> 8) & 0xFF)]
    for byte in payload[:7]:
        crc = table[crc ^ byte]
    return crc ^ 0xFF


class CounterVerdict(Enum):
    """How an E2E-valid frame's alive counter relates to the last accepted one."""

    VALID = "valid"
    COUNTER_REPEATED = "counter_repeated"
    COUNTER_JUMP = "counter_jump"


class AliveCounterChecker:
    """Receiver side of the 4-bit alive counter, per message (CAN-MATRIX.md verdicts).

    Difference to the last accepted counter (mod 16): 1 → valid; 2..4 → valid with 1..3
    frames counted lost; 0 → repeated (discarded); else → jump (discarded, and the checker
    resynchronises on it). The first frame after start or :meth:`reset` is accepted.
    """

    __slots__ = ("_last", "lost_frames")

    def __init__(self) -> None:
        self._last: int | None = None
        self.lost_frames = 0

    def reset(self) -> None:
        """Forget the last counter (after start or a timeout): the next frame is accepted."""
        self._last = None

    def check(self, counter: int) -> CounterVerdict:
        """Verdict for ``counter`` (0..15) of a frame whose CRC was correct."""
        last = self._last
        self._last = counter
        if last is None:
            return CounterVerdict.VALID
        diff = (counter - last) & 0x0F
        if diff == 1:
            return CounterVerdict.VALID
        if 2 <= diff <= 4:
            self.lost_frames += diff - 1
            return CounterVerdict.VALID
        if diff == 0:
            return CounterVerdict.COUNTER_REPEATED
        return CounterVerdict.COUNTER_JUMP


class AliveCounter:
    """Sender side of the alive counter: 0, 1, ..., 15, 0, ..."""

    __slots__ = ("_next",)

    def __init__(self) -> None:
        self._next = 0

    def next(self) -> int:
        """The counter value for the next frame."""
        value = self._next
        self._next = (value + 1) & 0x0F
        return value
