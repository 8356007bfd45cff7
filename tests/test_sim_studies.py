"""Parameter studies reproduce the paper's trends (Figs. 6 and 12)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rtrate.errors import ScenarioError
from rtrate.sim.plots import Curve
from rtrate.sim.studies import STUDIES, run_study, study_curves


def _lag_error_kpa_s(curve: Curve) -> float:
    """RMS of dp_i/dt − dp_b/dt after the start-up transient, kPa/s."""
    keep = curve.t_s > 0.02
    return float(np.sqrt(np.mean((curve.dpi_dt_pa_s[keep] - curve.dpb_dt_pa_s[keep]) ** 2))) / 1e3


@pytest.mark.parametrize("kind", sorted(STUDIES))
def test_faster_device_tracks_better_with_less_differential_pressure(kind: str) -> None:
    curves = study_curves(kind, duration_s=0.25)
    # the variants are ordered from the slowest device (largest T) to the fastest
    errors = [_lag_error_kpa_s(c) for c in curves]
    p_d_peak = [float(c.p_d_pa[c.t_s > 0.02].max()) for c in curves]
    assert errors == sorted(errors, reverse=True), errors
    assert p_d_peak == sorted(p_d_peak, reverse=True), p_d_peak
    assert all("T_max" in c.label for c in curves)


def test_run_study_writes_png(tmp_path: Path) -> None:
    (path,) = run_study("channels", tmp_path, duration_s=0.1)
    assert path == tmp_path / "study_channels.png"
    assert path.read_bytes()[:4] == b"\x89PNG"


def test_unknown_study() -> None:
    with pytest.raises(ScenarioError, match="study: expected one of volume"):
        run_study("mass", Path("."))
