"""Parameter studies reproducing the trends of the paper's Figures 6 and 12.

Each study runs one application (0.6 MPa gauge supply, C = 2.2 dm³/(s·bar)) with the
paper's first device (V = 4.0e-5 m³, n = 30, r = 0.3 mm, L = 100 mm) and an ideal
isothermal container (the paper's Figs. 5, 6 and 12 ignore its temperature), varies one
parameter, and plots the measured rate dp_i/dt against the true dp_b/dt. Expected
trends: a smaller V, more channels, a larger radius or a shorter tube all shorten the lag
T = 1/(K p_i), K = π n r⁴/(8 μ L V), so dp_i/dt approaches dp_b/dt, but they also shrink
the differential pressure p_d that the sensor must resolve.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any

from rtrate.errors import ScenarioError
from rtrate.sim.integrate import integrate
from rtrate.sim.model import make_plant, viscosity_pa_s
from rtrate.sim.plots import Curve, plot_study
from rtrate.sim.scenarios import deep_merge, scenario_from_tree
from rtrate.sim.simulation import truth_from_trajectory

APPLY_AT_S = 0.01
STUDY_KINDS = ("volume", "channels", "radius", "length")
STUDY_DURATION_S = 0.6


def base_tree(duration_s: float) -> dict[str, Any]:
    """The studies' common scenario: the paper's first device, ideal isothermal container."""
    return {
        "name": "study",
        "duration_s": duration_s,
        "container": {"volume_m3": 4.0e-5, "isothermal": True},
        "tube": {"channels": 30, "radius_m": 3.0e-4, "length_m": 0.1},
        "valve": {"schedule": [[APPLY_AT_S, "apply"]]},
    }


@dataclass(frozen=True, slots=True)
class Study:
    """One study: the key it varies, the values, how to label them, the plot's title."""

    key: tuple[str, str]
    values: tuple[float, ...]
    label: str  # format of one value, after scaling by ``label_scale``
    title: str
    label_scale: float = 1.0


STUDIES = MappingProxyType({
    "volume": Study(("container", "volume_m3"), (1.6e-4, 8e-5, 4e-5, 2e-5),
                    "V = {:.1e} m³", "Container volume (paper Fig. 6): n = 30, r = 0.3 mm, "
                    "L = 100 mm"),
    "channels": Study(("tube", "channels"), (10, 30, 50, 100), "n = {}",
                      "Number of channels (paper Fig. 12a): V = 4e-5 m³, r = 0.3 mm, L = 100 mm"),
    "radius": Study(("tube", "radius_m"), (2e-4, 3e-4, 4e-4, 5e-4), "r = {:g} mm",
                    "Channel radius (paper Fig. 12b): V = 4e-5 m³, n = 30, L = 100 mm", 1e3),
    "length": Study(("tube", "length_m"), (0.2, 0.1, 0.05, 0.025), "L = {:g} mm",
                    "Channel length (paper Fig. 12c): V = 4e-5 m³, n = 30, r = 0.3 mm", 1e3),
})


def _variant_curve(study: Study, value: float, duration_s: float | None) -> Curve:
    section, key = study.key
    tree = deep_merge(base_tree(STUDY_DURATION_S if duration_s is None else duration_s),
                      {section: {key: value}})
    scenario = scenario_from_tree(tree)
    plant = make_plant(scenario)
    truth = truth_from_trajectory(integrate(plant, scenario), plant, scenario, 0.0)
    tube = scenario.tube
    mu = viscosity_pa_s(plant.theta_a, plant)
    # T_max = 1/(K p_a), K = π n r⁴/(8 μ L V)   (15)
    k = math.pi * tube.channels * tube.radius_m**4 / (8.0 * mu * tube.length_m * plant.volume)
    shown = value if study.label_scale == 1.0 else round(value * study.label_scale, 9)
    label = (f"{study.label.format(shown)}: T_max {1e3 / (k * plant.p_a):.1f} ms, "
             f"Re_max {truth.reynolds[truth.t_s > APPLY_AT_S + 0.005].max():.0f}")
    keep = truth.t_s >= APPLY_AT_S
    return Curve(label, truth.t_s[keep] - APPLY_AT_S, truth.dpb_dt_pa_s[keep],
                 truth.dpi_dt_pa_s[keep], truth.p_d_pa[keep])


def study_curves(kind: str, *, duration_s: float | None = None) -> list[Curve]:
    """The simulated variants of one study (no plotting)."""
    if kind not in STUDIES:
        raise ScenarioError(f"study: expected one of {', '.join(STUDY_KINDS)}, all; "
                            f"got {kind!r}")
    study = STUDIES[kind]
    return [_variant_curve(study, value, duration_s) for value in study.values]


def run_study(kind: str, out_dir: Path, *, duration_s: float | None = None) -> list[Path]:
    """Run study ``kind`` (volume, channels, radius, length or all); returns the PNGs."""
    kinds = STUDY_KINDS if kind == "all" else (kind,)
    curves = {name: study_curves(name, duration_s=duration_s) for name in kinds}
    return [plot_study(STUDIES[name].title, curves[name], Path(out_dir) / f"study_{name}.png")
            for name in kinds]
