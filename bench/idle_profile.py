"""Where the idle daemon's CPU goes, on a real SocketCAN interface (vcan; in the VM).

The service runs in this process on ``--channel`` with no traffic for ``--seconds``, with
the kernel sending the keep-alives (the default) or, with ``--loop-keepalives``, the loop.
Printed: the process's CPU in % of one CPU, wake-ups (loop steps) per second, the CPU time
of the loop's steps and of the kernel sender's calls (thread CPU, per second and per call),
and the gaps between the BRAKE_RATE frames heard on the bus.

    tools/vcan-vm -- .venv/bin/python bench/idle_profile.py [--seconds 5] [--loop-keepalives]

Each timed function is wrapped (a Python call and two clock reads more per call), so the
figures are a little above the unwrapped daemon's; ``bench/load_vcan.py`` measures the daemon
as a process.
"""

from __future__ import annotations

import argparse
import collections
import functools
import itertools
import socket
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import can

from rtrate.config.model import load_config
from rtrate.daemon import bcm, service
from rtrate.daemon.service import Service
from rtrate.pipeline import pipeline
from tests.support.fakes import RATE_ID, write_config

SO_RCVBUFFORCE = 33  # asm-generic/socket.h
TIMED = (
    (service.Service, ("step", "_tick", "_arm", "_steer", "_end_job", "_emit",
                       "_housekeeping", "_wait_s")),
    (bcm.CyclicSender, ("start", "steer", "stop")),
    (pipeline.Pipeline, ("advance", "planned_keepalives", "planned_diag")),
)


def timed(spent: collections.Counter[str], calls: collections.Counter[str],
          name: str, func: Callable[..., Any]) -> Callable[..., Any]:
    """``func`` adding its thread CPU time to ``spent[name]`` and a call to ``calls[name]``."""

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        start = time.thread_time()
        try:
            return func(*args, **kwargs)
        finally:
            spent[name] += time.thread_time() - start
            calls[name] += 1

    return wrapper


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--channel", default="vcan0")
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--loop-keepalives", action="store_true",
                        help="can.kernel_keepalives: false (the loop sends them; the default: the kernel)")
    args = parser.parse_args(argv)
    spent: collections.Counter[str] = collections.Counter()
    calls: collections.Counter[str] = collections.Counter()
    for cls, names in TIMED:
        for name in names:
            setattr(cls, name, timed(spent, calls, f"{cls.__name__}.{name}", getattr(cls, name)))
    with tempfile.TemporaryDirectory(prefix="rtrate-idle-") as tmp:
        extra = {"kernel_keepalives: true": "kernel_keepalives: false"} if args.loop_keepalives else None
        config = load_config(write_config(Path(tmp) / "rtrate.yaml", args.channel,
                                          interface="socketcan", extra=extra))
        ebs = can.Bus(interface="socketcan", channel=args.channel, ignore_config=True,
                      can_filters=[{"can_id": RATE_ID, "can_mask": 0x1FFFFFFF, "extended": True}])
        try:  # room for every frame heard while it is not read (root: beyond rmem_max)
            ebs.socket.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, 1 << 23)
        except OSError:
            ebs.socket.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 23)
        daemon = Service(config)
        thread = threading.Thread(target=daemon.run, daemon=True)
        thread.start()
        time.sleep(1.0)  # started, the first job running
        while ebs.recv(0.0) is not None:
            pass
        spent.clear()
        calls.clear()
        steps0, cpu0, start = daemon._steps, time.process_time(), time.monotonic()
        time.sleep(args.seconds)
        elapsed = time.monotonic() - start
        cpu, steps = time.process_time() - cpu0, daemon._steps - steps0
        figures, counts = dict(spent), dict(calls)
        senders = [job.sender for job in daemon._jobs]  # (closed with the bus at the stop)
        daemon.control.request_stop("done")
        thread.join(10.0)
        heard = []
        while (msg := ebs.recv(0.0)) is not None:
            heard.append(msg.timestamp)
        ebs.shutdown()
    mode = "the loop" if args.loop_keepalives else "the kernel"
    steering = "".join(
        f"; {job.what}: timer latency learnt {1e3 * sender.lag_s:.3f} ms per period, "
        f"{sender.steers} interval changes"
        for job, sender in zip(daemon._jobs, senders) if isinstance(sender, bcm.CyclicSender))
    print(f"idle {args.seconds:g} s on {args.channel}, keep-alives from {mode}: process CPU "
          f"{100 * cpu / elapsed:.1f} % of one CPU, {steps / elapsed:.1f} wake-ups/s; kernel "
          f"keep-alives {daemon.stats.kernel_keepalives}, kernel DIAG pages "
          f"{daemon.stats.kernel_pages}, ambiguous stops "
          f"{daemon.stats.kernel_ambiguous}{steering}")
    print("| function | ms CPU per s | calls per s | µs per call |\n|---|---|---|---|")
    for name, seconds in sorted(figures.items(), key=lambda item: -item[1]):
        print(f"| {name} | {1e3 * seconds / elapsed:.2f} | {counts[name] / elapsed:.1f} | "
              f"{1e6 * seconds / counts[name]:.0f} |")
    gaps = sorted(b - a for a, b in itertools.pairwise(heard))
    if gaps:
        p99 = gaps[min(len(gaps) - 1, int(0.99 * len(gaps)))]
        print(f"keep-alive gaps (ms): p50 {1e3 * gaps[len(gaps) // 2]:.2f}, p99 {1e3 * p99:.2f}, "
              f"max {1e3 * gaps[-1]:.2f}, min {1e3 * gaps[0]:.2f}; "
              f"{sum(g > 0.012 for g in gaps)} of {len(gaps)} over 12 ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
