"""Real-SocketCAN helpers shared by the vcan tests (tests/vcan/) and benchmarks (bench/*_vcan.py).

What both need to drive ``rtrate run`` on a vcan interface with real peers: the CAN matrix
constants a peer needs (ids, data ids, CRC), candump -L files, a ``candump`` recorder and
``canplayer`` (can-utils: C programs, so an emulated CPU spends its time on the daemon,
not on the test harness), raw CAN_RAW sockets with kernel filters, kernel timestamps and
drop counts, the kernel's receiver lists, the daemon as a subprocess with its log lines
and its stop line parsed, and process CPU time. Nothing here imports rtrate: a peer knows
the matrix, not the implementation.
"""

from __future__ import annotations

import contextlib
import os
import platform
import queue
import re
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO

REPO = Path(__file__).resolve().parents[2]
DBC = REPO / "dbc" / "rtrate.dbc"
BUNDLED_CONFIG = REPO / "config" / "rtrate.yaml"

PI_ID, PD_ID, RATE_ID, DIAG_ID = 0x0CFF5080, 0x0CFF5181, 0x0CFF6090, 0x18FF6190
SENSOR_IDS = (PI_ID, PD_ID)
OUTPUT_IDS = (RATE_ID, DIAG_ID)
PI_DATA_ID, PD_DATA_ID, RATE_DATA_ID, DIAG_DATA_ID = 0xFF50, 0xFF51, 0xFF60, 0xFF61
VALID, DEGRADED, INVALID_INPUT, INITIALISING, NOT_AVAILABLE = 0, 1, 2, 3, 15

CAN_EFF_FLAG = 0x80000000
CAN_EFF_MASK = 0x1FFFFFFF
CAN_FRAME = struct.Struct("=IB3x8s")
SOL_CAN_RAW = getattr(socket, "SOL_CAN_RAW", 101)
CAN_RAW_FILTER = getattr(socket, "CAN_RAW_FILTER", 1)
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
SO_RXQ_OVFL = 40
SO_RCVBUFFORCE = 33
TIMESPEC = struct.Struct("@ll")


# -- the matrix, as a peer sees it -----------------------------------------------------------
def crc8_sae_j1850(data: bytes) -> int:
    """CRC-8/SAE-J1850: poly 0x1D, init 0xFF, no reflection, final XOR 0xFF."""
    crc = 0xFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


assert crc8_sae_j1850(b"123456789") == 0x4B  # the check value of CAN-MATRIX.md


def e2e_ok(data: bytes, data_id: int) -> bool:
    """Byte 7 is the CRC over the data id (low byte first) and bytes 0..6."""
    return crc8_sae_j1850(bytes((data_id & 0xFF, data_id >> 8)) + data[:7]) == data[7]


def sensor_payload(raw: int, counter: int, data_id: int) -> bytes:
    """8 bytes: the 16-bit value (Intel), zeros, the alive counter (bits 48-51), the CRC."""
    body = struct.pack("<H4xB", raw, counter & 0x0F)
    return body + bytes((crc8_sae_j1850(bytes((data_id & 0xFF, data_id >> 8)) + body),))


def rate_status(data: bytes) -> int:
    """RATE_Status of a BRAKE_RATE payload."""
    return data[4] & 0x0F


def diag_page(data: bytes) -> int:
    """DIAG_Page of an RTRATE_DIAG payload."""
    return data[0] & 0x0F


# -- candump -L files ------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class Frame:
    """One CAN frame of a recording: timestamp (s), 29/11-bit id, payload."""

    t: float
    can_id: int
    data: bytes

    @property
    def key(self) -> tuple[int, bytes]:
        """What identifies the frame's content (id and payload)."""
        return self.can_id, self.data


def parse_candump(path: Path) -> tuple[list[Frame], list[str]]:
    """Frames of a ``candump -L`` log, and its DROPCOUNT/other non-frame lines."""
    frames: list[Frame] = []
    other: list[str] = []
    for line in path.read_text(encoding="ascii", errors="replace").splitlines():
        parts = line.split()
        if len(parts) == 3 and parts[0].startswith("(") and "#" in parts[2]:
            ident, _, payload = parts[2].partition("#")
            frames.append(Frame(float(parts[0][1:-1]), int(ident, 16), bytes.fromhex(payload)))
        elif line.strip():
            other.append(line)
    return frames, other


def write_candump(path: Path, frames: Iterable[Frame], channel: str) -> None:
    """``frames`` as a candump -L log on ``channel`` (29-bit ids)."""
    with path.open("w", encoding="ascii") as out:
        for f in frames:
            out.write(f"({f.t:017.6f}) {channel} {f.can_id:08X}#{f.data.hex().upper()}\n")


# -- the kernel ------------------------------------------------------------------------------
def open_raw(iface: str, ids: Iterable[int] = (), *, rcvbuf: int = 0,
             timestamps: bool = False) -> socket.socket:
    """A CAN_RAW socket on ``iface``; ``ids`` (29-bit) as exact receive filters, none: all;
    with ``timestamps``, kernel receive stamps and the drop count on every recvmsg."""
    sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    ids = list(ids)
    if ids:
        sock.setsockopt(SOL_CAN_RAW, CAN_RAW_FILTER, b"".join(
            struct.pack("=II", i | CAN_EFF_FLAG, CAN_EFF_MASK | CAN_EFF_FLAG) for i in ids))
    if timestamps:
        sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        sock.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
    if rcvbuf:
        try:
            sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, rcvbuf)
        except OSError:  # not root: capped at net.core.rmem_max
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    sock.bind((iface,))
    return sock


def receivers(iface: str, can_id: int) -> int:
    """CAN_RAW receivers on ``iface`` with a filter on ``can_id`` (/proc/net/can/rcvlist_*)."""
    count = 0
    for name in ("rcvlist_all", "rcvlist_fil", "rcvlist_eff", "rcvlist_sff"):
        try:
            text = Path("/proc/net/can", name).read_text()
        except OSError:
            continue
        for line in text.splitlines():
            cols = line.split()
            if len(cols) >= 3 and cols[0] == iface:
                with contextlib.suppress(ValueError):
                    if int(cols[1], 16) & CAN_EFF_MASK == can_id:
                        count += 1
    return count


def can_tx_frames() -> int | None:
    """Frames sent on all CAN interfaces since boot (/proc/net/can/stats TXF), or None."""
    with contextlib.suppress(OSError, ValueError):
        for line in Path("/proc/net/can/stats").read_text().splitlines():
            if "(TXF)" in line:
                return int(line.split()[0])
    return None


def process_cpu_s(pid: int) -> float:
    """utime + stime of process ``pid`` (s), from /proc/PID/stat."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def machine() -> str:
    """One line on where this runs: the VM or the host, kernel, CPUs, Python."""
    cpu = "?"
    text = ""
    with contextlib.suppress(OSError):
        text = Path("/proc/cpuinfo").read_text()
    for line in text.splitlines():
        if line.startswith("model name"):
            cpu = line.split(":", 1)[1].strip()
            break
    virt = "hypervisor" if " hypervisor" in text else "bare metal?"
    where = "tools/vcan-vm guest (qemu)" if os.environ.get("RTRATE_VCAN_VM") == "1" else "host"
    return (f"{where}; {platform.system()} {platform.release()} {platform.machine()}; "
            f"{os.cpu_count()} CPUs ({cpu}, {virt}); Python {platform.python_version()}")


# -- can-utils -------------------------------------------------------------------------------
class Candump:
    """``candump -L -d -D IFACE,ID:MASK,...`` into a file (µs kernel stamps); -D survives
    the link going down. Started once the kernel lists its filter."""

    def __init__(self, iface: str, ids: Sequence[int], path: Path, *,
                 tool: str = "candump") -> None:
        self.path = path
        before = receivers(iface, ids[0])
        spec = ",".join([iface] + [f"{i:08X}:{CAN_EFF_MASK:08X}" for i in ids])
        self._out = path.open("wb")
        self.proc = subprocess.Popen([tool, "-L", "-d", "-D", spec], stdout=self._out,
                                     stderr=subprocess.PIPE)
        deadline = time.monotonic() + 10.0
        while receivers(iface, ids[0]) <= before and time.monotonic() < deadline:
            if self.proc.poll() is not None:
                break
            time.sleep(0.01)
        if self.proc.poll() is not None:
            raise RuntimeError(f"candump failed: {self._stop()}")

    def _stop(self) -> str:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            _, err = self.proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            _, err = self.proc.communicate()
        self._out.close()
        return err.decode(errors="replace")

    def stop(self) -> tuple[list[Frame], list[str]]:
        """The recorded frames, and the other lines (DROPCOUNT, errors; not "interface down")."""
        err = self._stop()
        frames, other = parse_candump(self.path)
        return frames, other + [line for line in err.splitlines()
                                if line.strip() and "interface down" not in line]


def canplayer(log: Path, iface: str, *, tool: str = "canplayer") -> subprocess.Popen[bytes]:
    """canplayer replaying ``log`` (recorded on can0) into ``iface`` at its pace (started)."""
    return subprocess.Popen([tool, "-I", str(log), f"{iface}=can0"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


# -- the daemon ------------------------------------------------------------------------------
def rtrate_cmd() -> list[str]:
    """The installed ``rtrate`` script beside this Python, or ``python -m rtrate.cli``."""
    script = Path(sys.executable).with_name("rtrate")
    return [str(script)] if script.exists() else [sys.executable, "-m", "rtrate.cli"]


_STOP_LINE = re.compile(r"stopped \(.*?\): (?P<status>\w+); bus \S+ (?:up|DOWN); (?P<rest>.*)")
_FIGURES = {
    "rx": r"rx (\d+) frames", "ok": r"\((\d+) sensor ok\)", "tx": r"tx (\d+);",
    "kernel_drops": r"kernel drops (\d+)", "shed": r"shed (\d+)", "late": r"late (\d+)",
    "overtaken": r"overtaken (\d+)",
    "err": r"error frames (\d+)", "bus": r"bus (\d+),", "rxerr": r", rx (\d+),",
    "dropped": r"tx dropped (\d+)", "reopens": r"reopens (\d+)",
}


def stop_figures(log: str) -> dict[str, int | str] | None:
    """The figures of the daemon's "stopped (...): STATUS; bus ...; rx N frames ..." line."""
    match = None
    for match in _STOP_LINE.finditer(log):
        pass
    if match is None:
        return None
    rest = match["rest"]
    figures: dict[str, int | str] = {"status": match["status"]}
    for name, pattern in _FIGURES.items():
        found = re.search(pattern, rest)
        if found:
            figures[name] = int(found.group(1))
    return figures


class DaemonProcess:
    """``rtrate run --config FILE [--channel IFACE]`` as a subprocess; its log lines kept.

    Started once it logged its output clock's start (``start_s``, the receive-clock time
    that ``rtrate replay --start`` takes), or RuntimeError with its log.
    """

    START = re.compile(r"output clock started at (\d+\.\d+)")

    def __init__(self, config: Path, channel: str | None = None, *, cwd: Path = REPO,
                 timeout_s: float = 180.0, command: Sequence[str] | None = None) -> None:
        self.lines: list[str] = []
        self._queue: queue.Queue[str] = queue.Queue()
        args = [*(command or rtrate_cmd()), "run", "--config", str(config)]
        if channel is not None:
            args += ["--channel", channel]
        self.proc = subprocess.Popen(args, cwd=cwd, stdin=subprocess.DEVNULL,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                     text=True, bufsize=1)
        self.pid = self.proc.pid
        self._reader = threading.Thread(target=self._read, args=(self.proc.stderr,), daemon=True)
        self._reader.start()
        try:
            match = self.wait_for(self.START, timeout_s)
        except BaseException:
            self.stop()
            raise
        self.start_text = match.group(1)
        self.start_s = float(self.start_text)

    def _read(self, stream: IO[str]) -> None:
        for line in stream:
            self._queue.put(line.rstrip("\n"))
        stream.close()

    def _drain(self) -> None:
        with contextlib.suppress(queue.Empty):
            while True:
                self.lines.append(self._queue.get_nowait())

    def log(self) -> str:
        """Everything it logged so far."""
        self._drain()
        return "\n".join(self.lines)

    def wait_for(self, pattern: re.Pattern[str], timeout_s: float = 60.0,
                 after: int = 0) -> re.Match[str]:
        """The first log line from index ``after`` on that matches; RuntimeError on exit or
        timeout (with the log)."""
        deadline = time.monotonic() + timeout_s
        seen = after
        while True:
            self._drain()
            for line in self.lines[seen:]:
                match = pattern.search(line)
                if match:
                    return match
            seen = max(seen, len(self.lines))
            if self.proc.poll() is not None:
                time.sleep(0.2)
                raise RuntimeError(f"rtrate run exited ({self.proc.returncode}) before logging "
                                   f"{pattern.pattern!r}:\n{self.log()}")
            if time.monotonic() > deadline:
                raise RuntimeError(f"rtrate run did not log {pattern.pattern!r} within "
                                   f"{timeout_s:.0f} s:\n{self.log()}")
            time.sleep(0.02)

    def signal(self, signum: int) -> None:
        """Send ``signum`` to the daemon."""
        self.proc.send_signal(signum)

    def stop(self, timeout_s: float = 60.0) -> int:
        """SIGTERM, wait (kill after ``timeout_s``); its exit status."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            rc = self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            rc = self.proc.wait()
        self._reader.join(10)
        self._drain()
        return rc

    def figures(self) -> dict[str, int | str] | None:
        """The figures of its stop line (None before it stopped)."""
        return stop_figures(self.log())


def set_config_key(text: str, key: str, value: Callable[[str], str]) -> str:
    """``text`` (a YAML config) with the one line ``key: old`` set to ``value(old)``."""
    pattern = re.compile(rf"^(\s*{key}:\s*)(\S+)", re.MULTILINE)
    new, count = pattern.subn(lambda m: m.group(1) + value(m.group(2)), text)
    if count != 1:
        raise ValueError(f"config: {count} lines set {key}; expected exactly one")
    return new


def vcan_config(dest: Path, iface: str, *, scale: float = 1.0, source: Path = BUNDLED_CONFIG,
                settings: dict[str, str] | None = None) -> Path:
    """``source`` on socketcan/``iface`` with the absolute DBC path, ``timing.max_skew_s``
    and ``stale_timeout_s`` times ``scale`` (for sensor logs played ``scale`` times slower:
    pairing and staleness stay as at 1 kHz) and the other ``settings`` (key: value)."""
    text = source.read_text(encoding="utf-8")
    dbc = re.search(r"^\s*dbc:\s*(\S+)", text, re.MULTILINE)
    dbc_path = (source.parent / dbc.group(1)).resolve() if dbc else DBC
    for key, value in {"interface": "socketcan", "channel": iface, "dbc": str(dbc_path),
                       **(settings or {})}.items():
        text = set_config_key(text, key, lambda _old, v=value: v)
    if scale != 1.0:
        for key in ("max_skew_s", "stale_timeout_s"):
            text = set_config_key(text, key, lambda old: repr(float(old) * scale))
    dest.write_text(text, encoding="utf-8")
    return dest
