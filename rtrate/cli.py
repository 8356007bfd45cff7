"""The `rtrate` command line: design, replay, simulate, study, plot, run, calibration tools.

Exit status: 0 success; 1 runtime error (reported, no traceback); 2 usage error;
3 design outside limits (`rtrate design`); 4 malformed input with ``--strict``;
78 configuration error (EX_CONFIG, the key path in the message).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path

from rtrate import __version__
from rtrate.config import BUNDLED_CONFIG_PATH, ESTIMATORS, Config, load_config
from rtrate.errors import ConfigError, DbcError, LogFormatError, RtrateError

EXIT_OK = 0
EXIT_ERROR = 1
EXIT_USAGE = 2
EXIT_STRICT = 4
EXIT_CONFIG = 78

log = logging.getLogger("rtrate")


def _config_from(args: argparse.Namespace) -> Config:
    path = Path(args.config) if args.config else BUNDLED_CONFIG_PATH
    config = load_config(path)
    estimator = getattr(args, "estimator", None)
    if estimator:
        config = replace(config, estimator=replace(config.estimator, kind=estimator))
    return config


def _add_config(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--config", metavar="FILE",
        help=f"YAML configuration (default: the bundled {BUNDLED_CONFIG_PATH.name})",
    )


def cmd_design(args: argparse.Namespace) -> int:
    """`rtrate design`: print the device's design figures and the verdict."""
    from rtrate.design import EXIT_DESIGN_OUT_OF_LIMITS, design_report, format_report

    config = _config_from(args)
    max_rate = args.max_rate * 1e3 if args.max_rate is not None else None
    report = design_report(config, max_rate)
    if args.json:
        print(json.dumps(report.to_dict(), indent=2, sort_keys=True))
    else:
        print(format_report(report))
    return EXIT_OK if report.ok else EXIT_DESIGN_OUT_OF_LIMITS


def cmd_replay(args: argparse.Namespace) -> int:
    """`rtrate replay`: run the pipeline over a recorded log."""
    from rtrate.replay import progress_stream, replay

    config = _config_from(args)
    summary = replay(
        Path(args.input), config,
        output=Path(args.output) if args.output else None,
        csv_path=Path(args.csv) if args.csv else None,
        strict=args.strict,
        progress=None if args.quiet else progress_stream(),
        start_s=args.start,
    )
    if not args.quiet:
        print(summary.format())
    return EXIT_OK


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rtrate",
        description="Brake pressure change rate from a laminar tube and an isothermal container "
        "(Hu et al., Sensors 2022) over SocketCAN.",
    )
    parser.add_argument("--version", action="version", version=f"rtrate {__version__}")
    parser.add_argument("--log-level", choices=("debug", "info", "warning", "error"), default=None)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser("design", help="device design figures and limits (paper §2.2)")
    _add_config(p)
    p.add_argument("--max-rate", type=float, metavar="KPA_S", help="maximum rate to check, kPa/s")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=cmd_design)

    p = sub.add_parser("replay", help="run the pipeline over a recorded CAN log")
    p.add_argument("input", metavar="INPUT", help="candump -L log, or .asc/.blf/.trc/.csv/.mf4")
    _add_config(p)
    p.add_argument("--estimator", choices=ESTIMATORS, help="override estimator.kind")
    p.add_argument("--output", metavar="OUT.log", help="candump log of the frames rtrate sends")
    p.add_argument("--csv", metavar="OUT.csv", help="CSV of the estimates")
    p.add_argument("--strict", action="store_true", help="fail on the first malformed line")
    p.add_argument("--quiet", action="store_true", help="no summary, no progress bar")
    p.add_argument("--start", type=float, metavar="T_S",
                   help="start the output clock at T_S (the daemon logs its own; default: first frame)")
    p.set_defaults(func=cmd_replay)

    for register in _optional_commands():
        register(sub)
    return parser


def _optional_commands() -> list[Callable[[argparse._SubParsersAction], None]]:
    """Commands implemented in their own modules (simulator, daemon, tools)."""
    from rtrate import commands

    return commands.REGISTRARS


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `rtrate` console script."""
    parser = _build_parser()
    args = parser.parse_args(argv)
    level = args.log_level or "info"
    logging.basicConfig(
        level=getattr(logging, level.upper()), stream=sys.stderr,
        format="%(levelname)s %(name)s: %(message)s",
    )
    try:
        return int(args.func(args))
    except ConfigError as err:
        print(f"rtrate: config error: {err}", file=sys.stderr)
        return EXIT_CONFIG
    except DbcError as err:
        print(f"rtrate: DBC error: {err}", file=sys.stderr)
        return EXIT_CONFIG
    except LogFormatError as err:
        if err.line_number == 0:  # the file as a whole: missing, unreadable, unknown format
            print(f"rtrate: error: {err}", file=sys.stderr)
            return EXIT_ERROR
        print(f"rtrate: malformed input: {err}", file=sys.stderr)
        return EXIT_STRICT
    except RtrateError as err:
        print(f"rtrate: error: {err}", file=sys.stderr)
        return EXIT_ERROR
    except OSError as err:
        where = f" {err.filename}" if err.filename else ""
        print(f"rtrate: error:{where}: {err.strerror or err}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        return EXIT_OK


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
