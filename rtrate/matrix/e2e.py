"""End-to-end protection of the CAN matrix: CRC-8/SAE-J1850 and the 4-bit alive counter.

CRC-8/SAE-J1850: polynomial 0x1D, initial value 0xFF, no reflection, final XOR 0xFF
(check value 0x4B for ASCII "123456789"). rtrate's frames carry it in byte 7, computed
over the two data-ID bytes (low byte first) followed by data bytes 0..6.

For the per-frame path the CRC is evaluated as an affine map of the payload bits. The
register update ``r' = T[r ^ b]`` is linear over GF(2), so for a fixed data ID

    crc(b0..b6) = K(data ID) ^ L0[b0] ^ L1[b1] ^ ... ^ L6[b6]

where ``Li[b]`` is what byte ``b`` at position ``i`` contributes on its own (register 0,
then the remaining zero bytes) and ``K`` is the CRC of the data ID followed by seven zero
bytes. :func:`crc_tables` merges the positions pairwise into 16-bit tables, so the CRC of
a frame unpacked by :data:`E2E_FIELDS` costs four lookups.
"""

from __future__ import annotations

import struct
from enum import Enum
from functools import cache, lru_cache
from typing import NamedTuple


def _make_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_TABLE = _make_table()
_PAYLOAD_BYTES = 7  # data bytes 0..6 are covered; byte 7 carries the CRC


def crc8_sae_j1850(data: bytes) -> int:
    """CRC-8/SAE-J1850 of ``data``."""
    crc = 0xFF
    table = _TABLE
    for byte in data:
        crc = table[crc ^ byte]
    return crc ^ 0xFF


@lru_cache(maxsize=256)
def _data_id_state(data_id: int) -> int:
    """CRC register after the initial value and the two data-ID bytes (low byte first)."""
    crc = _TABLE[0xFF ^ (data_id & 0xFF)]
    return _TABLE[crc ^ ((data_id >> 8) & 0xFF)]


@cache
def _position_tables() -> tuple[tuple[int, ...], ...]:
    """``L[i][b]``: the linear contribution of byte ``b`` at payload position ``i`` (0..6)."""
    tables = []
    for position in range(_PAYLOAD_BYTES):
        row = []
        for byte in range(256):
            crc = _TABLE[byte]
            for _ in range(_PAYLOAD_BYTES - 1 - position):
                crc = _TABLE[crc]
            row.append(crc)
        tables.append(tuple(row))
    return tuple(tables)


@cache
def _pair_tables() -> tuple[tuple[int, ...], tuple[int, ...], tuple[int, ...]]:
    """Contributions of the 16-bit little-endian chunks of bytes 0-1, 2-3 and 4-5."""
    pos = _position_tables()
    return tuple(  # type: ignore[return-value]
        tuple(high ^ low for high in pos[2 * k + 1] for low in pos[2 * k]) for k in range(3)
    )


@lru_cache(maxsize=64)
def _tail_table(data_id: int) -> tuple[int, ...]:
    """K ^ L6[b]: byte 6's contribution with K, the CRC of the data ID and seven zero bytes."""
    crc = _data_id_state(data_id)
    for _ in range(_PAYLOAD_BYTES):
        crc = _TABLE[crc]
    k = crc ^ 0xFF
    return tuple(k ^ c for c in _position_tables()[6])


#: An 8-byte E2E frame as the fields the CRC tables take: the little-endian halfwords of
#: bytes 0-1, 2-3 and 4-5, byte 6 and byte 7 (the CRC).
E2E_FIELDS = struct.Struct("<HHHBB")


class CrcTables(NamedTuple):
    """Lookup tables of the matrix CRC of one data ID, indexed by the fields of :data:`E2E_FIELDS`.

    crc = low[bytes 0-1] ^ mid[bytes 2-3] ^ high[bytes 4-5] ^ tail[byte 6]
    """

    low: tuple[int, ...]  # L0 ^ L1
    mid: tuple[int, ...]  # L2 ^ L3
    high: tuple[int, ...]  # L4 ^ L5
    tail: tuple[int, ...]  # K ^ L6 (256 entries)


@lru_cache(maxsize=64)
def crc_tables(data_id: int) -> CrcTables:
    """The :class:`CrcTables` of ``data_id`` (0..0xFFFF)."""
    low, mid, high = _pair_tables()
    return CrcTables(low, mid, high, _tail_table(data_id))


def e2e_crc(data_id: int, payload: bytes) -> int:
    """The matrix's E2E CRC: over data-ID low byte, data-ID high byte, then ``payload[0:7]``."""
    if len(payload) < _PAYLOAD_BYTES:
        crc = _data_id_state(data_id & 0xFFFF)
        table = _TABLE
        for byte in payload:
            crc = table[crc ^ byte]
        return crc ^ 0xFF
    low, mid, high = _pair_tables()
    h0, h1, h2, b6, _ = E2E_FIELDS.unpack(bytes(payload[:_PAYLOAD_BYTES]) + b"\0")
    return low[h0] ^ mid[h1] ^ high[h2] ^ _tail_table(data_id & 0xFFFF)[b6]


class CounterVerdict(Enum):
    """How an E2E-valid frame's alive counter relates to the last accepted one."""

    VALID = "valid"
    COUNTER_REPEATED = "counter_repeated"
    COUNTER_JUMP = "counter_jump"


def counter_verdict(last: int | None, counter: int) -> tuple[CounterVerdict, int]:
    """(verdict, frames lost) for ``counter`` after the last accepted ``last`` (None: first)."""
    if last is None:
        return CounterVerdict.VALID, 0
    diff = (counter - last) & 0x0F
    if diff == 1:
        return CounterVerdict.VALID, 0
    if 2 <= diff <= 4:
        return CounterVerdict.VALID, diff - 1
    if diff == 0:
        return CounterVerdict.COUNTER_REPEATED, 0
    return CounterVerdict.COUNTER_JUMP, 0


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
        verdict, lost = counter_verdict(self._last, counter)
        self._last = counter
        self.lost_frames += lost
        return verdict
