"""``rtrate simulate`` and ``rtrate study``: run a scenario or a parameter study.

Heavy modules (numpy, cantools, matplotlib) are imported only when a command runs, so
registering these subcommands keeps ``rtrate --help`` fast.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from rtrate.config.args import seed
from rtrate.errors import RtrateError, ScenarioError
from rtrate.sim.params import DEFAULT_T0_S

STUDY_CHOICES = ("volume", "channels", "radius", "length", "all")


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``simulate`` and ``study``; each imports the simulator only when run."""
    p = sub.add_parser("simulate", help="physics simulation: CAN log plus ground truth")
    add_arguments(p)
    p.set_defaults(func=run)
    p = sub.add_parser("study", help="parameter studies of V, n, r, L (paper Figs. 6 and 12)")
    add_study_arguments(p)
    p.set_defaults(func=run_study_cli)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``rtrate simulate`` options to ``parser``."""
    parser.add_argument("--scenario", default="paper", metavar="NAME|FILE.yaml",
                        help="bundled scenario name or a scenario YAML file (default: paper)")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="KEY.PATH=VALUE",
                        help="override one scenario key, e.g. --set container.hs_w_k=2.24 "
                             "(value parsed as YAML; repeatable)")
    parser.add_argument("--seed", type=seed, default=0, help="noise seed, 0 to 2**64 - 1 (default 0)")
    parser.add_argument("--output", type=Path, metavar="OUT.log",
                        help="candump -L log to write")
    parser.add_argument("--truth", type=Path, metavar="TRUTH.csv",
                        help="truth CSV to write (its sidecar TRUTH.meta.json goes next to it)")
    parser.add_argument("--t0", type=float, default=DEFAULT_T0_S, metavar="EPOCH_S",
                        help=f"log timestamp of simulation time 0 (default {DEFAULT_T0_S:.1f})")
    parser.add_argument("--channel", default="can0", help="interface name in the log")
    parser.add_argument("--dbc", type=Path, default=None,
                        help="DBC with the sensor messages (default: the project's)")
    parser.add_argument("--plot", type=Path, default=None, metavar="PLOT.png",
                        help="also draw an overview plot (needs matplotlib)")
    parser.add_argument("--list-scenarios", action="store_true",
                        help="list the bundled scenarios and exit")
    parser.add_argument("--dump-scenario", action="store_true",
                        help="print the resolved scenario (after --set) as YAML and exit")


def run(args: argparse.Namespace) -> int:
    """Run ``rtrate simulate``; 0 on success (errors raise RtrateError subclasses)."""
    from rtrate.sim.scenarios import list_scenarios, load_scenario

    if args.list_scenarios:
        for name, description in list_scenarios():
            print(f"{name:12s} {description}")
        return 0
    scenario = load_scenario(args.scenario, args.overrides)
    if args.dump_scenario:
        import yaml

        from rtrate.config.schema import to_plain

        sys.stdout.write(yaml.safe_dump(to_plain(scenario), sort_keys=False))
        return 0
    if args.output is None or args.truth is None:
        raise ScenarioError("rtrate simulate: --output OUT.log and --truth TRUTH.csv are "
                            "required (or use --list-scenarios / --dump-scenario)")
    if not 0.0 <= args.t0 < 1e11:
        raise ScenarioError(f"--t0: expected a timestamp from 0 to 1e11 s, got {args.t0!r}")
    if args.plot is not None:  # before the simulation, not after it
        from rtrate.analysis.plotting import check_figure_path

        check_figure_path(args.plot, "--plot")
    from rtrate.sim.output import meta_path_for, write_log, write_truth_csv, write_truth_meta
    from rtrate.sim.simulation import settled_mask, simulate

    result = simulate(scenario, args.seed, t0_s=args.t0, channel=args.channel,
                      dbc_path=args.dbc)
    frames = write_log(result, args.output)
    rows = write_truth_csv(result, args.truth)
    meta = meta_path_for(args.truth)
    write_truth_meta(result, meta)
    if args.plot is not None:
        from rtrate.sim.plots import plot_scenario

        plot_scenario(result, args.plot)
    rate = result.truth.dpb_dt_pa_s[settled_mask(result)]
    print(f"{scenario.name}: {scenario.duration_s:g} s simulated in {result.cpu_s:.2f} s CPU; "
          f"{frames} frames → {args.output}; {rows} truth rows → {args.truth} (+ {meta.name}); "
          f"dp_b/dt {rate.min() / 1e3:.0f} to {rate.max() / 1e3:.0f} kPa/s "
          f"(5 ms after switches masked)")
    return 0


def add_study_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``rtrate study`` options to ``parser``."""
    parser.add_argument("kind", choices=STUDY_CHOICES,
                        help="which parameter to vary (paper Figs. 6 and 12), or all")
    parser.add_argument("--out", type=Path, required=True, metavar="DIR",
                        help="directory for the PNG plots")


def run_study_cli(args: argparse.Namespace) -> int:
    """Run ``rtrate study``; prints the PNGs written."""
    from rtrate.sim.studies import run_study

    for path in run_study(args.kind, args.out):
        print(path)
    return 0


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry point (``python -m rtrate.sim.cli``); 2 on a reported error."""
    parser = argparse.ArgumentParser(prog="rtrate simulate", description=__doc__)
    add_arguments(parser)
    try:
        return run(parser.parse_args(argv))
    except RtrateError as err:
        print(f"rtrate simulate: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
