"""Per-sample cost of the Kalman estimator (µs per PD sample, one core), and EKF vs UKF.

Measurements come from a simulated log (``rtrate.sim``) through the pipeline's decoder
and pairing, so the estimator sees exactly what ``rtrate replay`` gives it. Timed:

    lean          KalmanEstimator (plain-float EKF step, rtrate.estimators.kalman.core)
    filterpy-ekf  the same filter with filterpy's ExtendedKalmanFilter doing the matrix work
                  and its own RK4 integration of the mean (rtrate.estimators.kalman.reference)
    filterpy-ukf  the same model as an UnscentedKalmanFilter (filterpy, Merwe sigma points)
    parts         the lean step's pieces, and filterpy's bare predict()+update() on fixed
                  5×5 matrices (its per-call overhead, without any model)

Each figure is the best of several passes over all samples (the minimum is the cost;
the rest is other load on the machine). The accuracy of the three on the same data
(RMS / p99 of |error| in % of peak, 5 ms after switching masked) is printed with it.

    .venv/bin/python bench/kalman_step.py [--scenarios paper,abs] [--repeat 7]
        [--sensor-period-s 0.002] [--cores lean]

``--sensor-period-s`` samples PI and PD at that period instead of the scenarios' 1 ms (the
pairing and staleness limits scaled with it): a sample step longer than the core's
MAX_SUBSTEP_S is predicted in several steps, so the cost per sample depends on the rate.

It says first whether the estimator's modules are compiled (``make compile``, mypyc) or
interpreted: the two differ by about 4× in cost, not in output.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
import timeit
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

import accuracy as acc_bench
from filterpy.kalman import ExtendedKalmanFilter

from rtrate.analysis.evaluate import accuracy
from rtrate.config.model import BUNDLED_CONFIG_PATH, Config, load_config
from rtrate.estimators.kalman.estimator import KalmanEstimator
from rtrate.pipeline.pipeline import Pipeline
from rtrate.sim.scenarios import load_scenario
from rtrate.sim.simulation import SimResult, simulate
from rtrate.values import Estimate, Measurement

CORES = ("lean", "filterpy-ekf", "filterpy-ukf")


class _Recorder:
    """A Kalman estimator that keeps every measurement the pipeline gives it."""

    name = "kalman"

    def __init__(self, config: Config) -> None:
        self.inner = KalmanEstimator(config)
        self.seen: list[Measurement] = []

    def update(self, measurement: Measurement) -> Estimate:
        self.seen.append(measurement)
        return self.inner.update(measurement)

    def reset(self) -> None:
        self.inner.reset()


def compiled_state() -> str:
    """Whether the estimator's modules run as mypyc C extensions (``make compile``) or not."""
    from rtrate.estimators.kalman import core, estimator

    kinds = {Path(m.__file__ or "").suffix for m in (core, estimator)}
    return "compiled (mypyc)" if kinds == {".so"} else "interpreted" if kinds == {".py"} else "mixed"


def measurements(config: Config, result: SimResult) -> list[Measurement]:
    """The paired measurements the pipeline hands to its estimator, one per paired PD sample.

    (``Pipeline.last_measurement`` builds a new Measurement at each call, so collecting it
    after every frame would repeat a pair at each PI frame: a zero Δt, which resets the
    filter, and half the "steps" timed were resets.)
    """
    recorder = _Recorder(config)
    pipeline = Pipeline(config, recorder)
    for frame in result.frames:
        pipeline.process(frame)
    return recorder.seen


def per_update_us(config: Config, ms: list[Measurement], core: str, repeat: int) -> float:
    """Best-of-``repeat`` µs per ``update()`` over all measurements."""
    best = float("inf")
    for _ in range(repeat):
        est = KalmanEstimator(config, core=core)
        update = est.update
        start = time.perf_counter()
        for m in ms:
            update(m)
        best = min(best, (time.perf_counter() - start) / len(ms))
    return best * 1e6


def parts_us(config: Config, ms: list[Measurement], repeat: int) -> dict[str, float]:
    """Cost of the pieces of one lean step, µs."""
    est = KalmanEstimator(config)
    for m in ms[: len(ms) // 3]:  # mid-application state
        est.update(m)
    ekf, model = est.ekf, est.model
    x0, p0 = list(ekf.x), [list(r) for r in ekf.P]
    p, th, lh, _, thb = x0
    g = {"ekf": ekf, "model": model, "x0": x0, "p0": p0, "p": p, "th": th, "lh": lh, "thb": thb}
    reset = "ekf.x = list(x0); ekf.P = [list(r) for r in p0]"
    n = 2000

    def t(stmt: str) -> float:
        return min(timeit.repeat(stmt, setup=reset, globals=g, number=1, repeat=n)) * 1e6

    kf = ExtendedKalmanFilter(dim_x=5, dim_z=1)
    kf.x = np.array(x0).reshape(5, 1)
    kf.P = np.array(p0)
    kf.F = np.eye(5)
    kf.Q = np.eye(5) * 1e-6
    h = np.zeros((1, 5))
    h[0, 0] = 1.0
    g.update(kf=kf, h=h, z=np.array([[p]]), r=np.array([[1700.0]]))

    def bare() -> None:
        kf.predict()
        kf.update(g["z"], lambda _x: h, lambda x: h @ x, R=g["r"])

    g["bare"] = bare
    return {
        "model.linearise (one evaluation)": t("model.linearise(p, th, lh, thb, 500.0)"),
        "predict (x⁻, F P Fᵀ + Q)": t("ekf.predict(0.001, 500.0, 505.0, 1.0)"),
        "update_scalar (Joseph, H = e₀)": t("ekf.update_scalar(0, 20.0, 1700.0, ekf.P[0][0] + 1700.0, (2,))"),
        "filterpy EKF predict()+update(), fixed 5×5, no model": min(
            timeit.repeat("bare()", globals=g, number=1, repeat=n)) * 1e6,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", default="paper,abs,release")
    parser.add_argument("--repeat", type=int, default=7)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--sensor-period-s", type=float, default=None,
                        help="PI and PD sample period (default: the scenario's, 1 ms)")
    parser.add_argument("--cores", default=",".join(CORES))
    args = parser.parse_args(argv)
    cores = args.cores.split(",")
    if unknown := [core for core in cores if core not in CORES]:
        parser.error(f"--cores: unknown {', '.join(unknown)}; expected some of {', '.join(CORES)}")
    base = load_config(BUNDLED_CONFIG_PATH)
    period_set: tuple[str, ...] = ()
    if args.sensor_period_s is not None:
        period = args.sensor_period_s
        period_set = (f"sensors.pi.period_s={period!r}", f"sensors.pd.period_s={period!r}")
        scale = max(1.0, period / 0.001)  # pairing and staleness as at 1 kHz
        timing = dataclasses.replace(base.timing, max_skew_s=base.timing.max_skew_s * scale,
                                     stale_timeout_s=base.timing.stale_timeout_s * scale)
        base = dataclasses.replace(base, timing=timing)
        print(f"PI and PD sampled every {period * 1e3:g} ms")
    labels = {s[0]: s for s in acc_bench.SCENARIOS}
    print(f"Kalman modules: {compiled_state()}\n")
    print("| scenario | core | µs per PD sample | RMS masked % | p99 masked % |")
    print("|---|---|---|---|---|")
    first = None
    for label in args.scenarios.split(","):
        _, name, overrides = labels[label]
        result = simulate(load_scenario(name, tuple(overrides) + period_set), args.seed)
        cfg = acc_bench.scenario_config(base, result, "kalman")
        ms = measurements(cfg, result)
        truth = acc_bench.truth_of(result)
        first = first or (cfg, ms)
        for core in cores:
            reps = args.repeat if core == "lean" else max(1, args.repeat // 3)
            us = per_update_us(cfg, ms, core, reps)
            a = accuracy(acc_bench.published(cfg, result, KalmanEstimator(cfg, core=core)), truth)
            print(f"| {label} | {core} | {us:.1f} | {a.rms_masked_pct:.2f} | {a.p99_masked_pct:.2f} |")
    assert first is not None
    print("\n| piece of the lean step | µs |\n|---|---|")
    for what, us in parts_us(first[0], first[1], args.repeat).items():
        print(f"| {what} | {us:.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
