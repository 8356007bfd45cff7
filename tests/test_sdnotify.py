"""SdNotifier against a fake systemd: a real AF_UNIX datagram socket standing in for NOTIFY_SOCKET."""

from __future__ import annotations

import logging
import os
import socket
import struct
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from rtrate.daemon.sdnotify import SdNotifier

RECV_TIMEOUT_S = 2.0


class FakeSystemd:
    """The manager's end of the notify socket: receives what the daemon sends."""

    def __init__(self, sock: socket.socket, notify_socket: str) -> None:
        self.sock = sock
        self.notify_socket = notify_socket

    @property
    def environ(self) -> dict[str, str]:
        return {"NOTIFY_SOCKET": self.notify_socket}

    def receive(self) -> str:
        return self.sock.recv(4096).decode("utf-8")

    def receive_with_sender_pid(self) -> tuple[str, int]:
        """One message and the sender's pid from SCM_CREDENTIALS (what NotifyAccess=main checks)."""
        creds_size = struct.calcsize("3i")
        data, ancdata, _flags, _addr = self.sock.recvmsg(4096, socket.CMSG_SPACE(creds_size))
        for level, kind, payload in ancdata:
            if level == socket.SOL_SOCKET and kind == socket.SCM_CREDENTIALS:
                pid, _uid, _gid = struct.unpack("3i", payload[:creds_size])
                return data.decode("utf-8"), pid
        raise AssertionError("no SCM_CREDENTIALS attached to the datagram")


def _receiver() -> socket.socket:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.settimeout(RECV_TIMEOUT_S)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_PASSCRED, 1)
    return sock


@pytest.fixture
def path_systemd(tmp_path: Path) -> Iterator[FakeSystemd]:
    """A notify socket bound to a file system path, like /run/systemd/notify."""
    path = tmp_path / "notify"
    if len(os.fsencode(path)) >= 108:  # sizeof(sun_path)
        pytest.skip(f"tmp_path too long for an AF_UNIX socket path: {path}")
    with _receiver() as sock:
        sock.bind(os.fsencode(path))
        yield FakeSystemd(sock, str(path))


@pytest.fixture
def abstract_systemd() -> Iterator[FakeSystemd]:
    """A notify socket in the Linux abstract namespace ('@' in NOTIFY_SOCKET)."""
    name = f"rtrate-test-{os.getpid()}-{uuid.uuid4().hex}"
    with _receiver() as sock:
        sock.bind(b"\0" + name.encode("ascii"))
        yield FakeSystemd(sock, "@" + name)


@pytest.fixture(params=["path", "abstract"])
def systemd(request: pytest.FixtureRequest) -> FakeSystemd:
    """Each protocol test runs against both kinds of notify socket."""
    fixture_name = "path_systemd" if request.param == "path" else "abstract_systemd"
    fake: FakeSystemd = request.getfixturevalue(fixture_name)
    return fake


# -- the messages --------------------------------------------------------------


def test_ready_sends_ready_1(systemd: FakeSystemd) -> None:
    with SdNotifier(systemd.environ) as notifier:
        assert notifier.enabled
        assert notifier.ready() is True
        assert systemd.receive() == "READY=1"


def test_ready_with_status_sends_both_in_one_datagram(systemd: FakeSystemd) -> None:
    with SdNotifier(systemd.environ) as notifier:
        notifier.ready(status="estimating on can0")
        assert systemd.receive() == "READY=1\nSTATUS=estimating on can0"


def test_watchdog_sends_watchdog_1(systemd: FakeSystemd) -> None:
    with SdNotifier(systemd.environ) as notifier:
        assert notifier.watchdog() is True
        assert systemd.receive() == "WATCHDOG=1"


def test_status_sends_text(systemd: FakeSystemd) -> None:
    with SdNotifier(systemd.environ) as notifier:
        notifier.status("rate 12.5 bar/s, 0 frames dropped")
        assert systemd.receive() == "STATUS=rate 12.5 bar/s, 0 frames dropped"


def test_status_cannot_inject_a_second_assignment(systemd: FakeSystemd) -> None:
    with SdNotifier(systemd.environ) as notifier:
        notifier.status("bus-off\nREADY=1")
        assert systemd.receive() == "STATUS=bus-off READY=1"


def test_stopping_sends_stopping_1(systemd: FakeSystemd) -> None:
    with SdNotifier(systemd.environ) as notifier:
        assert notifier.stopping() is True
        assert systemd.receive() == "STOPPING=1"


def test_reloading_carries_monotonic_usec(systemd: FakeSystemd) -> None:
    with SdNotifier(systemd.environ, monotonic_ns=lambda: 123_456_789_012) as notifier:
        notifier.reloading()
        assert systemd.receive() == "RELOADING=1\nMONOTONIC_USEC=123456789"


def test_lifecycle_messages_arrive_in_order(path_systemd: FakeSystemd) -> None:
    with SdNotifier(path_systemd.environ) as notifier:
        notifier.ready()
        notifier.watchdog()
        notifier.status("running")
        notifier.stopping()
    received = [path_systemd.receive() for _ in range(4)]
    assert received == ["READY=1", "WATCHDOG=1", "STATUS=running", "STOPPING=1"]


def test_datagram_carries_the_senders_pid(path_systemd: FakeSystemd) -> None:
    with SdNotifier(path_systemd.environ) as notifier:
        notifier.ready()
        message, pid = path_systemd.receive_with_sender_pid()
    assert (message, pid) == ("READY=1", os.getpid())


# -- outside systemd -------------------------------------------------------------


def test_without_notify_socket_every_call_is_a_no_op(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.DEBUG, logger="rtrate.daemon.sdnotify")
    with SdNotifier({}) as notifier:
        assert not notifier.enabled
        assert notifier.ready() is False
        assert notifier.watchdog() is False
        assert notifier.status("x") is False
        assert notifier.stopping() is False
        assert notifier.reloading() is False
        assert notifier.watchdog_interval_s() is None
        assert notifier.failures == 0
    assert caplog.records == []


def test_empty_notify_socket_is_treated_as_unset() -> None:
    with SdNotifier({"NOTIFY_SOCKET": ""}) as notifier:
        assert not notifier.enabled
        assert notifier.ready() is False


def test_default_environment_is_os_environ(
    path_systemd: FakeSystemd, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("NOTIFY_SOCKET", path_systemd.notify_socket)
    with SdNotifier() as notifier:
        notifier.ready()
    assert path_systemd.receive() == "READY=1"


# -- failures: logged once, never raised ----------------------------------------


def test_relative_notify_socket_is_refused_and_logged(caplog: pytest.LogCaptureFixture) -> None:
    with SdNotifier({"NOTIFY_SOCKET": "run/notify"}) as notifier:
        assert not notifier.enabled
        assert notifier.ready() is False
    assert [r.levelno for r in caplog.records] == [logging.ERROR]
    assert "run/notify" in caplog.records[0].getMessage()


def test_missing_socket_is_logged_once_with_its_errno(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.DEBUG, logger="rtrate.daemon.sdnotify")
    with SdNotifier({"NOTIFY_SOCKET": str(tmp_path / "absent")}) as notifier:
        assert notifier.ready() is False
        assert notifier.watchdog() is False
        assert notifier.watchdog() is False
        assert notifier.failures == 3
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1
    assert "ENOENT" in warnings[0].getMessage()
    assert sum(r.levelno == logging.DEBUG for r in caplog.records) == 2


def test_manager_going_away_does_not_raise(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    path = tmp_path / "notify"
    with _receiver() as sock:
        sock.bind(os.fsencode(path))
        notifier = SdNotifier({"NOTIFY_SOCKET": str(path)})
    path.unlink()
    with notifier:
        assert notifier.watchdog() is False
    assert notifier.failures == 1
    assert "ENOENT" in caplog.records[0].getMessage()


def test_full_queue_drops_the_message_instead_of_blocking(
    path_systemd: FakeSystemd, caplog: pytest.LogCaptureFixture
) -> None:
    with SdNotifier(path_systemd.environ) as notifier:
        sent = 0
        while notifier.watchdog():  # nobody reads: the queue fills up
            sent += 1
            assert sent < 100_000, "the receive queue never filled"
    assert sent > 0
    assert notifier.failures == 1
    assert "EAGAIN" in caplog.records[0].getMessage()


def test_a_new_errno_is_logged_again(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    path = tmp_path / "notify"
    with _receiver() as sock:
        sock.bind(os.fsencode(path))
        with SdNotifier({"NOTIFY_SOCKET": str(path)}) as notifier:
            while notifier.watchdog():  # EAGAIN once the queue is full
                pass
            path.unlink()
            notifier.watchdog()  # ENOENT
    messages = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(messages) == 2
    assert "EAGAIN" in messages[0]
    assert "ENOENT" in messages[1]


# -- lifetime --------------------------------------------------------------------


def test_close_is_idempotent_and_silences_later_calls(path_systemd: FakeSystemd) -> None:
    notifier = SdNotifier(path_systemd.environ)
    notifier.close()
    notifier.close()
    assert not notifier.enabled
    assert notifier.ready() is False
    assert notifier.failures == 0


def test_exit_closes_even_on_error(path_systemd: FakeSystemd) -> None:
    with pytest.raises(RuntimeError), SdNotifier(path_systemd.environ) as notifier:
        raise RuntimeError("main loop failed")
    assert not notifier.enabled


# -- watchdog interval -------------------------------------------------------------

PID = 4242


@pytest.mark.parametrize(
    ("environ", "expected_s"),
    [
        ({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(PID)}, 2.0),
        ({"WATCHDOG_USEC": "500000"}, 0.5),  # no WATCHDOG_PID: meant for us
        ({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "1"}, None),  # inherited by a child
        ({"WATCHDOG_PID": str(PID)}, None),
        ({}, None),
    ],
)
def test_watchdog_interval_from_environment(
    environ: dict[str, str], expected_s: float | None
) -> None:
    with SdNotifier(environ, pid=PID) as notifier:
        assert notifier.watchdog_interval_s() == expected_s


@pytest.mark.parametrize(
    "environ",
    [
        {"WATCHDOG_USEC": "2s"},
        {"WATCHDOG_USEC": "0"},
        {"WATCHDOG_USEC": "-1000"},
        {"WATCHDOG_USEC": "1000", "WATCHDOG_PID": "self"},
    ],
)
def test_invalid_watchdog_values_disable_the_watchdog_with_a_warning(
    environ: dict[str, str], caplog: pytest.LogCaptureFixture
) -> None:
    with SdNotifier(environ, pid=PID) as notifier:
        assert notifier.watchdog_interval_s() is None
    assert [r.levelno for r in caplog.records] == [logging.WARNING]
    assert "WATCHDOG_" in caplog.records[0].getMessage()


def test_watchdog_pid_defaults_to_this_process() -> None:
    environ = {"WATCHDOG_USEC": "1000000", "WATCHDOG_PID": str(os.getpid())}
    with SdNotifier(environ) as notifier:
        assert notifier.watchdog_interval_s() == 1.0


def test_environment_is_read_once(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("WATCHDOG_USEC", "1000000")
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    with SdNotifier() as notifier:
        monkeypatch.setenv("WATCHDOG_USEC", "3000000")
        assert notifier.watchdog_interval_s() == 1.0
