"""Frame-in to frame-out latency of ``rtrate run`` on a real SocketCAN interface (vcan).

    tools/vcan-vm -- /work/main/.venv/bin/python bench/latency_vcan.py [--frames 10000]
        [--floor-frames 5000] [--rate 1000] [--warmup-s 1] [--channel vcan0]
        [--config FILE] [--no-python-can-floor] [--json FILE]

canplayer plays a generated log of PI_SENSOR and PD_SENSOR at ``--rate`` (1 kHz) each, PD
0.5 ms after PI; ``rtrate run`` serves the interface as a subprocess; candump records every
PD frame and every BRAKE_RATE frame with its kernel timestamp. On vcan the kernel stamps a
frame once, when it is sent, and every receiving socket gets that stamp, so

    latency = stamp(BRAKE_RATE frame) - stamp(the PD frame that caused it)

is the time from the PD frame entering the bus to rtrate's answer entering it: the daemon's
wake-up, receive, pipeline, encode and send. Each PD frame carries an index in its value
(p_i fixed at 300 kPa, p_d = 5 + 20 * (k mod 200) Pa) and RATE_Pressure = p_i + p_d gives
it back, so every answer is matched to its PD frame by content, in order. Feeder and
recorder are C programs (can-utils): on an emulated machine a Python feeder and listener
would take the CPU the daemon needs (candump's stamps have 1 us resolution).

The floor, measured in the same run with the same feed and recorder: an echo process that
answers each PD frame at once, (1) with raw sockets (blocking recv, send) -- the raw-socket
round trip: sent on one socket, received on another, answered, with kernel stamps -- and
(2) with python-can (``bus.recv(0.002)``, ``bus.send``: the daemon's own receive and send
calls, without the pipeline). The goal: rtrate's p99 at most 3x the raw floor's p99.

The daemon runs as a subprocess (``rtrate run``, as in production), not as a thread of this
script: in-process it would share the GIL with whatever else runs here, and the GIL's 5 ms
switch interval would be measured instead of the daemon; as a process it has its own CPU
time (printed; bench/load_vcan.py measures CPU and memory under load).

If the responder cannot keep up (its CPU near 100 %, "unanswered" PD frames), the figures
are queueing delays, not per-frame latency: lower ``--rate``. Under software emulation
(tools/vcan-vm without KVM) every figure is several times the native one; compare rtrate's
only with the floor printed beside it.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import platform
import re
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
BUNDLED_CONFIG = REPO / "config" / "rtrate.yaml"

PI_ID, PD_ID, RATE_ID, DIAG_ID = 0x0CFF5080, 0x0CFF5181, 0x0CFF6090, 0x18FF6190
ECHO_ID = 0x0CFF60F0  # the floor's answer
PI_DATA_ID, PD_DATA_ID = 0xFF50, 0xFF51
VALID, DEGRADED, INVALID_INPUT, INITIALISING, NOT_AVAILABLE = 0, 1, 2, 3, 15

PI_RAW = 15000  # 300.00 kPa (0.02 kPa per bit)
PD_OFFSET_RAW = 32000  # raw of 0 Pa (1 Pa per bit, offset -32 kPa)
INDEX_CYCLE = 200  # p_d = 5 + 20 * j Pa, j = k mod 200: up to 3.985 kPa, inside full scale

CAN_EFF_FLAG = 0x80000000
CAN_EFF_MASK = 0x1FFFFFFF
CAN_FRAME = struct.Struct("=IB3x8s")
SOL_CAN_RAW = getattr(socket, "SOL_CAN_RAW", 101)
CAN_RAW_FILTER = getattr(socket, "CAN_RAW_FILTER", 1)
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
SO_RXQ_OVFL = 40
SO_RCVBUFFORCE = 33
TIMESPEC = struct.Struct("@ll")


# -- frames -------------------------------------------------------------------------------
def crc8_sae_j1850(data: bytes) -> int:
    """CRC-8/SAE-J1850: poly 0x1D, init 0xFF, no reflection, final XOR 0xFF."""
    crc = 0xFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


assert crc8_sae_j1850(b"123456789") == 0x4B


def sensor_payload(raw: int, counter: int, data_id: int) -> bytes:
    """8 bytes: the 16-bit value (Intel), zeros, the alive counter (bits 48-51), the CRC."""
    body = struct.pack("<H4xB", raw, counter & 0x0F)
    return body + bytes((crc8_sae_j1850(bytes((data_id & 0xFF, data_id >> 8)) + body),))


def pd_raw(index: int) -> int:
    return PD_OFFSET_RAW + 5 + 20 * (index % INDEX_CYCLE)


class SensorFrames:
    """PI and PD payloads for index k (alive counters run mod 16), precomputed."""

    def __init__(self) -> None:
        self._pi = [sensor_payload(PI_RAW, c, PI_DATA_ID) for c in range(16)]
        self._pd = [[sensor_payload(pd_raw(j), c, PD_DATA_ID) for c in range(16)]
                    for j in range(INDEX_CYCLE)]

    def pi_payload(self, k: int) -> bytes:
        return self._pi[k % 16]

    def pd_payload(self, k: int) -> bytes:
        return self._pd[k % INDEX_CYCLE][k % 16]


def answer_index(can_id: int, data: bytes) -> int | None:
    """The PD index (mod INDEX_CYCLE) an answer carries, or None (keep-alive, other)."""
    if can_id == ECHO_ID:
        raw = data[0] | data[1] << 8
        j, rest = divmod(raw - PD_OFFSET_RAW - 5, 20)
    elif can_id == RATE_ID:
        if data[4] & 0x0F not in (VALID, DEGRADED):
            return None
        j, rest = data[2] + (data[3] << 8) - PI_RAW, 0  # RATE_Pressure: 20 Pa per bit
    else:
        return None
    return j if rest == 0 and 0 <= j < INDEX_CYCLE else None


# -- sockets ------------------------------------------------------------------------------
def open_raw(iface: str, ids: Iterable[int] = (), *, rcvbuf: int = 0,
             timestamps: bool = False) -> socket.socket:
    """A CAN_RAW socket on ``iface``; ``ids`` (29-bit) as exact receive filters, none: all."""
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


def feed_log(path: Path, seconds: float, rate_hz: float = 1000.0, *,
             extras: Sequence[str] = (), extras_per_period: float = 0.0,
             pd_offset_s: float = 0.0005) -> tuple[int, int, int]:
    """A candump -L log for canplayer: PI_k at k/rate, PD_k ``pd_offset_s`` later (at most
    half a period; k < seconds * rate), and unrelated frames (``extras``: "ID#DATA" texts,
    in turn, ``extras_per_period`` per period on average, right after each PI).
    Returns the numbers of (PI, PD, other) frames."""
    frames = SensorFrames()
    period = 1.0 / rate_hz
    pd_offset = min(pd_offset_s, period / 2) / period
    count = round(seconds * rate_hz)
    owed, e, other = 0.0, 0, 0
    lines = []
    for k in range(count):
        t = 1.0 + k * period
        lines.append(f"({t:.6f}) can0 {PI_ID:08X}#{frames.pi_payload(k).hex().upper()}\n")
        if extras:
            owed += extras_per_period
            while owed >= 1.0:
                owed -= 1.0
                lines.append(f"({t:.6f}) can0 {extras[e % len(extras)]}\n")
                e += 1
                other += 1
        lines.append(f"({t + pd_offset * period:.6f}) can0 "
                     f"{PD_ID:08X}#{frames.pd_payload(k).hex().upper()}\n")
    path.write_text("".join(lines), encoding="ascii")
    return count, count, other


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


class Candump:
    """``candump -L -d IFACE,ID:MASK,...`` into a file (µs kernel stamps); C, so it costs
    little CPU on an emulated machine, where a Python listener would compete with rtrate."""

    def __init__(self, iface: str, ids: Sequence[int], path: Path) -> None:
        self.path = path
        before = receivers(iface, ids[0])
        spec = ",".join([iface] + [f"{i:08X}:{CAN_EFF_MASK:08X}" for i in ids])
        self._out = path.open("wb")
        self.proc = subprocess.Popen(["candump", "-L", "-d", "-D", spec], stdout=self._out,
                                     stderr=subprocess.PIPE)
        deadline = time.monotonic() + 10.0
        while receivers(iface, ids[0]) <= before and time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"candump failed: {self.proc.communicate()[1]!r}")
            time.sleep(0.01)

    def stop(self) -> tuple[list[tuple[int, int, bytes]], list[str]]:
        """(stamp in ns, id, payload) of each frame, and the other lines (DROPCOUNT...)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        _, err = self.proc.communicate(timeout=30)
        self._out.close()
        frames, other = [], [ln for ln in err.decode(errors="replace").splitlines()
                             if ln.strip() and "interface down" not in ln]
        with self.path.open(encoding="ascii", errors="replace") as log:
            for line in log:
                parts = line.split()
                if len(parts) == 3 and parts[0].startswith("(") and "#" in parts[2]:
                    sec, _, usec = parts[0][1:-1].partition(".")
                    ident, _, payload = parts[2].partition("#")
                    frames.append((int(sec) * 1_000_000_000 + int(usec) * 1000, int(ident, 16),
                                   bytes.fromhex(payload)))
                elif line.strip():
                    other.append(line.strip())
        return frames, other


def canplayer(log: Path, iface: str, timeout_s: float) -> subprocess.Popen[bytes]:
    """canplayer replaying ``log`` (recorded on can0) into ``iface`` at its pace (started)."""
    return subprocess.Popen(["canplayer", "-I", str(log), f"{iface}=can0"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


# -- the daemon ---------------------------------------------------------------------------
STOPPED = re.compile(r"stopped \(.*?\): (?P<status>\w+); bus \S+ (?:up|DOWN); rx (?P<rx>\d+) "
                     r"frames \((?P<ok>\d+) sensor ok\), tx (?P<tx>\d+); faults: error frames "
                     r"(?P<err>\d+), bus (?P<bus>\d+), rx (?P<rxerr>\d+), tx dropped "
                     r"(?P<dropped>\d+), reopens (?P<reopens>\d+)")


def scaled_config(source: Path, factor: float, dest: Path) -> Path:
    """``source`` with timing.max_skew_s and stale_timeout_s times ``factor`` (for sensor
    rates below 1 kHz, so that pairing and staleness stay as at 1 kHz) and the DBC path
    made absolute; ``source`` itself when ``factor`` is 1."""
    if factor == 1.0:
        return source
    text = source.read_text(encoding="utf-8")

    def setting(key: str, value: object) -> None:
        nonlocal text
        pattern = re.compile(rf"^(\s*{key}:\s*)(\S+)", re.MULTILINE)
        text, count = pattern.subn(lambda m: m.group(1) + str(value(m.group(2)) if callable(value)
                                                          else value), text)
        if count != 1:
            raise SystemExit(f"{source}: cannot set {key} ({count} matches)")

    dbc = re.search(r"^\s*dbc:\s*(\S+)", text, re.MULTILINE)
    if dbc:
        setting("dbc", (source.parent / dbc.group(1)).resolve())
    for key in ("max_skew_s", "stale_timeout_s"):
        setting(key, lambda old: repr(float(old) * factor))
    dest.write_text(text, encoding="utf-8")
    return dest


def rtrate_cmd() -> list[str]:
    script = Path(sys.executable).with_name("rtrate")
    return [str(script)] if script.exists() else [sys.executable, "-m", "rtrate.cli"]


class DaemonProcess:
    """``rtrate run --config FILE --channel IFACE`` with its stderr collected by a thread."""

    def __init__(self, config: Path, channel: str, timeout_s: float = 180.0) -> None:
        self.lines: list[str] = []
        self.proc = subprocess.Popen(
            [*rtrate_cmd(), "run", "--config", str(config), "--channel", channel],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
            text=True, bufsize=1, cwd=REPO)
        self._ready = threading.Event()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        deadline = time.monotonic() + timeout_s
        while not self._ready.wait(0.1):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.stop()
                raise RuntimeError("rtrate run did not start:\n" + "\n".join(self.lines))
        self.pid = self.proc.pid

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.lines.append(line.rstrip("\n"))
            if "output clock started at" in line:
                self._ready.set()

    def stop(self) -> dict[str, str] | None:
        """SIGTERM, wait; the figures of its last status line (None if it logged none)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(60)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._reader.join(10)
        if self.proc.stderr is not None:
            self.proc.stderr.close()
        match = STOPPED.search("\n".join(self.lines))
        return match.groupdict() if match else None


class EchoProcess:
    """This script as the floor's echo (``--echo raw|python-can``)."""

    def __init__(self, kind: str, channel: str) -> None:
        self.proc = subprocess.Popen([sys.executable, __file__, "--echo", kind, "--channel", channel],
                                     stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, text=True)
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        if line.strip() != "ready":
            self.stop()
            raise RuntimeError(f"echo {kind} did not start: {line!r}")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        self.proc.wait(30)
        if self.proc.stdout is not None:
            self.proc.stdout.close()


def run_echo(kind: str, channel: str) -> int:
    """The floor's responder: answer each PD frame with ECHO_ID and the same payload."""
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    if kind == "raw":
        sock = open_raw(channel, [PD_ID])
        print("ready", flush=True)
        recv, send, unpack, pack = sock.recv, sock.send, CAN_FRAME.unpack, CAN_FRAME.pack
        echo_id = ECHO_ID | CAN_EFF_FLAG
        while True:
            _, dlc, data = unpack(recv(CAN_FRAME.size))
            send(pack(echo_id, dlc, data))
    import can

    bus = can.Bus(interface="socketcan", channel=channel, ignore_config=True,
                  can_filters=[{"can_id": PD_ID, "can_mask": CAN_EFF_MASK, "extended": True}])
    print("ready", flush=True)
    try:
        while True:
            msg = bus.recv(0.002)  # the daemon's receive timeout
            if msg is not None:
                bus.send(can.Message(arbitration_id=ECHO_ID, data=msg.data, is_extended_id=True),
                         timeout=0.0005)
    finally:
        bus.shutdown()


# -- figures ------------------------------------------------------------------------------
def percentile(sorted_values: Sequence[float], q: float) -> float:
    """Nearest-rank percentile of sorted values."""
    if not sorted_values:
        return math.nan
    rank = max(1, math.ceil(q / 100.0 * len(sorted_values)))
    return sorted_values[min(rank, len(sorted_values)) - 1]


@dataclass
class Latencies:
    name: str
    values_us: list[float] = field(default_factory=list)
    pd_frames: int = 0
    answers: int = 0
    unmatched: int = 0  # answers with no PD frame before them
    unanswered: int = 0  # PD frames in the window without an answer
    listener_drops: int = 0

    def summary(self) -> dict[str, float]:
        v = sorted(self.values_us)
        return {"n": len(v), "p50": percentile(v, 50), "p90": percentile(v, 90),
                "p99": percentile(v, 99), "p99.9": percentile(v, 99.9),
                "max": v[-1] if v else math.nan, "mean": sum(v) / len(v) if v else math.nan}


def match(frames: list[tuple[int, int, bytes]], answer_id: int, skip: int, name: str) -> Latencies:
    """Latency of each answer from its PD frame (by the index in the value, in order);
    the first ``skip`` PD frames are warm-up."""
    pds = [(t, (d[0] | d[1] << 8) - PD_OFFSET_RAW) for t, i, d in frames if i == PD_ID]
    pds = [(t, (raw - 5) // 20) for t, raw in pds]
    result = Latencies(name, pd_frames=max(0, len(pds) - skip))
    p = 0
    answered = [False] * len(pds)
    for t, can_id, data in frames:
        if can_id != answer_id:
            continue
        j = answer_index(can_id, data)
        if j is None:
            continue
        result.answers += 1
        q = p
        while q < len(pds) and not (pds[q][1] == j and pds[q][0] <= t):
            q += 1
        if q == len(pds):
            result.unmatched += 1
            continue
        p = q + 1
        answered[q] = True
        if q >= skip:
            result.values_us.append((t - pds[q][0]) / 1e3)
    result.unanswered = sum(1 for a in answered[skip:] if not a)
    return result


def machine() -> str:
    cpu = "?"
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    flags = ""
    with contextlib.suppress(OSError):
        flags = Path("/proc/cpuinfo").read_text()
    virt = "hypervisor" if " hypervisor" in flags else "bare metal?"
    where = "tools/vcan-vm guest (qemu)" if os.environ.get("RTRATE_VCAN_VM") == "1" else "host"
    return (f"{where}; {platform.system()} {platform.release()} {platform.machine()}; "
            f"{os.cpu_count()} CPUs ({cpu}, {virt}); Python {platform.python_version()}")


def process_cpu_s(pid: int) -> float:
    """utime + stime of process ``pid`` (s), from /proc/PID/stat."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@dataclass
class Played:
    """What one measurement fed and recorded."""

    frames: list[tuple[int, int, bytes]]
    seconds: float  # canplayer's wall time
    responder_cpu_s: float  # the answering process's CPU time meanwhile
    other_lines: list[str]  # candump's DROPCOUNT and error lines
    stopped: dict[str, str] | None = None


def play(channel: str, log: Path, record_ids: Sequence[int], responder: object,
         tmp: Path, timeout_s: float) -> Played:
    """candump records ``record_ids`` while canplayer plays ``log`` to ``responder`` (started,
    with ``proc`` and ``stop()``), which is stopped half a second after the end."""
    dump = Candump(channel, record_ids, tmp / "recorded.log")
    try:
        pid = responder.proc.pid  # type: ignore[attr-defined]
        time.sleep(0.2)
        cpu0, t0 = process_cpu_s(pid), time.monotonic()
        player = canplayer(log, channel, timeout_s)
        try:
            _, err = player.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            player.kill()
            player.communicate()
            raise
        seconds = time.monotonic() - t0
        if player.returncode != 0:
            raise RuntimeError(f"canplayer failed ({player.returncode}): {err!r}")
        time.sleep(0.5)
        cpu = process_cpu_s(pid) - cpu0
    finally:
        stopped = responder.stop()  # type: ignore[attr-defined]
        frames, other = dump.stop()
    return Played(frames, seconds, cpu, other, stopped)


def _measure(name: str, channel: str, answer_id: int, log: Path, warmup: int, responder: object,
             tmp: Path, timeout_s: float) -> tuple[Latencies, Played]:
    played = play(channel, log, [PD_ID, answer_id], responder, tmp, timeout_s)
    lat = match(played.frames, answer_id, warmup, name)
    return lat, played


def _row(lat: Latencies) -> str:
    s = lat.summary()
    return (f"  {lat.name:<22} {s['n']:>6} {s['p50']:>8.0f} {s['p90']:>8.0f} {s['p99']:>8.0f} "
            f"{s['p99.9']:>8.0f} {s['max']:>9.0f} {s['mean']:>8.0f}")


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=10_000,
                        help="PD frames measured through rtrate run (default 10000)")
    parser.add_argument("--floor-frames", type=int, default=5_000,
                        help="PD frames measured per floor (default 5000; 0: no floor)")
    parser.add_argument("--rate", type=float, default=1000.0,
                        help="frames per second of PI and of PD each (default 1000)")
    parser.add_argument("--warmup-s", type=float, default=1.0,
                        help="seconds fed before measuring, per run (default 1)")
    parser.add_argument("--channel", default=os.environ.get("RTRATE_VCAN_IFACE") or "vcan0")
    parser.add_argument("--config", type=Path, default=BUNDLED_CONFIG,
                        help="rtrate configuration (default: the bundled one; --channel wins; "
                             "below 1 kHz its max_skew_s and stale_timeout_s are scaled by "
                             "1000/rate)")
    parser.add_argument("--no-python-can-floor", action="store_true",
                        help="skip the python-can echo")
    parser.add_argument("--json", type=Path, metavar="FILE", help="also write the figures as JSON")
    parser.add_argument("--echo", choices=("raw", "python-can"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.echo:
        return run_echo(args.echo, args.channel)

    import tempfile

    warmup = int(args.warmup_s * args.rate)
    print(f"latency_vcan on {args.channel}: {machine()}")
    print(f"feed: canplayer, PI and PD at {args.rate:g} Hz each (PD 0.5 ms after PI); "
          f"{args.frames} PD frames measured through rtrate run, {args.floor_frames} per floor, "
          f"after {warmup} warm-up frames each; recorder: candump", flush=True)
    floors = [] if args.floor_frames <= 0 else (
        ["raw"] if args.no_python_can_floor else ["raw", "python-can"])
    results: list[tuple[Latencies, Played]] = []
    with tempfile.TemporaryDirectory(prefix="rtrate-latency-") as tmp_dir:
        tmp = Path(tmp_dir)
        runs = [(f"floor: {kind} echo", ECHO_ID, args.floor_frames,
                 lambda kind=kind: EchoProcess(kind, args.channel)) for kind in floors]
        config = scaled_config(args.config, max(1.0, 1000.0 / args.rate), tmp / "rtrate.yaml")
        runs.append(("rtrate run", RATE_ID, args.frames,
                     lambda: DaemonProcess(config, args.channel)))
        for name, answer_id, frames, start in runs:
            log = tmp / "feed.log"
            feed_log(log, (frames + warmup) / args.rate, args.rate)
            timeout = 120.0 + 3.0 * (frames + warmup) / args.rate
            lat, played = _measure(name, args.channel, answer_id, log, warmup, start(), tmp,
                                   timeout)
            results.append((lat, played))
            print(_row(lat).strip(), flush=True)

    print("\nlatency from the PD frame's kernel stamp to the answer's (us, candump stamps)")
    print(f"  {'':<22} {'n':>6} {'p50':>8} {'p90':>8} {'p99':>8} {'p99.9':>8} {'max':>9} {'mean':>8}")
    for lat, _ in results:
        print(_row(lat))
    print("\nchecks")
    for lat, played in results:
        print(f"  {lat.name:<22} {lat.answers} answers to {lat.pd_frames} measured PD frames: "
              f"{lat.unanswered} unanswered, {lat.unmatched} unmatched; fed "
              f"{(lat.pd_frames + warmup) / played.seconds:.0f} PD/s; responder CPU "
              f"{played.responder_cpu_s / played.seconds * 100:.0f} % of one CPU"
              + (f"; candump: {played.other_lines[:3]}" if played.other_lines else ""))
    stopped = results[-1][1].stopped
    if stopped:
        print(f"  rtrate run: rx {stopped['rx']} frames ({stopped['ok']} sensor ok), tx "
              f"{stopped['tx']}, tx dropped {stopped['dropped']}, status at stop "
              f"{stopped['status']}")
    verdict: dict[str, object] = {}
    daemon = results[-1][0].summary()
    if floors:
        floor = results[0][0].summary()
        ratio = daemon["p99"] / floor["p99"]
        verdict = {"p99_ratio_to_raw_floor": ratio, "goal_3x_met": ratio <= 3.0}
        print(f"\nrtrate p99 {daemon['p99']:.0f} us = {ratio:.1f} x the raw-socket floor's p99 "
              f"({floor['p99']:.0f} us); p50 {daemon['p50'] / floor['p50']:.1f} x; goal <= 3x: "
              f"{'met' if ratio <= 3.0 else 'NOT met'}")
        if len(floors) > 1:
            pc = results[1][0].summary()
            print(f"python-can's own echo: p50 {pc['p50']:.0f} us, p99 {pc['p99']:.0f} us "
                  f"({pc['p99'] / floor['p99']:.1f} x the raw floor's p99)")
    if args.json:
        args.json.write_text(json.dumps({
            "machine": machine(), "rate_hz": args.rate,
            "results": {lat.name: lat.summary() for lat, _ in results},
            "verdict": verdict}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
