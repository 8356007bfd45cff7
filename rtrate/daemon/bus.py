"""The daemon's CAN bus: open with receive filters, receive, send with bounded retries.

Every failure leaves this module as a :class:`BusFault` whose ``kind`` tells the main loop
what to do (:func:`classify`)::

    TX_BUSY   ENOBUFS, EAGAIN, python-can's "Transmit buffer full"   retry ≤ N, then drop (counted)
    LINK      ENETDOWN, ENODEV, ENXIO, EBADF, ENETUNREACH, bus-off,   close, reopen with backoff
              interface down or missing, transmit stalled ≥ 1 s
    FATAL     EPERM, EACCES, EAFNOSUPPORT (seccomp, permissions, no   exit non-zero
              AF_CAN in the kernel)
    RX_ERROR  anything else raised while receiving (a python-can or   count; repeated → LINK
              backend bug, a malformed message)

SocketCAN gets kernel receive filters (``can_filters`` with ``extended``), so unrelated
traffic never wakes Python; python-can's socketcan backend also sets
``CAN_RAW_ERR_FILTER = CAN_ERR_MASK``, and the kernel delivers error frames independently of
``CAN_RAW_FILTER``, so error frames still arrive. Other interfaces (``virtual`` in tests and
the demo) are filtered here, keeping error frames, because python-can's software filter
would drop them.
"""

from __future__ import annotations

import errno
import logging
import socket
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Any

import can

from rtrate.config.model import Config
from rtrate.daemon.rawcan import RawCanSocket
from rtrate.errors import ConfigError
from rtrate.logs.pycan import frame_from_message, message_from_frame
from rtrate.values import CanFrame

log = logging.getLogger("rtrate.daemon")
CAN_EFF_MASK = 0x1FFFFFFF
CAN_SFF_MASK = 0x7FF
IFF_UP = 0x1
SYS_CLASS_NET = Path("/sys/class/net")

# linux/can/error.h: error classes in the can_id of an error frame
CAN_ERR_CLASSES = (
    (0x001, "tx-timeout"), (0x002, "lost-arbitration"), (0x004, "controller"),
    (0x008, "protocol"), (0x010, "transceiver"), (0x020, "no-ack"), (0x040, "bus-off"),
    (0x080, "bus-error"), (0x100, "restarted"), (0x200, "error-counters"),
)
CAN_ERR_BUSOFF = 0x040
CAN_ERR_RESTARTED = 0x100

BusFactory = Callable[..., can.BusABC]
SensorId = tuple[int, bool]  # (bare identifier, extended)


class FaultKind(Enum):
    """What the main loop does about a bus failure."""

    TX_BUSY = "tx-busy"
    LINK = "link"
    FATAL = "fatal"
    RX_ERROR = "rx-error"


_LINK_ERRNOS = frozenset((errno.ENETDOWN, errno.ENODEV, errno.ENXIO, errno.EBADF,
                          errno.ENETUNREACH, errno.ENETRESET, errno.EPIPE))
_BUSY_ERRNOS = frozenset((errno.ENOBUFS, errno.EAGAIN, errno.EWOULDBLOCK, errno.EINTR))
_FATAL_ERRNOS = frozenset((errno.EPERM, errno.EACCES, errno.EAFNOSUPPORT, errno.EPROTONOSUPPORT))


def error_number(err: BaseException) -> int | None:
    """The errno behind ``err``: python-can's ``error_code``, an OSError's, or its cause's."""
    seen: BaseException | None = err
    while seen is not None:
        code = getattr(seen, "error_code", None)
        if isinstance(code, int):
            return code
        if isinstance(seen, OSError) and seen.errno is not None:
            return seen.errno
        seen = seen.__cause__
    return None


def errno_name(code: int | None) -> str:
    """``ENETDOWN`` for 100; ``no errno`` for None."""
    return "no errno" if code is None else errno.errorcode.get(code, f"errno {code}")


def classify(err: BaseException, during: str) -> FaultKind:
    """Fault kind of an exception raised while ``during`` is "send", "recv" or "open"."""
    code = error_number(err)
    if code in _FATAL_ERRNOS:
        return FaultKind.FATAL
    if code in _LINK_ERRNOS:
        return FaultKind.LINK
    if code in _BUSY_ERRNOS:
        return FaultKind.TX_BUSY if during == "send" else FaultKind.RX_ERROR
    if during == "send" and code is None and isinstance(err, can.CanError):
        # python-can: "Transmit buffer full" (socketcan select timeout), virtual queue full,
        # CanTimeoutError; none carries an errno.
        return FaultKind.TX_BUSY
    if during == "open":
        return FaultKind.LINK
    return FaultKind.LINK if during == "send" else FaultKind.RX_ERROR


class BusFault(Exception):
    """A bus failure with its kind; ``cause`` is the original exception (or None)."""

    def __init__(self, kind: FaultKind, message: str, code: int | None = None) -> None:
        super().__init__(message)
        self.kind = kind
        self.code = code

    @classmethod
    def from_error(cls, err: BaseException, during: str, channel: str) -> BusFault:
        """Wrap ``err`` (keep it as ``__cause__``), classified for ``during``."""
        code = error_number(err)
        text = getattr(err, "strerror", None) or str(err) or type(err).__name__
        fault = cls(classify(err, during), f"{channel}: {during} failed ({errno_name(code)}: {text})",
                    code)
        fault.__cause__ = err
        return fault


@dataclass(frozen=True, slots=True)
class BusSettings:
    """What opening the bus depends on; a reload reopens the bus when this changes."""

    interface: str
    channel: str
    bitrate: int | None
    receive_own_messages: bool
    sensor_ids: tuple[SensorId, ...]
    kernel_keepalives: bool = False  # idle keep-alives by CAN_BCM (SocketCAN only)

    @classmethod
    def from_config(cls, config: Config, sensor_ids: Iterable[SensorId]) -> BusSettings:
        """Settings of ``config.can`` with the pipeline's input identifiers."""
        can_cfg = config.can
        return cls(can_cfg.interface, can_cfg.channel, can_cfg.bitrate,
                   can_cfg.receive_own_messages, tuple(sorted(set(sensor_ids))),
                   can_cfg.kernel_keepalives and can_cfg.interface == "socketcan")

    @property
    def kernel_filtered(self) -> bool:
        """True when the receive filters go into the kernel (SocketCAN)."""
        return self.interface == "socketcan"

    def filters(self) -> list[dict[str, Any]]:
        """python-can ``can_filters``: one exact-match filter per input identifier."""
        return [
            {"can_id": ident, "can_mask": CAN_EFF_MASK if ext else CAN_SFF_MASK, "extended": ext}
            for ident, ext in self.sensor_ids
        ]

    def bus_kwargs(self) -> dict[str, Any]:
        """Keyword arguments for ``can.Bus``: explicit settings only, never ~/.canrc."""
        kwargs: dict[str, Any] = {
            "interface": self.interface, "channel": self.channel,
            "receive_own_messages": self.receive_own_messages, "ignore_config": True,
        }
        if self.bitrate is not None and self.interface not in ("socketcan", "virtual"):
            kwargs["bitrate"] = self.bitrate  # SocketCAN: the interface's (systemd-networkd)
        if self.kernel_filtered:
            kwargs["can_filters"] = self.filters()
        return kwargs


@dataclass(frozen=True, slots=True)
class TxPolicy:
    """Bounded sending: ``send(timeout)`` per attempt, retries, and when to call it a stall."""

    timeout_s: float = 0.0005
    retries: int = 2
    retry_sleep_s: float = 0.0002
    stall_s: float = 1.0


def link_problem(channel: str, sys_net: Path = SYS_CLASS_NET) -> BusFault | None:
    """A LINK fault if SocketCAN interface ``channel`` is missing or down, else None."""
    base = sys_net / channel
    try:
        flags = int((base / "flags").read_text(encoding="ascii").strip(), 16)
    except FileNotFoundError:
        return BusFault(FaultKind.LINK, f"{channel}: interface does not exist", errno.ENODEV)
    except (OSError, ValueError):
        return None  # cannot tell (sysfs hidden): let the socket report it
    if not flags & IFF_UP:
        return BusFault(FaultKind.LINK, f"{channel}: interface is down", errno.ENETDOWN)
    return None


def describe_error_frame(frame: CanFrame) -> tuple[str, bool, bool]:
    """(error classes, bus-off, restarted) of an error frame's class bits."""
    bits = frame.arbitration_id
    names = [name for bit, name in CAN_ERR_CLASSES if bits & bit] or [f"class 0x{bits:X}"]
    return ",".join(names), bool(bits & CAN_ERR_BUSOFF), bool(bits & CAN_ERR_RESTARTED)


# recv_queued_many: frames read one by one before the rest of a backlog in one recvmmsg
SINGLE_READS = 3


class LiveBus:
    """One open python-can bus with the daemon's receive filter and send policy.

    Receiving and sending go through :class:`rtrate.daemon.rawcan.RawCanSocket` on a
    SocketCAN bus (python-can's socket, read lean), through python-can's ``recv``/``send``
    on any other (the virtual bus of the tests and the demo). Both ways ``recv`` waits for
    a wanted frame until its timeout: a frame the id check drops does not end the wait, as
    in python-can's ``BusABC.recv``, so None always means "nothing came in time".
    """

    def __init__(self, bus: can.BusABC, settings: BusSettings, tx: TxPolicy,
                 sleep: Callable[[float], None], monotonic: Callable[[], float]) -> None:
        self._bus = bus
        self.settings = settings
        self._tx = tx
        self._sleep = sleep
        self._monotonic = monotonic
        self._keys = frozenset((ident << 1) | ext for ident, ext in settings.sensor_ids)
        self._congested = False
        self._stalled_since: float | None = None
        self._closed = False
        self.healthy = False  # a frame went through since open
        sock = getattr(bus, "socket", None)
        self._raw = (RawCanSocket(sock, settings.channel)
                     if settings.kernel_filtered and isinstance(sock, socket.socket) else None)
        # Ids are checked in software where nothing filters them (the virtual bus) and, on
        # SocketCAN, until the queue is first found empty: python-can binds the socket
        # before it installs the kernel filters, so frames of other ids can be queued right
        # after opening; after a receive timeout only the filters' frames can come.
        self._check_ids = True

    @property
    def kernel_drops(self) -> int:
        """Frames the kernel dropped from the full receive queue since open (SocketCAN)."""
        return self._raw.kernel_drops if self._raw is not None else 0

    def _wanted(self, frame: CanFrame) -> bool:
        return frame.is_error_frame or ((frame.arbitration_id << 1) | frame.is_extended_id) \
            in self._keys

    def recv(self, timeout_s: float) -> CanFrame | None:
        """The next wanted frame (or error frame), or None when ``timeout_s`` passed."""
        try:
            frame = self._read(timeout_s)
            if frame is None:
                self._queue_was_empty()
            elif self._check_ids and not self._wanted(frame):
                frame = self._recv_wanted(timeout_s)
        except Exception as err:  # every receive failure goes to the main loop, classified
            raise BusFault.from_error(err, "recv", self.settings.channel) from err
        if frame is not None:
            self.healthy = True
        return frame

    def recv_queued_many(self, limit: int) -> list[CanFrame]:
        """Up to ``limit`` queued wanted frames (or error frames), in order; never waits.

        On SocketCAN the first SINGLE_READS frames are read one by one and what is queued
        after them with one ``recvmmsg`` (RawCanSocket.read_many): under emulation a
        recvmmsg costs more than a recvmsg while it brings fewer than about four frames,
        and less than half as much per frame from 8 on (bench/README.md). The frames the
        id check drops count against ``limit``.
        """
        frames: list[CanFrame] = []
        raw = self._raw
        try:
            if raw is None:
                while len(frames) < limit and (frame := self._bus_recv(0.0)) is not None:
                    frames.append(frame)
            else:
                singles = min(limit, SINGLE_READS)
                while len(frames) < singles and (frame := raw.read_queued()) is not None:
                    frames.append(frame)
                if len(frames) == SINGLE_READS < limit:  # more may be queued
                    frames += raw.read_many(limit - SINGLE_READS)
        except Exception as err:
            if not frames:
                raise BusFault.from_error(err, "recv", self.settings.channel) from err
            # what was read goes on; a lasting fault raises again on the next read
        if self._check_ids:
            frames = [frame for frame in frames if self._wanted(frame)]
        return frames

    def _recv_wanted(self, timeout_s: float) -> CanFrame | None:
        """After a dropped frame: the next wanted one within what is left of the timeout."""
        deadline = self._monotonic() + timeout_s
        while True:
            frame = self._read(max(0.0, deadline - self._monotonic()))
            if frame is None:
                self._queue_was_empty()
                return None
            if self._wanted(frame):
                return frame

    def _read(self, timeout_s: float) -> CanFrame | None:
        return self._raw.read(timeout_s) if self._raw is not None else self._bus_recv(timeout_s)

    def _queue_was_empty(self) -> None:
        if self._raw is not None:  # behind kernel filters from now on
            self._check_ids = False

    def _bus_recv(self, timeout_s: float) -> CanFrame | None:
        msg = self._bus.recv(timeout_s)
        return None if msg is None else frame_from_message(msg, self.settings.channel)

    def send(self, frame: CanFrame) -> bool:
        """Send ``frame``; False when dropped after bounded retries (TX_BUSY); raises BusFault."""
        raw = self._raw
        msg = message_from_frame(frame) if raw is None else None
        attempts = 1 if self._congested else 1 + self._tx.retries
        for attempt in range(attempts):
            try:
                if msg is None:
                    raw.write(frame)  # type: ignore[union-attr]  # msg is None only with raw
                else:
                    self._bus.send(msg, timeout=self._tx.timeout_s)
            except Exception as err:
                fault = BusFault.from_error(err, "send", self.settings.channel)
                if fault.kind is not FaultKind.TX_BUSY:
                    raise fault from err
                if attempt + 1 < attempts:
                    self._sleep(self._tx.retry_sleep_s)
                continue
            self._congested = False
            self._stalled_since = None
            self.healthy = True
            return True
        # Dropped: until a send succeeds, try each frame once only, so a congested bus
        # costs at most one short attempt per frame and never stalls the loop.
        self._congested = True
        now = self._monotonic()
        if self._stalled_since is None:
            self._stalled_since = now
        elif now - self._stalled_since >= self._tx.stall_s:
            raise BusFault(FaultKind.LINK, f"{self.settings.channel}: transmit stalled for "
                           f"{now - self._stalled_since:.1f} s (every send failed)", errno.ENOBUFS)
        return False

    def close(self) -> None:
        """Shut the python-can bus down; safe to call twice."""
        if self._closed:
            return
        self._closed = True
        try:
            self._bus.shutdown()
        except Exception as err:  # noqa: BLE001 - closing a broken bus must not mask the fault
            log.debug("closing %s: %s", self.settings.channel, err)

    @property
    def closed(self) -> bool:
        """True after close()."""
        return self._closed


def open_bus(settings: BusSettings, *, factory: BusFactory = can.Bus, tx: TxPolicy | None = None,
             sleep: Callable[[float], None] = time.sleep,
             monotonic: Callable[[], float] = time.monotonic,
             sys_net: Path = SYS_CLASS_NET) -> LiveBus:
    """Open the bus; BusFault when it cannot be opened, ConfigError for an unknown interface."""
    if settings.interface == "socketcan":
        problem = link_problem(settings.channel, sys_net)
        if problem is not None:
            raise problem
    try:
        bus = factory(**settings.bus_kwargs())
    except NotImplementedError as err:  # unknown name, or its driver module cannot load
        raise ConfigError("can.interface", f"python-can cannot open interface "
                          f"{settings.interface!r}: {err}") from err
    except Exception as err:  # OSError (bind: ENODEV), CanError, backend ValueError
        raise BusFault.from_error(err, "open", settings.channel) from err
    return LiveBus(bus, settings, tx or TxPolicy(), sleep, monotonic)
