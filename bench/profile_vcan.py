"""Where ``rtrate run`` spends its CPU per sensor frame, under load on vcan (cProfile).

    tools/vcan-vm --timeout 1200 -- /work/main/.venv/bin/python bench/profile_vcan.py
        [--estimator kalman] [--sensor-rate 500] [--other-rate 2500] [--duration 10] [--gc]

The daemon runs as ``rtrate run`` with cProfile (on CPU time) switched on once its service has started
(the start-up -- imports, DBC, CRC tables -- is not what a frame costs) while canplayer
plays the feed of bench/load_vcan.py; after its orderly stop the profile's own time per
function is summed into the steps of a frame's way through the daemon and divided by the
sensor frames it received. cProfile's hooks slow every call, so the figures are larger than
without it; their shares are what this is for (bench/README.md, "Profile of the live
daemon").

``--gc`` measures the garbage collector's pauses instead, without cProfile, twice on the
same feed: as ``rtrate run`` ships (the heap frozen after start-up, ``gc.freeze``) and
with the freeze left out. ``gc.callbacks`` time each collection from the service's start
to its stop; printed per generation: collections, their total and longest pause, and the
sum against the process's CPU time over the same stretch.
"""

from __future__ import annotations

import argparse
import json
import os
import pstats
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from load_vcan import feed_log

from tests.support.vcan import (
    BUNDLED_CONFIG,
    DaemonProcess,
    canplayer,
    machine,
    vcan_config,
)

# step -> (file part, function names or None for any); the first match wins
STEPS: tuple[tuple[str, str, frozenset[str] | None], ...] = (
    ("receive (python-can)", "can/interfaces/socketcan", frozenset(
        ("_recv_internal", "capture_message", "dissect_can_frame"))),
    ("receive (python-can)", "can/bus.py", frozenset(("recv", "_matches_filters"))),
    ("receive (python-can)", "can/message.py", frozenset(("__init__", "_check"))),
    ("receive (lean socket read)", "rtrate/daemon/rawcan.py", frozenset((
        "read", "read_queued", "_frame", "read_many", "parse", "control_messages"))),
    ("receive (kernel calls)", "~", frozenset(("<method 'recvmsg' of '_socket.socket' objects>",
                                              "<method 'poll' of 'select.poll' objects>",
                                              "<built-in method select.select>"))),
    ("send (kernel calls)", "~", frozenset(("<method 'send' of '_socket.socket' objects>",
                                           "<method 'sendall' of '_socket.socket' objects>"))),
    ("send (python-can)", "can/interfaces/socketcan", frozenset(("send", "_send_once",
                                                                 "build_can_frame"))),
    ("send", "rtrate/daemon/rawcan.py", frozenset(("write",))),
    ("send", "rtrate/logs/pycan.py", frozenset(("message_from_frame",))),
    ("conversion to CanFrame", "rtrate/logs/pycan.py", frozenset(("frame_from_message",))),
    ("receive filter (id check)", "rtrate/daemon/bus.py", frozenset(("_wanted",))),
    ("daemon bus layer", "rtrate/daemon/bus.py", None),
    ("decode", "rtrate/matrix/decode.py", None),
    ("decode", "rtrate/matrix/layout.py", None),
    ("decode", "rtrate/matrix/e2e.py", None),
    ("pairing", "rtrate/pipeline/pairing.py", None),
    ("estimator", "rtrate/estimators/", None),
    ("encode (BRAKE_RATE, DIAG)", "rtrate/matrix/encode.py", None),
    ("encode (BRAKE_RATE, DIAG)", "rtrate/matrix/signals.py", None),
    ("encode (BRAKE_RATE, DIAG)", "rtrate/matrix/diag.py", None),
    ("pipeline and its clock", "rtrate/pipeline/", None),
    ("loop: emit, shed, late check", "rtrate/daemon/service.py", frozenset((
        "_emit", "_on_frames", "_on_frame", "_pipeline_call", "<lambda>", "_count_late",
        "_shed", "_behind"))),
    ("loop: wait computation, ticks", "rtrate/daemon/service.py", frozenset((
        "_wait_s", "_tick", "_up_step", "step", "next_due_s"))),
    ("housekeeping (watchdog, STATUS=, logs)", "rtrate/daemon/", None),
    ("housekeeping (watchdog, STATUS=, logs)", "logging/", None),
)


def step_of(filename: str, function: str) -> str:
    """The step a profiled function belongs to ("other" for the rest)."""
    for step, part, names in STEPS:
        if part in filename and (names is None or function in names):
            return step
    return "other (interpreter, time, gc, ...)"


# ``python -c`` program: rtrate's CLI with the profiler enabled from Service.start on
_PROFILED_RTRATE = """
import atexit, cProfile, sys, time
from rtrate.daemon import service
profile = cProfile.Profile(time.process_time)  # CPU time: the waits in recvmsg are not work
start = service.Service.start
def profiled_start(self):
    start(self)
    profile.enable()
service.Service.start = profiled_start
path = sys.argv[1]
atexit.register(lambda: (profile.disable(), profile.dump_stats(path)))
from rtrate.cli import main
sys.exit(main(sys.argv[2:]))
"""


# ``python -c`` program: rtrate's CLI with each collection timed from Service.start to its
# stop (argv: the JSON file, "freeze" or "thaw", then rtrate's arguments); "thaw" leaves
# out the CLI's gc.freeze of the start-up heap
_GC_TIMED_RTRATE = """
import atexit, gc, json, sys, time
from rtrate.daemon import cli, service
pauses = {0: [], 1: [], 2: []}
began = [0.0, 0.0]
def timed(phase, info):
    if phase == "start":
        began[0] = time.perf_counter()
    elif began[1]:
        pauses[info["generation"]].append(time.perf_counter() - began[0])
gc.callbacks.append(timed)
if sys.argv[2] == "thaw":
    cli._freeze_heap = lambda: None
start, stop = service.Service.start, service.Service.stop
def timed_start(self):
    start(self)
    began[1] = time.process_time()
def timed_stop(self, *args, **kwargs):
    if began[1] and "cpu" not in pauses:
        pauses["cpu"] = time.process_time() - began[1]
        began[1] = 0.0
    return stop(self, *args, **kwargs)
service.Service.start, service.Service.stop = timed_start, timed_stop
path = sys.argv[1]
atexit.register(lambda: open(path, "w").write(json.dumps(pauses)))
from rtrate.cli import main
sys.exit(main(sys.argv[3:]))
"""


def gc_report(label: str, pauses: dict[str, Any]) -> None:
    """One table row per generation of a run's collections (``pauses``: _GC_TIMED_RTRATE's
    JSON: the pauses in wall-clock seconds per generation, and "cpu", the process's CPU
    seconds over the same stretch)."""
    cpu = float(pauses.get("cpu", 0.0))
    for gen in ("0", "1", "2"):
        times = sorted(pauses.get(gen, []))
        total = sum(times)
        print(f"| {label} | {gen} | {len(times)} | {total * 1e3:.1f} | "
              f"{(times[-1] * 1e3 if times else 0.0):.2f} | "
              f"{(total / cpu * 100 if cpu else 0.0):.2f} % |")


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--estimator", choices=("isothermal", "kalman"), default="kalman")
    parser.add_argument("--sensor-rate", type=float, default=500.0)
    parser.add_argument("--other-rate", type=float, default=2500.0)
    parser.add_argument("--duration", type=float, default=10.0)
    parser.add_argument("--channel", default=os.environ.get("RTRATE_VCAN_IFACE") or "vcan0")
    parser.add_argument("--config", type=Path, default=BUNDLED_CONFIG)
    parser.add_argument("--top", type=int, default=15, help="also print the N costliest functions")
    parser.add_argument("--gc", action="store_true",
                        help="time the garbage collector's pauses, with and without gc.freeze")
    args = parser.parse_args(argv)

    from rtrate.config.model import load_config

    print(f"profile_vcan on {args.channel}: {machine()}")
    with tempfile.TemporaryDirectory(prefix="rtrate-profile-") as tmp_dir:
        tmp = Path(tmp_dir)
        config = vcan_config(tmp / "rtrate.yaml", args.channel,
                             scale=max(1.0, 1000.0 / args.sensor_rate), source=args.config,
                             settings={"kind": args.estimator})
        log = tmp / "feed.log"
        feed_log(log, args.duration, args.sensor_rate, args.other_rate,
                 load_config(config).rate_coefficient_per_pa_s())

        def played(command: list[str]) -> dict[str, int | str]:
            daemon = DaemonProcess(config, args.channel, command=command)
            try:
                time.sleep(1.0)
                player = canplayer(log, args.channel)
                player.communicate(timeout=120 + 4 * args.duration)
                time.sleep(0.5)
            finally:
                daemon.stop()
            return daemon.figures() or {}

        if args.gc:
            print(f"{args.estimator}, PI and PD at {args.sensor_rate:g} Hz + {args.other_rate:g} "
                  f"other frames/s for {args.duration:g} s: garbage collections from the "
                  f"service's start to its stop (pauses in wall-clock time, their sum against the "
                  f"process's CPU time)\n\n| heap | generation | collections | total ms | "
                  f"longest ms | total / CPU time |\n|---|---|---|---|---|---|")
            for mode, label in (("freeze", "frozen after start-up (as shipped)"),
                                ("thaw", "not frozen")):
                out = tmp / f"gc-{mode}.json"
                played([sys.executable, "-c", _GC_TIMED_RTRATE, str(out), mode])
                gc_report(label, json.loads(out.read_text()))
            return 0
        prof = tmp / "daemon.prof"
        figures = played([sys.executable, "-c", _PROFILED_RTRATE, str(prof)])
        stats = pstats.Stats(str(prof))
    received = int(figures.get("rx", 0))
    print(f"{args.estimator}, PI and PD at {args.sensor_rate:g} Hz + {args.other_rate:g} other "
          f"frames/s for {args.duration:g} s: the daemon received {received} sensor frames "
          f"(kernel drops {figures.get('kernel_drops')}, shed {figures.get('shed')}, late "
          f"{figures.get('late')})")
    by_step: dict[str, float] = {}
    rows = []
    for (filename, _line, function), (_cc, _nc, tottime, _ct, _callers) in stats.stats.items():  # type: ignore[attr-defined]
        step = step_of(filename, function)
        by_step[step] = by_step.get(step, 0.0) + tottime
        rows.append((tottime, f"{Path(filename).name}:{function}", step))
    total = sum(by_step.values())
    per = 1e6 / max(received, 1)
    print("\n| step | µs per sensor frame (under cProfile) | share |\n|---|---|---|")
    for step, seconds in sorted(by_step.items(), key=lambda kv: -kv[1]):
        print(f"| {step} | {seconds * per:.1f} | {seconds / total * 100:.0f} % |")
    print(f"| total | {total * per:.1f} | |")
    print(f"\ncostliest {args.top} functions (own time):")
    for tottime, name, step in sorted(rows, reverse=True)[:args.top]:
        print(f"  {tottime * per:7.1f} µs/frame  {name}  [{step}]")
    return 0


if __name__ == "__main__":
    sys.exit(main())
