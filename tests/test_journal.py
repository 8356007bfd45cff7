"""Journal priorities: ``<N>`` prefixes on stderr under systemd, an err stream for faulthandler.

The subprocess tests make stderr "the journal" the way systemd does: ``JOURNAL_STREAM``
names the device and inode of the file stderr is. journald itself is not needed to see
the prefixes; it would store each prefixed line at that priority (checked for real under
systemd as PID 1 by ``make test-systemd``).
"""

from __future__ import annotations

import logging
import os
import socket
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from rtrate.journal import JournalFormatter, prefixed, priority_of, stream_is_journal

REPO = Path(__file__).resolve().parent.parent


def _run_as_journal(tmp_path: Path, args: list[str], *, journal: bool = True,
                    env: dict[str, str] | None = None) -> tuple[int, list[str]]:
    """Run ``args`` (after the interpreter) with stderr a file; (exit status, stderr lines)."""
    path = tmp_path / "stderr.log"
    with path.open("w") as err:
        st = os.fstat(err.fileno())
        full_env = {**os.environ, "PYTHONPATH": str(REPO), **(env or {})}
        full_env.pop("JOURNAL_STREAM", None)
        if journal:
            full_env["JOURNAL_STREAM"] = f"{st.st_dev}:{st.st_ino}"
        rc = subprocess.run([sys.executable, *args], stdout=subprocess.DEVNULL, stderr=err,
                            env=full_env, cwd=tmp_path, timeout=120, check=False).returncode
    return rc, path.read_text().splitlines()


def _bad_config(tmp_path: Path) -> Path:
    text = (REPO / "config" / "rtrate.yaml").read_text()
    bad = text.replace("tube_length_m:", "tube_lenght_m:").replace(
        "../dbc/rtrate.dbc", str(REPO / "dbc" / "rtrate.dbc"))
    assert bad != text
    path = tmp_path / "bad.yaml"
    path.write_text(bad)
    return path


def test_priorities_of_the_logging_levels() -> None:
    assert [priority_of(level) for level in (logging.DEBUG, logging.INFO, logging.WARNING,
                                             logging.ERROR, logging.CRITICAL)] == [7, 6, 4, 3, 2]
    assert priority_of(logging.WARNING + 5) == 4  # a custom level between counts as the lower
    assert priority_of(1) == 7


def test_every_line_of_a_record_carries_the_priority() -> None:
    formatter = JournalFormatter("%(name)s: %(message)s")
    try:
        raise ValueError("bad frame")
    except ValueError:
        record = logging.LogRecord("rtrate.daemon", logging.ERROR, __file__, 1,
                                   "pipeline failed", None, sys.exc_info())
    lines = formatter.format(record).split("\n")
    assert lines[0] == "<3>rtrate.daemon: pipeline failed"
    assert len(lines) > 3 and all(line.startswith("<3>") for line in lines)
    assert lines[-1] == "<3>ValueError: bad frame"
    warning = logging.LogRecord("rtrate", logging.WARNING, __file__, 1, "a\nb", None, None)
    assert formatter.format(warning) == "<4>rtrate: a\n<4>b"
    assert prefixed("x", 6) == "<6>x"


def test_stream_is_journal_compares_device_and_inode(tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    with (tmp_path / "a").open("w") as a, (tmp_path / "b").open("w") as b:
        st = os.fstat(a.fileno())
        monkeypatch.setenv("JOURNAL_STREAM", f"{st.st_dev}:{st.st_ino}")
        assert stream_is_journal(a)
        assert not stream_is_journal(b)
        monkeypatch.setenv("JOURNAL_STREAM", "garbage")
        assert not stream_is_journal(a)
        monkeypatch.delenv("JOURNAL_STREAM")
        assert not stream_is_journal(a)


def test_a_config_error_reaches_the_journal_at_err_priority(tmp_path: Path) -> None:
    bad = _bad_config(tmp_path)
    rc, lines = _run_as_journal(tmp_path, ["-m", "rtrate.cli", "run", "--config", str(bad)])
    assert rc == 78
    assert lines == [line for line in lines if line.startswith("<3>")], lines
    assert any("<3>rtrate: config error: device.tube_lenght_m: unknown key" in line
               for line in lines), lines


def test_without_the_journal_nothing_is_prefixed(tmp_path: Path) -> None:
    bad = _bad_config(tmp_path)
    rc, lines = _run_as_journal(tmp_path, ["-m", "rtrate.cli", "design", "--config", str(bad)],
                                journal=False)
    assert rc == 78
    assert lines and lines[0].startswith("rtrate: config error: device.tube_lenght_m")
    assert not any(line.startswith("<") for line in lines)


def test_a_usage_error_reaches_the_journal_at_err_priority(tmp_path: Path) -> None:
    rc, lines = _run_as_journal(tmp_path, ["-m", "rtrate.cli", "run", "--no-such-option"])
    assert rc == 2
    assert lines and all(line.startswith("<3>") for line in lines), lines
    assert any("unrecognized arguments: --no-such-option" in line for line in lines)


def test_an_uncaught_traceback_is_err_on_every_line(tmp_path: Path) -> None:
    code = ("from rtrate.journal import setup_logging\n"
            "import logging, threading, warnings\n"
            "setup_logging('info')\n"
            "logging.getLogger('rtrate.x').warning('bus down')\n"
            "warnings.warn('old option')\n"
            "t = threading.Thread(target=lambda: 1 / 0, name='reload'); t.start(); t.join()\n"
            "raise RuntimeError('a bug')\n")
    rc, lines = _run_as_journal(tmp_path, ["-c", code])
    assert rc == 1
    assert "<4>rtrate.x: bus down" in lines
    assert any(line.startswith("<4>py.warnings:") and "old option" in line for line in lines)
    rest = [line for line in lines if not line.startswith("<4>")]
    assert rest and all(line.startswith("<3>") for line in rest), lines
    assert "<3>Exception in thread reload:" in rest
    assert "<3>ZeroDivisionError: division by zero" in rest
    assert rest[-1] == "<3>RuntimeError: a bug"


class FakeJournald:
    """journald's stdout stream socket: accepts one connection and keeps what it sent."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.server.bind(str(path))
        self.server.listen(1)
        self.server.settimeout(60)
        self.data = b""
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        try:
            conn, _ = self.server.accept()
        except OSError:
            return
        with conn:
            while chunk := conn.recv(65536):
                self.data += chunk

    def close(self) -> bytes:
        self.thread.join(timeout=60)
        self.server.close()
        return self.data


def test_the_fault_handler_dump_goes_to_an_err_stream(tmp_path: Path) -> None:
    journald = FakeJournald(tmp_path / "stdout")
    code = ("import os, signal, rtrate.journal as j\n"
            f"j.JOURNAL_STDOUT_SOCKET = {str(journald.path)!r}\n"
            "j.setup_logging('info')\n"
            "os.kill(os.getpid(), signal.SIGABRT)\n")
    rc, lines = _run_as_journal(tmp_path, ["-c", code], env={"PYTHONFAULTHANDLER": "1"})
    data = journald.close().decode()
    assert rc == -6  # died of SIGABRT, as under the watchdog
    header, _, dump = data.partition("0\n0\n0\n0\n")
    assert header == "rtrate\n\n3\n"  # identifier, no unit id, priority 3 (err), then flags
    assert "Fatal Python error: Aborted" in dump
    assert "most recent call first" in dump
    assert not any("Fatal Python error" in line for line in lines)  # not also at info


def test_the_fault_handler_stays_on_stderr_when_journald_is_unreachable(tmp_path: Path) -> None:
    code = ("import os, signal, rtrate.journal as j\n"
            f"j.JOURNAL_STDOUT_SOCKET = {str(tmp_path / 'missing')!r}\n"
            "j.setup_logging('info')\n"
            "os.kill(os.getpid(), signal.SIGABRT)\n")
    rc, lines = _run_as_journal(tmp_path, ["-c", code], env={"PYTHONFAULTHANDLER": "1"})
    assert rc == -6
    assert any(line.startswith("<4>rtrate: fault handler stays on stderr") for line in lines)
    assert "Fatal Python error: Aborted" in lines


def test_no_fault_stream_without_the_fault_handler(tmp_path: Path) -> None:
    journald = FakeJournald(tmp_path / "stdout")
    code = ("import rtrate.journal as j\n"
            f"j.JOURNAL_STDOUT_SOCKET = {str(journald.path)!r}\n"
            "j.setup_logging('info')\n"
            "assert j._fault_stream is None\n")
    rc, lines = _run_as_journal(tmp_path, ["-c", code], env={"PYTHONFAULTHANDLER": ""})
    journald.server.close()
    assert rc == 0, lines
