"""Fixtures for tests that need a real SocketCAN interface (virtual CAN, vcan).

``vcan_channel`` gives the interface name (``$RTRATE_VCAN_IFACE``, default
``vcan0``) when the kernel has CAN and the interface is up, and skips the test
with the reason otherwise.  On a kernel without CAN, run the tests through
``tools/vcan-vm`` (``make test-vcan``), which boots a small VM that has one.
Inside that VM ``RTRATE_VCAN_REQUIRE=1`` is set: a missing interface is then an
error, never a silent skip.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import socket
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

IFACE_ENV = "RTRATE_VCAN_IFACE"
DEFAULT_IFACE = "vcan0"
REQUIRE_ENV = "RTRATE_VCAN_REQUIRE"
HINT = "run `make test-vcan` (tools/vcan-vm runs the tests in a VM with a vcan interface)"

ARPHRD_CAN = 280  # include/uapi/linux/if_arp.h
IFF_UP = 0x1


def vcan_iface_name() -> str:
    """Interface the vcan tests use: ``$RTRATE_VCAN_IFACE`` or ``vcan0``."""
    return os.environ.get(IFACE_ENV) or DEFAULT_IFACE


def can_socket_error() -> str | None:
    """Why no raw CAN socket can be opened here, or None if one can."""
    if not hasattr(socket, "AF_CAN") or not hasattr(socket, "CAN_RAW"):
        return "this Python has no socket.AF_CAN (not Linux?)"
    try:
        sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        return f"kernel has no CAN (AF_CAN socket failed: {exc})"
    sock.close()
    return None


def iface_error(name: str) -> str | None:
    """Why ``name`` is not a usable (existing, CAN, up) interface, or None."""
    base = Path("/sys/class/net") / name
    if not base.is_dir():
        return f"interface {name} does not exist"
    try:
        if_type = int((base / "type").read_text().strip())
        flags = int((base / "flags").read_text().strip(), 16)
    except (OSError, ValueError) as exc:
        return f"cannot read the state of {name}: {exc}"
    if if_type != ARPHRD_CAN:
        return f"interface {name} is not a CAN interface (type {if_type})"
    if not flags & IFF_UP:
        return f"interface {name} is down"
    return None


def _run(*cmd: str) -> str | None:
    """Run a command; the error text if it failed, else None."""
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=30, check=False)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"{' '.join(cmd)}: {exc}"
    if proc.returncode != 0:
        return f"{' '.join(cmd)}: {(proc.stderr or proc.stdout).strip() or proc.returncode}"
    return None


def create_vcan(name: str) -> str | None:
    """Create ``name`` as a vcan interface and bring it up, if the kernel allows
    it and we are root.  Returns None on success, else the reason it failed."""
    if iface_error(name) is None:
        return None
    if os.geteuid() != 0:
        return f"not root, cannot create or bring up {name}"
    ip = shutil.which("ip") or shutil.which("ip", path="/usr/sbin:/sbin:/usr/bin:/bin")
    if ip is None:
        return "ip(8) not found (install iproute2)"
    if not (Path("/sys/class/net") / name).exists():
        modprobe = shutil.which("modprobe", path="/usr/sbin:/sbin:/usr/bin:/bin")
        if modprobe is not None:
            _run(modprobe, "-q", "vcan")  # best effort; the add below tells
        err = _run(ip, "link", "add", "dev", name, "type", "vcan")
        if err is not None:
            return err
    err = _run(ip, "link", "set", "up", "dev", name)
    if err is not None:
        return err
    return iface_error(name)


def vcan_unavailable_reason(name: str, create: bool = True) -> str | None:
    """Why the vcan tests cannot run on ``name`` here, or None if they can."""
    err = can_socket_error()
    if err is not None:
        return err
    if iface_error(name) is None:
        return None
    if create and os.environ.get("RTRATE_VCAN_NO_CREATE") != "1":
        err = create_vcan(name)
        if err is None:
            return None
        return f"{iface_error(name) or 'interface unusable'} and could not be set up ({err})"
    return iface_error(name)


def _vcan_required() -> bool:
    return os.environ.get(REQUIRE_ENV, "") not in ("", "0")


SO_TIMESTAMPNS = 35  # asm-generic/socket.h (Python's socket module does not name it)


@pytest.fixture(scope="session")
def vcan_channel() -> Iterator[str]:
    """Name of an up vcan interface; skips (or fails under RTRATE_VCAN_REQUIRE=1)
    when the kernel has no CAN or the interface cannot be used.

    For the session it also holds a socket with receive timestamps on. Linux stamps
    received frames only while some socket wants stamps, and switches that on in a
    deferred work item when the first such socket asks (net_enable_timestamp); a frame
    received before the work ran is stamped when it is read ("race occurred between
    timestamp enabling and packet receiving", net/socket.c). Tests that open all their
    sockets afresh, one after another, would each start in that window: in the VM, 12 of
    30 frames sent right after a fresh socket asked for stamps carried the time they were
    read 200 ms later, none of 30 with such a socket held open (2026-12-18), and a kernel
    job's test once saw its first frame stamped 1 s late beside a CPU hog. A daemon on a
    gateway holds its socket open, so only its very first frames could meet the window;
    this keeps the tests where the daemon is, not at a switch-on each time.
    """
    name = vcan_iface_name()
    reason = vcan_unavailable_reason(name)
    if reason is not None:
        message = f"{reason}; {HINT}"
        if _vcan_required():
            pytest.fail(f"{REQUIRE_ENV} is set but vcan is unusable: {message}", pytrace=False)
        pytest.skip(message)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as stamps_on:
        stamps_on.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        time.sleep(0.05)  # (the deferred switch-on: let it run before the first test)
        yield name


@pytest.fixture
def make_bus(vcan_channel: str) -> Iterator[Callable[..., Any]]:
    """Factory for python-can SocketCAN buses on the vcan interface; every bus
    it made is shut down after the test."""
    import can

    buses: list[can.BusABC] = []

    def factory(**kwargs: Any) -> can.BusABC:
        kwargs.setdefault("channel", vcan_channel)
        bus = can.Bus(interface="socketcan", ignore_config=True, **kwargs)
        buses.append(bus)
        return bus

    yield factory
    for bus in reversed(buses):
        with contextlib.suppress(Exception):
            bus.shutdown()


@pytest.fixture
def ip_tool() -> str:
    """ip(8), for tests that take interfaces down or delete them (they need root)."""
    if os.geteuid() != 0:
        pytest.skip("needs root to take the interface down")
    ip = shutil.which("ip") or shutil.which("ip", path="/usr/sbin:/sbin:/usr/bin:/bin")
    if ip is None:
        pytest.skip("ip(8) not found")
    return ip
