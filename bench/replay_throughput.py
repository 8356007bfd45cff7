"""Replay throughput: sensor frames/s through the whole pipeline vs a bare cantools decode loop.

Both loops run in the same process on the same in-memory sensor frames (a simulated
paper-case application, repeated to the requested count). The pipeline decodes with
E2E and J1939 checks, pairs, estimates and encodes a BRAKE_RATE frame per PD sample;
the bare loop only calls cantools' generic ``Message.decode`` on each frame.

    .venv/bin/python bench/replay_throughput.py [--frames N] [--repeats R] [--estimator NAME]
"""

from __future__ import annotations

import argparse
import statistics
import time
from dataclasses import replace
from pathlib import Path

import cantools

from rtrate.config.model import BUNDLED_CONFIG_PATH, load_config
from rtrate.pipeline.pipeline import Pipeline
from rtrate.sim.scenarios import load_scenario
from rtrate.sim.simulation import simulate
from rtrate.values import CanFrame

ROOT = Path(__file__).resolve().parent.parent


def sensor_frames(count: int) -> list[CanFrame]:
    """The paper scenario's PI/PD frames, shifted in time and repeated up to ``count``."""
    result = simulate(load_scenario("paper", []), 1)
    base = [f for f in result.frames if f.arbitration_id in (0x0CFF5080, 0x0CFF5181)]
    span = base[-1].timestamp_s - base[0].timestamp_s + 0.001
    frames: list[CanFrame] = []
    k = 0
    while len(frames) < count:
        # whole repetitions only, so that alive counters stay consistent across the seam
        frames.extend(f._replace(timestamp_s=f.timestamp_s + k * span) for f in base)
        k += 1
    return frames[:count]


def time_pipeline(frames: list[CanFrame], estimator: str) -> float:
    config = load_config(BUNDLED_CONFIG_PATH)
    config = replace(config, estimator=replace(config.estimator, kind=estimator))
    pipeline = Pipeline(config)
    process = pipeline.process
    start = time.perf_counter()
    for frame in frames:
        process(frame)
    return time.perf_counter() - start


def time_cantools(frames: list[CanFrame]) -> float:
    db = cantools.database.load_file(ROOT / "dbc" / "rtrate.dbc")
    by_id = {m.frame_id & 0x1FFFFFFF: m for m in db.messages}
    start = time.perf_counter()
    for frame in frames:
        by_id[frame.arbitration_id].decode(frame.data)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=200_000)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--estimator", default="isothermal", choices=("isothermal", "kalman"))
    args = parser.parse_args()
    frames = sensor_frames(args.frames)
    pipe, bare = [], []
    for _ in range(args.repeats):
        pipe.append(time_pipeline(frames, args.estimator))
        bare.append(time_cantools(frames))
    n = len(frames)
    p, b = min(pipe), min(bare)
    print(f"sensor frames per run        {n}")
    print(f"pipeline ({args.estimator:10s})     {n / p:12,.0f} frames/s  {p / n * 1e6:6.2f} µs/frame "
          f"(median {statistics.median(pipe) / n * 1e6:.2f})")
    print(f"bare cantools decode        {n / b:12,.0f} frames/s  {b / n * 1e6:6.2f} µs/frame "
          f"(median {statistics.median(bare) / n * 1e6:.2f})")
    print(f"pipeline speed / bare decode {b / p:.2f}x  (goal >= 1.5x)")


if __name__ == "__main__":
    main()
