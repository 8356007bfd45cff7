"""``rtrate calibrate``, ``rtrate conductance`` and ``rtrate thermal``: options and runners.

Only argparse is imported at registration; numpy, the fits and matplotlib load when a
command runs. Errors are :class:`~rtrate.errors.CalibrationError` (exit 1 with the
message, via ``rtrate.cli.main``); ``--json`` prints one JSON document on stdout.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from rtrate.config.args import config_from_args

DEFAULT_PLOT = "-"  # sentinel of a bare --plot: a PNG next to the log


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``calibrate``, ``conductance`` and ``thermal``; numpy loads only when run."""
    p = sub.add_parser("calibrate", help="fit K and h_i·S_i of the device to a recorded "
                       "calibration run")
    add_calibrate_arguments(p)
    p.set_defaults(func=run_calibrate)
    p = sub.add_parser("conductance", help="sonic conductance C (and b) of a valve from an "
                       "isothermal vent (eq. 27)")
    add_conductance_arguments(p)
    p.set_defaults(func=run_conductance)
    p = sub.add_parser("thermal", help="gas temperature at valve closures (eq. 26) and h_i·S_i")
    add_thermal_arguments(p)
    p.set_defaults(func=run_thermal)


def _common(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("log", type=Path, metavar="LOG",
                   help="candump -L log, or .asc/.blf/.trc/.csv/.mf4 (as replay reads)")
    p.add_argument("--config", type=Path, metavar="FILE",
                   help="YAML configuration (default: the bundled rtrate.yaml)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--plot", nargs="?", const=DEFAULT_PLOT, default=None, metavar="OUT.png",
                   help=f"draw the {what} (needs the plot extra); without a name: LOG.{what}.png")


def add_calibrate_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``rtrate calibrate``."""
    _common(p, "calibration")
    p.add_argument("--reference", type=Path, metavar="LOG_OR_CSV",
                   help="chamber-side reference pressure: a CSV with t_s (log clock) and p_b_pa "
                        "(or p_b_kpa), or a CAN log with --reference-signal")
    p.add_argument("--reference-signal", metavar="MESSAGE.SIGNAL",
                   help="the reference pressure's DBC message and signal in a CAN log")
    p.add_argument("--reference-dbc", type=Path, metavar="FILE",
                   help="DBC of the reference message (default: the config's can.dbc)")
    p.add_argument("--method", choices=("dynamic", "fill"), default="dynamic",
                   help="dynamic: fit K and h_i·S_i to the rate; fill: K from the mass balance "
                        "of a fill between two rests, then h_i·S_i (default dynamic)")
    p.add_argument("--inflow", choices=("auto", "include", "exclude"), default="auto",
                   help="use windows with flow into the container (auto: not with the ε-NTU "
                        "tube model in the dynamic method)")
    p.add_argument("--window", type=int, default=11, metavar="N",
                   help="samples of the centred window the rates are averaged over (odd, default 11)")
    p.add_argument("--tube-gas", choices=("ntu", "ambient"), default=None,
                   help="gas temperature in the capillaries (default: estimator.kalman's)")
    p.add_argument("--paper-flow", action="store_true",
                   help="the paper's G = p_i p_d/r_s instead of the compressible p_b² − p_i² law")
    p.add_argument("--no-heat-transfer", action="store_true",
                   help="hold h_i·S_i at the configured value, fit K only")
    p.add_argument("--max-condition", type=float, default=1e3,
                   help="refuse a 2-parameter fit above this condition number (default 1e3)")
    p.add_argument("--max-k-error", type=float, default=0.02, metavar="REL",
                   help="refuse K above this relative standard error (default 0.02)")
    p.add_argument("--max-hs-error", type=float, default=0.25, metavar="REL",
                   help="hold h_i·S_i when its relative standard error exceeds this (default 0.25)")
    p.add_argument("--write", type=Path, metavar="NEW.yaml",
                   help="write a copy of --config with the fitted values (comments kept)")


def add_conductance_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``rtrate conductance``."""
    _common(p, "conductance")
    p.add_argument("--volume-m3", type=float, default=None,
                   help="container volume under test (default device.container_volume_m3)")
    p.add_argument("--temperature-k", type=float, default=None,
                   help="gas temperature of the isothermal vent (default ambient.temperature_k)")
    p.add_argument("--b", type=float, default=None, dest="critical_ratio",
                   help="the valve's critical pressure ratio if known (default: fitted from the "
                        "vent, else the conservative 0.2)")


def add_thermal_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``rtrate thermal``."""
    _common(p, "thermal")
    p.add_argument("--volume-m3", type=float, default=None,
                   help="container volume (default device.container_volume_m3)")


def _plot_path(args: argparse.Namespace, what: str) -> Path | None:
    if args.plot is None:
        return None
    if args.plot == DEFAULT_PLOT:
        return args.log.with_name(f"{args.log.name}.{what}.png")
    return Path(args.plot)


def _emit(args: argparse.Namespace, data: dict[str, Any], text: str) -> None:
    print(json.dumps(data, indent=2, sort_keys=True, ensure_ascii=False) if args.json else text)


def run_calibrate(args: argparse.Namespace) -> int:
    """``rtrate calibrate``."""
    from rtrate.calib.calibrate import calibrate
    from rtrate.calib.fit import FitOptions
    from rtrate.calib.logdata import read_reference
    from rtrate.errors import CalibrationError

    config = config_from_args(args)
    if args.window < 3 or args.window % 2 == 0:
        raise CalibrationError(f"--window: expected an odd number of samples ≥ 3, got {args.window}")
    options = FitOptions(
        method=args.method, inflow=args.inflow, window=args.window,
        fit_heat_transfer=not args.no_heat_transfer,
        compressible=False if args.paper_flow else None,
        ntu=None if args.tube_gas is None else args.tube_gas == "ntu",
        max_condition=args.max_condition, max_k_rel_stderr=args.max_k_error,
        max_hs_rel_stderr=args.max_hs_error)
    reference = None
    if args.reference is not None:
        message = signal = None
        if args.reference_signal:
            message, dot, signal = args.reference_signal.partition(".")
            if not dot or not message or not signal:
                raise CalibrationError(f"--reference-signal: expected MESSAGE.SIGNAL, got "
                                       f"{args.reference_signal!r}")
        reference = read_reference(args.reference, config, message=message, signal=signal,
                                   dbc=args.reference_dbc)
    elif args.reference_signal:
        raise CalibrationError("--reference-signal needs --reference LOG (the log that carries it)")
    result = calibrate(args.log, config, options, reference,
                       str(args.reference) if args.reference else None)
    data = result.to_dict()
    text = result.format()
    if args.write is not None:
        written = _write(args, config, result)
        data["written"] = written
        text += "\n" + "\n".join(f"  {line}" for line in written)
    plot = _plot_path(args, "calibration")
    if plot is not None:
        from rtrate.calib.plots import plot_calibration

        data["plot"] = str(plot_calibration(result, plot))
        text += f"\n  plot {data['plot']}"
    _emit(args, data, text)
    return 0


def _write(args: argparse.Namespace, config: Any, result: Any) -> list[str]:
    """Write the calibrated config; lines describing what was written."""
    from rtrate.calib.configwrite import Edit, write_config
    from rtrate.errors import CalibrationError

    if config.source is None:
        raise CalibrationError("--write needs the config's text: give --config FILE")
    try:
        text = Path(config.source).read_text(encoding="utf-8")
    except OSError as err:
        raise CalibrationError(f"{config.source}: cannot read: {err.strerror or err}") from err
    k = result.k
    origin = f"{Path(result.source).name}, {result.method} method"
    edits = [Edit("tube_radius_m", result.effective_radius_m.value,
                  f"effective radius for K = {k.value:.6g} ± {k.rel:.2%} 1/(Pa·s) ({origin}; "
                  f"was {result.configured_radius_m:g})")]
    if result.heat_transfer_fitted:
        h = result.heat_transfer
        edits.append(Edit("heat_transfer_w_k", h.value,
                          f"h_i·S_i = {h.value:.4g} ± {h.rel:.1%} W/K ({origin}; was "
                          f"{result.heat_transfer_configured:g})"))
    report = write_config(config, text, args.write, edits, k_expected=k.value,
                          heat_transfer_expected=result.heat_transfer.value)
    lines = [f"wrote {report.path}: device.{e.key} = {e.value:.7g}" for e in report.edits]
    lines += [f"warning: {w}" for w in report.warnings]
    return lines


def run_conductance(args: argparse.Namespace) -> int:
    """``rtrate conductance``."""
    from rtrate.calib.conductance import measure_conductance

    result = measure_conductance(args.log, config_from_args(args), volume_m3=args.volume_m3,
                                 theta_k=args.temperature_k, b_given=args.critical_ratio)
    data, text = result.to_dict(), result.format()
    plot = _plot_path(args, "conductance")
    if plot is not None:
        from rtrate.calib.plots import plot_conductance

        data["plot"] = str(plot_conductance(result, plot))
        text += f"\n  plot {data['plot']}"
    _emit(args, data, text)
    return 0


def run_thermal(args: argparse.Namespace) -> int:
    """``rtrate thermal``."""
    from rtrate.calib.thermal import measure_thermal

    result = measure_thermal(args.log, config_from_args(args), volume_m3=args.volume_m3)
    data, text = result.to_dict(), result.format()
    plot = _plot_path(args, "thermal")
    if plot is not None:
        from rtrate.calib.plots import plot_thermal

        data["plot"] = str(plot_thermal(result, plot))
        text += f"\n  plot {data['plot']}"
    _emit(args, data, text)
    return 0
