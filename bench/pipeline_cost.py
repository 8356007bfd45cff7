"""CPU of ``Pipeline.process`` per sensor frame over load_vcan.py's feed, in process (no I/O).

    .venv/bin/python bench/pipeline_cost.py [--sensor-rate 500] [--seconds 4] [--repeat 3]

The feed of ``bench/load_vcan.py`` (PI and PD at ``--sensor-rate``, a p_b sine and its
container's response; no other traffic), parsed once, then handed frame by frame to a fresh
pipeline of each estimator (the bundled config, pairing and staleness scaled as load_vcan
scales them); the figure is the least process time of ``--repeat`` passes, per sensor
frame (passes timed as a whole), and per PI and PD frame apart (passes timed frame by frame,
which adds two clock readings per frame). Set beside load_vcan's CPU per sensor frame of the
daemon (same machine, same feed), it says how much of the daemon's cost is the pipeline's
and how much its loop's and I/O's. It says whether the Kalman modules are compiled
(``make compile``). Inside ``tools/vcan-vm`` it measures the guest.

It also prints the pipeline's share of an idle wake-up: ``Pipeline.advance`` over one
RTRATE_DIAG period with no inputs (ten keep-alives and five pages), the least of
``--repeat`` passes of 2,000 periods each.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

import load_vcan
from kalman_step import compiled_state

from rtrate.config.model import load_config
from rtrate.logs.candump import parse_candump_line
from rtrate.pipeline.pipeline import Pipeline
from rtrate.values import CanFrame
from tests.support.vcan import machine, vcan_config


def feed(config_path: Path, rate_hz: float, seconds: float, tmp: Path) -> list[CanFrame]:
    """load_vcan.py's feed log, parsed."""
    log = tmp / "feed.log"
    load_vcan.feed_log(log, seconds, rate_hz, 0.0, load_config(config_path).rate_coefficient_per_pa_s())
    frames = []
    for number, line in enumerate(log.read_text(encoding="ascii").splitlines(), 1):
        item = parse_candump_line(line, number, source=str(log))
        if not isinstance(item, CanFrame):
            raise SystemExit(f"{log}:{number}: not a frame: {item!r}")
        frames.append(item)
    return frames


def per_frame_us(config_path: Path, frames: list[CanFrame], repeat: int) -> tuple[float, float, float]:
    """(all, PI, PD) µs of process time per frame, the least of ``repeat`` passes each: all
    from passes timed as a whole, PI and PD from passes timed frame by frame (so with the
    cost of two clock readings per frame in them)."""
    clock = time.process_time
    total = pi = pd = float("inf")
    for _ in range(repeat):
        pipeline = Pipeline(load_config(config_path))
        pipeline.start(frames[0].timestamp_s - 0.001)
        process = pipeline.process
        t0 = clock()
        for frame in frames:
            process(frame)
        total = min(total, (clock() - t0) / len(frames) * 1e6)
    for _ in range(repeat):
        pipeline = Pipeline(load_config(config_path))
        pipeline.start(frames[0].timestamp_s - 0.001)
        spent = {True: 0.0, False: 0.0}
        count = {True: 0, False: 0}
        for frame in frames:
            t0 = clock()
            pipeline.process(frame)
            is_pi = frame.arbitration_id == load_vcan.PI_ID
            spent[is_pi] += clock() - t0
            count[is_pi] += 1
        pi = min(pi, spent[True] / count[True] * 1e6)
        pd = min(pd, spent[False] / count[False] * 1e6)
    return total, pi, pd


def idle_period_us(config_path: Path, repeat: int, periods: int = 2000) -> float:
    """µs of process time for ``Pipeline.advance`` over one idle RTRATE_DIAG period."""
    config = load_config(config_path)
    period = config.timing.diag_period_s
    best = float("inf")
    for _ in range(repeat):
        pipeline = Pipeline(config)
        t = 1.7e9
        pipeline.start(t)
        advance = pipeline.advance
        t0 = time.process_time()
        for n in range(1, periods + 1):
            advance(t + n * period)
        best = min(best, (time.process_time() - t0) / periods * 1e6)
    return best


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sensor-rate", type=float, default=500.0)
    parser.add_argument("--seconds", type=float, default=4.0)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args(argv)
    print(f"pipeline_cost: {machine()}; Kalman modules {compiled_state()}")
    print(f"PI and PD at {args.sensor_rate:g} Hz each for {args.seconds:g} s\n")
    print("| estimator | µs per sensor frame | per PI frame | per PD frame |\n|---|---|---|---|")
    with tempfile.TemporaryDirectory(prefix="rtrate-pipecost-") as tmp_dir:
        tmp = Path(tmp_dir)
        scale = max(1.0, 1000.0 / args.sensor_rate)  # as load_vcan.py
        for kind in ("isothermal", "kalman"):
            config = vcan_config(tmp / f"{kind}.yaml", "vcan0", scale=scale, settings={"kind": kind})
            frames = feed(config, args.sensor_rate, args.seconds, tmp)
            total, pi, pd = per_frame_us(config, frames, args.repeat)
            print(f"| {kind} | {total:.1f} | {pi:.1f} | {pd:.1f} |")
        idle = idle_period_us(tmp / "isothermal.yaml", args.repeat)
    print(f"\nidle: Pipeline.advance over one RTRATE_DIAG period (ten keep-alives, five "
          f"pages): {idle:.1f} µs")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
