"""Keep-alives from the kernel while the inputs are idle: one CAN_BCM transmit job at a time.

Idle, the daemon's outputs are a BRAKE_RATE keep-alive every 10 ms and the RTRATE_DIAG
pages every 100 ms. Waking every 10 ms to send a keep-alive costs more CPU than the idle
budget on a gateway-class core (bench/README.md, "Idle"). SocketCAN's broadcast manager
(CAN_BCM) sends a sequence of frames from a kernel timer, so the loop hands it the
keep-alives its output clock will emit until the next DIAG page (they differ in their alive
counter and CRC: one frame each) and sleeps until then (rtrate.daemon.service).

What this relies on, from the kernel's net/can/bcm.c (Linux 4.x to 6.x):

* ``TX_SETUP`` with ``SETTIMER | STARTTIMER`` sends the job's first frame at once
  (STARTTIMER implies TX_ANNOUNCE), then the next one every ``ival1`` while ``count`` is
  above zero; with ``ival2`` zero the job ends after ``count`` frames. Each transmission,
  the first one included, takes ``count`` down by one.
* The timer is re-armed from the instant the previous frame went out, so frame j (from 0)
  goes out no earlier than T + j·ival1, T the instant of the TX_SETUP call; the period is
  stretched by the timer's latency (about 0.4 ms per 10 ms under qemu's emulation). The
  sender learns that stretch from the stamps of the frames it hears back (below) and
  shortens the next job's ival1 by it, so the keep-alives keep their period.
* ``TX_READ`` answers at once with ``TX_STATUS`` carrying the job's ``count``: the frames
  sent so far are the frames given minus ``count``. ``TX_DELETE`` cancels the timer and
  waits for a running transmission to finish.

Stopping a running job exactly (:meth:`CyclicSender.stop`): TX_READ, then TX_DELETE. The
count says how many frames the kernel tried to send, and one more may have gone out between
the two calls, but not before its earliest time (T + a·ival1, a the frames tried). A CAN_RAW
socket on the same interface decides: the kernel loops every frame sent back to the host's
other sockets, so it hears the job's frames (its filter lets them in only while a job runs),
and a frame the kernel could not send (the link went down) is not heard. Only when that
socket cannot be read is a stop reported as ambiguous and the frame that may have gone out
counted as sent: the receivers then see the alive counter step by 2 (one frame lost, still
valid, CAN-MATRIX.md) if it had not, where counting it as unsent would have sent a repeated
counter. On a controller that echoes a frame only once it is on the wire, an echo later
than ECHO_WAIT_S is taken for a frame not sent.
"""

from __future__ import annotations

import math
import select
import socket
import struct
import time
from collections.abc import Callable, Sequence
from typing import NamedTuple, Protocol

from rtrate.daemon.rawcan import RawCanSocket

MAX_FRAMES = 256  # MAX_NFRAMES in net/can/bcm.c: frames per job
CAN_EFF_FLAG = 0x80000000
CAN_RTR_FLAG = 0x40000000
CAN_EFF_MASK = 0x1FFFFFFF
CAN_SFF_MASK = 0x7FF
# the longest a stop waits to hear back a frame the kernel may have sent just before it:
# the loopback is delivered right after the timer's softirq that sent the frame
ECHO_WAIT_S = 0.002
SO_TIMESTAMPNS = 35  # asm-generic/socket.h (Python's socket module does not name it)
# struct bcm_msg_head (linux/can/bcm.h): opcode, flags, count, ival1 and ival2 (struct
# bcm_timeval: two longs each), can_id, nframes; its frames[] are 8-byte aligned
_HEAD = struct.Struct("@3I4l2I")
_HEAD_SIZE = (_HEAD.size + 7) & ~7
_PAD = bytes(_HEAD_SIZE - _HEAD.size)
_FRAME = struct.Struct("=IB3x8s")  # struct can_frame
_COUNT = struct.Struct("@3I")  # opcode, flags, count of a TX_STATUS reply
_RULE = struct.Struct("=II")  # struct can_filter: can_id, can_mask


class Stopped(NamedTuple):
    """What a stopped job sent: its first ``sent`` frames; ``ambiguous``: one of them
    (the last) may not have gone out (see the module docstring)."""

    sent: int
    ambiguous: bool


class Cyclic(Protocol):
    """A kernel sender of frame sequences (:class:`CyclicSender`; a fake in the tests)."""

    def start(self, can_id: int, extended: bool, payloads: Sequence[bytes], period_s: float) -> None:
        """Send ``payloads[0]`` now and the next one every ``period_s``, then stop."""
        ...

    def finished(self) -> bool:
        """True when the job has sent all its frames (or there is none)."""
        ...

    def stop(self) -> Stopped:
        """End the job (if one runs); how many of its frames went out."""
        ...

    def close(self) -> None:
        """End the job and release the sender."""
        ...


class CyclicSender:
    """One CAN_BCM socket on ``channel`` running at most one transmit job, and a CAN_RAW
    socket that hears the job's frames (the kernel loops every frame sent back to the other
    sockets of the host) to settle a stop the count alone cannot; OSError when the kernel
    has no CAN_BCM (``EPROTONOSUPPORT``) or the interface is gone (``ENODEV``)."""

    def __init__(self, channel: str, monotonic: Callable[[], float] = time.monotonic) -> None:
        self._monotonic = monotonic
        self._sock = socket.socket(socket.AF_CAN, socket.SOCK_DGRAM, socket.CAN_BCM)
        self._echo = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        try:
            self._sock.connect((channel,))
            self._echo.setblocking(False)
            self._echo.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
            self._heard_frames = RawCanSocket(self._echo, channel)
            self._hear(None)  # nothing until a job runs
            self._echo.bind((channel,))
        except OSError:
            self._sock.close()
            self._echo.close()
            raise
        self._poll = select.poll()
        self._poll.register(self._echo.fileno(), select.POLLIN)
        # how much the kernel's timer stretches each period (its latency), learnt from the
        # stamps of the frames heard back; the next job's interval is shortened by as much
        self.lag_s = 0.0
        self._interval_s = 0.0
        self._can_id = 0
        self._frames = 0  # frames of the running job; 0: none
        self._started_at = 0.0  # monotonic instant just before its TX_SETUP
        self._period_s = 0.0

    def start(self, can_id: int, extended: bool, payloads: Sequence[bytes], period_s: float) -> None:
        """Send ``payloads[0]`` now and the next one every ``period_s`` (8-byte payloads at
        most, 1 to MAX_FRAMES of them); a running job is stopped first (:meth:`stop`)."""
        if not 1 <= len(payloads) <= MAX_FRAMES:
            raise ValueError(f"a job has 1 to {MAX_FRAMES} frames, not {len(payloads)}")
        if self._frames:
            self.stop()
        raw_id = can_id | (CAN_EFF_FLAG if extended else 0)
        micros = max(1, round((period_s - self.lag_s) * 1e6))
        head = _HEAD.pack(socket.CAN_BCM_TX_SETUP,
                          socket.CAN_BCM_SETTIMER | socket.CAN_BCM_STARTTIMER,
                          len(payloads), micros // 1_000_000, micros % 1_000_000, 0, 0,
                          raw_id, len(payloads))
        body = b"".join(_FRAME.pack(raw_id, len(data), data) for data in payloads)
        self._hear(raw_id)
        self._started_at = self._monotonic()
        self._sock.send(head + _PAD + body)
        self._can_id, self._frames, self._period_s = raw_id, len(payloads), period_s
        self._interval_s = micros / 1e6

    def finished(self) -> bool:
        """True when the running job has sent all its frames, or none runs (TX_READ)."""
        return not self._frames or self._count_left() == 0

    def stop(self) -> Stopped:
        """End the running job; how many of its frames went out (Stopped(0, False) if none).

        The count read before the delete says how many the kernel tried to send; one more
        may have gone out between the read and the delete when that returned after the
        frame's earliest time. The frames heard back decide (after waiting up to
        ECHO_WAIT_S for the last ones): a frame the kernel could not send (the link went
        down) is not heard. Only if the echo socket cannot be read is the stop reported as
        ``ambiguous`` and the frame that may have gone out counted as sent.
        """
        frames = self._frames
        if not frames:
            return Stopped(0, False)
        self._frames = 0
        heard = (0, math.nan, math.nan)
        try:
            tried = frames - self._count_left()
            self._command(socket.CAN_BCM_TX_DELETE)
            # frame number `tried` (from 0) may have gone out between the read and the delete
            maybe = tried < frames and self._monotonic() >= self._started_at + tried * self._interval_s
            try:
                heard = self._heard(tried + maybe)
            except OSError:
                return Stopped(tried + maybe, maybe)
            return Stopped(min(heard[0], tried + maybe), False)
        finally:
            self._hear(None)
            self._learn_lag(*heard)

    def close(self) -> None:
        """Stop the job and close the sockets (closing alone would also end the job)."""
        try:
            if self._frames:
                self.stop()
        finally:
            self._sock.close()
            self._echo.close()

    def _count_left(self) -> int:
        """The running job's ``count`` (frames not yet sent), by TX_READ. A link that went
        down leaves its error on the socket, reported once by the next receive: read twice."""
        for attempt in (1, 2):
            self._command(socket.CAN_BCM_TX_READ)
            try:
                reply = self._sock.recv(_HEAD_SIZE + MAX_FRAMES * _FRAME.size, socket.MSG_DONTWAIT)
            except OSError:
                if attempt == 2:
                    raise
                continue
            opcode, _, count = _COUNT.unpack_from(reply)
            if opcode == socket.CAN_BCM_TX_STATUS:
                return int(count)
        raise OSError(f"CAN_BCM answered TX_READ with opcode {opcode}, not TX_STATUS")

    def _command(self, opcode: int) -> None:
        self._sock.send(_HEAD.pack(opcode, 0, 0, 0, 0, 0, 0, self._can_id, 0) + _PAD)

    def _hear(self, raw_id: int | None) -> None:
        """Let the echo socket hear ``raw_id`` (None: nothing) and empty its queue."""
        mask = CAN_EFF_MASK | CAN_EFF_FLAG | CAN_RTR_FLAG
        if raw_id is not None and not raw_id & CAN_EFF_FLAG:
            mask = CAN_SFF_MASK | CAN_EFF_FLAG | CAN_RTR_FLAG
        rule = b"" if raw_id is None else _RULE.pack(raw_id, mask)
        self._echo.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER, rule)
        self._drain()

    def _drain(self) -> None:
        try:
            self._heard_frames.skim()
        except OSError:
            pass

    def _heard(self, wanted: int) -> tuple[int, float, float]:
        """How many of the job's frames the echo socket heard, and the stamps of the first
        and the last, waiting up to ECHO_WAIT_S for ``wanted`` of them; OSError when it
        cannot be read."""
        count, first, last = self._heard_frames.skim()
        deadline = self._monotonic() + ECHO_WAIT_S
        while count < wanted and (left := deadline - self._monotonic()) > 0.0:
            self._poll.poll(left * 1e3)
            more, head, last_more = self._heard_frames.skim()
            if more:
                first = head if count == 0 else first
                count, last = count + more, last_more
        return count, first, last

    def _learn_lag(self, count: int, first_s: float, last_s: float) -> None:
        """From the stamps of a job's first and last frames heard back: how much longer than
        its interval the kernel took per frame; the next job's interval is shortened by that
        (at most by a fifth of the period)."""
        if count < 3 or not math.isfinite(last_s - first_s):
            return
        per_frame = (last_s - first_s) / (count - 1)
        lag = per_frame - self._interval_s  # this job's, with its interval
        self.lag_s = min(max(0.0, 0.5 * (self.lag_s + lag)), 0.2 * self._period_s)
