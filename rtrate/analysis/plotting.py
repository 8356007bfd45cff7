"""`rtrate plot`: an estimate against the truth, in the manner of the paper's Figs. 19-20.

Panels: true dp_b/dt, rtrate's published rate and a finite difference of the measured
brake pressure (p_i + p_d); the error of rtrate's rate; the container temperature (truth
and the estimator's). matplotlib comes with the ``plot`` extra and is imported lazily.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import numpy as np

from rtrate.analysis.evaluate import PUBLISHED, Truth, accuracy, load_estimates, load_truth
from rtrate.errors import RtrateError, UsageError

INSTALL_HINT = "matplotlib is not installed; install the plot extra: pip install 'rtrate[plot]'"


def require_matplotlib() -> Any:
    """The pyplot module with a file-only backend, or RtrateError with the install hint."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as err:
        raise RtrateError(INSTALL_HINT) from err
    return plt


def check_figure_path(path: Path, option: str) -> None:
    """Refuse, before any work, an image path that cannot be written.

    The suffix must be a format matplotlib writes (UsageError, exit 2) and the directory
    must exist (RtrateError, exit 1, as replay's and simulate's outputs): plots never create
    directories.
    """
    try:
        from matplotlib.backend_bases import FigureCanvasBase
    except ImportError as err:
        raise RtrateError(INSTALL_HINT) from err
    formats = FigureCanvasBase.get_supported_filetypes()
    suffix = path.suffix.lower().removeprefix(".")
    if suffix not in formats:
        got = f"format {suffix!r}" if suffix else "no suffix"
        raise UsageError(f"{option} {path}: {got}; expected an image file name ending in one "
                         f"of {', '.join('.' + f for f in sorted(formats))}")
    if not path.parent.is_dir():
        raise RtrateError(f"{option} {path}: cannot write: directory {path.parent} does not "
                          "exist (create it first; plots do not create directories)")


def _replay_columns(replay_csv: Path) -> dict[str, np.ndarray]:
    cols: dict[str, list[float]] = {"t": [], "p_b": [], "rate": [], "temp": []}
    with replay_csv.open(newline="") as fh:
        for row in csv.DictReader(fh):
            if not row["p_d_kpa"]:
                continue
            published = row["status"] in PUBLISHED
            cols["t"].append(float(row["t_s"]))
            cols["p_b"].append(float(row["p_i_kpa"]) + float(row["p_d_kpa"]))
            cols["rate"].append(float(row["dpdt_kpa_s"]) if published and row["dpdt_kpa_s"] else np.nan)
            cols["temp"].append(float(row["temperature_c"]) if row["temperature_c"] else np.nan)
    return {k: np.asarray(v) for k, v in cols.items()}


def finite_difference_kpa_s(t_s: np.ndarray, p_kpa: np.ndarray) -> np.ndarray:
    """Backward difference of a sampled pressure, kPa/s (what differentiating a sensor gives)."""
    rate = np.full(t_s.shape, np.nan)
    dt = np.diff(t_s)
    good = dt > 0
    rate[1:][good] = np.diff(p_kpa)[good] / dt[good]
    return rate


def save_figure(plt: Any, fig: Any, path: Path) -> Path:
    """Lay out, write and close ``fig``; RtrateError naming ``path`` if it cannot be written."""
    fig.tight_layout()
    try:
        fig.savefig(path, dpi=110)
    except OSError as err:
        raise RtrateError(f"{path}: cannot write the plot: {err.strerror or err}") from err
    finally:
        plt.close(fig)
    return path


def plot_comparison(replay_csv: Path, truth_csv: Path, out_png: Path, title: str | None = None) -> Path:
    """Write the comparison figure; returns its path."""
    plt = require_matplotlib()
    check_figure_path(out_png, "--output")
    truth: Truth = load_truth(truth_csv)
    estimates = load_estimates(replay_csv)  # checks the file line by line, names what is wrong
    try:
        rep = _replay_columns(replay_csv)
    except (OSError, KeyError, ValueError) as err:
        raise RtrateError(f"{replay_csv}: cannot read replay CSV: {err}") from err
    if rep["t"].size == 0:
        raise RtrateError(f"{replay_csv}: no estimate rows to plot")
    acc = accuracy(estimates, truth)
    t0 = truth.t_s[0]
    tt = truth.t_s - t0
    te = rep["t"] - t0
    fd = finite_difference_kpa_s(rep["t"], rep["p_b"])
    rate_err = rep["rate"] - np.interp(rep["t"], truth.t_s, truth.dpb_dt_pa_s) / 1e3

    fig, axes = plt.subplots(3, 1, figsize=(9.0, 8.5), sharex=True,
                             gridspec_kw={"height_ratios": [3, 1.4, 1.4]})
    ax = axes[0]
    ax.plot(te, fd, color="0.75", lw=0.6, label="finite difference of p_i + p_d")
    ax.plot(tt, truth.dpb_dt_pa_s / 1e3, color="k", lw=1.2, label="true dp_b/dt")
    ax.plot(te, rep["rate"], color="tab:red", lw=1.0, label="rtrate RATE_DpDt")
    span = np.nanmax(np.abs(truth.dpb_dt_pa_s[np.abs(truth.dpb_dt_pa_s) < 3 * acc.peak_rate_kpa_s * 1e3])) / 1e3
    ax.set_ylim(-1.3 * span, 1.3 * span)
    ax.set_ylabel("rate / kPa/s")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(title or f"{replay_csv.name} vs {truth_csv.name}: RMS {acc.rms_pct:.2f} % "
                 f"({acc.rms_masked_pct:.2f} % masked), p99 {acc.p99_pct:.2f} % of peak")
    ax.grid(alpha=0.3)
    ax = axes[1]
    ax.plot(te, rate_err, color="tab:red", lw=0.8)
    lim = max(0.1 * acc.peak_rate_kpa_s, float(np.nanpercentile(np.abs(rate_err), 99.5)) * 1.2)
    ax.set_ylim(-lim, lim)
    ax.set_ylabel("error / kPa/s")
    ax.grid(alpha=0.3)
    ax = axes[2]
    ax.plot(tt, truth.theta_i_k - 273.15, color="k", lw=1.0, label="true container θ_i")
    ax.plot(te, rep["temp"], color="tab:blue", lw=0.8, label="estimator's θ")
    ax.set_ylabel("θ / °C")
    ax.set_xlabel("time / s")
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(alpha=0.3)
    return save_figure(plt, fig, out_png)
