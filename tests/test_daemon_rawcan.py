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
    _ANC_SIZE,
    _HEAD,
    BATCH_MAX,
    CAN_EFF_FLAG,
    CAN_ERR_FLAG,
    CAN_RTR_FLAG,
    CANFD_MTU,
    SCM_TIMESTAMPNS,
    SO_RXQ_OVFL,
    RawCanSocket,
    control_messages,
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


# -- the batch read (recvmmsg) ---------------------------------------------------------------
_HDR = struct.Struct("@NiI")  # struct cmsghdr
_ALIGN = socket.CMSG_SPACE(1) - socket.CMSG_LEN(0)


def _cmsg(level: int, kind: int, data: bytes) -> bytes:
    """One control message as the kernel writes it, padded to the next one."""
    length = socket.CMSG_LEN(len(data))
    pad = -length % _ALIGN
    return _HDR.pack(length, level, kind) + bytes(socket.CMSG_LEN(0) - _HDR.size) + data \
        + bytes(pad)


_STAMP = st.builds(lambda s, ns: _cmsg(socket.SOL_SOCKET, SCM_TIMESTAMPNS,
                                       struct.pack("@ll", s, ns)),
                   st.integers(0, 2**33), st.integers(0, 999_999_999))
_DROPS = st.builds(lambda n: _cmsg(socket.SOL_SOCKET, SO_RXQ_OVFL, struct.pack("@I", n)),
                   st.integers(0, 2**32 - 1))
# control messages of other kinds (SCM_TIMESTAMP, SO_TIMESTAMPING), of other levels
_OTHER = st.builds(lambda level, kind, n: _cmsg(level, kind, bytes(n)),
                   st.sampled_from([socket.SOL_SOCKET, 0x65]), st.sampled_from([29, 37]),
                   st.integers(0, 16))
# the control bytes of one message: the usual layouts, and others the general path must take
_CONTROL = st.one_of(
    _STAMP, st.tuples(_STAMP, _DROPS).map(b"".join), st.tuples(_DROPS, _STAMP).map(b"".join),
    st.just(b""), st.lists(st.one_of(_OTHER, _STAMP, _DROPS), max_size=3).map(b"".join),
).filter(lambda c: len(c) <= _ANC_SIZE)
_CAN_ID = st.one_of(st.integers(0, 0x7FF), st.integers(0, 0x1FFFFFFF).map(lambda i: i | CAN_EFF_FLAG),
                    st.integers(0, 2**32 - 1))


@st.composite
def _message(draw: st.DrawFn) -> tuple[bytes, bytes, bytes]:
    """One recvmmsg message: its mmsghdr, frame buffer and control buffer bytes."""
    fd = draw(st.booleans())  # a CAN FD frame, or a classic one
    msg_len = CANFD_MTU if fd else 16  # what CAN_RAW gives
    can_id = draw(_CAN_ID)
    length = draw(st.integers(0, 64 if fd else 15))
    payload = draw(st.binary(min_size=CANFD_MTU - 8, max_size=CANFD_MTU - 8))
    frame = struct.pack("=IB3x", can_id, length) + payload
    control = draw(_CONTROL)
    flags = draw(st.sampled_from([0, 0, socket.MSG_DONTROUTE, int(socket.MSG_CTRUNC)]))
    stale = draw(st.binary(min_size=_ANC_SIZE - len(control), max_size=_ANC_SIZE - len(control)))
    return _HEAD.pack(len(control), flags, msg_len), frame, control + stale


@given(st.lists(_message(), max_size=BATCH_MAX))
def test_a_batch_is_parsed_as_each_of_its_messages_alone(
        messages: list[tuple[bytes, bytes, bytes]]) -> None:
    # the general path, per message: _frame of its bytes and the control messages recvmsg
    # gives; so the batch parse must give the same frames and the same drop count
    ours, peer = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    try:
        batch, alone = RawCanSocket(ours, "vcan9"), RawCanSocket(ours, "vcan9")
        alone.kernel_drops = batch.kernel_drops = 7
        heads, data, control = (b"".join(part) for part in zip(*messages)) if messages \
            else (b"", b"", b"")
        expected = []
        for head, frame, ctrl in messages:
            control_len, _, msg_len = _HEAD.unpack(head)
            expected.append(alone._frame(frame[:msg_len], control_messages(ctrl[:control_len])))
        assert batch.parse(heads, data, control) == expected
        assert batch.kernel_drops == alone.kernel_drops
    finally:
        ours.close()
        peer.close()


def test_control_messages_are_what_recvmsg_gives(pair: tuple[RawCanSocket, socket.socket]) -> None:
    raw, peer = pair
    sock = raw._sock
    sock.setsockopt(socket.SOL_SOCKET, SCM_TIMESTAMPNS, 1)  # = SO_TIMESTAMPNS
    peer.send(CAN_FRAME.pack(0x123, 8, bytes(8)))
    size = socket.CMSG_SPACE(16) + socket.CMSG_SPACE(4)
    _, ancdata, _, _ = sock.recvmsg(CANFD_MTU, size, socket.MSG_PEEK)
    assert [kind for _, kind, _ in ancdata] == [SCM_TIMESTAMPNS]
    frames = raw.read_many(4)  # the same message, through recvmmsg
    seconds, nanoseconds = struct.unpack("@ll", ancdata[0][2])
    assert frames == [CanFrame(kernel_stamp_s(seconds, nanoseconds), 0x123, bytes(8), False,
                               "vcan9")]
    assert control_messages(_cmsg(*ancdata[0])) == ancdata


def test_a_batch_read_takes_what_is_queued_up_to_its_limit(
        pair: tuple[RawCanSocket, socket.socket]) -> None:
    raw, peer = pair
    raw._sock.setsockopt(socket.SOL_SOCKET, SCM_TIMESTAMPNS, 1)  # = SO_TIMESTAMPNS
    assert raw.read_many(8) == []
    sent = [(0x0CFF5080 + i % 3, bytes([i]) * (i % 9)) for i in range(BATCH_MAX + 10)]
    before = time.time()
    for ident, data in sent:
        peer.send(CAN_FRAME.pack(ident | CAN_EFF_FLAG, len(data), data.ljust(8, b"\0")))
    got = raw.read_many(5) + raw.read_many(1000) + raw.read_many(1000)
    assert raw.read_many(1000) == []
    assert [(f.arbitration_id, f.data, f.is_extended_id) for f in got] == \
        [(ident, data, True) for ident, data in sent]
    stamps = [f.timestamp_s for f in got]
    assert stamps == sorted(stamps) and before - 1.0 < stamps[0] <= time.time()


def test_a_skim_counts_what_it_read_before_an_error_and_raises_one_before_any(
        pair: tuple[RawCanSocket, socket.socket], monkeypatch: pytest.MonkeyPatch) -> None:
    # (the echo socket of rtrate.daemon.bcm counts a kernel job's frames with it: a link
    # going down while it reads must not lose the frames already read from the count)
    raw, peer = pair
    raw._sock.setsockopt(socket.SOL_SOCKET, SCM_TIMESTAMPNS, 1)  # = SO_TIMESTAMPNS
    for i in range(BATCH_MAX + 3):
        peer.send(CAN_FRAME.pack(0x0CFF5080 | CAN_EFF_FLAG, 8, bytes([i % 256]) * 8))
    real = raw._receive
    fail = [False, True]  # the first batch is read, then the socket reports ENETDOWN

    def receive(batch: object, limit: int) -> int:
        if fail and fail.pop(0):
            raise OSError(100, "Network is down")
        return real(batch, limit)  # type: ignore[arg-type]

    monkeypatch.setattr(raw, "_receive", receive)
    count, first, last = raw.skim()
    assert count == BATCH_MAX and first <= last
    assert raw.skim()[0] == 3  # the rest, the error having been reported
    fail.append(True)
    with pytest.raises(OSError, match="Network is down"):
        raw.skim()
