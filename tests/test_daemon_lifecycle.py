"""Lifecycle: sd_notify against a fake NOTIFY_SOCKET, signals, SIGHUP reload, exit statuses."""

from __future__ import annotations

import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from itertools import pairwise
from pathlib import Path

import pytest

from rtrate import cli
from rtrate.config.model import Config, load_config
from rtrate.daemon.runtime import Cause
from rtrate.daemon.sdnotify import SdNotifier
from rtrate.daemon.service import Service
from rtrate.daemon.signals import Control, installed
from rtrate.journal import JournalFormatter
from rtrate.pipeline.pipeline import Pipeline
from rtrate.values import CanFrame
from tests.support.fakes import RATE_ID, START, FakeClock, Medium, unique_channel, write_config

REPO = Path(__file__).resolve().parent.parent


class FakeSystemd:
    """The manager's end of NOTIFY_SOCKET: an AF_UNIX datagram socket in tmp_path."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(os.fsencode(path))

    def environ(self, watchdog_usec: int | None = None) -> dict[str, str]:
        env = {"NOTIFY_SOCKET": str(self.path)}
        if watchdog_usec is not None:
            env["WATCHDOG_USEC"] = str(watchdog_usec)
        return env

    def drain(self) -> list[str]:
        self.sock.setblocking(False)
        out: list[str] = []
        while True:
            try:
                out.append(self.sock.recv(4096).decode())
            except BlockingIOError:
                return out

    def wait_for(self, prefix: str, timeout_s: float = 30.0) -> list[str]:
        """Messages up to and including the first one starting with ``prefix``."""
        self.sock.setblocking(True)
        self.sock.settimeout(timeout_s)
        seen: list[str] = []
        while True:
            message = self.sock.recv(4096).decode()
            seen.append(message)
            if message.startswith(prefix):
                return seen


@pytest.fixture
def systemd(tmp_path: Path) -> Iterator[FakeSystemd]:
    path = tmp_path / "notify"
    if len(os.fsencode(path)) >= 108:
        pytest.skip(f"tmp_path too long for an AF_UNIX socket path: {path}")
    fake = FakeSystemd(path)
    yield fake
    fake.sock.close()


class Script:
    """A tap that plays signals at fake times (what systemd would send)."""

    def __init__(self, clock: FakeClock, control: Control, cues: list[tuple[float, int]],
                 systemd: FakeSystemd | None = None) -> None:
        self.clock, self.control, self.cues = clock, control, sorted(cues)
        self.fired: list[tuple[float, int]] = []
        self.systemd = systemd
        self.messages: list[str] = []

    def on_received(self, frame: CanFrame) -> None:
        pass

    def on_output(self, pipeline: Pipeline, frame: CanFrame, sent: bool, cause: Cause,
                  measured: object) -> None:
        if self.systemd is not None:  # read as systemd does, before the socket queue fills
            self.messages.extend(self.systemd.drain())
        while self.cues and self.clock.t >= self.cues[0][0]:
            _at, signum = self.cues.pop(0)
            self.fired.append((self.clock.t, signum))
            self.control.on_signal(signum)


def test_sd_notify_ready_watchdog_status_reload_stopping(tmp_path: Path, systemd: FakeSystemd) -> None:
    path = write_config(tmp_path / "rtrate.yaml", unique_channel())
    clock = FakeClock(base=START)
    medium = Medium(clock)
    control = Control()
    script = Script(clock, control, [(1.5, signal.SIGHUP), (2.5, signal.SIGTERM)], systemd)
    with SdNotifier(systemd.environ(watchdog_usec=600_000)) as notifier:
        service = Service(load_config(path), load_config=lambda: load_config(path),
                          notifier=notifier, control=control, clock=clock,
                          bus_factory=medium.factory, tap=script)
        assert service.run() == 0
    messages = script.messages + systemd.drain()
    assert messages[0].startswith("READY=1\nSTATUS=INITIALISING; bus ")
    watchdogs = messages.count("WATCHDOG=1")
    assert 8 <= watchdogs <= 10  # every 0.3 s (half of WatchdogSec) over 2.5 s
    reload_at = next(i for i, m in enumerate(messages) if m.startswith("RELOADING=1\nMONOTONIC_USEC="))
    assert messages[reload_at + 1].startswith("READY=1\nSTATUS=")
    statuses = [m for m in messages if m.startswith("STATUS=")]
    assert len(statuses) >= 2 and "rx 0 frames" in statuses[0] and "faults:" in statuses[0]
    assert messages[-2] == "STOPPING=1" and messages[-1].startswith("STATUS=stopped: NOT_AVAILABLE")
    assert control.stop_reason == "SIGTERM"
    # the loop reacted at its next step: at most one wait after the signal, and the wait
    # ends at the next keep-alive (10 ms) plus the hold-back at the latest
    keepalive = service.config.timing.keepalive_period_s + service.hold_back_s
    assert clock.t - script.fired[-1][0] <= min(service.timing.max_wait_s, keepalive) + 1e-6
    assert service.stats.reloads == 1


def test_signal_handlers_only_set_flags_and_are_restored() -> None:
    control = Control()
    before = signal.getsignal(signal.SIGTERM)
    with installed(control):
        assert signal.getsignal(signal.SIGTERM) == control.on_signal
        assert signal.getsignal(signal.SIGHUP) == control.on_signal
        os.kill(os.getpid(), signal.SIGHUP)
        os.kill(os.getpid(), signal.SIGINT)  # no KeyboardInterrupt
        for _ in range(100_000):
            if control.stop_requested and control.reload_requested:
                break
    assert signal.getsignal(signal.SIGTERM) == before
    assert control.reload_requested and control.stop_requested and control.stop_reason == "SIGINT"
    control.on_signal(signal.SIGTERM)
    assert control.stop_reason == "SIGINT"  # the first reason is kept


def _reload_setup(tmp_path: Path, caplog: pytest.LogCaptureFixture):  # type: ignore[no-untyped-def]
    caplog.set_level(logging.INFO, logger="rtrate")
    channel = unique_channel()
    path = write_config(tmp_path / "rtrate.yaml", channel)
    clock = FakeClock(base=START)
    medium = Medium(clock)
    applied: list[Config] = []
    service = Service(load_config(path), load_config=lambda: load_config(path), clock=clock,
                      bus_factory=medium.factory, on_config=applied.append)
    service.start()
    for _ in range(20):
        service.step()
    return channel, path, clock, medium, service, applied


def test_reload_with_a_good_config_rebuilds_the_pipeline_on_the_same_bus(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    channel, path, clock, medium, service, applied = _reload_setup(tmp_path, caplog)
    old_pipeline, old_bus = service.pipeline, service.bus
    write_config(path, channel, extra={"keepalive_period_s: 0.010": "keepalive_period_s: 0.020"})
    service.control.on_signal(signal.SIGHUP)
    service.step()
    assert service.pipeline is not old_pipeline and service.bus is old_bus
    assert service.config.timing.keepalive_period_s == 0.020 and applied == [service.config]
    t_reload = clock.time()
    for _ in range(60):
        service.step()
    assert len(medium.opens) == 1 and service.stats.reloads == 1
    sent = [t for t, m in medium.sent if m.arbitration_id == RATE_ID and t >= t_reload]
    gaps = {round(b - a, 3) for a, b in pairwise(sent[1:])}
    assert gaps <= {0.020, 0.021, 0.019, 0.022}, gaps
    assert "configuration reloaded" in caplog.text
    service.stop()


def test_reload_with_a_new_channel_reopens_the_bus(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    _channel, path, _clock, medium, service, _applied = _reload_setup(tmp_path, caplog)
    new_channel = unique_channel()
    write_config(path, new_channel)
    assert service.reload()
    assert len(medium.opens) == 2 and medium.opens[-1][1]["channel"] == new_channel
    assert medium.buses[0].closed and not medium.buses[1].closed
    assert service.settings.channel == new_channel
    service.stop()


@pytest.mark.parametrize(("change", "expected"), [
    ({"stale_timeout_s: 0.005": "stale_timeout_s: -1"}, "timing.stale_timeout_s"),
    ({"version: 1": "version: 1\nbogus_key: 3"}, "bogus_key"),
    ({"interface: virtual": "interface: no-such-backend"}, "can.interface"),
    ({"log_level: info": "log_level: [unclosed"}, "not valid YAML"),
])
def test_reload_with_a_bad_config_keeps_the_running_one(
        tmp_path: Path, caplog: pytest.LogCaptureFixture, change: dict[str, str], expected: str) -> None:
    channel, path, _clock, medium, service, applied = _reload_setup(tmp_path, caplog)
    old = service.config, service.pipeline, service.bus
    write_config(path, channel, extra=change)
    assert service.reload() is False
    assert (service.config, service.pipeline, service.bus) == old and applied == []
    assert service.stats.reload_failures == 1 and "reload rejected" in caplog.text
    assert expected in caplog.text
    for _ in range(10):
        service.step()  # and it carries on, on the bus it had
    assert service.bus is old[2] and not medium.buses[0].closed and len(medium.buses) == 1
    service.stop()


def test_reload_with_a_missing_dbc_keeps_the_running_config(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    _channel, path, _clock, _medium, service, _applied = _reload_setup(tmp_path, caplog)
    text = path.read_text().replace(f"dbc: {REPO / 'dbc' / 'rtrate.dbc'}", "dbc: /nonexistent/x.dbc")
    assert "/nonexistent/x.dbc" in text
    path.write_text(text)
    assert service.reload() is False
    assert "cannot read the DBC file" in caplog.text and service.stats.reload_failures == 1
    service.stop()


# -- the command line -----------------------------------------------------------------


def test_run_with_a_bad_config_exits_78_naming_the_key(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = write_config(tmp_path / "bad.yaml", "x", extra={"max_skew_s: 0.002": "max_skew_s: 0.5"})
    assert cli.main(["run", "--config", str(bad)]) == cli.EXIT_CONFIG
    err = capsys.readouterr().err
    assert "config error" in err and "timing.max_skew_s" in err and "Traceback" not in err


def test_run_with_a_missing_dbc_or_config_exits_78(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = write_config(tmp_path / "c.yaml", "x")
    cfg.write_text(cfg.read_text().replace(str(REPO / "dbc" / "rtrate.dbc"), "/nonexistent/x.dbc"))
    assert cli.main(["run", "--config", str(cfg)]) == 78
    assert "DBC error" in capsys.readouterr().err
    assert cli.main(["run", "--config", str(tmp_path / "missing.yaml")]) == 78
    assert "cannot read config file" in capsys.readouterr().err
    assert cli.main(["run", "--config", str(cfg), "--channel", "two words"]) == 78
    assert "--channel" in capsys.readouterr().err


def _rtrate(*args: str, **kwargs) -> subprocess.Popen[str]:  # type: ignore[no-untyped-def]
    env = {**os.environ, "PYTHONPATH": str(REPO), **kwargs.pop("env", {})}
    return subprocess.Popen([sys.executable, "-m", "rtrate.cli", *args], env=env, text=True,
                            cwd=REPO, **kwargs)


def test_the_installed_entry_point_exits_78_for_a_config_error(tmp_path: Path) -> None:
    bad = write_config(tmp_path / "bad.yaml", "x", extra={"keepalive_period_s: 0.010": "keepalive_period_s: fast"})
    proc = _rtrate("run", "--config", str(bad), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    _out, err = proc.communicate(timeout=60)
    assert proc.returncode == 78, err
    assert "timing.keepalive_period_s" in err


def test_a_bus_that_cannot_be_opened_exits_1_for_a_restart(tmp_path: Path) -> None:
    cfg = write_config(tmp_path / "c.yaml", "can0", interface="socketcan")
    proc = _rtrate("run", "--config", str(cfg), "--channel", "rtrate-nosuch0",
                   stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    _out, err = proc.communicate(timeout=60)
    assert proc.returncode == 1, err
    assert "cannot open the CAN bus" in err and "rtrate-nosuch0" in err


def test_the_daemon_process_under_a_fake_systemd(tmp_path: Path, systemd: FakeSystemd) -> None:
    cfg = write_config(tmp_path / "c.yaml", unique_channel())
    log_path = tmp_path / "stderr.log"
    with log_path.open("w") as log_file:
        st = os.fstat(log_file.fileno())
        env = {**systemd.environ(watchdog_usec=2_000_000),
               "JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}"}
        proc = _rtrate("run", "--config", str(cfg), "--log-level", "info", env=env,
                       stdout=subprocess.DEVNULL, stderr=log_file)
        try:
            assert systemd.wait_for("READY=1")[-1].startswith("READY=1\nSTATUS=")
            systemd.wait_for("WATCHDOG=1")
            proc.send_signal(signal.SIGHUP)
            systemd.wait_for("RELOADING=1")
            assert systemd.wait_for("READY=1")[-1].startswith("READY=1")
            proc.send_signal(signal.SIGTERM)
            systemd.wait_for("STOPPING=1")
            assert proc.wait(timeout=30) == 0
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    text = log_path.read_text()
    assert "<6>rtrate.daemon: running on virtual channel" in text
    assert "<6>rtrate.daemon: configuration reloaded" in text
    assert "<6>rtrate.daemon: stopped (SIGTERM)" in text


def test_journal_prefixes_carry_syslog_priorities() -> None:
    formatter = JournalFormatter("%(name)s: %(message)s")
    record = logging.LogRecord("rtrate.daemon", logging.WARNING, __file__, 1, "bus down", None, None)
    assert formatter.format(record) == "<4>rtrate.daemon: bus down"


def test_a_background_reload_keeps_the_output_going_while_the_new_pipeline_is_built(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    # real clock, virtual bus: the rebuild takes 0.3 s (a slow gateway reading its DBC);
    # the keep-alives go on meanwhile, and the new configuration is applied when it is built
    caplog.set_level(logging.INFO, logger="rtrate")
    path = write_config(tmp_path / "rtrate.yaml", unique_channel())
    built = threading.Event()

    def slow_load() -> Config:
        time.sleep(0.3)
        config = load_config(path)
        built.set()
        return config

    sent: list[float] = []

    class Times:
        def on_received(self, frame: CanFrame) -> None:
            pass

        def on_output(self, pipeline: Pipeline, frame: CanFrame, sent_ok: bool,
                      cause: Cause, measured: object) -> None:
            if sent_ok and frame.arbitration_id == RATE_ID:
                sent.append(time.monotonic())

    control = Control()
    service = Service(load_config(path), load_config=slow_load, control=control, tap=Times(),
                      background_reload=True)
    service.start()
    try:
        deadline = time.monotonic() + 0.1
        while time.monotonic() < deadline:
            service.step()
        control.reload_requested = True
        t_reload = time.monotonic()
        deadline = t_reload + 5.0
        while service.stats.reloads == 0 and time.monotonic() < deadline:
            service.step()
    finally:
        service.stop()
    assert built.is_set() and service.stats.reloads == 1 and "configuration reloaded" in caplog.text
    during = [t for t in sent if t_reload <= t <= t_reload + 0.3]
    assert len(during) >= 10  # about 30 keep-alives of 10 ms while the build slept 0.3 s
