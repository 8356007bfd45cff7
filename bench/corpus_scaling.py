"""Corpus replay on Dask: speed-up from 1 to 2 worker processes, and the cost per sensor frame.

Builds a corpus of ``--logs`` distinct simulated vehicle logs (paper, abs, emergency,
release and slow_ramp cycles, each log a few of them 3 s apart, every log shifted in time
so that no two are alike), then runs `rtrate corpus run` over it with a LocalCluster of 1
and of 2 worker processes, each into a fresh RUN_DIR, ``--repeats`` times alternating.
The speed-up compares the processing times (first task submitted to last result; the
cluster's start-up of 2-4 s is printed beside it): wall clock, so it means something only
on a machine nobody else is using (the load average is printed before and after). The
cost per sensor frame is the tasks' own CPU time (``cpu_time_s`` of the table, the task
thread's) over the sensor frames replayed: everything a task does (sha256, replay with its
CSV, the outputs compressed, the summary), per core; CPU time, so a busy machine disturbs
it much less than the wall clock. The sizing at the end projects it to a corpus of
vehicle-hours at 1 kHz PI + 1 kHz PD, with the measured parallel efficiency.

    .venv/bin/python bench/corpus_scaling.py [--logs 40] [--cycles 4] [--repeats 1]
                                             [--estimator isothermal|kalman] [--work DIR]
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from rtrate.config.model import BUNDLED_CONFIG_PATH, load_config
from rtrate.corpus.run import RunReport, run_corpus
from rtrate.corpus.table import read_table
from rtrate.logs.files import CandumpWriter
from rtrate.sim.scenarios import load_scenario
from rtrate.sim.simulation import simulate
from rtrate.values import CanFrame

SCENARIOS = ("paper", "abs", "emergency", "release", "slow_ramp")
SENSOR_FRAMES_PER_VEHICLE_HOUR = 2 * 1000 * 3600  # PI and PD at 1 kHz
GAP_S = 3.0


def build_corpus(root: Path, logs: int, cycles: int) -> int:
    """Write ``logs`` candump logs under ``root`` (reused when already there); returns the
    number of log lines."""
    marker = root / f".built-{logs}-{cycles}"
    if marker.exists():
        return int(marker.read_text())
    shutil.rmtree(root, ignore_errors=True)
    root.mkdir(parents=True)
    bases: list[list[CanFrame]] = [list(simulate(load_scenario(s, []), 0).frames) for s in SCENARIOS]
    lines = 0
    for i in range(logs):
        offset = 1000.0 * i  # a different recording time: no two logs alike
        vehicle = root / f"vehicle{i % 10:02d}"
        vehicle.mkdir(exist_ok=True)
        with CandumpWriter(vehicle / f"log{i:03d}.log") as writer:
            t = offset
            for k in range(cycles):
                base = bases[(i + k) % len(bases)]
                shift = t - base[0].timestamp_s
                for frame in base:
                    writer.write(frame._replace(timestamp_s=round(frame.timestamp_s + shift, 6)))
                t = base[-1].timestamp_s + shift + GAP_S
            lines += writer.frames_written
    marker.write_text(str(lines))
    return lines


def task_cpu_s(report: RunReport) -> float:
    """The tasks' own CPU time over a run's table."""
    return sum(r["cpu_time_s"] or 0.0 for r in read_table(report.run_dir))


def one_run(corpus: Path, work: Path, workers: int, estimator: str) -> tuple[RunReport, float]:
    config = load_config(BUNDLED_CONFIG_PATH)
    config = replace(config, estimator=replace(config.estimator, kind=estimator))
    run_dir = work / f"run-{workers}w"
    shutil.rmtree(run_dir, ignore_errors=True)
    start = time.perf_counter()
    report = run_corpus([str(corpus)], run_dir, config, workers=workers)
    total = time.perf_counter() - start
    if report.failed or report.cached:
        raise SystemExit(f"unexpected: {report.failed} failed, {report.cached} cached logs")
    return report, total


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--logs", type=int, default=40)
    parser.add_argument("--cycles", type=int, default=4, help="brake cycles per log")
    parser.add_argument("--repeats", type=int, default=1, help="runs per worker count (best kept)")
    parser.add_argument("--estimator", default="isothermal", choices=("isothermal", "kalman"))
    parser.add_argument("--work", type=Path, default=None,
                        help="where the corpus and the runs go (default: a temporary directory)")
    parser.add_argument("--vehicle-hours", type=float, default=1000.0)
    parser.add_argument("--gate-hours", type=float, default=1.0)
    args = parser.parse_args()
    temporary = args.work is None
    work = Path(tempfile.mkdtemp(prefix="rtrate-corpus-bench-")) if temporary else args.work
    try:
        corpus = work / "corpus"
        lines = build_corpus(corpus, args.logs, args.cycles)
        best: dict[int, tuple[RunReport, float]] = {}
        load_before = os.getloadavg()
        for _ in range(args.repeats):
            for workers in (1, 2):
                report, total = one_run(corpus, work, workers, args.estimator)
                print(f"  {workers} worker(s): processing {report.processing_s:6.2f} s, with "
                      f"cluster start-up {total:6.2f} s")
                if workers not in best or report.processing_s < best[workers][0].processing_s:
                    best[workers] = (report, total)
        load_after = os.getloadavg()
        one, two = best[1][0], best[2][0]
        frames = one.sensor_frames
        cost_s = task_cpu_s(one) / frames
        speedup = one.processing_s / two.processing_s
        print(f"corpus: {args.logs} logs, {lines:,} log lines, {frames:,} sensor frames, "
              f"estimator {args.estimator}")
        print(f"1 worker   {one.processing_s:7.2f} s   {frames / one.processing_s:10,.0f} "
              f"sensor frames/s")
        print(f"2 workers  {two.processing_s:7.2f} s   {frames / two.processing_s:10,.0f} "
              f"sensor frames/s")
        print(f"speed-up   {speedup:.2f}x  (goal >= 1.8x)")
        print(f"cost       {cost_s * 1e6:.2f} µs of task CPU per sensor frame "
              f"({task_cpu_s(one) / lines * 1e6:.2f} µs per log line; with 2 workers "
              f"{task_cpu_s(two) / frames * 1e6:.2f} µs; wall clock of 1 worker "
              f"{one.processing_s / frames * 1e6:.2f} µs)")
        print(f"load       1-min load average {load_before[0]:.2f} before, "
              f"{load_after[0]:.2f} after, on {os.cpu_count()} CPUs")
        efficiency = min(1.0, speedup / 2.0)
        frames_total = args.vehicle_hours * SENSOR_FRAMES_PER_VEHICLE_HOUR
        core_s = frames_total * cost_s
        cores = core_s / (args.gate_hours * 3600.0)
        print(f"sizing     {args.vehicle_hours:g} vehicle-hours = {frames_total:.3g} sensor "
              f"frames = {core_s / 3600:.1f} core-hours; a {args.gate_hours:g} h gate needs "
              f"{math.ceil(cores)} cores at full efficiency, {math.ceil(cores / efficiency)} at "
              f"the measured {efficiency * 100:.0f} %")
    finally:
        if temporary:
            shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
