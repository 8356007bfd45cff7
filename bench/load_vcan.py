"""``rtrate run`` under a saturated bus on a real SocketCAN interface (vcan): losses, CPU, memory.

    tools/vcan-vm --timeout 1200 -- /work/main/.venv/bin/python bench/load_vcan.py
        [--duration 60] [--sensor-rate 1000] [--other-rate 5000] [--warmup-s 5]
        [--channel vcan0] [--config FILE] [--json FILE]

canplayer plays a generated log: PI_SENSOR and PD_SENSOR at ``--sensor-rate`` each (PD 0.5 ms
after PI) and ``--other-rate`` unrelated frames per second (J1939 traffic, the 11-bit id 0x080
that equals PI's low 11 bits, the 29-bit id 0x1CFF5080 one bit off PI's), for ``--duration``
seconds of bus time after a warm-up. The defaults give about 7,000 frames/s, what a 1 Mbit/s
classic CAN bus carries when saturated with 29-bit 8-byte frames (vcan has no bitrate, so
the rate is the generator's). ``rtrate run`` is a subprocess; candump records its output.

Printed:
* losses: sensor frames sent vs the daemon's received and accepted counts (its stop line),
  DIAG page 1 (RxSensorFrames, RxRejected, LostFrames; unwrapped over the run), BRAKE_RATE
  frames vs PD frames (one per PD sample);
* CPU: the daemon's utime + stime (/proc/PID/stat) over the measured window, per sensor
  frame and in % of one CPU, beside a floor measured in the same run: the CPU time of one
  raw-socket receive plus one send in Python (this script, no load);
* memory: the daemon's RSS (/proc/PID/status VmRSS) sampled every ``--sample-s``: at the start
  of the window, at its end, the maximum, and the least-squares slope.

Under software emulation (tools/vcan-vm, TCG) the daemon may not keep up with 2,000 sensor
frames/s: the figures say so (frames lost, CPU near 100 %); ``--sensor-rate`` and
``--other-rate`` scale the load down, ``--duration`` shortens the run.
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import os
import sys
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from latency_vcan import (  # the bench directory, put on the path above
    BUNDLED_CONFIG,
    CAN_EFF_FLAG,
    CAN_FRAME,
    DEGRADED,
    DIAG_ID,
    INVALID_INPUT,
    RATE_ID,
    VALID,
    Candump,
    DaemonProcess,
    canplayer,
    feed_log,
    machine,
    open_raw,
    process_cpu_s,
    scaled_config,
)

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


@dataclass
class Sample:
    t: float  # monotonic
    cpu_s: float
    rss_kib: int
    wall: float = 0.0  # time.time(): the clock of the kernel's frame stamps


@dataclass
class Sampler:
    """The daemon's CPU time and RSS every ``period_s`` (a thread)."""

    pid: int
    period_s: float
    samples: list[Sample] = field(default_factory=list)

    def __post_init__(self) -> None:
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def take(self) -> Sample | None:
        try:
            status = Path(f"/proc/{self.pid}/status").read_text()
            rss = next(int(line.split()[1]) for line in status.splitlines()
                       if line.startswith("VmRSS:"))
            return Sample(time.monotonic(), process_cpu_s(self.pid), rss, time.time())
        except (OSError, StopIteration, ValueError):
            return None

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            sample = self.take()
            if sample is not None:
                self.samples.append(sample)

    def stop(self) -> list[Sample]:
        self._stop.set()
        self._thread.join(10)
        return self.samples


def raw_floor_us(channel: str, count: int = 5000) -> float:
    """CPU time (us) of one raw-socket send plus one receive, in Python, without load."""
    rx = open_raw(channel, [0x1FFFFF00])
    tx = open_raw(channel, [0x1FFFFF01])  # sees nothing
    frame = CAN_FRAME.pack(0x1FFFFF00 | CAN_EFF_FLAG, 8, bytes(8))
    try:
        for _ in range(100):
            tx.send(frame)
            rx.recv(16)
        t0 = time.process_time()
        for _ in range(count):
            tx.send(frame)
            rx.recv(16)
        return (time.process_time() - t0) / count * 1e6
    finally:
        rx.close()
        tx.close()


def unwrap(values: Sequence[int], modulus: int) -> int:
    """Total increase of a counter that wraps modulo ``modulus`` (sampled often enough)."""
    total = 0
    for a, b in itertools.pairwise(values):
        total += (b - a) % modulus
    return total


def _unwrapped(values: Sequence[int], modulus: int) -> list[int]:
    """Running totals of a counter that wraps modulo ``modulus``."""
    out = values[:1]
    for a, b in itertools.pairwise(values):
        out.append(out[-1] + (b - a) % modulus)
    return list(out)


def slope_per_min(samples: Sequence[Sample]) -> float:
    """Least-squares slope of RSS (KiB per minute)."""
    n = len(samples)
    if n < 2:
        return 0.0
    mt = sum(s.t for s in samples) / n
    mr = sum(s.rss_kib for s in samples) / n
    var = sum((s.t - mt) ** 2 for s in samples)
    cov = sum((s.t - mt) * (s.rss_kib - mr) for s in samples)
    return cov / var * 60.0 if var else 0.0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--duration", type=float, default=60.0,
                        help="seconds of bus time measured, after the warm-up (default 60)")
    parser.add_argument("--warmup-s", type=float, default=5.0,
                        help="seconds of load before the measured window (default 5)")
    parser.add_argument("--sensor-rate", type=float, default=1000.0,
                        help="PI frames/s and PD frames/s each (default 1000)")
    parser.add_argument("--other-rate", type=float, default=5000.0,
                        help="unrelated frames/s (default 5000)")
    parser.add_argument("--idle-s", type=float, default=3.0,
                        help="seconds without traffic before the load, to measure idle CPU")
    parser.add_argument("--sample-s", type=float, default=1.0,
                        help="CPU/RSS sampling period (default 1 s)")
    parser.add_argument("--channel", default=os.environ.get("RTRATE_VCAN_IFACE") or "vcan0")
    parser.add_argument("--config", type=Path, default=BUNDLED_CONFIG,
                        help="rtrate configuration (default: the bundled one; --channel wins; "
                             "below 1 kHz its max_skew_s and stale_timeout_s are scaled by "
                             "1000/rate)")
    parser.add_argument("--json", type=Path, metavar="FILE", help="also write the figures as JSON")
    args = parser.parse_args(argv)
    channel = args.channel
    total_s = args.warmup_s + args.duration
    print(f"load_vcan on {channel}: {machine()}")
    floor_us = raw_floor_us(channel)
    print(f"load: PI and PD at {args.sensor_rate:g} Hz each + {args.other_rate:g} unrelated "
          f"frames/s = {2 * args.sensor_rate + args.other_rate:g} frames/s for {total_s:g} s "
          f"({args.warmup_s:g} s warm-up); feeder canplayer, recorder candump", flush=True)

    with tempfile.TemporaryDirectory(prefix="rtrate-load-") as tmp_dir:
        tmp = Path(tmp_dir)
        log = tmp / "load.log"
        n_pi, n_pd, n_other = feed_log(log, total_s, args.sensor_rate, extras=OTHER_FRAMES,
                                       extras_per_period=args.other_rate / args.sensor_rate)
        config = scaled_config(args.config, max(1.0, 1000.0 / args.sensor_rate),
                               tmp / "rtrate.yaml")
        dump = Candump(channel, [RATE_ID, DIAG_ID], tmp / "out.log")
        daemon = DaemonProcess(config, channel)
        sampler = Sampler(daemon.pid, args.sample_s)
        stopped = None
        try:
            time.sleep(0.5)
            idle = sampler.take()
            time.sleep(args.idle_s)  # no traffic: the cost of the idle ticks alone
            idle_end = sampler.take()
            t_play = time.monotonic()
            player = canplayer(log, channel, total_s * 3 + 120)
            _, err = player.communicate(timeout=total_s * 3 + 120)
            play_s = time.monotonic() - t_play
            if player.returncode != 0:
                raise RuntimeError(f"canplayer failed: {err!r}")
            time.sleep(0.5)
            end = sampler.take()
        finally:
            samples = sampler.stop()
            stopped = daemon.stop()
            out, dump_other = dump.stop()

    sensor_sent = n_pi + n_pd
    pace = play_s / total_s  # > 1: canplayer fell behind the log's time
    window_start = t_play + args.warmup_s * pace
    window = [s for s in samples if window_start <= s.t <= t_play + play_s]
    if end is not None:
        window.append(end)
    print(f"\nbus: {sensor_sent + n_other} frames in {play_s:.1f} s (log time {total_s:g} s): "
          f"{sensor_sent / play_s:.0f} sensor + {n_other / play_s:.0f} other = "
          f"{(sensor_sent + n_other) / play_s:.0f} frames/s")

    # losses
    rate_frames = [(t, d) for t, i, d in out if i == RATE_ID]
    statuses = Counter(d[4] & 0x0F for _, d in rate_frames)
    diag1_stamped = [(t / 1e9, d) for t, i, d in out if i == DIAG_ID and d[0] & 0x0F == 1]
    diag1 = [d for _, d in diag1_stamped]
    rx_sensor = [d[1] | d[2] << 8 for d in diag1]
    rx_rejected = [d[3] | d[4] << 8 for d in diag1]
    lost = [d[5] for d in diag1]
    figures: dict[str, object] = {"machine": machine(), "args": {
        "duration_s": args.duration, "warmup_s": args.warmup_s,
        "sensor_rate_hz": args.sensor_rate, "other_rate_hz": args.other_rate}}
    print("\nsensor frames")
    print(f"  sent by the feeder          {sensor_sent} ({n_pi} PI, {n_pd} PD)")
    if stopped:
        rx, ok = int(stopped["rx"]), int(stopped["ok"])
        print(f"  received by rtrate run      {rx} ({ok} accepted); lost {sensor_sent - rx}")
        print(f"  rtrate run sent             {stopped['tx']} frames, tx dropped "
              f"{stopped['dropped']}, bus faults {stopped['bus']}")
        figures.update(sensor_sent=sensor_sent, received=rx, accepted=ok, lost=sensor_sent - rx)
    if diag1:
        print(f"  DIAG page 1 (unwrapped)     RxSensorFrames +{unwrap(rx_sensor, 64000)} since "
              f"the first page, RxRejected {unwrap(rx_rejected, 64000) + rx_rejected[0]}, "
              f"LostFrames {unwrap(lost, 250) + lost[0]}")
        figures.update(diag_rejected=unwrap(rx_rejected, 64000) + rx_rejected[0],
                       diag_lost=unwrap(lost, 250) + lost[0])
    data_frames = statuses[VALID] + statuses[DEGRADED]
    print(f"  BRAKE_RATE frames           {len(rate_frames)}: {data_frames} with a value for "
          f"{n_pd} PD frames, {statuses[INVALID_INPUT]} INVALID_INPUT keep-alives; statuses "
          f"{dict(sorted(statuses.items()))}")
    if dump_other:
        print(f"  candump: {dump_other[:3]}")
    verdict_lost = bool(stopped) and int(stopped["rx"]) == sensor_sent
    print(f"  zero sensor frames lost:    {'yes' if verdict_lost else 'NO'}")

    # CPU
    print("\nCPU of rtrate run (utime + stime)")
    if len(window) >= 2:
        w0, w1 = window[0], window[-1]
        cpu = w1.cpu_s - w0.cpu_s
        seconds = w1.t - w0.t
        frames = sensor_sent / play_s * seconds
        per_frame = cpu / frames * 1e6
        # sensor frames the daemon accepted in the window: DIAG page 1 at its two ends
        at = [rx for rx, (t, _) in zip(_unwrapped(rx_sensor, 64000), diag1_stamped, strict=True)
              if w0.wall <= t <= w1.wall]
        handled = at[-1] - at[0] if len(at) >= 2 else 0
        print(f"  window {seconds:.1f} s: {cpu:.2f} s CPU = {cpu / seconds * 100:.1f} % of one CPU; "
              f"{per_frame:.1f} us per sensor frame offered ({frames:.0f} frames)")
        per_handled = cpu / handled * 1e6 if handled else per_frame
        if handled:
            print(f"  {per_handled:.1f} us per sensor frame accepted by the daemon "
                  f"({handled} frames, from DIAG page 1)")
            figures.update(cpu_us_per_accepted_frame=per_handled)
        print(f"  floor, same run: {floor_us:.1f} us CPU per raw-socket send + receive in Python "
              f"-> rtrate uses {per_handled / floor_us:.1f} x that per sensor frame it handles")
        if idle is not None and idle_end is not None and idle_end.t > idle.t:
            idle_pct = (idle_end.cpu_s - idle.cpu_s) / (idle_end.t - idle.t) * 100
            print(f"  idle (no traffic, {idle_end.t - idle.t:.1f} s before the load): "
                  f"{idle_pct:.1f} % of one CPU (keep-alives, DIAG, 2 ms receive timeouts)")
            figures.update(idle_cpu_percent=idle_pct)
        figures.update(cpu_percent=cpu / seconds * 100, cpu_us_per_sensor_frame=per_frame,
                       floor_us_raw_send_recv=floor_us)
    else:
        print("  too few samples (run longer)")

    # memory
    print("\nRSS of rtrate run")
    if len(window) >= 2:
        first, last = window[0], window[-1]
        peak = max(s.rss_kib for s in window)
        slope = slope_per_min(window)
        print(f"  start {first.rss_kib / 1024:.1f} MiB, end {last.rss_kib / 1024:.1f} MiB "
              f"({last.rss_kib - first.rss_kib:+d} KiB), max {peak / 1024:.1f} MiB; slope "
              f"{slope:+.1f} KiB/min over {len(window)} samples")
        grows = last.rss_kib - first.rss_kib > 1024 or slope > 256
        print(f"  memory does not grow:       {'yes' if not grows else 'NO'} "
              f"(criterion: < 1 MiB over the window and < 256 KiB/min)")
        figures.update(rss_start_kib=first.rss_kib, rss_end_kib=last.rss_kib,
                       rss_max_kib=peak, rss_slope_kib_min=slope)
    if args.json:
        args.json.write_text(json.dumps(figures, indent=2))
    return 0


if __name__ == "__main__":
    with contextlib.suppress(KeyboardInterrupt):
        sys.exit(main())
