"""The daemon's lean SocketCAN read and write (rtrate.daemon.rawcan), on a datagram socket pair.

AF_CAN needs a CAN-enabled kernel (tests/vcan/ run it on vcan); the parsing of
``struct can_frame``, the receive timeout, the send and the timestamp conversion are the
same on an AF_UNIX datagram pair, which every kernel has.
"""

from __future__ import annotations

import socket
import struct
import time
from collections.abc import Iterator

import pytest
from hypothesis import given
from hypothesis import strategies as st

from rtrate.daemon.rawcan import (
    CAN_EFF_FLAG,
    CAN_ERR_FLAG,
    CAN_RTR_FLAG,
    RawCanSocket,
    kernel_stamp_s,
)
from rtrate.values import CanFrame

CAN_FRAME = struct.Struct("=IB3x8s")


@pytest.fixture
def pair() -> Iterator[tuple[RawCanSocket, socket.socket]]:
    ours, peer = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    try:
        yield RawCanSocket(ours, "vcan9"), peer
    finally:
        ours.close()
        peer.close()


@given(st.integers(0, 2**33), st.integers(0, 999_999_999))
def test_kernel_stamps_are_what_candumps_line_of_the_same_frame_parses_to(
        seconds: int, nanoseconds: int) -> None:
    # candump -L prints "(%010ld.%06ld)": the microseconds cut, not rounded
    assert kernel_stamp_s(seconds, nanoseconds) == float(f"{seconds}.{nanoseconds // 1000:06d}")


def test_frames_are_parsed_with_ids_flags_and_payload(pair: tuple[RawCanSocket, socket.socket]) -> None:
    raw, peer = pair
    peer.send(CAN_FRAME.pack(0x0CFF5080 | CAN_EFF_FLAG, 8, bytes(range(8))))
    peer.send(CAN_FRAME.pack(0x080, 3, b"abc" + bytes(5)))
    peer.send(CAN_FRAME.pack(0x040 | CAN_ERR_FLAG, 8, bytes(8)))
    peer.send(CAN_FRAME.pack(0x123 | CAN_RTR_FLAG, 2, bytes(8)))
    got = [raw.read(0.1) for _ in range(4)]
    assert got[0] == CanFrame(0.0, 0x0CFF5080, bytes(range(8)), True, "vcan9")
    assert got[1] == CanFrame(0.0, 0x080, b"abc", False, "vcan9")
    assert got[2] is not None and got[2].is_error_frame and got[2].is_extended_id  # logs' rule
    assert got[2].arbitration_id == 0x040
    assert got[3] is not None and got[3].is_remote_frame and got[3].data == b""


def test_a_read_waits_at_most_its_timeout_and_then_returns_none(
        pair: tuple[RawCanSocket, socket.socket]) -> None:
    raw, _ = pair
    for timeout in (0.004, 0.0002, 0.03, 0.001):  # shorter, longer: SO_RCVTIMEO follows
        t0 = time.monotonic()
        assert raw.read(timeout) is None
        waited = time.monotonic() - t0
        assert waited < timeout + 0.05
        assert waited >= min(timeout, 0.001) * 0.5 or timeout > 0.001


def test_a_write_is_one_struct_can_frame(pair: tuple[RawCanSocket, socket.socket]) -> None:
    raw, peer = pair
    raw.write(CanFrame(1.0, 0x0CFF6090, b"\x01\x02", True, "vcan9"))
    raw.write(CanFrame(1.0, 0x7FF, bytes(8), False, "vcan9"))
    assert CAN_FRAME.unpack(peer.recv(16)) == (0x0CFF6090 | CAN_EFF_FLAG, 2,
                                               b"\x01\x02" + bytes(6))
    assert CAN_FRAME.unpack(peer.recv(16)) == (0x7FF, 8, bytes(8))
