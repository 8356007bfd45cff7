"""A lean read and write of the SocketCAN socket python-can opened (the daemon's hot path).

python-can stays the owner of the bus: it opens and binds the socket, installs the kernel
receive filters and the error-frame mask, and shuts it down. Per frame, though, its
``recv`` costs a ``select`` plus a ``recvmsg``, a ``Message`` with a dozen validated
attributes and a software filter pass, and its ``send`` another ``select`` and a new
``Message``; under emulation (the gateway-class CPU of ``make test-vcan``) receiving was
the largest part of the daemon's CPU per sensor frame (bench/README.md, "Profile of the
live daemon"). Here receiving a frame is one ``poll`` (until the frame or the loop's next
deadline; it returns at once while frames are queued) and one ``recvmsg`` with
``MSG_DONTWAIT``, parsed with one ``struct`` unpack; sending is one ``struct`` pack and one
``send`` with ``MSG_DONTWAIT``. (The socket's own ``SO_RCVTIMEO`` would save the ``poll``,
but the kernel counts it in jiffies -- 4 ms steps at HZ=250 -- too coarse for a 10 ms
keep-alive held to ±2 ms.)

The kernel's receive stamp (``SO_TIMESTAMPNS``, which python-can enabled) becomes
:func:`kernel_stamp_s`: cut to the microsecond in integers as candump does, the double
nearest to the decimal ``seconds.micros`` -- the very value the candump -L line of the same
frame parses to, so a candump recording of what the daemon received replays with the
daemon's own times, bit for bit. ``SO_RXQ_OVFL`` is
switched on: a ``recvmsg`` then carries the socket's running count of frames the kernel
dropped because the receive queue was full, which is how a daemon that fell behind learns
how much it lost. (python-can's own ``recv`` expects a single control message and must not
be called on the socket afterwards; the daemon never does.)

struct can_frame (linux/can.h), 16 bytes: u32 can_id (flags in bits 29..31), u8 len,
3 bytes padding, 8 data bytes; struct canfd_frame is 72 bytes with 64 data bytes.
"""

from __future__ import annotations

import select
import socket
import struct

from rtrate.values import CanFrame

SO_RXQ_OVFL = 40  # asm-generic/socket.h
SCM_TIMESTAMPNS = 35  # = SO_TIMESTAMPNS
CAN_EFF_FLAG = 0x80000000
CAN_RTR_FLAG = 0x40000000
CAN_ERR_FLAG = 0x20000000
CAN_EFF_MASK = 0x1FFFFFFF
CAN_SFF_MASK = 0x7FF
CANFD_MTU = 72

_FRAME = struct.Struct("=IB3x")  # can_id, len; the data follows at offset 8
_TIMESPEC = struct.Struct("@ll")
_COUNT = struct.Struct("@I")
_ANC_SIZE = socket.CMSG_SPACE(_TIMESPEC.size) + socket.CMSG_SPACE(_COUNT.size)
_TX = struct.Struct("=IB3x8s")
_DONTWAIT = socket.MSG_DONTWAIT
_SOL_SOCKET = socket.SOL_SOCKET
_RTR_OR_ERR = CAN_RTR_FLAG | CAN_ERR_FLAG
_new_frame = tuple.__new__  # CanFrame(...) without NamedTuple's keyword handling


def kernel_stamp_s(seconds: int, nanoseconds: int) -> float:
    """A kernel timespec as seconds, cut to the microsecond as candump prints it.

    ``(s·10⁶ + ⌊ns/1000⌋) / 10⁶`` in exact integers, then one correctly rounded division:
    the double nearest to ``s.µµµµµµ``, what ``float()`` of candump's text gives. (python-can's
    ``seconds + nanoseconds * 1e-9`` is a double with 0.24 µs steps at today's epoch, so
    no rounding of it reproduces candump's microseconds; it also costs a decimal
    conversion per frame.)
    """
    return (seconds * 1_000_000 + nanoseconds // 1000) / 1e6


class RawCanSocket:
    """Frame I/O on python-can's bound CAN_RAW socket; see the module docstring."""

    def __init__(self, sock: socket.socket, channel: str) -> None:
        self._sock = sock
        self._channel = channel
        sock.setsockopt(_SOL_SOCKET, SO_RXQ_OVFL, 1)
        self._poll = select.poll()
        self._poll.register(sock.fileno(), select.POLLIN)
        # frames the kernel dropped because this socket's receive queue was full: the
        # kernel's running total since the socket was made (sent only when non-zero)
        self.kernel_drops = 0

    def read(self, timeout_s: float) -> CanFrame | None:
        """The next frame, waiting at most ``timeout_s``; None when none came in time.

        Raises OSError as the socket reports it (ENETDOWN when the link goes down, ...).
        """
        # poll counts in milliseconds and rounds up: a deadline is never met early
        if not self._poll.poll(timeout_s * 1e3):
            return None
        return self.read_queued()

    def read_queued(self) -> CanFrame | None:
        """The next frame if one is queued, else None (never blocks)."""
        try:
            raw, ancdata, _, _ = self._sock.recvmsg(CANFD_MTU, _ANC_SIZE, _DONTWAIT)
        except BlockingIOError:
            return None
        return self._frame(raw, ancdata)

    def _frame(self, raw: bytes, ancdata: list[tuple[int, int, bytes]]) -> CanFrame:
        can_id, length = _FRAME.unpack_from(raw)
        stamp = 0.0
        for level, kind, payload in ancdata:
            if level == _SOL_SOCKET:
                if kind == SCM_TIMESTAMPNS:
                    seconds, nanoseconds = _TIMESPEC.unpack_from(payload)
                    # kernel_stamp_s, inline: a call less per frame
                    stamp = (seconds * 1_000_000 + nanoseconds // 1000) / 1e6
                elif kind == SO_RXQ_OVFL:
                    self.kernel_drops = _COUNT.unpack_from(payload)[0]
        if not can_id & _RTR_OR_ERR:  # the common case, a data frame: two tests fewer
            extended = can_id >= CAN_EFF_FLAG
            ident = can_id & CAN_EFF_MASK if extended else can_id & CAN_SFF_MASK
            return _new_frame(CanFrame, (stamp, ident, raw[8:8 + length], extended,
                                         self._channel, False, False, len(raw) == CANFD_MTU))
        error = bool(can_id & CAN_ERR_FLAG)
        remote = bool(can_id & CAN_RTR_FLAG)
        extended = bool(can_id & CAN_EFF_FLAG) or error
        ident = can_id & (CAN_EFF_MASK if extended else CAN_SFF_MASK)
        return _new_frame(CanFrame, (stamp, ident, b"" if remote else raw[8:8 + length],
                                     extended, self._channel, error, remote,
                                     len(raw) == CANFD_MTU))

    def write(self, frame: CanFrame) -> None:
        """Queue ``frame`` for sending; OSError (EAGAIN, ENOBUFS, ...) when it cannot."""
        can_id = frame.arbitration_id | (CAN_EFF_FLAG if frame.is_extended_id else 0)
        data = frame.data
        self._sock.send(_TX.pack(can_id, len(data), data), _DONTWAIT)
