"""From the floor to ``rtrate run``, one rung at a time, on vcan: where the CPU per frame goes.

    tools/vcan-vm --timeout 1500 -- /work/main/.venv/bin/python bench/floor_ladder.py
        [--estimator isothermal] [--sensor-rate 500] [--other-rate 2500] [--duration 12]
        [--rounds 3] [--channel vcan0]

bench/load_vcan.py compares ``rtrate run`` with a floor: the least Python that does the
daemon's I/O. This plays the same feed to four programs, each a subprocess facing the
same canplayer traffic, each adding one part of the daemon to the one before:

1. ``floor``: load_vcan.py's floor (a blocking ``recvmsg`` with the kernel stamp per
   frame, one 8-byte frame sent per PD frame);
2. ``read``: the daemon's lean read instead (rtrate.daemon.rawcan: ``poll`` with a
   timeout, ``recvmsg``, a CanFrame), one frame written per PD frame with its ``write``;
3. ``read + pipeline``: the same read, each frame through ``Pipeline.process`` and what it
   returns written (the pipeline without the daemon's loop: no deadlines, no ticks);
4. ``rtrate run``: the daemon (its loop, the kernel's idle frames, housekeeping).

Printed: the CPU per sensor frame of each (utime + stime during the play over the sensor
frames offered) in every round, the median, and its ratio to the floor's median. The
rounds interleave the programs, so a slower stretch of the machine falls on all of them;
under emulation one run of a program moves by 20 % or more, hence several rounds.
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from load_vcan import ECHO_ID, FloorProcess, ReadyProcess, feed_log

from tests.support.vcan import (
    BUNDLED_CONFIG,
    PD_ID,
    PI_ID,
    DaemonProcess,
    canplayer,
    machine,
    open_raw,
    process_cpu_s,
    vcan_config,
)

RUNGS = (  # (name, what it adds, its --rungs key)
    ("floor", "blocking recvmsg + stamp, one frame sent per PD frame", "floor"),
    ("read", "the daemon's lean read: poll with a timeout, recvmsg, a CanFrame", "read"),
    ("read + pipeline", "each frame through Pipeline.process, its frames written", "pipeline"),
    ("rtrate run", "the daemon's loop, deadlines, kernel idle jobs, housekeeping", "rtrate"),
)


def run_rung(rung: str, channel: str, config_path: Path) -> None:
    """Rungs 2 and 3 (the child process): read until SIGTERM."""
    from rtrate.config.model import load_config
    from rtrate.daemon.rawcan import RawCanSocket
    from rtrate.pipeline.pipeline import Pipeline
    from rtrate.values import CanFrame

    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    raw = RawCanSocket(open_raw(channel, [PI_ID, PD_ID], timestamps=True), channel)
    read, write = raw.read, raw.write
    pipeline = Pipeline(load_config(config_path))
    pipeline.start(time.time())
    print("ready", flush=True)
    if rung == "read":
        echo = CanFrame(0.0, ECHO_ID, bytes(8), True, channel)
        while True:
            frame = read(1.0)
            if frame is not None and frame.arbitration_id == PD_ID:
                write(echo)
    process = pipeline.process
    while True:
        frame = read(1.0)
        if frame is not None:
            for out in process(frame):
                write(out)


def played_cpu_s(pid: int, log: Path, channel: str, timeout_s: float) -> float:
    """CPU seconds of process ``pid`` while canplayer plays ``log`` (and 0.2 s after)."""
    time.sleep(0.3)
    cpu0 = process_cpu_s(pid)
    player = canplayer(log, channel)
    _, err = player.communicate(timeout=timeout_s)
    if player.returncode != 0:
        raise RuntimeError(f"canplayer failed ({player.returncode}): {err!r}")
    time.sleep(0.2)
    return process_cpu_s(pid) - cpu0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--estimator", choices=("isothermal", "kalman"), default="isothermal")
    parser.add_argument("--sensor-rate", type=float, default=500.0)
    parser.add_argument("--other-rate", type=float, default=2500.0)
    parser.add_argument("--duration", type=float, default=12.0)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--rungs", default="floor,read,pipeline,rtrate",
                        help="the rungs to run, comma-separated (ratios need the floor)")
    parser.add_argument("--channel", default=os.environ.get("RTRATE_VCAN_IFACE") or "vcan0")
    parser.add_argument("--rung", help=argparse.SUPPRESS)
    parser.add_argument("--config", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.rung is not None:
        run_rung(args.rung, args.channel, args.config)
        return 0

    from rtrate.config.model import load_config

    keys = {key for key in args.rungs.split(",") if key}
    unknown = keys - {key for _, _, key in RUNGS}
    if unknown:
        parser.error(f"--rungs: unknown {', '.join(sorted(unknown))} (expected some of "
                     f"{', '.join(key for _, _, key in RUNGS)})")
    rungs = [(name, adds) for name, adds, key in RUNGS if key in keys]
    print(f"floor_ladder on {args.channel}: {machine()}")
    with tempfile.TemporaryDirectory(prefix="rtrate-ladder-") as tmp_dir:
        tmp = Path(tmp_dir)
        config = vcan_config(tmp / "rtrate.yaml", args.channel,
                             scale=max(1.0, 1000.0 / args.sensor_rate), source=BUNDLED_CONFIG,
                             settings={"kind": args.estimator})
        log = tmp / "feed.log"
        feed_log(log, args.duration, args.sensor_rate, args.other_rate,
                 load_config(config).rate_coefficient_per_pa_s())
        sensor_frames = 2.0 * args.sensor_rate * args.duration
        timeout_s = 120.0 + 4.0 * args.duration
        starters: dict[str, Callable[[], tuple[int, Callable[[], object]]]] = {
            "floor": lambda: _started(FloorProcess(args.channel)),
            "read": lambda: _started(_rung_process("read", args.channel, config)),
            "read + pipeline": lambda: _started(_rung_process("pipeline", args.channel, config)),
            "rtrate run": lambda: _started(DaemonProcess(config, args.channel)),
        }
        cpu_us: dict[str, list[float]] = {rung: [] for rung, _ in rungs}
        for round_no in range(args.rounds):
            for rung, _ in rungs:
                pid, stop = starters[rung]()
                try:
                    seconds = played_cpu_s(pid, log, args.channel, timeout_s)
                finally:
                    stop()
                cpu_us[rung].append(seconds / sensor_frames * 1e6)
            print(f"  round {round_no + 1}: " + ", ".join(
                f"{rung} {values[-1]:.0f}" for rung, values in cpu_us.items()), flush=True)
    print(f"\n{args.estimator}, PI and PD at {args.sensor_rate:g} Hz + {args.other_rate:g} other "
          f"frames/s for {args.duration:g} s, {args.rounds} rounds: µs of CPU per sensor frame\n")
    floor = statistics.median(cpu_us["floor"]) if "floor" in cpu_us else math.nan
    print("| rung | adds | each round | median | × the floor |\n|---|---|---|---|---|")
    for rung, adds in rungs:
        values = cpu_us[rung]
        median = statistics.median(values)
        print(f"| {rung} | {adds} | {', '.join(f'{v:.0f}' for v in values)} | {median:.0f} "
              f"| {median / floor:.2f} |")
    return 0


def _rung_process(rung: str, channel: str, config_path: Path) -> ReadyProcess:
    """This script as rung 2 or 3 (``--rung``), started and ready."""
    return ReadyProcess([__file__, "--rung", rung, "--channel", channel, "--config",
                         str(config_path)], f"rung {rung!r}")


def _started(program: ReadyProcess | DaemonProcess) -> tuple[int, Callable[[], object]]:
    return program.pid, program.stop


if __name__ == "__main__":
    sys.exit(main())
