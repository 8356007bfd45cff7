"""Replay throughput end to end: `rtrate replay LOG --output OUT.log` beside a plain decode loop.

The log: the paper scenario's simulated recording (seed 1, 2 s: PI and PD at 1 kHz, TI and
five other ids), repeated whole (so that alive counters run on) to ``--duration`` seconds.
The plain loop (bench/plain_decode_loop.py) is what a user would write over the same file:
one compiled regular expression per line for ``(ts) iface id#data``, and cantools'
``db.decode_message(id, data)`` for the two sensor ids (the other lines skipped); it writes
the number of frames decoded.

Both run as subprocesses, files in and files out, alternately, ``--repeats`` times; each
figure is the best CPU time (user + system) of the child. The cost per sensor frame is
(T(log) − T(one repetition)) / (N(log) − N(one repetition)), so start-up cancels; start-up
is what remains of T(one repetition). Issue 14's goal: replay at least 1.5× faster.

Then where replay's time goes, measured in this process (with replay's GC setting) over
the same file, best of ``--repeats``: read (the file's bytes, in the reader's blocks),
parse (LogReader's batches: the sensor frames), pipeline (Pipeline.process_many per batch, as
replay without --csv),
write (CandumpWriter.write_all of each batch's outputs, as replay flushes them).

    .venv/bin/python bench/replay_throughput.py [--duration S] [--repeats N] [--estimator NAME]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import cantools

from rtrate.config.model import BUNDLED_CONFIG_PATH, load_config
from rtrate.logs.files import MAX_LINE_BYTES, CandumpWriter, LogReader
from rtrate.pipeline.pipeline import Pipeline
from rtrate.replay import relax_gc
from rtrate.sim.scenarios import load_scenario
from rtrate.sim.simulation import simulate

ROOT = Path(__file__).resolve().parent.parent
DBC = ROOT / "dbc" / "rtrate.dbc"
LOOP = Path(__file__).resolve().parent / "plain_decode_loop.py"
SENSORS = ("PI_SENSOR", "PD_SENSOR")


def write_logs(directory: Path, duration_s: float) -> tuple[Path, Path, int]:
    """The long log, the one-repetition log, and how many repetitions the long one holds."""
    frames = sorted(simulate(load_scenario("paper", []), 1).frames, key=lambda f: f.timestamp_s)
    span = frames[-1].timestamp_s - frames[0].timestamp_s + 0.001
    repetitions = max(2, round(duration_s / span))
    short, long = directory / "short.log", directory / "long.log"
    with CandumpWriter(short) as writer:
        writer.write_all(frames)
    with CandumpWriter(long) as writer:
        for k in range(repetitions):
            writer.write_all([f._replace(timestamp_s=round(f.timestamp_s + k * span, 6))
                              for f in frames])
    return long, short, repetitions


def child_cpu_s(command: list[str]) -> float:
    """User + system CPU seconds of one run of ``command`` (which must succeed)."""
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL)
    _, status, usage = os.wait4(process.pid, 0)
    process.returncode = os.waitstatus_to_exitcode(status)
    if process.returncode:
        raise SystemExit(f"{command} failed with exit {process.returncode}")
    return usage.ru_utime + usage.ru_stime


def sensor_frame_count(log: Path) -> int:
    db = cantools.database.load_file(DBC)
    ids = frozenset(db.get_message_by_name(name).frame_id for name in SENSORS)
    with LogReader(log, id_filter=ids) as reader:
        for _ in reader.batches():
            pass
    return reader.stats.frames


def end_to_end(long: Path, short: Path, directory: Path, estimator: str,
               repeats: int) -> dict[str, tuple[float, float]]:
    """{name: (µs per sensor frame, start-up s)} for replay and the plain loop."""
    py = sys.executable
    commands: dict[str, Callable[[Path], list[str]]] = {
        "replay": lambda log: [py, "-m", "rtrate.cli", "replay", str(log), "--estimator",
                               estimator, "--output", str(directory / "out.log"), "--quiet"],
        "loop": lambda log: [py, str(LOOP), str(log), str(directory / "loop.txt")],
    }
    best = {(name, log): float("inf") for name in commands for log in (long, short)}
    for _ in range(repeats):
        for name, command in commands.items():
            for log in (long, short):
                best[name, log] = min(best[name, log], child_cpu_s(command(log)))
    n_long, n_short = sensor_frame_count(long), sensor_frame_count(short)
    result = {}
    for name in commands:
        per_frame = (best[name, long] - best[name, short]) / (n_long - n_short)
        result[name] = (per_frame * 1e6, best[name, short] - per_frame * n_short)
    return result


def split(log: Path, estimator: str, repeats: int, directory: Path) -> tuple[dict[str, float], int]:
    """replay's stages in this process: {stage: µs per sensor frame}, and the sensor frames."""
    relax_gc()  # as rtrate replay does
    config = load_config(BUNDLED_CONFIG_PATH)
    config = replace(config, estimator=replace(config.estimator, kind=estimator))
    best = dict.fromkeys(("read", "parse", "pipeline", "write"), float("inf"))
    sensor_frames = 0
    clock = time.process_time
    for _ in range(repeats):
        start = clock()
        with open(log, "rb") as raw:
            while raw.read(MAX_LINE_BYTES):
                pass
        best["read"] = min(best["read"], clock() - start)
        pipeline = Pipeline(config)
        ids = frozenset(pipeline.decoder.decoder(q).layout.frame_id
                        for q in pipeline.decoder.quantities)
        start = clock()
        batches = [batch.items for batch in LogReader(log, id_filter=ids,
                                                      channel=config.can.channel).batches()]
        best["parse"] = min(best["parse"], clock() - start)
        process_many = pipeline.process_many
        start = clock()
        outputs = [process_many(items) for items in batches]  # type: ignore[arg-type]  # frames only
        best["pipeline"] = min(best["pipeline"], clock() - start)
        sensor_frames = pipeline.counters.sensor_frames
        start = clock()
        with CandumpWriter(directory / "split.log") as writer:
            for sent in outputs:
                writer.write_all(sent)
        best["write"] = min(best["write"], clock() - start)
    return {stage: s / sensor_frames * 1e6 for stage, s in best.items()}, sensor_frames


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--duration", type=float, default=120.0, help="seconds of traffic")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--estimator", default="isothermal", choices=("isothermal", "kalman"))
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        directory = Path(tmp)
        long, short, repetitions = write_logs(directory, args.duration)
        load = os.getloadavg()[0]
        figures = end_to_end(long, short, directory, args.estimator, args.repeats)
        stages, sensor_frames = split(long, args.estimator, args.repeats, directory)
    replay_us, replay_start = figures["replay"]
    loop_us, loop_start = figures["loop"]
    print(f"log: the paper scenario x {repetitions} ({args.duration:.0f} s), "
          f"{sensor_frames} sensor frames; load average {load:.1f} at the start")
    print(f"per sensor frame, CPU time, best of {args.repeats}, start-up subtracted:")
    print(f"  rtrate replay LOG --output OUT.log ({args.estimator:10s})"
          f"  {replay_us:6.2f} µs  (start-up {replay_start:.2f} s)")
    print(f"  regex + cantools decode_message loop         {loop_us:6.2f} µs  "
          f"(start-up {loop_start:.2f} s)")
    print(f"  replay speed / loop                          {loop_us / replay_us:6.2f}x "
          " (goal >= 1.5x)")
    print(f"replay's stages in one process, per sensor frame (best of {args.repeats}):")
    for stage, us in stages.items():
        print(f"  {stage:9s} {us:6.2f} µs")
    print(f"  sum       {sum(stages.values()):6.2f} µs  (end to end above: {replay_us:.2f})")


if __name__ == "__main__":
    main()
