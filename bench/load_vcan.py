"""``rtrate run`` under load on real SocketCAN (vcan) beside a floor, in one run: the real-time goals.

    tools/vcan-vm --timeout 1200 -- /work/main/.venv/bin/python bench/load_vcan.py
        [--estimator kalman] [--sensor-rate 500] [--other-rate 2500] [--duration 20]
        [--warmup-s 2] [--idle-s 10] [--channel vcan0] [--config FILE] [--json FILE]

canplayer plays one generated log twice: PI_SENSOR and PD_SENSOR at ``--sensor-rate`` each
(PD half a period after PI; p_b a 1 Hz sine of ±50 kPa around 400 kPa and p_i its
container's isothermal response, so that either estimator tracks a physical signal) and
``--other-rate`` unrelated frames/s (J1939 traffic and near misses of the sensor ids that
only an exact kernel filter keeps out). The first time the **floor** answers it: the least
Python that does the daemon's I/O -- a raw CAN_RAW socket with kernel filters on the two
sensor ids, one ``recvmsg`` with the kernel timestamp per frame, one 8-byte frame sent per
PD frame. The second time ``rtrate run`` does (a subprocess, ``estimator.kind`` from
``--estimator``). candump (C) records the PD frames and the answers with kernel stamps.

Printed per program, over the frames after the warm-up:
* CPU per sensor frame: its utime + stime during the play (/proc/PID/stat) over the sensor
  frames offered, and in % of one CPU;
* PD frames without an answer: answers are matched to PD frames by content (``evaluate``:
  the floor echoes the PD payload; a BRAKE_RATE frame that carries an estimate, VALID or
  DEGRADED, has the p_b of its PD frame in RATE_Pressure; a keep-alive answers none), so a
  PD frame withheld as late or shed leaves no trace on the matches after it; answers that
  match no PD frame are counted too;
* latency from the PD frame's kernel stamp to its answer's;
* for rtrate also its idle CPU (``--idle-s`` with no traffic: keep-alives and DIAG only),
  beside the idle floor's (the same frames from the least Python: a wake-up every 10 ms, one
  keep-alive, five DIAG frames every tenth wake-up), and what its stop line counts as
  behind: kernel receive-queue drops, shed frames, late frames, frames a tick overtook.

Then the ratios and the goals of the live path: no more unanswered PD frames than the floor,
CPU per sensor frame <= 1.5x the floor's, p99 latency <= 3x the floor's, idle CPU <= 3 %.
Under software emulation (tools/vcan-vm) every figure is several times a native one; only
the ratios to the floor measured in the same run mean anything.
"""

from __future__ import annotations

import argparse
import bisect
import contextlib
import itertools
import json
import math
import os
import select
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from tests.support.vcan import (
    BUNDLED_CONFIG,
    CAN_FRAME,
    PD_DATA_ID,
    PD_ID,
    PI_DATA_ID,
    PI_ID,
    RATE_ID,
    SO_RXQ_OVFL,
    TIMESPEC,
    Candump,
    DaemonProcess,
    Frame,
    canplayer,
    machine,
    open_raw,
    process_cpu_s,
    sensor_payload,
    vcan_config,
)

ECHO_ID = 0x0CFF60F0  # the floor's answer
# what the answer to a PD frame carries, from the PD frame and the PI frames before and after it
Expected = Callable[[Frame, Frame | None, Frame | None], int | bytes]
CAN_EFF_FLAG = 0x80000000

# Unrelated traffic: J1939 messages of a truck's powertrain/body bus, and near misses of
# the sensor ids that only the kernel filter's exact mask and EFF flag keep out.
OTHER_FRAMES = (
    "0CF00400#F07D7D000000F07D",  # EEC1
    "0CF00300#D10000FFFFFFFFFF",  # EEC2
    "18FEF100#F7A02D00001F1FFF",  # CCVS
    "18FEEE00#7D6E2A2AFFFF41FF",  # ET1
    "0CF00203#CC0000FFF8FFFFFF",  # ETC1
    "18F0010B#C0FFF0FFFFFFFFFF",  # EBC1
    "18FEBF0B#00007D7D7D7DFFFF",  # EBC2
    "080#0102030405060708",  # 11-bit, = PI_SENSOR's id & 0x7FF
    "1CFF5080#0884000000000166",  # PI_SENSOR's id with bit 28 set
    "0CFF5082#0884000000000166",  # PI_SENSOR's PGN from another source address
)


# -- the feed ----------------------------------------------------------------------------------
def feed_log(path: Path, seconds: float, rate_hz: float, other_rate_hz: float,
             k_per_pa_s: float) -> tuple[int, int, int]:
    """The candump -L log canplayer plays; returns the numbers of (PI, PD, other) frames.

    p_b(t) = 400 kPa + 50 kPa sin(2π t / 1 s); the container follows it by the isothermal
    law dp_i/dt = K p_i (p_b − p_i) (eq. 10), integrated with 10 substeps per period; PI
    carries p_i (20 Pa per bit), PD p_d = p_b − p_i half a period later (1 Pa per bit).
    """
    period = 1.0 / rate_hz
    p_i = 400e3
    owed, e, other, lines = 0.0, 0, 0, []
    count = round(seconds * rate_hz)
    for k in range(count):
        t = k * period
        stamp = 1.0 + t
        lines.append(f"({stamp:.6f}) can0 {PI_ID:08X}#"
                     f"{sensor_payload(round(p_i / 20.0), k, PI_DATA_ID).hex().upper()}\n")
        owed += other_rate_hz * period
        while owed >= 1.0:
            owed -= 1.0
            lines.append(f"({stamp:.6f}) can0 {OTHER_FRAMES[e % len(OTHER_FRAMES)]}\n")
            e += 1
            other += 1
        for j in range(10):
            p_b = 400e3 + 50e3 * math.sin(2.0 * math.pi * (t + (j + 0.5) * period / 10))
            p_i += k_per_pa_s * p_i * (p_b - p_i) * period / 10
            if j == 4:
                p_d = p_b - p_i
        lines.append(f"({stamp + period / 2:.6f}) can0 {PD_ID:08X}#"
                     f"{sensor_payload(round(p_d) + 32000, k, PD_DATA_ID).hex().upper()}\n")
    path.write_text("".join(lines), encoding="ascii")
    return count, count, other


# -- the floor ---------------------------------------------------------------------------------
def run_floor(channel: str) -> int:
    """The floor: recvmsg with the kernel stamp per sensor frame, one frame sent per PD."""
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    sock = open_raw(channel, [PI_ID, PD_ID], timestamps=True)
    print("ready", flush=True)
    anc = socket.CMSG_SPACE(TIMESPEC.size) + socket.CMSG_SPACE(4)
    recvmsg, send, unpack, pack = sock.recvmsg, sock.send, CAN_FRAME.unpack, CAN_FRAME.pack
    pd_key, echo_id = PD_ID | CAN_EFF_FLAG, ECHO_ID | CAN_EFF_FLAG
    while True:
        raw, ancdata, _, _ = recvmsg(CAN_FRAME.size, anc)
        for level, kind, payload in ancdata:  # the same work on the stamp as the daemon
            if level == socket.SOL_SOCKET and kind != SO_RXQ_OVFL:
                TIMESPEC.unpack_from(payload)
        can_id, dlc, data = unpack(raw)
        if can_id == pd_key:
            send(pack(echo_id, dlc, data))


def run_idle_floor(channel: str, seconds: float) -> int:
    """The idle floor: what the daemon sends without traffic, with the least Python -- a wake
    every 10 ms (poll until the deadline), one keep-alive, and a DIAG page every second wake;
    prints its CPU as a percentage of one CPU."""
    sock = open_raw(channel, [])
    poll = select.poll()
    poll.register(sock.fileno(), select.POLLIN)
    frame = CAN_FRAME.pack(RATE_ID | CAN_EFF_FLAG, 8, bytes(8))
    send, monotonic = sock.send, time.monotonic
    start_cpu, start = process_cpu_s(os.getpid()), monotonic()
    due, wakes = start, 0
    while monotonic() - start < seconds:
        due += 0.010
        poll.poll(max(0.0, due - monotonic()) * 1e3)
        for _ in range(2 if wakes % 2 == 1 else 1):
            send(frame, socket.MSG_DONTWAIT)
        wakes += 1
    cpu_s = process_cpu_s(os.getpid()) - start_cpu
    print(f"idle-floor {100.0 * cpu_s / (monotonic() - start):.3f}", flush=True)
    return 0


def machine_busy_s() -> float:
    """CPU seconds the whole machine has been busy, all CPUs, processes and kernel alike
    (/proc/stat: user, nice, system, irq, softirq, steal)."""
    ticks = [int(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:9]]
    return (sum(ticks) - ticks[3] - ticks[4]) / os.sysconf("SC_CLK_TCK")


class IdleListener:
    """Hears BRAKE_RATE (and RTRATE_DIAG) without reading them while it listens: the kernel
    queues the frames with their stamps, so listening costs no wake-up; :meth:`gaps` reads
    them afterwards."""

    def __init__(self, channel: str) -> None:
        self.sock = open_raw(channel, [RATE_ID], rcvbuf=1 << 23, timestamps=True)

    def gaps(self) -> tuple[list[float], int]:
        """The intervals between the BRAKE_RATE frames heard (s), and the kernel's drops."""
        stamps: list[float] = []
        drops = 0
        self.sock.setblocking(False)
        try:
            while True:
                _, ancdata, _, _ = self.sock.recvmsg(CAN_FRAME.size, 64)
                for level, kind, data in ancdata:
                    if level == socket.SOL_SOCKET and kind == SO_RXQ_OVFL:
                        drops = int.from_bytes(data[:4], sys.byteorder)
                    elif level == socket.SOL_SOCKET:
                        seconds, nanoseconds = TIMESPEC.unpack_from(data)
                        stamps.append(seconds + nanoseconds * 1e-9)
        except BlockingIOError:
            pass
        finally:
            self.sock.close()
        return [b - a for a, b in itertools.pairwise(stamps)], drops


def gap_figures(gaps: list[float]) -> str:
    """p50 / p99 / max of keep-alive gaps, in ms, and how many exceed 12 ms."""
    if not gaps:
        return "no keep-alives heard"
    ordered = sorted(gaps)
    p99 = ordered[min(len(ordered) - 1, int(0.99 * len(ordered)))]
    return (f"keep-alive gaps p50 / p99 / max {ordered[len(ordered) // 2] * 1e3:.2f} / "
            f"{p99 * 1e3:.2f} / {ordered[-1] * 1e3:.2f} ms, {sum(g > 0.012 for g in gaps)} "
            f"of {len(gaps)} over 12 ms")


def idle_floor_percent(channel: str, seconds: float) -> float:
    """:func:`run_idle_floor` in a process of its own (``--idle-floor``)."""
    out = subprocess.run([sys.executable, __file__, "--idle-floor", "--channel", channel,
                          "--idle-s", repr(seconds)], check=True, capture_output=True,
                         text=True, timeout=seconds + 60).stdout
    return float(out.split()[-1])


class ReadyProcess:
    """``python ARGS...`` as a subprocess, started once it printed "ready" (else RuntimeError
    naming ``what``); stopped with SIGTERM."""

    def __init__(self, args: Sequence[str], what: str) -> None:
        self.proc = subprocess.Popen([sys.executable, *args], stdin=subprocess.DEVNULL,
                                     stdout=subprocess.PIPE, text=True)
        self.pid = self.proc.pid
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        if line.strip() != "ready":
            self.stop()
            raise RuntimeError(f"{what} did not start: {line!r}")

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        rc = self.proc.wait(30)
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        return rc


class FloorProcess(ReadyProcess):
    """This script as the floor (``--floor``), started and ready."""

    def __init__(self, channel: str) -> None:
        super().__init__([__file__, "--floor", "--channel", channel], "the floor")


# -- figures -----------------------------------------------------------------------------------
def percentile(sorted_values: Sequence[float], q: float) -> float:
    """Nearest-rank percentile of sorted values (nan for none)."""
    if not sorted_values:
        return math.nan
    rank = max(1, math.ceil(q / 100.0 * len(sorted_values)))
    return sorted_values[min(rank, len(sorted_values)) - 1]


@dataclass
class Result:
    """What one program did with the play."""

    name: str
    sensor_frames: int  # offered in the measured window
    pd_frames: int
    answered: int
    cpu_s: float  # during the measured window (the play's CPU in proportion)
    play_s: float
    play_cpu_s: float  # during the whole play
    latencies_us: list[float] = field(default_factory=list)
    behind: dict[str, int] = field(default_factory=dict)
    stray: int = 0  # answers matched to no PD frame

    @property
    def unanswered(self) -> int:
        return self.pd_frames - self.answered

    @property
    def cpu_us_per_frame(self) -> float:
        return self.cpu_s / self.sensor_frames * 1e6 if self.sensor_frames else math.nan

    @property
    def cpu_percent(self) -> float:
        return self.play_cpu_s / self.play_s * 100.0

    def p(self, q: float) -> float:
        return percentile(sorted(self.latencies_us), q)


# an answer is matched to one of the MATCH_WINDOW PD frames stamped last before it (64 ms at
# 500 Hz: estimates older than the stale timeout, 10 ms there, are not sent)
MATCH_WINDOW = 32
# the alignment's price of a PD frame left without an answer, in bits of RATE_Pressure
SKIP_COST = 4.0
MISS_CAP = 64.0  # and the most one answer's content mismatch costs
BYTES_MISMATCH = 1e6  # an echo that is not the PD payload: never a match


def expected_echo(pd: Frame, before: Frame | None, after: Frame | None) -> int | bytes:
    """What the floor's answer to ``pd`` carries: the PD frame's payload."""
    return pd.data


def echo_key(frame: Frame) -> int | bytes | None:
    return frame.data


def _p_i_raw(frame: Frame) -> int:
    return int.from_bytes(frame.data[0:2], "little")


def expected_rate_pressure(interpolate: bool) -> Expected:
    """What RATE_Pressure (raw, 20 Pa per bit) of rtrate's answer to a PD frame carries: p_i
    + p_d measured, p_i that of the PI frame before it (the isothermal estimator's p_b) or,
    with ``interpolate``, p_i interpolated to the PD frame's time between the PI frames
    around it (the Kalman filter's posterior p_i is one at that time). -1 without a PI frame
    before it: nothing matches."""
    def expected(pd: Frame, before: Frame | None, after: Frame | None) -> int | bytes:
        if before is None:
            return -1
        p_i_pa = _p_i_raw(before) * 20.0
        if interpolate and after is not None and after.t > before.t:
            p_i_pa += (_p_i_raw(after) * 20.0 - p_i_pa) * (pd.t - before.t) / (after.t - before.t)
        p_d_pa = int.from_bytes(pd.data[0:2], "little") - 32000
        return round((p_i_pa + p_d_pa) / 20.0)
    return expected


def rate_pressure_key(frame: Frame) -> int | bytes | None:
    """A BRAKE_RATE frame's RATE_Pressure if it carries an estimate (RATE_Status 0 VALID or
    1 DEGRADED), else None: a keep-alive answers no PD frame."""
    return int.from_bytes(frame.data[2:4], "little") if frame.data[4] & 0x0F in (0, 1) else None


def align(answer_t: Sequence[float], got: Sequence[int | bytes], pd_t: Sequence[float],
          wanted: Sequence[int | bytes]) -> list[int | None]:
    """Each answer's PD frame (an index into ``pd_t``), or None: the monotone assignment of
    least cost (dynamic programming), each answer to one of the MATCH_WINDOW PD frames
    stamped last before it, later answers to later PD frames; cost: the content mismatch
    |got − wanted| per match (capped at MISS_CAP; bytes: 0 or BYTES_MISMATCH), SKIP_COST per
    PD frame left without an answer. An answer with no PD frame left to take is None."""
    # back[k] = (answer, PD index, back index of the answer before): the states placed so far
    back: list[tuple[int, int, int]] = []
    prev: list[tuple[int, float, int]] = []  # (j, cost, state index), ascending j
    for a, (t, g) in enumerate(zip(answer_t, got)):
        hi = bisect.bisect_right(pd_t, t)  # PD frames stamped up to the answer: [0, hi)
        states: list[tuple[int, float, int]] = []
        k = 0
        best, best_state = math.inf, -1  # min over the states j' < j of cost' − SKIP_COST j'
        for j in range(max(0, hi - MATCH_WINDOW), hi):
            while k < len(prev) and prev[k][0] < j:
                value = prev[k][1] - SKIP_COST * prev[k][0]
                if value < best:
                    best, best_state = value, prev[k][2]
                k += 1
            if prev and best_state < 0:
                continue  # no earlier answer's PD frame before j
            want = wanted[j]
            if isinstance(g, int) and isinstance(want, int):
                miss = min(float(abs(g - want)), MISS_CAP)
            else:
                miss = 0.0 if g == want else BYTES_MISMATCH
            before = best + SKIP_COST * (j - 1) if prev else SKIP_COST * j
            states.append((j, before + miss, len(back)))
            back.append((a, j, best_state if prev else -1))
        if states:
            prev = states
    matched: list[int | None] = [None] * len(answer_t)
    if prev:
        n = len(pd_t)
        _, _, state = min(prev, key=lambda s: s[1] + SKIP_COST * (n - 1 - s[0]))
        while state >= 0:
            a, j, state = back[state]
            matched[a] = j
    return matched


def evaluate(name: str, frames: list[Frame], answer_id: int, warmup_s: float, play_cpu_s: float,
             play_s: float, *, expected: Expected = expected_echo,
             key: Callable[[Frame], int | bytes | None] = echo_key) -> Result:
    """Answers matched by content to PD frames (:func:`align`), counted from ``warmup_s``
    after the first PD frame on; the CPU of the warm-up is left out in proportion to the PD
    frames in it.

    An answer is a frame whose ``key`` is not None: the floor's echoes the PD payload;
    rtrate's carries an estimate (VALID or DEGRADED; a keep-alive answers no PD frame) with
    p_b in RATE_Pressure, which moves by up to 31 bits per PD frame of the feed and differs
    from the measured p_i + p_d by ±5 bits for nine answers in ten (the Kalman filter's
    posterior p_i). A PD frame left without an answer (withheld as late, shed) and a frame
    that answers none then shift no match after them; near the sine's extremes, where p_b
    stands still for a few PD frames, the alignment takes the order of the answers, so an
    answer after PD frames without one may be matched to one of those (too long a latency).
    Checked in process (the pipeline's own answers to this feed at 500 Hz, sent 0.7 to
    2.7 ms after their PD frame, 5 % of them left out at random): isothermal, 5 of 4,757
    answers matched to an earlier PD frame than their own (p99 2.68 ms); Kalman, 863 (p99
    4.6 ms); with the gaps in bursts of 1 to 12 instead, 0 and 320 (p99 2.69 and 4.4 ms).
    So a Kalman run's p99 is an overestimate by up to a PD period or two where it withholds.
    """
    every: list[Frame] = []
    around: list[list[Frame | None]] = []  # per PD frame: the PI frames before and after it
    waiting: list[list[Frame | None]] = []
    pi: Frame | None = None
    answers: list[Frame] = []
    got: list[int | bytes] = []
    for frame in frames:
        if frame.can_id == PI_ID:
            pi = frame
            for pair in waiting:
                pair[1] = frame
            waiting.clear()
        elif frame.can_id == PD_ID:
            every.append(frame)
            around.append([pi, None])
            waiting.append(around[-1])
        elif frame.can_id == answer_id and (value := key(frame)) is not None:
            answers.append(frame)
            got.append(value)
    wanted = [expected(pd, before, after) for pd, (before, after) in zip(every, around)]
    matched = align([f.t for f in answers], got, [pd.t for pd in every], wanted)
    t_from = every[0].t + warmup_s
    pds = [pd for pd in every if pd.t >= t_from]
    cpu_s = play_cpu_s * len(pds) / len(every)
    result = Result(name, 2 * len(pds), len(pds), 0, cpu_s, play_s, play_cpu_s)
    for answer, j in zip(answers, matched):
        if j is None:
            result.stray += answer.t >= t_from
        elif every[j].t >= t_from:
            result.latencies_us.append((answer.t - every[j].t) * 1e6)
            result.answered += 1
    return result


def play(channel: str, log: Path, answer_id: int, pid: int, tmp: Path,
         timeout_s: float) -> tuple[list[Frame], float, float]:
    """candump records PI, PD and the answers while canplayer plays ``log``; (frames, play
    seconds, CPU seconds of process ``pid`` meanwhile)."""
    dump = Candump(channel, [PI_ID, PD_ID, answer_id], tmp / f"recorded-{answer_id:X}.log")
    try:
        time.sleep(0.3)
        cpu0, t0 = process_cpu_s(pid), time.monotonic()
        player = canplayer(log, channel)
        try:
            _, err = player.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            player.kill()
            player.communicate()
            raise
        seconds = time.monotonic() - t0
        time.sleep(0.3)  # the answers to the last frames
        cpu = process_cpu_s(pid) - cpu0
        if player.returncode != 0:
            raise RuntimeError(f"canplayer failed ({player.returncode}): {err!r}")
    finally:
        frames, other = dump.stop()
    if other:
        print(f"  candump: {other[:3]}")
    return frames, seconds, cpu


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--estimator", choices=("isothermal", "kalman"), default="kalman")
    parser.add_argument("--sensor-rate", type=float, default=500.0,
                        help="PI frames/s and PD frames/s each (default 500)")
    parser.add_argument("--other-rate", type=float, default=2500.0,
                        help="unrelated frames/s (default 2500)")
    parser.add_argument("--duration", type=float, default=20.0,
                        help="seconds measured, after the warm-up (default 20)")
    parser.add_argument("--warmup-s", type=float, default=2.0)
    parser.add_argument("--idle-s", type=float, default=10.0,
                        help="seconds without traffic to measure rtrate's idle CPU")
    parser.add_argument("--channel", default=os.environ.get("RTRATE_VCAN_IFACE") or "vcan0")
    parser.add_argument("--config", type=Path, default=BUNDLED_CONFIG)
    parser.add_argument("--json", type=Path, metavar="FILE", help="also write the figures as JSON")
    parser.add_argument("--floor", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--idle-floor", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.floor:
        return run_floor(args.channel)
    if args.idle_floor:
        return run_idle_floor(args.channel, args.idle_s)

    from rtrate.config.model import load_config

    channel, rate = args.channel, args.sensor_rate
    total_s = args.warmup_s + args.duration
    print(f"load_vcan on {channel}: {machine()}")
    print(f"load: PI and PD at {rate:g} Hz each + {args.other_rate:g} other frames/s for "
          f"{total_s:g} s ({args.warmup_s:g} s warm-up); rtrate estimator {args.estimator}",
          flush=True)
    results: list[Result] = []
    idle_pct = idle_floor = idle_machine = idle_floor_machine = math.nan
    idle_gaps: list[float] = []
    floor_gaps: list[float] = []
    with tempfile.TemporaryDirectory(prefix="rtrate-load-") as tmp_dir:
        tmp = Path(tmp_dir)
        scale = max(1.0, 1000.0 / rate)  # pairing and staleness as at 1 kHz
        config = vcan_config(tmp / "rtrate.yaml", channel, scale=scale, source=args.config,
                             settings={"kind": args.estimator})
        k = load_config(config).rate_coefficient_per_pa_s()
        log = tmp / "load.log"
        _, n_pd, n_other = feed_log(log, total_s, rate, args.other_rate, k)
        timeout = 120.0 + 4.0 * total_s

        floor = FloorProcess(channel)
        try:
            frames, seconds, cpu = play(channel, log, ECHO_ID, floor.pid, tmp, timeout)
        finally:
            floor.stop()
        results.append(evaluate("floor", frames, ECHO_ID, args.warmup_s, cpu, seconds))
        listener = IdleListener(channel)
        busy0, t0 = machine_busy_s(), time.monotonic()
        idle_floor = idle_floor_percent(channel, args.idle_s)
        idle_floor_machine = (machine_busy_s() - busy0) / (time.monotonic() - t0) * 100.0
        floor_gaps, _ = listener.gaps()

        daemon = DaemonProcess(config, channel)
        try:
            time.sleep(1.0)
            listener = IdleListener(channel)
            cpu0, busy0, t0 = process_cpu_s(daemon.pid), machine_busy_s(), time.monotonic()
            time.sleep(args.idle_s)
            idle_s = time.monotonic() - t0
            idle_pct = (process_cpu_s(daemon.pid) - cpu0) / idle_s * 100.0
            idle_machine = (machine_busy_s() - busy0) / idle_s * 100.0
            idle_gaps, _ = listener.gaps()
            frames, seconds, cpu = play(channel, log, RATE_ID, daemon.pid, tmp, timeout)
        finally:
            daemon.stop()
        result = evaluate(f"rtrate ({args.estimator})", frames, RATE_ID, args.warmup_s, cpu,
                          seconds, key=rate_pressure_key,
                          expected=expected_rate_pressure(args.estimator == "kalman"))
        figures = daemon.figures() or {}
        result.behind = {key: int(figures.get(key, -1)) for key in ("kernel_drops", "shed", "late",
                                                                   "overtaken")}
        results.append(result)

    print(f"\n{n_pd} PD frames and {n_other} other frames per play; measured from "
          f"{args.warmup_s:g} s after the first PD frame")
    print("| program | CPU per sensor frame | CPU during play | PD frames without an answer "
          "| answers of no PD frame | latency p50 / p99 / max (µs) |")
    print("|---|---|---|---|---|---|")
    for r in results:
        print(f"| {r.name} | {r.cpu_us_per_frame:.0f} µs | {r.cpu_percent:.1f} % | "
              f"{r.unanswered} of {r.pd_frames} | {r.stray} | {r.p(50):.0f} / {r.p(99):.0f} / "
              f"{max(r.latencies_us, default=math.nan):.0f} |")
    floor_r, rt = results
    print(f"\nrtrate idle (no traffic, {args.idle_s:g} s): {idle_pct:.1f} % of one CPU (the idle "
          f"floor, a keep-alive every 10 ms and a DIAG page every 20 ms from the least Python: "
          f"{idle_floor:.1f} %); the whole machine busy meanwhile {idle_machine:.1f} % of one "
          f"CPU (during the idle floor {idle_floor_machine:.1f} %)\n"
          f"  rtrate idle {gap_figures(idle_gaps)}; idle floor {gap_figures(floor_gaps)}\n"
          f"behind: "
          f"kernel drops {rt.behind['kernel_drops']}, shed {rt.behind['shed']}, "
          f"late {rt.behind['late']}; overtaken by a tick {rt.behind['overtaken']}")
    ratios = {
        "cpu_per_frame_ratio": rt.cpu_us_per_frame / floor_r.cpu_us_per_frame,
        "p99_ratio": rt.p(99) / floor_r.p(99),
        "idle_ratio": idle_pct / idle_floor if idle_floor > 0 else math.nan,
    }
    goals = {
        "unanswered_not_above_floor": rt.unanswered <= floor_r.unanswered,
        "cpu_per_frame_le_1.5x": ratios["cpu_per_frame_ratio"] <= 1.5,
        "p99_le_3x": ratios["p99_ratio"] <= 3.0,
        "idle_le_3_percent": idle_pct <= 3.0,
    }
    print(f"goals: unanswered {rt.unanswered} vs floor {floor_r.unanswered}: "
          f"{_met(goals['unanswered_not_above_floor'])}; CPU per sensor frame "
          f"{ratios['cpu_per_frame_ratio']:.2f} x the floor (<= 1.5): "
          f"{_met(goals['cpu_per_frame_le_1.5x'])}; p99 latency {ratios['p99_ratio']:.2f} x the "
          f"floor (<= 3): {_met(goals['p99_le_3x'])}; idle CPU {idle_pct:.1f} % (<= 3 %): "
          f"{_met(goals['idle_le_3_percent'])}")
    if args.json:
        args.json.write_text(json.dumps({
            "machine": machine(), "args": vars(args) | {"config": str(args.config),
                                                         "json": str(args.json)},
            "results": [{"name": r.name, "cpu_us_per_frame": r.cpu_us_per_frame,
                         "cpu_percent": r.cpu_percent, "unanswered": r.unanswered,
                         "pd_frames": r.pd_frames, "stray_answers": r.stray,
                         "p50_us": r.p(50), "p99_us": r.p(99),
                         "behind": r.behind} for r in results],
            "idle_cpu_percent": idle_pct, "idle_floor_cpu_percent": idle_floor,
            "idle_machine_busy_percent": idle_machine,
            "idle_floor_machine_busy_percent": idle_floor_machine,
            "idle_keepalive_gaps_s": sorted(idle_gaps)[-5:],
            "ratios": ratios, "goals": goals}, indent=2))
    return 0


def _met(ok: bool) -> str:
    return "met" if ok else "NOT met"


if __name__ == "__main__":
    with contextlib.suppress(KeyboardInterrupt):
        sys.exit(main())
