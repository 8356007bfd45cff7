"""A small sd_notify(3) client: tell systemd that rtrate is ready, alive or stopping.

The protocol is one datagram per message to the AF_UNIX socket named in
``$NOTIFY_SOCKET`` (a leading ``@`` names a Linux abstract-namespace socket);
the payload is newline-separated ``KEY=VALUE`` assignments. The kernel attaches
the sender's credentials (systemd sets ``SO_PASSCRED``), which is how
``NotifyAccess=main`` tells the main process from its children.

Outside systemd (``$NOTIFY_SOCKET`` unset) every call is a no-op. A failed
notification never raises: it is logged once per errno and the call returns
``False``, because losing one watchdog ping must not take the estimator down.

Typical use from the daemon's main loop::

    with SdNotifier() as notifier:
        ...start up...
        notifier.ready()
        interval_s = notifier.watchdog_interval_s()   # ping at interval_s / 2
        while not should_exit:
            ...tick...
            notifier.watchdog()
        notifier.stopping()

Call it from one thread (the main loop); it keeps no lock.
"""

from __future__ import annotations

import errno
import logging
import os
import socket
import time
from collections.abc import Callable, Mapping
from types import TracebackType
from typing import Self

__all__ = ["SdNotifier"]

_log = logging.getLogger(__name__)


def _socket_address(value: str) -> bytes:
    """Return the sockaddr_un path for a ``$NOTIFY_SOCKET`` value; raise ValueError if unusable."""
    if value.startswith("@"):
        if len(value) < 2:
            raise ValueError("abstract socket name is empty")
        # Abstract namespace: sun_path starts with a NUL byte, no terminator.
        return b"\0" + os.fsencode(value[1:])
    if value.startswith("/"):
        return os.fsencode(value)
    raise ValueError("expected an absolute path or an '@' abstract name")


def _parse_watchdog_interval_s(environ: Mapping[str, str], pid: int) -> float | None:
    """Watchdog timeout in seconds from ``$WATCHDOG_USEC`` / ``$WATCHDOG_PID``, or None.

    None when the watchdog is off for this process: ``WATCHDOG_USEC`` unset, or
    ``WATCHDOG_PID`` set to another process (the variables were inherited).
    Raises ValueError for a value that is not a positive integer.
    """
    usec_text = environ.get("WATCHDOG_USEC")
    if usec_text is None:
        return None
    pid_text = environ.get("WATCHDOG_PID")
    if pid_text is not None:
        try:
            watchdog_pid = int(pid_text)
        except ValueError:
            raise ValueError(f"WATCHDOG_PID={pid_text!r}: expected a process id") from None
        if watchdog_pid != pid:
            return None
    try:
        usec = int(usec_text)
    except ValueError:
        raise ValueError(
            f"WATCHDOG_USEC={usec_text!r}: expected microseconds as an integer"
        ) from None
    if usec <= 0:
        raise ValueError(f"WATCHDOG_USEC={usec_text!r}: expected a positive number of microseconds")
    return usec / 1_000_000


class SdNotifier:
    """sd_notify client holding one datagram socket for the daemon's lifetime.

    ``environ`` defaults to ``os.environ`` and is read once, here; ``pid`` (for
    ``WATCHDOG_PID``) defaults to ``os.getpid()``; ``monotonic_ns`` supplies
    CLOCK_MONOTONIC for ``reloading()``.
    """

    def __init__(
        self,
        environ: Mapping[str, str] | None = None,
        *,
        pid: int | None = None,
        monotonic_ns: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        env = os.environ if environ is None else environ
        self._notify_socket = env.get("NOTIFY_SOCKET") or None
        self._watchdog_env = {k: env[k] for k in ("WATCHDOG_USEC", "WATCHDOG_PID") if k in env}
        self._pid = os.getpid() if pid is None else pid
        self._monotonic_ns = monotonic_ns
        self._address: bytes | None = None
        self._sock: socket.socket | None = None
        self._closed = False
        self._logged_errnos: set[int] = set()
        self._failures = 0
        if self._notify_socket is None:
            return
        try:
            self._address = _socket_address(self._notify_socket)
        except ValueError as err:
            _log.error(
                "NOTIFY_SOCKET=%r is unusable (%s); not notifying systemd", self._notify_socket, err
            )
            return
        try:
            # Unconnected, so a restarted (re-executed) systemd is still reached;
            # non-blocking, so a full queue costs one message, never a stalled loop.
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.setblocking(False)
        except OSError as err:
            self._sock = None
            self._note_failure(err)

    # -- state ----------------------------------------------------------------

    @property
    def enabled(self) -> bool:
        """True when running under systemd with a usable notify socket."""
        return self._sock is not None

    @property
    def failures(self) -> int:
        """Number of notifications that could not be sent."""
        return self._failures

    # -- messages --------------------------------------------------------------

    def ready(self, status: str | None = None) -> bool:
        """Send READY=1 (start-up or reload finished), optionally with a STATUS= line."""
        return self.notify("READY=1" if status is None else f"READY=1\n{_status_line(status)}")

    def watchdog(self) -> bool:
        """Send WATCHDOG=1; call at least every ``watchdog_interval_s() / 2`` seconds."""
        return self.notify("WATCHDOG=1")

    def status(self, text: str) -> bool:
        """Send STATUS=<text>, shown by ``systemctl status``; newlines become spaces."""
        return self.notify(_status_line(text))

    def stopping(self) -> bool:
        """Send STOPPING=1 at the start of an orderly shutdown."""
        return self.notify("STOPPING=1")

    def reloading(self) -> bool:
        """Send RELOADING=1 with MONOTONIC_USEC (Type=notify-reload); follow with ready()."""
        usec = self._monotonic_ns() // 1000
        return self.notify(f"RELOADING=1\nMONOTONIC_USEC={usec}")

    def notify(self, message: str) -> bool:
        """Send raw newline-separated assignments; True if the datagram went out."""
        sock = self._sock
        if sock is None or self._address is None:
            return False
        payload = message.encode("utf-8")
        try:
            # A datagram goes out whole or not at all.
            sock.sendto(payload, self._address)
        except OSError as err:
            self._note_failure(err)
            return False
        return True

    # -- watchdog ----------------------------------------------------------------

    def watchdog_interval_s(self) -> float | None:
        """The unit's WatchdogSec= in seconds for this process, or None when off or invalid."""
        try:
            return _parse_watchdog_interval_s(self._watchdog_env, self._pid)
        except ValueError as err:
            _log.warning("ignoring the systemd watchdog: %s", err)
            return None

    # -- lifetime ----------------------------------------------------------------

    def close(self) -> None:
        """Close the socket; later calls are no-ops. Safe to call more than once."""
        if self._closed:
            return
        self._closed = True
        sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"SdNotifier(notify_socket={self._notify_socket!r}, enabled={self.enabled})"

    def _note_failure(self, err: OSError) -> None:
        """Count a failed notification; log the first one of each errno at WARNING."""
        self._failures += 1
        code = err.errno if err.errno is not None else 0
        if code in self._logged_errnos:
            _log.debug("sd_notify to %s failed again: %s", self._notify_socket, err)
            return
        self._logged_errnos.add(code)
        name = errno.errorcode.get(code, str(code))
        _log.warning(
            "sd_notify to %s failed (%s: %s); further %s failures are logged at debug level",
            self._notify_socket,
            name,
            err.strerror or err,
            name,
        )


def _status_line(text: str) -> str:
    """Return a single STATUS= assignment; a newline would start another assignment."""
    return "STATUS=" + " ".join(text.splitlines())
