"""Diagnostics → RTRATE_DIAG payloads: five multiplexed pages, each once per diag period,
spread over it (rtrate.pipeline.clock; CAN-MATRIX.md).

    page 0  DIAG_Estimator, DIAG_Health, DIAG_Reynolds, DIAG_TimeConstant
    page 1  DIAG_RxSensorFrames, DIAG_RxRejected, DIAG_LostFrames        (running totals)
    page 2  DIAG_BusErrors, DIAG_TxDropped, DIAG_BusReopens              (running totals)
    page 3  DIAG_PdOffset, DIAG_HeatTransfer, DIAG_TempInnovation
    page 4  DIAG_RxOverflow, DIAG_RxShed, DIAG_TxLate                    (running totals)

With E2E enabled each page frame gets the next alive counter and the CRC of its data ID
and bytes 0..6 in byte 7 (rtrate.matrix.signals.E2EStamp); with E2E disabled both are 0.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from rtrate.errors import DbcError
from rtrate.matrix.layout import ByteOrder, MessageLayout, SignalLayout, UnitKind
from rtrate.matrix.signals import E2EStamp, ScaledSignal, scaled_signal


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
    rx_overflow: int = 0  # the live daemon's kernel receive-queue drops
    rx_shed: int = 0  # sensor frames it read too late and skipped
    tx_late: int = 0  # frames it did not send because they were too old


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
    (4, (("rx_overflow", "DIAG_RxOverflow", _COUNTER),
         ("rx_shed", "DIAG_RxShed", _COUNTER),
         ("tx_late", "DIAG_TxLate", _COUNTER))),
)


# DiagSnapshot field index, kind, the scaling of a physical field, the signal, its start bit
# when Intel unsigned (raw << start is then its pack: every raw value below fits), its name
_DiagField = tuple[int, str | UnitKind, ScaledSignal | None, SignalLayout, int | None, str]


class DiagEncoder:
    """Encodes a :class:`DiagSnapshot` as the five multiplexed RTRATE_DIAG pages, in page order.

    Counters wrap modulo the DBC maximum + 1 (64000 or 250), so they never take a J1939
    reserved value; physical values are saturated into the DBC range, and a non-finite one
    is sent as "not available" (all ones). Each page frame advances the alive counter.
    """

    __slots__ = ("_e2e", "_last", "_pages", "layout")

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
                scaled = (scaled_signal(signal, kind, 1.0, 0.0, where)
                          if isinstance(kind, UnitKind) else None)
                shifts = signal.byte_order is ByteOrder.LITTLE_ENDIAN and not signal.is_signed
                index = DiagSnapshot._fields.index(field_name)
                compiled.append((index, kind, scaled, signal, signal.start_bit if shifts else None,
                                 f"DiagSnapshot.{field_name}"))
            pages.append((page_signal.pack(page), tuple(compiled)))
        self._pages = tuple(pages)
        self._e2e = E2EStamp(layout, "DIAG", data_id, e2e_enabled, 0)
        self.layout = layout
        # per page, the last snapshot it was encoded from and its word
        self._last: list[tuple[DiagSnapshot, int] | None] = [None] * len(pages)

    def continue_counter(self, previous: DiagEncoder) -> None:
        """Give the next page the alive counter ``previous`` would have given it."""
        self._e2e.next_counter = previous._e2e.next_counter

    def encode_page(self, page: int, snapshot: DiagSnapshot) -> bytes:
        """Page ``page``'s payload for ``snapshot`` (advances the alive counter).

        Idle, every period reports the same snapshot: the page's word of the last one is
        kept, and only the alive counter and CRC are new (tests/test_codec.py checks the
        outputs against a fresh encoder's)."""
        last = self._last[page]
        if last is not None and last[0] == snapshot:
            word = last[1]
        else:
            base, fields = self._pages[page]
            word = self._page_word(base, fields, snapshot)
            self._last[page] = (snapshot, word)
        return self._e2e.stamp(word)

    def encode(self, snapshot: DiagSnapshot) -> list[bytes]:
        """The five page payloads for ``snapshot``, in page order (five alive counters)."""
        return [self.encode_page(page, snapshot) for page in range(len(self._pages))]

    def peek(self, pages: list[tuple[int, DiagSnapshot]]) -> list[bytes]:
        """The payloads the next calls of :meth:`encode_page` with these pages and snapshots
        will give, without advancing the alive counter (what the kernel is handed to send
        ahead, rtrate.daemon.bcm)."""
        stamp = self._e2e
        start = stamp.next_counter
        try:
            return [self.encode_page(page, snapshot) for page, snapshot in pages]
        finally:
            stamp.next_counter = start

    @staticmethod
    def _page_word(base: int, fields: tuple[_DiagField, ...], snapshot: DiagSnapshot) -> int:
        """Little-endian frame integer of one page (page number and its fields)."""
        word = base
        for index, kind, scaled, signal, start, what in fields:
            value = snapshot[index]
            if scaled is not None:
                if isinstance(value, float) and not math.isfinite(value):
                    raw = (1 << signal.length) - 1  # J1939 "not available"
                else:
                    raw = scaled.raw(value, what)[0]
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
