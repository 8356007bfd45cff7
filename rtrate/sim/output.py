"""Files of a simulation: the candump -L log, the truth CSV and its JSON sidecar.

The sidecar ``<truth>.meta.json`` (next to the CSV, ``truth.csv`` → ``truth.meta.json``)
holds the exact valve switching instants on the log's clock (a benchmark masks a few
milliseconds after each), the sensors' phases, the nominal device an estimator should
be configured with, and the whole resolved scenario. Every file is a pure function of
(scenario, seed, t0): same inputs, same bytes.
"""

from __future__ import annotations

import json
from pathlib import Path
from types import MappingProxyType
from typing import Any

from rtrate import __version__
from rtrate.config.schema import to_plain
from rtrate.errors import RtrateError
from rtrate.logs.files import CandumpWriter
from rtrate.sim.params import VALVE_STATES
from rtrate.sim.simulation import TRUTH_COLUMNS, SimResult, nominal_device

UNITS = MappingProxyType({
    "t_s": "s (log clock)", "p_b_pa": "Pa abs", "p_i_pa": "Pa abs", "p_d_pa": "Pa",
    "dpb_dt_pa_s": "Pa/s", "dpi_dt_pa_s": "Pa/s", "theta_i_k": "K", "theta_b_k": "K",
    "x_b_m": "m", "mass_flow_kg_s": "kg/s", "reynolds": "1",
    "valve_state": "0 hold, 1 apply, 2 exhaust",
})


def meta_path_for(truth_path: Path) -> Path:
    """The sidecar of a truth CSV: same directory and stem, suffix ``.meta.json``."""
    return truth_path.with_name(truth_path.stem + ".meta.json")


def write_log(result: SimResult, path: Path) -> int:
    """Write the frames as a candump -L log; returns the number of frames."""
    with CandumpWriter(path) as writer:
        for frame in result.frames:
            writer.write(frame)
        return writer.frames_written


def write_truth_csv(result: SimResult, path: Path) -> int:
    """Write the truth table (header + one row per output step); returns the row count."""
    truth = result.truth
    columns = [getattr(truth, name) for name, _ in TRUTH_COLUMNS]
    template = ",".join(fmt for _, fmt in TRUTH_COLUMNS) + "\n"
    try:
        with open(path, "w", encoding="ascii", newline="\n") as fh:
            fh.write(",".join(name for name, _ in TRUTH_COLUMNS) + "\n")
            fh.writelines(template % row for row in zip(*(column.tolist() for column in columns)))
    except OSError as err:
        raise RtrateError(f"{path}: cannot write truth CSV: {err.strerror}") from err
    return int(truth.t_s.size)


def truth_meta(result: SimResult) -> dict[str, Any]:
    """The sidecar's content."""
    s = result.scenario
    return {
        "rtrate_version": __version__,
        "scenario": s.name,
        "description": s.description,
        "seed": result.seed,
        "t0_s": result.t0_s,
        "clock": "t_s and switch times are log timestamps: t0_s + simulation time",
        "truth_step_s": s.integration.truth_step_s,
        "integration_step_s": s.integration.step_s,
        "columns": {name: UNITS[name] for name, _ in TRUTH_COLUMNS},
        "valve_states": list(VALVE_STATES),
        "valve_switches": [{"t_s": t, "state": state} for t, state in
                           zip(result.switch_times_s, result.switch_states)],
        "sensor_phase_s": {name: stream.phase_s for name, stream in result.streams.items()},
        "sensor_latency_s": {"pi": s.sensors.pi.latency_s, "pd": s.sensors.pd.latency_s,
                             "ti": s.sensors.ti.latency_s},
        "frames": len(result.frames),
        "nominal_device": nominal_device(s),
        "scenario_resolved": to_plain(s),
    }


def write_truth_meta(result: SimResult, path: Path) -> None:
    """Write the sidecar JSON (sorted keys, so the bytes are reproducible)."""
    try:
        path.write_text(json.dumps(truth_meta(result), indent=1, sort_keys=True) + "\n",
                        encoding="utf-8")
    except OSError as err:
        raise RtrateError(f"{path}: cannot write truth metadata: {err.strerror}") from err
