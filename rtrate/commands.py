"""Registration of the subcommands that live in their own modules.

Each registrar adds one subparser whose ``func`` imports its module only when run, so
``rtrate --help`` stays fast and optional extras (matplotlib) load only when needed.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path

Registrar = Callable[["argparse._SubParsersAction[argparse.ArgumentParser]"], None]


def _simulate(sub: argparse._SubParsersAction) -> None:
    from rtrate.sim import cli as sim_cli

    p = sub.add_parser("simulate", help="physics simulation: CAN log plus ground truth")
    sim_cli.add_arguments(p)
    p.set_defaults(func=sim_cli.run)


def _study(sub: argparse._SubParsersAction) -> None:
    from rtrate.sim import cli as sim_cli

    p = sub.add_parser("study", help="parameter studies of V, n, r, L (paper Figs. 6 and 12)")
    sim_cli.add_study_arguments(p)
    p.set_defaults(func=sim_cli.run_study_cli)


def _plot(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("plot", help="plot a replay CSV against a simulator truth CSV (PNG)")
    p.add_argument("replay_csv", type=Path, metavar="REPLAY.csv")
    p.add_argument("truth_csv", type=Path, metavar="TRUTH.csv")
    p.add_argument("--output", "-o", type=Path, required=True, metavar="OUT.png")
    p.add_argument("--title", default=None)
    p.set_defaults(func=_run_plot)


def _run_plot(args: argparse.Namespace) -> int:
    from rtrate.plotting import plot_comparison

    print(plot_comparison(args.replay_csv, args.truth_csv, args.output, args.title))
    return 0


def _evaluate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("evaluate", help="accuracy of a replay CSV against a simulator truth CSV")
    p.add_argument("replay_csv", type=Path, metavar="REPLAY.csv")
    p.add_argument("truth_csv", type=Path, metavar="TRUTH.csv")
    p.add_argument("--mask-ms", type=float, default=5.0,
                   help="leave out this long after each valve switch in the masked figures")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_run_evaluate)


def _run_evaluate(args: argparse.Namespace) -> int:
    import json

    from rtrate.evaluate import accuracy, load_estimates, load_truth

    acc = accuracy(load_estimates(args.replay_csv), load_truth(args.truth_csv), args.mask_ms * 1e-3)
    print(json.dumps(acc.to_dict(), indent=2) if args.json else acc.format())
    return 0


def _run(sub: argparse._SubParsersAction) -> None:
    from rtrate.daemon import cli as daemon_cli

    p = sub.add_parser("run", help="the live daemon: SocketCAN in, BRAKE_RATE and RTRATE_DIAG out")
    daemon_cli.add_run_arguments(p)
    p.set_defaults(func=daemon_cli.run_command)


def _demo(sub: argparse._SubParsersAction) -> None:
    from rtrate.daemon import cli as daemon_cli

    p = sub.add_parser("demo", help="the live daemon on a virtual bus fed by the simulator")
    daemon_cli.add_demo_arguments(p)
    p.set_defaults(func=daemon_cli.demo_command)


def _calibrate(sub: argparse._SubParsersAction) -> None:
    from rtrate.calib import cli as calib_cli

    p = sub.add_parser("calibrate", help="fit K and h_i·S_i of the device to a recorded calibration run")
    calib_cli.add_calibrate_arguments(p)
    p.set_defaults(func=calib_cli.run_calibrate)


def _conductance(sub: argparse._SubParsersAction) -> None:
    from rtrate.calib import cli as calib_cli

    p = sub.add_parser("conductance", help="sonic conductance C (and b) of a valve from an isothermal vent (eq. 27)")
    calib_cli.add_conductance_arguments(p)
    p.set_defaults(func=calib_cli.run_conductance)


def _thermal(sub: argparse._SubParsersAction) -> None:
    from rtrate.calib import cli as calib_cli

    p = sub.add_parser("thermal", help="gas temperature at valve closures (eq. 26) and h_i·S_i")
    calib_cli.add_thermal_arguments(p)
    p.set_defaults(func=calib_cli.run_thermal)


REGISTRARS: list[Registrar] = [_simulate, _study, _plot, _evaluate, _run, _demo,
                              _calibrate, _conductance, _thermal]
