"""PNG plots of a simulation and of the parameter studies (matplotlib, imported lazily).

Figures are built with matplotlib's object API (``Figure`` + Agg canvas), never pyplot,
so no global backend or figure state is touched.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from rtrate.errors import RtrateError

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class Curve:
    """One variant of a study: label, time (s), dp_b/dt, dp_i/dt (Pa/s), p_d (Pa)."""

    label: str
    t_s: FloatArray
    dpb_dt_pa_s: FloatArray
    dpi_dt_pa_s: FloatArray
    p_d_pa: FloatArray


def _figure(rows: int, height_in: float) -> Any:
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as err:
        raise RtrateError("plots need matplotlib: pip install 'rtrate[plot]'") from err
    fig = Figure(figsize=(8.0, height_in), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, 1, sharex=True)
    return fig, axes


def _save(fig: Any, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        fig.savefig(path, metadata={"Software": None})
    except OSError as err:
        raise RtrateError(f"{path}: cannot write plot: {err.strerror}") from err
    return path


def _limits(ax: Any, series: Sequence[FloatArray], scale: float) -> None:
    """Y limits from the 0.2–99.8 percentiles, so a switching transient does not dominate."""
    data = np.concatenate([np.asarray(item, dtype=np.float64) for item in series]) / scale
    lo, hi = float(np.percentile(data, 0.2)), float(np.percentile(data, 99.8))
    lo, hi = min(lo, 0.0), max(hi, 0.0)
    span = max(hi - lo, 1e-9)
    ax.set_ylim(lo - 0.12 * span, hi + 0.12 * span)


def plot_scenario(result: Any, path: Path) -> Path:
    """Overview of one simulation (paper Fig. 14 style): pressures, rates, temperatures."""
    truth = result.truth
    t = truth.t_s - result.t0_s
    fig, (ax_p, ax_r, ax_d, ax_t) = _figure(4, 10.0)
    fig.suptitle(f"rtrate simulate: {result.scenario.name} (seed {result.seed})")
    ax_p.plot(t, truth.p_b_pa / 1e3, label="p_b chamber")
    ax_p.plot(t, truth.p_i_pa / 1e3, "--", label="p_i container")
    ax_p.set_ylabel("pressure, kPa abs")
    ax_r.plot(t, truth.dpb_dt_pa_s / 1e3, label="dp_b/dt (true rate)")
    ax_r.plot(t, truth.dpi_dt_pa_s / 1e3, "--", label="dp_i/dt (container)")
    _limits(ax_r, [truth.dpb_dt_pa_s, truth.dpi_dt_pa_s], 1e3)
    ax_r.set_ylabel("rate, kPa/s")
    ax_d.plot(t, truth.p_d_pa / 1e3, label="p_d = p_b - p_i")
    _limits(ax_d, [truth.p_d_pa], 1e3)
    ax_d.set_ylabel("p_d, kPa")
    ax_t.plot(t, truth.theta_i_k, label="θ_i container gas")
    ax_t.plot(t, truth.theta_b_k, "--", label="θ_b chamber gas")
    if "ti" in result.streams:
        ti = result.streams["ti"]
        ax_t.plot(ti.timestamp_s, ti.value, ".", markersize=3, label="TI sensor")
    ax_t.set_ylabel("temperature, K")
    ax_t.set_xlabel("time, s")
    for t_switch, state in zip(result.switch_times_s, result.switch_states):
        for ax in (ax_p, ax_r, ax_d, ax_t):
            ax.axvline(t_switch - result.t0_s, color="0.7", linewidth=0.6, zorder=0)
        ax_p.annotate(state, (t_switch - result.t0_s, 1.0), xycoords=("data", "axes fraction"),
                      fontsize=7, rotation=90, va="top", ha="right", color="0.4")
    for ax in (ax_p, ax_r, ax_d, ax_t):
        ax.grid(True, linewidth=0.3)
        ax.legend(loc="best", fontsize=8)
    return _save(fig, path)


def plot_study(title: str, curves: Sequence[Curve], path: Path) -> Path:
    """A parameter study (paper Figs. 6, 12): rates, lag error and differential pressure.

    Each variant's own dp_b/dt is drawn wide and pale under its dp_i/dt: a larger container
    draws more air from the chamber and so slows the chamber itself a little.
    """
    fig, (ax_r, ax_e, ax_d) = _figure(3, 9.0)
    fig.suptitle(title)
    colours = [f"C{index}" for index in range(len(curves))]
    for colour, curve in zip(colours, curves):
        ax_r.plot(curve.t_s, curve.dpb_dt_pa_s / 1e3, color=colour, linewidth=2.0, alpha=0.35)
        ax_r.plot(curve.t_s, curve.dpi_dt_pa_s / 1e3, color=colour, linewidth=1.0,
                  label=f"dp_i/dt, {curve.label}")
        ax_e.plot(curve.t_s, (curve.dpi_dt_pa_s - curve.dpb_dt_pa_s) / 1e3, color=colour,
                  linewidth=1.0, label=curve.label)
        ax_d.plot(curve.t_s, curve.p_d_pa / 1e3, color=colour, linewidth=1.0,
                  label=curve.label)
    ax_r.plot([], [], color="0.5", linewidth=2.0, alpha=0.35,
              label="dp_b/dt calculation (wide, pale; each variant's own)")
    _limits(ax_r, [c.dpi_dt_pa_s for c in curves] + [c.dpb_dt_pa_s for c in curves], 1e3)
    _limits(ax_e, [c.dpi_dt_pa_s - c.dpb_dt_pa_s for c in curves], 1e3)
    _limits(ax_d, [c.p_d_pa for c in curves], 1e3)
    ax_r.set_ylabel("rate, kPa/s")
    ax_e.set_ylabel("dp_i/dt - dp_b/dt, kPa/s")
    ax_d.set_ylabel("p_d, kPa")
    ax_d.set_xlabel("time after valve opening, s")
    for ax in (ax_r, ax_e, ax_d):
        ax.grid(True, linewidth=0.3)
        ax.legend(loc="best", fontsize=7)
    return _save(fig, path)
