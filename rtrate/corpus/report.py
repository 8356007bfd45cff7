"""`rtrate corpus report RUN_DIR`: the fleet summary of one run, and its plot.

Fleet figures count each log content once: a duplicate (same sha256 as an earlier path)
is counted among the logs but left out of the frames, hours and distributions. The plot
(``--plot``, matplotlib from the ``plot`` extra) shows the availability and peak |rate|
distributions over the logs.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rtrate.corpus.run import read_manifest
from rtrate.corpus.table import read_table
from rtrate.errors import RtrateError

_SHOWN_FAILURES = 10
_PERCENTILES = (0, 5, 50, 95, 100)


@dataclass(slots=True)
class FleetSummary:
    """What a run found over the fleet."""

    run_dir: str
    rtrate_version: str | None
    config_hash: str | None
    estimator: str | None
    logs: int
    ok: int
    failed: int
    duplicates: int
    hours_covered: float
    sensor_frames: int
    input_bytes: int
    outputs_by_status: dict[str, int]
    rejections: dict[str, int]
    availability_pct: dict[str, float]  # percentile → value over the ok logs
    peak_rate_kpa_s: dict[str, float]
    logs_with_flag: dict[str, int]
    filter_resets: int
    logs_with_resets: int
    failures: list[tuple[str, str]] = field(default_factory=list)
    accuracy: dict[str, float] = field(default_factory=dict)  # over the logs with a truth

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return asdict(self)

    def format(self) -> str:
        """The human report."""
        lines = [
            (f"corpus report of {self.run_dir} (rtrate {self.rtrate_version}, config "
            f"{self.config_hash}, {self.estimator})"),
            (f"  logs               {self.logs}: {self.ok} ok, {self.failed} failed, "
            f"{self.duplicates} duplicates"),
            (f"  covered            {self.hours_covered:.2f} vehicle-hours, "
            f"{self.sensor_frames:,} sensor frames, {self.input_bytes / 1e6:,.1f} MB of logs"),
            "  availability %     " + _percentiles(self.availability_pct),
            "  peak |rate| kPa/s  " + _percentiles(self.peak_rate_kpa_s),
            "  BRAKE_RATE         " + ", ".join(f"{k} {v:,}" for k, v in
                                               self.outputs_by_status.items() if v),
            "  rejections         " + (", ".join(f"{k} {v:,}" for k, v in
                                                 sorted(self.rejections.items()) if v) or "none"),
            "  health flags seen  " + (", ".join(f"{k} in {v} logs" for k, v in
                                                 sorted(self.logs_with_flag.items())) or "none"),
            f"  filter resets      {self.filter_resets} in {self.logs_with_resets} logs",
        ]
        if self.accuracy:
            lines.append("  accuracy vs truth  " + ", ".join(
                f"{k} {v:.2f}" for k, v in self.accuracy.items()))
        if self.failures:
            lines.append("  failed logs")
            lines += [f"    {reason if reason.startswith(path) else f'{path}: {reason}'}"
                      for path, reason in self.failures]
            if self.failed > len(self.failures):
                lines.append(f"    ... and {self.failed - len(self.failures)} more (see the table)")
        return "\n".join(lines)


def _percentiles(values: dict[str, float]) -> str:
    if not values:
        return "no data"
    return "  ".join(f"{k} {v:.1f}" for k, v in values.items())


def fleet_summary(run_dir: Path) -> FleetSummary:
    """The fleet figures of a finished run."""
    rows = read_table(run_dir)
    manifest = read_manifest(run_dir)
    ok = [r for r in rows if r["status"] == "ok"]
    unique = [r for r in ok if r.get("duplicate_of") is None]
    outputs: Counter[str] = Counter()
    rejections: Counter[str] = Counter()
    flags: Counter[str] = Counter()
    for r in unique:
        for k, v in r.items():
            if k.startswith("out_") and v:
                outputs[k.removeprefix("out_")] += v
            elif k.startswith("rej_") and v:
                rejections[k.removeprefix("rej_")] += v
        for flag in filter(None, (r.get("health_flags") or "").split("|")):
            flags[flag] += 1
    availability = [100.0 * r["availability"] for r in unique if r.get("availability") is not None]
    peaks = [r["peak_abs_rate_kpa_s"] for r in unique if r.get("peak_abs_rate_kpa_s") is not None]
    failed = [r for r in rows if r["status"] != "ok"]
    with_truth = [r for r in unique if r.get("acc_rms_masked_pct") is not None]
    accuracy: dict[str, float] = {}
    if with_truth:
        accuracy = {
            "logs": float(len(with_truth)),
            "mean RMS masked %": float(np.mean([r["acc_rms_masked_pct"] for r in with_truth])),
            "worst RMS masked %": float(max(r["acc_rms_masked_pct"] for r in with_truth)),
            "worst p99 masked %": float(max(r["acc_p99_masked_pct"] for r in with_truth)),
        }
    return FleetSummary(
        run_dir=str(run_dir), rtrate_version=manifest.get("rtrate_version"),
        config_hash=manifest.get("config_hash"), estimator=manifest.get("estimator"),
        logs=len(rows), ok=len(ok), failed=len(failed),
        duplicates=sum(r.get("duplicate_of") is not None for r in rows),
        hours_covered=sum(r.get("duration_s") or 0.0 for r in unique) / 3600.0,
        sensor_frames=sum(r.get("sensor_frames") or 0 for r in unique),
        input_bytes=sum(r.get("input_size_bytes") or 0 for r in rows
                        if r.get("duplicate_of") is None),
        outputs_by_status=dict(outputs), rejections=dict(rejections),
        availability_pct=_distribution(availability), peak_rate_kpa_s=_distribution(peaks),
        logs_with_flag=dict(flags),
        filter_resets=sum(r.get("filter_resets") or 0 for r in unique),
        logs_with_resets=sum(1 for r in unique if r.get("filter_resets")),
        failures=[(r["input_path"], r["reason"]) for r in failed[:_SHOWN_FAILURES]],
        accuracy=accuracy,
    )


def _distribution(values: list[float]) -> dict[str, float]:
    if not values:
        return {}
    names = {0: "min", 50: "median", 100: "max"}
    figures = np.percentile(np.asarray(values, dtype=float), _PERCENTILES)
    out = {names.get(p, f"p{p}"): float(v) for p, v in zip(_PERCENTILES, figures, strict=True)}
    out["mean"] = float(np.mean(values))
    return out


def plot_fleet(run_dir: Path, output: Path) -> None:
    """Histograms of availability and peak |rate| over the run's ok logs (PNG)."""
    from rtrate.analysis.plotting import require_matplotlib, save_figure

    plt = require_matplotlib()
    rows = [r for r in read_table(run_dir) if r["status"] == "ok" and r.get("duplicate_of") is None]
    availability = [100.0 * r["availability"] for r in rows if r.get("availability") is not None]
    peaks = [r["peak_abs_rate_kpa_s"] for r in rows if r.get("peak_abs_rate_kpa_s") is not None]
    if not availability and not peaks:
        raise RtrateError(f"{run_dir}: no ok log with estimates: nothing to plot")
    fig, (ax_a, ax_p) = plt.subplots(1, 2, figsize=(11, 4))
    ax_a.hist(availability, bins=min(30, max(5, len(availability))), color="tab:blue")
    ax_a.set_xlabel("availability, % of measured PD samples published")
    ax_a.set_ylabel("logs")
    ax_p.hist(peaks, bins=min(30, max(5, len(peaks))), color="tab:orange")
    ax_p.set_xlabel("peak |RATE_DpDt|, kPa/s")
    ax_p.set_ylabel("logs")
    fig.suptitle(f"{run_dir.name}: {len(rows)} logs")
    save_figure(plt, fig, output)
