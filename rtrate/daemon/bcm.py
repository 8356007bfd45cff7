"""Idle frames from the kernel while the inputs are idle: cyclic CAN_BCM transmit jobs.

Idle, the daemon's outputs are a BRAKE_RATE keep-alive every 10 ms and an RTRATE_DIAG page
every 20 ms. Waking for each costs more CPU than the idle budget on a gateway-class core
(bench/README.md, "Idle"). SocketCAN's broadcast manager (CAN_BCM) sends a sequence of
frames from a kernel timer, cycling through it. Idle, the keep-alives differ only in their
alive counter (4 bits) and CRC, so sixteen frames repeat for as long as the silence lasts,
and the DIAG pages only in their page and alive counter, so eighty do: the loop hands each
sequence to a sender of its own once, at the message's first idle frame, and the job runs
until a frame arrives (rtrate.daemon.service). There is no job's end to hand over, so the
kernel's timer alone sets the frames' period.

What this relies on, from the kernel's net/can/bcm.c (Linux 4.x to 6.x):

* ``TX_SETUP`` with ``SETTIMER | STARTTIMER``, ``count`` 0 and an ``ival2`` sends the
  job's first frame at once (STARTTIMER implies TX_ANNOUNCE), then the next one every
  ``ival2``, from the first again after the last, until ``TX_DELETE``.
* The timer is re-armed from the instant its handler runs, so each period is stretched by
  the timer's latency (about 0.4 ms per 10 ms under qemu's emulation). The sender hears
  its frames back (below) and steers (:meth:`CyclicSender.steer`): it holds frame j at
  the first frame's time + j·period by shortening ``ival2`` by the latency it measured
  and by a share of the phase error. A ``TX_SETUP`` of the running job with ``SETTIMER``
  but not STARTTIMER, and the same number of frames, changes the interval from the next
  frame on without restarting the timer or the sequence.
* ``TX_SETUP`` with ``SETTIMER`` and both intervals zero cancels the timer (waiting for a
  running transmission) and keeps the job; ``TX_DELETE`` then removes it.
* With procfs, ``/proc/net/can-bcm/<socket inode>`` lists the socket's jobs, each with
  "# sent N": the frames the kernel handed to the interface (``frames_abs``; Linux 6.1
  counts only those ``can_send`` took, as a vCAN test with the link down and up shows).

Counting what a job sent (:meth:`CyclicSender.stop`): the stop halts the job's timer and
reads the kernel's own count from procfs, which no delay of the loopback can make wrong.
The echoes count instead where procfs does not say (the shipped systemd units hide
/proc/net: ``ProcSubset=pid``), and where the link went down during the job: the kernel
counts a frame it handed to an interface that is going down, which can still drop it
(vcan drops the loopback of a link no longer running, so candump never sees it). A
CAN_RAW socket on the same interface hears the job's frames (the kernel loops every frame
sent back to the host's other sockets; its filter lets them in only while a job runs),
and the frames its full queue dropped (a loop that did not read it for seconds) count
too; a frame the kernel could not send is not heard. After the halt, a frame sent just
before it may not have been looped back yet: when one was due, the stop waits up to
ECHO_WAIT_S for it (in the emulated guest beside two CPU hogs that count once came one
short, most likely an echo later than that: the frame is then sent again by the loop,
and the bus carries one alive counter twice). Only when that socket cannot be read is a
stop reported as ambiguous, with the frame
that may have gone out counted as sent: the receivers then see the alive counter step by
2 (one frame lost, still valid, CAN-MATRIX.md) if it had not, where counting it as unsent
would have sent a repeated counter. On a controller that echoes a frame only once it is on
the wire, an echo later than ECHO_WAIT_S is taken for a frame not sent.
"""

from __future__ import annotations

import math
import os
import re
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
# a frame is taken as possibly sent from this long before its earliest time (the stamp of
# the frame before it is taken a little after the timer's handler ran)
DUE_MARGIN_S = 0.0005
# how often a running job is re-timed, at most (at the loop's wake-ups; idle the loop wakes
# once a second, so this bounds only a loop woken more often): the phase error a change
# of the timer's latency builds up between two steers grows with it
STEER_PERIOD_S = 0.1
FIRST_STEER_S = 0.05  # the first time, this soon after the start: its latency is learnt then
STEER_FRAMES = 10  # a phase error is taken out over two steers' worth of frames, at least this
STEER_STEP_S = 2e-6  # a smaller change of the interval is not worth a TX_SETUP
SO_TIMESTAMPNS = 35  # asm-generic/socket.h (Python's socket module does not name it)
SO_MEMINFO = 55  # asm-generic/socket.h: u32 sk_meminfo[SK_MEMINFO_VARS] (linux/sock_diag.h)
SK_MEMINFO_DROPS = 8
_MEMINFO = struct.Struct("=9I")
# struct bcm_msg_head (linux/can/bcm.h): opcode, flags, count, ival1 and ival2 (struct
# bcm_timeval: two longs each), can_id, nframes; its frames[] are 8-byte aligned
_HEAD = struct.Struct("@3I4l2I")
_HEAD_SIZE = (_HEAD.size + 7) & ~7
_PAD = bytes(_HEAD_SIZE - _HEAD.size)
_FRAME = struct.Struct("=IB3x8s")  # struct can_frame
_RULE = struct.Struct("=II")  # struct can_filter: can_id, can_mask
# a transmit job's line in /proc/net/can-bcm/<inode> (net/can/bcm.c, bcm_proc_show)
_SENT = re.compile(r"^tx_op: .*# sent (\d+)$", re.MULTILINE)


class Stopped(NamedTuple):
    """What a stopped job sent: its first ``sent`` frames (counting on from the first of
    its sequence after the last); ``ambiguous``: one of them (the last) may not have gone
    out (see the module docstring)."""

    sent: int
    ambiguous: bool


class Cyclic(Protocol):
    """A kernel sender of a cyclic frame sequence (:class:`CyclicSender`; a fake in the tests)."""

    def start(self, can_id: int, extended: bool, payloads: Sequence[bytes], period_s: float) -> None:
        """Send ``payloads[0]`` now and the next one every ``period_s``, cycling, until stopped."""
        ...

    def steer(self) -> None:
        """Hold the running job to its period (cheap; the loop calls it when it wakes)."""
        ...

    def stop(self) -> Stopped:
        """End the job (if one runs); how many frames it sent."""
        ...

    def close(self) -> None:
        """End the job and release the sender."""
        ...


class CyclicSender:
    """One CAN_BCM socket on ``channel`` running at most one cyclic transmit job, and a
    CAN_RAW socket that hears the job's frames (the kernel loops every frame sent back to
    the other sockets of the host) to count them and to steer the job's timer; OSError when
    the kernel has no CAN_BCM (``EPROTONOSUPPORT``) or the interface is gone (``ENODEV``).

    Steering: with frame j heard at s_j and the first at s_0, the phase error is
    e = s_j − (s_0 + j·T) (T the period), the latency λ the mean interval since the last
    steer minus the interval set, and the interval set next  ival = T − λ − e/n, with n
    twice the frames since the last steer or until the next one at the soonest (at least
    STEER_FRAMES), kept within [T/2, T]: a drift of λ is taken out, and about half the error
    by the next steer (the latency under emulation varies by tenths of a millisecond from
    steer to steer: a harder correction overshoots).
    """

    def __init__(self, channel: str, monotonic: Callable[[], float] = time.monotonic,
                 wall: Callable[[], float] = time.time) -> None:
        """``wall``: the clock of the kernel's receive stamps (CLOCK_REALTIME)."""
        self._monotonic = monotonic
        self._wall = wall
        self._sock = socket.socket(socket.AF_CAN, socket.SOCK_DGRAM, socket.CAN_BCM)
        self._echo = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        try:
            self._sock.connect((channel,))
            # (bcm_connect names the socket's procfs entry after its inode)
            self._proc_path = f"/proc/net/can-bcm/{os.fstat(self._sock.fileno()).st_ino}"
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
        # stamps of the frames heard back; kept from job to job
        self.lag_s = 0.0
        self.steers = 0  # interval changes made (TX_SETUP of the running job)
        self._running = False
        self._raw_id = 0
        self._body = b""  # the running job's frames, as TX_SETUP gave them
        self._nframes = 0
        self._period_s = 0.0
        self._interval_s = 0.0  # the interval the kernel runs the job with now
        self._started_wall = math.nan
        self._heard = 0  # frames of the running job heard back
        self._first_s = math.nan  # the stamps of its first and of its last heard frame
        self._last_s = math.nan
        self._steered = (0, math.nan)  # (frames heard, last stamp) at the last steer
        self._steer_at = math.inf
        self._drops_seen = 0  # the echo socket's drop count, as last read
        self._lost_since_steer = False
        self._link_went_down = False  # the echo socket reported the link down during the job

    def start(self, can_id: int, extended: bool, payloads: Sequence[bytes], period_s: float) -> None:
        """Send ``payloads[0]`` now and the next one every ``period_s``, from the first again
        after the last, until :meth:`stop` (8-byte payloads at most, 1 to MAX_FRAMES of
        them); a running job is stopped first."""
        if not 1 <= len(payloads) <= MAX_FRAMES:
            raise ValueError(f"a job has 1 to {MAX_FRAMES} frames, not {len(payloads)}")
        if self._running:
            self.stop()
        raw_id = can_id | (CAN_EFF_FLAG if extended else 0)
        self._raw_id, self._nframes, self._period_s = raw_id, len(payloads), period_s
        self._body = b"".join(_FRAME.pack(raw_id, len(data), data) for data in payloads)
        self._hear(raw_id)
        self._heard, self._first_s, self._last_s = 0, math.nan, math.nan
        self._drops_seen, self._lost_since_steer = self._echo_drops(), False
        self._link_went_down = False
        self._steered = (0, math.nan)
        self._started_wall = self._wall()
        self._setup(socket.CAN_BCM_SETTIMER | socket.CAN_BCM_STARTTIMER, period_s - self.lag_s)
        self._running = True
        self._steer_at = self._monotonic() + FIRST_STEER_S

    def steer(self) -> None:
        """Every STEER_PERIOD_S (else nothing): count the frames heard since the last time
        and re-time the job (see the class docstring). OSError as the sockets report it."""
        now = self._monotonic()
        if now < self._steer_at:  # (also when no job runs: then it is inf)
            return
        self._steer_at = now + STEER_PERIOD_S
        self._listen()
        if self._lost_since_steer:  # (the next one measures from the first frame)
            self._lost_since_steer = False
            return
        if self._heard < 2:
            return
        period, j, last = self._period_s, self._heard - 1, self._last_s
        before, before_s = self._steered if self._steered[0] else (0, self._first_s)
        if j - before >= 3 and math.isfinite(last - before_s):
            # λ = mean interval since the last steer (or the first frame) − the interval the
            # kernel had; averaged (under emulation a new job's first frames lag most: the
            # emulator translates the timer's code on its first runs)
            lag = (last - before_s) / (j - before) - self._interval_s
            self.lag_s = min(max(0.0, 0.5 * (self.lag_s + lag)), 0.2 * period)
        self._steered = (j, last)
        error = last - (self._first_s + j * period)
        if not math.isfinite(error):
            return
        # ival = T − λ − e/n, n: two steers' worth of frames (since the last one, or until
        # the next at the soonest), within [T/2, T]
        spread = 2 * max(j - before, round(STEER_PERIOD_S / period), STEER_FRAMES // 2)
        interval = min(max(period - self.lag_s - error / spread, 0.5 * period), period)
        if abs(interval - self._interval_s) >= STEER_STEP_S:
            self._setup(socket.CAN_BCM_SETTIMER, interval)
            self.steers += 1

    def stop(self) -> Stopped:
        """End the running job; how many frames it sent (Stopped(0, False) if none ran).

        The kernel's count once the timer is halted (procfs, see the module docstring);
        without it the frames heard back, after waiting up to ECHO_WAIT_S for one that may
        have gone out just before the halt (one was due: the last heard + the interval).
        Only if the echo socket cannot be read then is the stop ``ambiguous``, that frame
        counted as sent.
        """
        if not self._running:
            return Stopped(0, False)
        self._running = False
        self._steer_at = math.inf
        try:
            self._tx_setup(socket.CAN_BCM_SETTIMER, 0)  # both intervals 0: the timer halts
            halted = self._wall()
            sent = self._kernel_count()
            self._command(socket.CAN_BCM_TX_DELETE)
            try:
                self._listen()
                # the kernel's count, unless the link went down meanwhile (see the module
                # docstring): the echoes then count what went out
                if sent is not None and not self._link_went_down:
                    return Stopped(sent, False)
                if self._due_by(halted):
                    self._await_one()
            except OSError:
                maybe = self._due_by(halted)
                return Stopped(self._heard + maybe, maybe)
            return Stopped(self._heard, False)
        finally:
            self._hear(None)

    def close(self) -> None:
        """Stop the job and close the sockets (closing alone would also end the job)."""
        try:
            if self._running:
                self.stop()
        finally:
            self._sock.close()
            self._echo.close()

    def _kernel_count(self) -> int | None:
        """The frames the kernel sent for the job ("# sent" in procfs), or None where procfs
        does not say (not mounted, another format)."""
        try:
            with open(self._proc_path, encoding="ascii", errors="replace") as entry:
                text = entry.read()
        except OSError:
            return None
        counts = _SENT.findall(text)
        return int(counts[0]) if len(counts) == 1 else None

    def _setup(self, flags: int, interval_s: float) -> None:
        """TX_SETUP of the job's frames with ``flags``, count 0, ival2 ``interval_s``."""
        micros = max(1, round(interval_s * 1e6))
        self._tx_setup(flags, micros)
        self._interval_s = micros / 1e6

    def _tx_setup(self, flags: int, ival2_us: int) -> None:
        """The TX_SETUP message itself: the job's frames, count 0, ival2 ``ival2_us``."""
        head = _HEAD.pack(socket.CAN_BCM_TX_SETUP, flags, 0, 0, 0,
                          ival2_us // 1_000_000, ival2_us % 1_000_000, self._raw_id, self._nframes)
        self._sock.send(head + _PAD + self._body)

    def _command(self, opcode: int) -> None:
        self._sock.send(_HEAD.pack(opcode, 0, 0, 0, 0, 0, 0, self._raw_id, 0) + _PAD)

    def _hear(self, raw_id: int | None) -> None:
        """Let the echo socket hear ``raw_id`` (None: nothing) and empty its queue."""
        mask = CAN_EFF_MASK | CAN_EFF_FLAG | CAN_RTR_FLAG
        if raw_id is not None and not raw_id & CAN_EFF_FLAG:
            mask = CAN_SFF_MASK | CAN_EFF_FLAG | CAN_RTR_FLAG
        rule = b"" if raw_id is None else _RULE.pack(raw_id, mask)
        self._echo.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER, rule)
        try:
            self._heard_frames.skim()
        except OSError:
            pass

    def _listen(self) -> None:
        """Count the job's frames heard back since the last call; OSError when the echo
        socket cannot be read."""
        heard_frames = self._heard_frames
        try:
            count, first, last = heard_frames.skim()
        except OSError:  # a link that went down leaves its error on it, reported once
            self._link_went_down = True
            count, first, last = heard_frames.skim()
        if count:
            if self._heard == 0:
                self._first_s = first
            self._heard += count
            self._last_s = last
        # frames its full queue could not take (a loop stalled for seconds): sent all the
        # same; the last stamp may then be an earlier frame's, so that steer is skipped
        drops = self._echo_drops()
        lost = drops - self._drops_seen
        if lost > 0:
            self._drops_seen = drops
            self._heard += lost
            self._steered = (0, math.nan)
            self._lost_since_steer = True

    def _echo_drops(self) -> int:
        """Frames the echo socket's full queue dropped since it was made (SO_MEMINFO: the
        frames queued after a drop carry the count, but a stalled reader's queue holds
        only frames from before it, so the count is read from the socket itself)."""
        info = self._echo.getsockopt(socket.SOL_SOCKET, SO_MEMINFO, _MEMINFO.size)
        return int(_MEMINFO.unpack_from(info)[SK_MEMINFO_DROPS])

    def _due_by(self, t_s: float) -> bool:
        """A frame after the last one heard may have gone out by ``t_s`` (wall clock)."""
        since = self._last_s if self._heard else self._started_wall - self._interval_s
        return t_s >= since + self._interval_s - DUE_MARGIN_S

    def _await_one(self) -> None:
        """Wait up to ECHO_WAIT_S for one more frame heard back."""
        heard = self._heard
        deadline = self._monotonic() + ECHO_WAIT_S
        while self._heard == heard and (left := deadline - self._monotonic()) > 0.0:
            self._poll.poll(left * 1e3)
            self._listen()
