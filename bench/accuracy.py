"""Accuracy benchmark of the published RATE_DpDt against the simulator's true dp_b/dt.

For every simulator scenario, the frames of ``rtrate.sim.simulate`` run through the same
pipeline as ``rtrate replay`` (decoder → pairing → estimator → BRAKE_RATE encoder, 1 kPa/s
per bit), once per estimator:

    finite-diff   (p_b,k − p_b,k−1)/Δt of the measured p_b = p_i + p_d
    isothermal    the paper's dp_i/dt = K p_i p_d (eq. 10), rate_output dpi_dt
    reference     the temperature-corrected formula (eqs. 28, 31; compressible flow, μ at
                  θ_a) fed with the simulator's TRUE θ_i, dθ_i/dt and p_d offset, with the
                  Kalman estimator's lag compensation and rate smoother: the bound of what a
                  perfect temperature estimate gives
    kalman        rtrate.estimators.kalman.estimator (TI_SENSOR not used)
    kalman+TI     the same with the TI_SENSOR configured (when the scenario has one)

Errors are taken at each BRAKE_RATE frame's timestamp against the truth interpolated there
(rtrate.analysis.evaluate), in % of the scenario's peak |dp_b/dt| outside the switching transients;
"masked" leaves out the 5 ms after each valve switching. Availability is the share of
estimate frames (one per paired PD sample) that are VALID or DEGRADED.

    .venv/bin/python bench/accuracy.py [--scenarios paper,abs] [--seed 0] [--out bench/out]
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from rtrate.analysis.evaluate import Accuracy, Estimates, Truth, accuracy
from rtrate.config.model import BUNDLED_CONFIG_PATH, Config, load_config
from rtrate.estimators.base import Estimator
from rtrate.estimators.kalman.model import ContainerModel
from rtrate.estimators.lagcomp import RateSmoother, lag_compensated_rate
from rtrate.physics import Tube
from rtrate.pipeline.pipeline import Pipeline
from rtrate.sim.scenarios import load_scenario
from rtrate.sim.simulation import SimResult, nominal_device, simulate
from rtrate.values import Estimate, Health, Measurement, RateStatus

# (label, bundled scenario, overrides)
SCENARIOS: list[tuple[str, str, tuple[str, ...]]] = [
    ("paper", "paper", ()),
    ("emergency", "emergency", ()),
    ("slow_ramp", "slow_ramp", ()),
    ("release", "release", ()),
    ("abs", "abs", ()),
    ("hs_x2", "hs_mismatch", ()),
    ("hs_x0.5", "hs_mismatch", ("container.hs_w_k=0.56",)),
    ("pd_offset", "pd_offset", ()),
    ("lost_frames", "lost_frames", ()),
]
ESTIMATORS = ("finite-diff", "isothermal", "reference", "kalman", "kalman+TI")
GOAL_RMS_PCT, GOAL_P99_PCT, GOAL_AVAIL = 1.5, 4.0, 0.99
SETTLED_MASK_S = 0.02  # the extra "settled" column: 20 ms after each switching masked


# -- configuration of the device under test --------------------------------------------
def scenario_config(base: Config, result: SimResult, kind: str, *, theta_sensor: bool = False,
                    rate_output: str | None = None) -> Config:
    """``base`` with the device the scenario's estimator is told about (its ``nominal``)."""
    s = result.scenario
    nominal = nominal_device(s)
    pi, pd = s.sensors.pi, s.sensors.pd
    device = dataclasses.replace(
        base.device,
        volume_m3=nominal["volume_m3"],
        tube=Tube(nominal["channels"], nominal["radius_m"], nominal["length_m"]),
        heat_transfer_w_k=nominal["hs_w_k"],
        # the simulated sensors' ranges (docs/SIMULATOR.md: p_d ±35 kPa, p_i to 1.2 MPa) as far
        # as the config allows: the pipeline rejects values beyond the sensor range it is told
        # of, and the bundled ±5 kPa would reject the valve-opening spikes these sensors read
        pi_max_pa=min(pi.adc_max_pa, 1.285e6),
        pd_full_scale_pa=min(max(-pd.adc_min_pa, pd.adc_max_pa), 32000.0),
    )
    ambient = dataclasses.replace(
        base.ambient, pressure_pa=s.ambient.pressure_pa, temperature_k=s.ambient.temperature_k,
        density_kg_m3=s.ambient.pressure_pa / (s.gas.r_j_kg_k * s.ambient.temperature_k),
        density_is_explicit=False,
    )
    can = base.can
    if theta_sensor and can.theta_i is None:
        from rtrate.config.model import InputConfig

        can = dataclasses.replace(can, theta_i=InputConfig(
            "theta_i", "TI_SENSOR", "TI_Temperature", "TI_Counter", "TI_CRC", True, 0xFF52))
    elif not theta_sensor:
        can = dataclasses.replace(can, theta_i=None)
    estimator = dataclasses.replace(base.estimator, kind=kind, rate_output=rate_output)
    return dataclasses.replace(base, device=device, ambient=ambient, can=can, estimator=estimator)


# -- the two comparison estimators that are not part of rtrate --------------------------
class FiniteDifference:
    """dp_b/dt ≈ (p_b,k − p_b,k−1)/Δt with p_b = p_i + p_d as measured."""

    name = "finite-diff"

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self._last: tuple[float, float] | None = None

    def update(self, m: Measurement) -> Estimate:
        p_b = m.p_i_pa + m.p_d_pa
        last, self._last = self._last, (m.timestamp_s, p_b)
        if last is None or m.timestamp_s <= last[0]:
            return Estimate(m.timestamp_s, 0.0, p_b, 293.0, Health.INITIALISING, 0.0, 0.0)
        rate = (p_b - last[1]) / (m.timestamp_s - last[0])
        return Estimate(m.timestamp_s, rate, p_b, 293.0, Health.OK, 0.0, 0.0)


class TrueTemperatureReference:
    """Eq. 31 with the simulator's true θ_i, dθ_i/dt and p_d offset (see the module doc)."""

    name = "reference"

    def __init__(self, config: Config, result: SimResult) -> None:
        kc = config.estimator.kalman
        s = result.scenario
        dev = config.device
        self.model = ContainerModel(config.gas, dev.tube, dev.volume_m3, config.ambient.temperature_k,
                                    tube_gas_temperature="ambient")
        truth = result.truth
        self._t = truth.t_s
        self._theta = truth.theta_i_k
        self._dtheta = np.gradient(truth.theta_i_k, truth.t_s)
        pd = s.sensors.pd
        self._latency = pd.latency_s + 0.5 * pd.jitter_s  # receive time → sampling instant
        self._offset = (pd.offset_pa, pd.drift_pa_s, result.t0_s)
        self._var_pd = kc.pd_noise_pa**2
        self.smoother = RateSmoother(kc.rate_smoother_jerk_pa_s3, kc.rate_smoother_jump_sigma)
        self.reset()

    def reset(self) -> None:
        self._last: tuple[float, float, float] | None = None  # t, u, rate_i
        self.smoother.reset()

    def update(self, m: Measurement) -> Estimate:
        t_sample = m.timestamp_s - self._latency
        theta = float(np.interp(t_sample, self._t, self._theta))
        dtheta = float(np.interp(t_sample, self._t, self._dtheta))
        off, drift, t0 = self._offset
        u = m.p_d_pa - (off + drift * (t_sample - t0))
        last = self._last
        p_i = m.p_i_pa
        if last is not None and m.p_i_timestamp_s is not None:
            p_i += (m.timestamp_s - m.p_i_timestamp_s) * last[2]  # PI sample → PD time
        model = self.model
        # G compressible, μ at θ_a; dp_i/dt = G R θ/V + (p_i/θ) dθ/dt  (28, 31)
        g = model.mass_flow(p_i, u)
        rate_i = g * model.r_gas * theta / model.volume_m3 + p_i / theta * dtheta
        lin = model.linearise(p_i, theta, 1.12, model.theta_a_k, u)
        beta, f_p, f_theta = lin.fp_u, lin.fp_p, lin.fp_theta
        if last is None or m.timestamp_s <= last[0]:
            self._last = (m.timestamp_s, u, rate_i)
            rate = self.smoother.update(0.0, rate_i, self._var_pd * beta * beta)
            return Estimate(m.timestamp_s, rate, p_i + u, theta, Health.INITIALISING, 0.0, 0.0)
        dt = m.timestamp_s - last[0]
        phi = self.smoother.slope - f_p * rate_i - f_theta * dtheta
        raw, gain = lag_compensated_rate(rate_i, u - last[1], dt, beta, phi)
        self._last = (m.timestamp_s, u, rate_i)
        rate = self.smoother.update(dt, raw, self._var_pd * gain * gain)
        return Estimate(m.timestamp_s, rate, p_i + u, theta, Health.OK, 0.0, 0.0)


# -- running --------------------------------------------------------------------------
def published(config: Config, result: SimResult, estimator: Estimator | None = None) -> Estimates:
    """BRAKE_RATE as the pipeline publishes it: one row per estimate frame."""
    pipeline = Pipeline(config, estimator)
    rate_id = pipeline.rate_frame_id
    t, rate, pressure, ok = [], [], [], []
    valid = (int(RateStatus.VALID), int(RateStatus.DEGRADED))
    for frame in result.frames:
        for out in pipeline.process(frame):
            if out.arbitration_id != rate_id or out is not pipeline.last_data_frame:
                continue
            r, p, status, _ = pipeline.describe_rate_frame(out.data)
            t.append(out.timestamp_s)
            rate.append(r * 1e3 if r is not None else math.nan)
            pressure.append(p * 1e3 if p is not None else math.nan)
            ok.append(status in valid)
    return Estimates(np.asarray(t), np.asarray(rate), np.asarray(pressure), np.asarray(ok, dtype=bool))


def truth_of(result: SimResult) -> Truth:
    """rtrate.analysis.evaluate's truth table of a simulation."""
    tr = result.truth
    return Truth(tr.t_s, tr.dpb_dt_pa_s, tr.dpi_dt_pa_s, tr.p_b_pa, tr.theta_i_k,
                 np.asarray(result.switch_times_s))


def run_scenario(label: str, name: str, overrides: tuple[str, ...], seed: int, base: Config,
                 estimators: tuple[str, ...] = ESTIMATORS) -> dict[str, object]:
    """Simulate one scenario and evaluate every estimator on it."""
    result = simulate(load_scenario(name, overrides), seed)
    truth = truth_of(result)
    rows: dict[str, object] = {}
    series: dict[str, Estimates] = {}
    for est in estimators:
        e: Estimator | None
        if est == "finite-diff":
            cfg, e = scenario_config(base, result, "isothermal"), FiniteDifference()
        elif est == "isothermal":
            cfg, e = scenario_config(base, result, "isothermal", rate_output="dpi_dt"), None
        elif est == "reference":
            cfg = scenario_config(base, result, "kalman")
            e = TrueTemperatureReference(cfg, result)
        elif est == "kalman":
            cfg, e = scenario_config(base, result, "kalman"), None
        else:
            if not result.scenario.sensors.ti.enabled:
                continue
            cfg, e = scenario_config(base, result, "kalman", theta_sensor=True), None
        estimates = published(cfg, result, e)
        acc = accuracy(estimates, truth)
        settled = accuracy(estimates, truth, mask_s=SETTLED_MASK_S)
        rows[est] = (acc, settled)
        series[est] = estimates
    return {"label": label, "result": result, "truth": truth, "rows": rows, "series": series}


def _fmt_row(label: str, est: str, acc: Accuracy, settled: Accuracy, ref_acc: Accuracy | None,
             iso_acc: Accuracy | None) -> tuple[str, list[str]]:
    cells = [label, est, f"{acc.rms_pct:.2f}", f"{acc.rms_masked_pct:.2f}", f"{acc.p99_pct:.2f}",
             f"{acc.p99_masked_pct:.2f}", f"{settled.rms_masked_pct:.2f}", f"{acc.availability * 100:.1f}"]
    misses: list[str] = []
    if est.startswith("kalman"):
        if ref_acc is not None:
            if acc.rms_masked_pct > 1.1 * ref_acc.rms_masked_pct:
                misses.append("RMS > 1.1×ref")
            if acc.p99_masked_pct > 1.1 * ref_acc.p99_masked_pct:
                misses.append("p99 > 1.1×ref")
        if iso_acc is not None and acc.rms_masked_pct * 2.5 > iso_acc.rms_masked_pct:
            misses.append(f"only {iso_acc.rms_masked_pct / acc.rms_masked_pct:.1f}× iso")
        bound_ok = ref_acc is None or (ref_acc.rms_masked_pct <= GOAL_RMS_PCT)
        if bound_ok and acc.rms_masked_pct > GOAL_RMS_PCT:
            misses.append("RMS > 1.5 %")
        if (ref_acc is None or ref_acc.p99_masked_pct <= GOAL_P99_PCT) and acc.p99_masked_pct > GOAL_P99_PCT:
            misses.append("p99 > 4 %")
        if acc.availability < GOAL_AVAIL:
            misses.append("avail < 99 %")
    cells.append("ok" if est.startswith("kalman") and not misses else "; ".join(misses))
    return est, cells


def markdown(results: list[dict[str, object]]) -> str:
    """The table: one row per scenario and estimator."""
    head = ["scenario", "estimator", "RMS %", "RMS masked %", "p99 %", "p99 masked %",
            "RMS settled %", "avail %", "goals (Kalman)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    legend = (
        "\nRMS and p99 of |RATE_DpDt − dp_b/dt| in % of the scenario's peak |dp_b/dt|; masked: "
        "without the 5 ms after each valve switching; settled: without 20 ms. Goals checked for "
        "the Kalman rows (masked figures): RMS and p99 ≤ 1.1 × reference, RMS ≥ 2.5× better "
        "than isothermal, RMS ≤ 1.5 % and p99 ≤ 4 % where the reference gets there, "
        "availability ≥ 99 %; a listed item is a goal not met."
    )
    for res in results:
        rows = res["rows"]
        assert isinstance(rows, dict)
        ref = rows.get("reference", (None,))[0]
        iso = rows.get("isothermal", (None,))[0]
        for est, (acc, settled) in rows.items():
            _, cells = _fmt_row(str(res["label"]), est, acc, settled, ref, iso)
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n" + legend


def plot(res: dict[str, object], path: Path) -> None:
    """Truth and estimates of one scenario, and the Kalman error."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    truth = res["truth"]
    series = res["series"]
    assert isinstance(truth, Truth) and isinstance(series, dict)
    t0 = truth.t_s[0]
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(11, 7), sharex=True)
    ax1.plot(truth.t_s - t0, truth.dpb_dt_pa_s / 1e3, "k", lw=1.2, label="true dp_b/dt")
    for est in ("isothermal", "reference", "kalman"):
        if est in series:
            e = series[est]
            ax1.plot(e.t_s - t0, e.rate_pa_s / 1e3, lw=0.7, label=est)
    ax1.set_ylabel("kPa/s")
    ax1.legend(loc="best", fontsize=8)
    ax1.set_title(f"{res['label']}: published RATE_DpDt against the simulator's truth")
    for est in ("isothermal", "reference", "kalman"):
        if est in series:
            e = series[est]
            err = e.rate_pa_s - np.interp(e.t_s, truth.t_s, truth.dpb_dt_pa_s)
            ax2.plot(e.t_s - t0, err / 1e3, lw=0.6, label=f"{est} error")
    ax2.set_ylim(-100, 100)
    ax2.set_ylabel("error, kPa/s")
    ax2.set_xlabel("t, s")
    ax2.legend(loc="best", fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", default=",".join(s[0] for s in SCENARIOS))
    parser.add_argument("--estimators", default=",".join(ESTIMATORS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--config", type=Path, default=BUNDLED_CONFIG_PATH)
    parser.add_argument("--out", type=Path, default=None, help="write accuracy.md and the plot here")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="extra scenario override for every scenario (rtrate simulate --set)")
    parser.add_argument("--kalman", action="append", default=[], metavar="KEY=VALUE",
                        help="override an estimator.kalman parameter (YAML value)")
    args = parser.parse_args(argv)
    base = load_config(args.config)
    if args.kalman:
        import yaml

        changes = {k: yaml.safe_load(v) for k, v in (kv.split("=", 1) for kv in args.kalman)}
        kalman = dataclasses.replace(base.estimator.kalman, **changes)
        base = dataclasses.replace(base, estimator=dataclasses.replace(base.estimator, kalman=kalman))
    wanted = args.scenarios.split(",")
    estimators = tuple(args.estimators.split(","))
    results = []
    for label, name, overrides in SCENARIOS:
        if label in wanted:
            extra = tuple(overrides) + tuple(args.set)
            results.append(run_scenario(label, name, extra, args.seed, base, estimators))
    table = markdown(results)
    print(table)
    def kalman_p99(res: dict[str, object]) -> float:
        rows = res["rows"]
        assert isinstance(rows, dict)
        return rows["kalman"][0].p99_masked_pct if "kalman" in rows else 0.0

    hardest = max(results, key=kalman_p99)
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "accuracy.md").write_text(table + "\n", encoding="utf-8")
        plot(hardest, args.out / f"accuracy_{hardest['label']}.png")
        print(f"\nplot of the hardest scenario ({hardest['label']}): {args.out}/accuracy_{hardest['label']}.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
