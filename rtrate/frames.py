"""The CAN frame value that every step before decoding and after encoding exchanges."""

from __future__ import annotations

from typing import NamedTuple


class CanFrame(NamedTuple):
    """One CAN frame as received or sent (immutable; ``_replace`` makes a changed copy).

    ``timestamp_s`` is the receive timestamp (seconds, the log's or the kernel's clock);
    ``arbitration_id`` is the bare identifier (no DBC bit 31); ``data`` holds the payload.
    A named tuple rather than a frozen dataclass: one is built per output frame, and a
    tuple is built several times faster.
    """

    timestamp_s: float
    arbitration_id: int
    data: bytes
    is_extended_id: bool = True
    channel: str = "can0"
    is_error_frame: bool = False
    is_remote_frame: bool = False
    is_fd: bool = False
