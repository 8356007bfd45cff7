"""rtrate's physics simulator: brake chamber, valve, laminar tube, container, sensors, CAN.

Independent of the estimator code so that it can judge it. Library API::

    from rtrate.sim import simulate, load_scenario
    result = simulate(load_scenario("paper", ["container.hs_w_k=2.24"]), seed=1)
    result.truth.dpb_dt_pa_s, result.frames, result.switch_times_s

The names below load their modules on first use (numpy and cantools are not needed to
register the CLI). See docs/SIMULATOR.md for the model, its assumptions and sources.
"""

from __future__ import annotations

import importlib
from types import MappingProxyType
from typing import Any

_EXPORTS = MappingProxyType({
    "DEFAULT_T0_S": "rtrate.sim.params",
    "Scenario": "rtrate.sim.params",
    "bundled_names": "rtrate.sim.scenarios",
    "list_scenarios": "rtrate.sim.scenarios",
    "load_scenario": "rtrate.sim.scenarios",
    "SimResult": "rtrate.sim.simulation",
    "Truth": "rtrate.sim.simulation",
    "settled_mask": "rtrate.sim.simulation",
    "simulate": "rtrate.sim.simulation",
    "run_study": "rtrate.sim.studies",
})
__all__ = ["DEFAULT_T0_S", "Scenario", "SimResult", "Truth", "bundled_names", "list_scenarios",
           "load_scenario", "run_study", "settled_mask", "simulate"]


def __getattr__(name: str) -> Any:
    """Import an exported name's module on first access (PEP 562)."""
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'rtrate.sim' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)
