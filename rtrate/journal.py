"""Priorities the systemd journal can filter on (``journalctl -p err``).

journald reads a service's stderr line by line. A line that starts with ``<N>``
(sd-daemon(3)) is stored at syslog priority N without the prefix; any other line at
the unit's default, info (6). So when stderr *is* the journal (systemd names the
stream's device and inode in ``$JOURNAL_STREAM``) every line rtrate writes there
carries its priority:

    log records        their level: error 3, critical 2, warning 4, info 6, debug 7
    fatal errors       3  ("rtrate: config error: device.tube_lenght_m: ...", exit 78)
    tracebacks         3 on every line (journald splits a record at each newline)
    usage errors       3  (argparse's message; the unit's command line is wrong)

Outside the journal (a terminal, a pipe, a file, the tests' capture) nothing changes.

The fault handler (``PYTHONFAULTHANDLER=1`` in the units: the watchdog's SIGABRT dumps
every thread's Python stack) writes from C straight to a file descriptor, so its lines
cannot be prefixed. Under the journal it gets a stream of its own instead, opened on
journald's stdout socket with a header that sets priority 3 for every line (the
protocol sd_journal_stream_fd(3) speaks); journald files that stream under the
service's unit from the peer's credentials, as it does the service's own stderr.
"""

from __future__ import annotations

import argparse
import faulthandler
import logging
import os
import socket
import sys
import threading
import traceback
from types import TracebackType
from typing import NoReturn, TextIO

# syslog priorities (sd-daemon(3)): what journalctl -p selects on
ERR = 3
WARNING = 4
INFO = 6
_LEVEL_PRIORITY = {logging.DEBUG: 7, logging.INFO: INFO, logging.WARNING: WARNING,
                   logging.ERROR: ERR, logging.CRITICAL: 2}
JOURNAL_STDOUT_SOCKET = "/run/systemd/journal/stdout"
LOG_FORMAT = "%(levelname)s %(name)s: %(message)s"
JOURNAL_LOG_FORMAT = "%(name)s: %(message)s"  # the priority says the level

_fault_stream: socket.socket | None = None  # kept open for faulthandler's file descriptor


def priority_of(levelno: int) -> int:
    """The syslog priority of a logging level (a custom level counts as the next one up)."""
    for level in sorted(_LEVEL_PRIORITY, reverse=True):
        if levelno >= level:
            return _LEVEL_PRIORITY[level]
    return _LEVEL_PRIORITY[logging.DEBUG]


def prefixed(text: str, priority: int) -> str:
    """``text`` with ``<priority>`` in front of every line (journald reads line by line)."""
    return "\n".join(f"<{priority}>{line}" for line in text.split("\n"))


def stream_is_journal(stream: TextIO | None = None) -> bool:
    """True when ``stream`` (default stderr) is the journal stream ``$JOURNAL_STREAM`` names."""
    stream = sys.stderr if stream is None else stream
    value = os.environ.get("JOURNAL_STREAM", "")
    try:
        device, inode = (int(part) for part in value.split(":"))
        st = os.fstat(stream.fileno())
    except (ValueError, OSError, AttributeError):
        return False
    return st.st_dev == device and st.st_ino == inode


class JournalFormatter(logging.Formatter):
    """Every line of a record (its traceback too) prefixed with the record's priority."""

    def format(self, record: logging.LogRecord) -> str:
        """``<priority>name: message``, and ``<priority>`` before each further line."""
        return prefixed(super().format(record), priority_of(record.levelno))


def error(message: str) -> None:
    """Write a fatal error line (or lines) to stderr, at err priority under the journal."""
    print(prefixed(message, ERR) if stream_is_journal() else message, file=sys.stderr)


class ArgumentParser(argparse.ArgumentParser):
    """argparse whose usage errors reach the journal at err priority (subparsers inherit it)."""

    def error(self, message: str) -> NoReturn:
        """Usage line and message to stderr, exit 2, as argparse does; prefixed under the journal."""
        text = f"{self.format_usage()}{self.prog}: error: {message}"
        if stream_is_journal():
            text = prefixed(text.rstrip("\n"), ERR)
        self.exit(2, text + "\n")


def _print_traceback(exc_type: type[BaseException], exc: BaseException,
                     tb: TracebackType | None, header: str = "") -> None:
    text = header + "".join(traceback.format_exception(exc_type, exc, tb))
    sys.stderr.write(prefixed(text.rstrip("\n"), ERR) + "\n")
    sys.stderr.flush()


def _excepthook(exc_type: type[BaseException], exc: BaseException,
                tb: TracebackType | None) -> None:
    _print_traceback(exc_type, exc, tb)


def _thread_excepthook(args: threading.ExceptHookArgs) -> None:
    if args.exc_type is SystemExit or args.exc_value is None:
        return
    name = args.thread.name if args.thread is not None else "?"
    _print_traceback(args.exc_type, args.exc_value, args.exc_traceback,
                     f"Exception in thread {name}:\n")


def open_stream(identifier: str, priority: int) -> socket.socket:
    """A stream to journald whose every line is stored at ``priority`` (sd_journal_stream_fd).

    Header, one line each: identifier, unit id (empty: journald takes the unit from the
    peer's cgroup), priority, level prefix (0: ``<N>`` is not parsed), forward to syslog,
    to kmsg, to the console (0, 0, 0). Raises OSError when journald cannot be reached.
    """
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        sock.connect(JOURNAL_STDOUT_SOCKET)
        sock.shutdown(socket.SHUT_RD)
        sock.sendall(f"{identifier}\n\n{priority}\n0\n0\n0\n0\n".encode())
    except OSError:
        sock.close()
        raise
    return sock


def _route_faulthandler(identifier: str) -> None:
    """Point an enabled fault handler at an err-priority journal stream (if journald answers)."""
    global _fault_stream
    if not faulthandler.is_enabled() or _fault_stream is not None:
        return
    try:
        _fault_stream = open_stream(identifier, ERR)
    except OSError as err:
        logging.getLogger("rtrate").warning(
            "fault handler stays on stderr (at info priority): cannot open a journal stream "
            "at %s: %s", JOURNAL_STDOUT_SOCKET, err)
        return
    faulthandler.enable(file=_fault_stream.fileno(), all_threads=True)


def setup_logging(level: str, identifier: str = "rtrate") -> None:
    """Root logger on stderr at ``level``; under the journal: priorities, hooks, fault stream.

    Called once by ``rtrate.cli.main``; calling it again only changes the level.
    """
    root = logging.getLogger()
    journal = stream_is_journal()
    if not root.handlers:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(JournalFormatter(JOURNAL_LOG_FORMAT) if journal
                             else logging.Formatter(LOG_FORMAT))
        root.addHandler(handler)
    # rtrate's own loggers at ``level``; every other library's (python-can, cantools, dask,
    # matplotlib, ...) from warnings up, unless ``level`` is debug
    chosen = getattr(logging, level.upper())
    root.setLevel(chosen if level == "debug" else max(chosen, logging.WARNING))
    logging.getLogger("rtrate").setLevel(chosen)
    if journal:
        sys.excepthook = _excepthook
        threading.excepthook = _thread_excepthook
        logging.captureWarnings(True)  # Python warnings become log records at warning (<4>)
        _route_faulthandler(identifier)
