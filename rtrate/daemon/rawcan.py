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

Behind the bus, :meth:`RawCanSocket.read_many` takes what is queued with one ``recvmmsg``
(Linux; libc through ctypes, since Python's socket module has no ``recvmmsg``) instead of
a ``recvmsg`` per frame: under emulation a system call costs tens of µs, more than the
frame's parsing. The messages land in buffers made once; ``struct.iter_unpack`` reads
their frames and control messages, and a message of any other shape (CAN FD, an error or
remote frame, control messages not in the usual order) is parsed by :meth:`_frame`, the
path of a single read, from the same bytes, so both paths give the same frames
(tests/test_daemon_rawcan.py pins them). Where libc has no ``recvmmsg`` it reads frame by
frame.

struct can_frame (linux/can.h), 16 bytes: u32 can_id (flags in bits 29..31), u8 len,
3 bytes padding, 8 data bytes; struct canfd_frame is 72 bytes with 64 data bytes.
"""

from __future__ import annotations

import ctypes
import errno
import math
import os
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
_DONTWAIT = int(socket.MSG_DONTWAIT)
_SOL_SOCKET = socket.SOL_SOCKET
_RTR_OR_ERR = CAN_RTR_FLAG | CAN_ERR_FLAG
_new_frame = tuple.__new__  # CanFrame(...) without NamedTuple's keyword handling
CAN_MTU = 16
BATCH_MAX = 64  # frames per recvmmsg
_MSG_CTRUNC = int(socket.MSG_CTRUNC)  # a plain int: IntFlag arithmetic costs a call


class _IoVec(ctypes.Structure):
    _fields_ = [("base", ctypes.c_void_p), ("len", ctypes.c_size_t)]


class _MsgHdr(ctypes.Structure):
    _fields_ = [("name", ctypes.c_void_p), ("namelen", ctypes.c_uint32),
                ("iov", ctypes.c_void_p), ("iovlen", ctypes.c_size_t),
                ("control", ctypes.c_void_p), ("controllen", ctypes.c_size_t),
                ("flags", ctypes.c_int)]


class _MMsgHdr(ctypes.Structure):
    _fields_ = [("hdr", _MsgHdr), ("len", ctypes.c_uint)]


# struct cmsghdr: size_t cmsg_len, int cmsg_level, int cmsg_type; its data at CMSG_LEN(0)
_CMSG_HDR = struct.Struct("@NiI")
_CMSG_DATA = socket.CMSG_LEN(0)
_CMSG_ALIGN = socket.CMSG_SPACE(1) - _CMSG_DATA
_STAMP_LEN = socket.CMSG_LEN(_TIMESPEC.size)
_DROPS_AT = socket.CMSG_SPACE(_TIMESPEC.size)
_DROPS_LEN = socket.CMSG_LEN(_COUNT.size)


def _layout(*fields: tuple[int, str], size: int) -> struct.Struct:
    """A native struct of ``fields`` (offset, format) in offset order, padded to ``size``."""
    text, at = "@", 0
    for offset, form in fields:
        text += f"{offset - at}x{form}"
        at = offset + struct.calcsize("@" + form)
    layout = struct.Struct(f"{text}{size - at}x")
    assert layout.size == size, (text, size)
    return layout


# The three views of message i of a recvmmsg: its header's controllen, flags and msg_len
# (struct mmsghdr); its frame's can_id, len and first 8 data bytes; its control bytes as the
# kernel lays them out for this socket (SCM_TIMESTAMPNS, then SO_RXQ_OVFL if not zero).
_HEAD = _layout((_MsgHdr.controllen.offset, "N"), (_MsgHdr.flags.offset, "i"),
                (_MMsgHdr.len.offset, "I"), size=ctypes.sizeof(_MMsgHdr))
_DATA = _layout((0, "I"), (4, "B"), (8, "8s"), size=CANFD_MTU)
_CTRL = _layout((0, "NiI"), (_CMSG_DATA, "ll"), (_DROPS_AT, "NiI"),
                (_DROPS_AT + _CMSG_DATA, "I"), size=_ANC_SIZE)


def _libc_recvmmsg() -> ctypes._CFuncPtr | None:  # type: ignore[name-defined]
    try:
        call = ctypes.CDLL(None, use_errno=True).recvmmsg
    except (OSError, AttributeError):
        return None
    call.argtypes = (ctypes.c_int, ctypes.c_void_p, ctypes.c_uint, ctypes.c_int, ctypes.c_void_p)
    call.restype = ctypes.c_int
    return call


_RECVMMSG = _libc_recvmmsg()


def control_messages(control: bytes) -> list[tuple[int, int, bytes]]:
    """The ``(level, type, data)`` list ``socket.recvmsg`` gives for a message's control bytes."""
    out = []
    at = 0
    while at + _CMSG_HDR.size <= len(control):
        length, level, kind = _CMSG_HDR.unpack_from(control, at)
        if length < _CMSG_DATA or at + length > len(control):
            break
        out.append((level, kind, control[at + _CMSG_DATA:at + length]))
        at += (length + _CMSG_ALIGN - 1) & ~(_CMSG_ALIGN - 1)
    return out


class _Batch:
    """recvmmsg's buffers, made once: BATCH_MAX messages of CANFD_MTU bytes and _ANC_SIZE
    control bytes each, their iovecs and headers, and a copy of the headers as they are
    before a call (the kernel writes each used header's lengths and flags)."""

    def __init__(self) -> None:
        n = BATCH_MAX
        self.data = ctypes.create_string_buffer(n * CANFD_MTU)
        self.control = ctypes.create_string_buffer(n * _ANC_SIZE)
        self.iov = (_IoVec * n)()
        self.headers = (_MMsgHdr * n)()
        data, control = ctypes.addressof(self.data), ctypes.addressof(self.control)
        for i in range(n):
            self.iov[i].base, self.iov[i].len = data + i * CANFD_MTU, CANFD_MTU
            hdr = self.headers[i].hdr
            hdr.iov, hdr.iovlen = ctypes.addressof(self.iov[i]), 1
            hdr.control, hdr.controllen = control + i * _ANC_SIZE, _ANC_SIZE
        self.pristine = ctypes.create_string_buffer(bytes(self.headers), ctypes.sizeof(self.headers))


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
        self._fd = sock.fileno()
        self._batch = _Batch() if _RECVMMSG is not None else None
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

    def read_many(self, limit: int) -> list[CanFrame]:
        """Up to ``limit`` queued frames (at most BATCH_MAX), in order; [] when none is queued.

        Never blocks; OSError as :meth:`read_queued` raises it.
        """
        batch = self._batch
        if batch is None:
            frames: list[CanFrame] = []
            while len(frames) < limit and (frame := self.read_queued()) is not None:
                frames.append(frame)
            return frames
        count = self._receive(batch, min(limit, BATCH_MAX))
        if not count:
            return []
        return self.parse(ctypes.string_at(batch.headers, count * ctypes.sizeof(_MMsgHdr)),
                          ctypes.string_at(batch.data, count * CANFD_MTU),
                          ctypes.string_at(batch.control, count * _ANC_SIZE))

    def _receive(self, batch: _Batch, limit: int) -> int:
        """One recvmmsg of up to ``limit`` queued messages into ``batch``; 0 when none."""
        # the kernel wrote the lengths and flags of the headers it used: back to the buffers'
        ctypes.memmove(batch.headers, batch.pristine, limit * ctypes.sizeof(_MMsgHdr))
        while True:
            count = _RECVMMSG(self._fd, batch.headers, limit, _DONTWAIT, None)  # type: ignore[misc]
            if count >= 0:
                return int(count)
            code = ctypes.get_errno()
            if code in (errno.EAGAIN, errno.EWOULDBLOCK):
                return 0
            if code != errno.EINTR:
                raise OSError(code, os.strerror(code))

    def skim(self) -> tuple[int, float, float]:
        """Empty the queue without making frames: how many it held, and the kernel stamps of
        the first and the last (NaN when none, or when a message carries no stamp). Never
        blocks; OSError as :meth:`read_queued` raises it, but only before a frame was read:
        an error after some (a link going down meanwhile; the socket reports it once) ends
        the skim with those, so they are never lost from the count."""
        batch = self._batch
        count, first, last = 0, math.nan, math.nan
        if batch is None:
            while True:
                try:
                    frame = self.read_queued()
                except OSError:
                    if count:
                        break
                    raise
                if frame is None:
                    break
                first = frame.timestamp_s if count == 0 else first
                last = frame.timestamp_s
                count += 1
            return count, first, last
        while True:
            try:
                got = self._receive(batch, BATCH_MAX)
            except OSError:
                if count:
                    break
                raise
            if not got:
                break
            if count == 0:
                first = self._stamp_of(batch, 0)
            last = self._stamp_of(batch, got - 1)
            count += got
        return count, first, last

    @staticmethod
    def _stamp_of(batch: _Batch, i: int) -> float:
        """The SCM_TIMESTAMPNS stamp of message ``i`` of the last recvmmsg, NaN if none."""
        control = ctypes.string_at(ctypes.addressof(batch.control) + i * _ANC_SIZE, _ANC_SIZE)
        stamp_len, level, kind, seconds, nanoseconds, _, _, _, _ = _CTRL.unpack(control)
        if stamp_len != _STAMP_LEN or level != _SOL_SOCKET or kind != SCM_TIMESTAMPNS:
            return math.nan
        return kernel_stamp_s(seconds, nanoseconds)

    def parse(self, heads: bytes, data: bytes, control: bytes) -> list[CanFrame]:
        """The frames of a recvmmsg's messages: their headers (struct mmsghdr each), frame
        buffers (CANFD_MTU bytes each) and control buffers (_ANC_SIZE bytes each).

        The usual message -- a classic data frame, its stamp and maybe the drop count laid
        out as this socket's kernel lays them out -- is read here; any other goes to
        :meth:`_frame` with the control messages ``recvmsg`` would have given.
        """
        channel = self._channel
        frames: list[CanFrame] = []
        append = frames.append
        drops = -1
        for i, ((control_len, flags, msg_len), (can_id, length, payload),
                (stamp_len, level, kind, seconds, nanoseconds, drops_len, drops_level,
                 drops_kind, dropped)) in enumerate(zip(
                    _HEAD.iter_unpack(heads), _DATA.iter_unpack(data),
                    _CTRL.iter_unpack(control))):
            if (msg_len == CAN_MTU and not can_id & _RTR_OR_ERR and length <= 8
                    and not flags & _MSG_CTRUNC and control_len >= _STAMP_LEN
                    and stamp_len == _STAMP_LEN and level == _SOL_SOCKET
                    and kind == SCM_TIMESTAMPNS):
                if (control_len >= _DROPS_AT + _DROPS_LEN and drops_len == _DROPS_LEN
                        and drops_level == _SOL_SOCKET and drops_kind == SO_RXQ_OVFL):
                    drops = dropped
                extended = can_id >= CAN_EFF_FLAG
                # kernel_stamp_s and _frame's data frame, inline
                append(_new_frame(CanFrame, (
                    (seconds * 1_000_000 + nanoseconds // 1000) / 1e6,
                    can_id & CAN_EFF_MASK if extended else can_id & CAN_SFF_MASK,
                    payload if length == 8 else payload[:length], extended, channel,
                    False, False, False)))
            else:
                if drops >= 0:
                    self.kernel_drops = drops
                    drops = -1
                at = i * _ANC_SIZE
                append(self._frame(data[i * CANFD_MTU:i * CANFD_MTU + msg_len],
                                   control_messages(control[at:at + control_len])))
        if drops >= 0:
            self.kernel_drops = drops
        return frames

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
