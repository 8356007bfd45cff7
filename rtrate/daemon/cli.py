"""``rtrate run`` and ``rtrate demo``: arguments, config loading, log level, exit status.

Exit status of ``rtrate run`` (through ``rtrate.cli.main``): 0 after an orderly stop
(SIGTERM, SIGINT); 78 for a ConfigError or DbcError at start (the key path in the message);
1 for a bus that cannot be opened or a fault reopening cannot cure (systemd restarts it).
"""

from __future__ import annotations

import argparse
import gc
import sys
from dataclasses import replace
from pathlib import Path

from rtrate.config.args import seed
from rtrate.config.model import (
    BUNDLED_CONFIG_PATH,
    DEFAULT_CONFIG_PATH,
    ESTIMATORS,
    LOG_LEVELS,
    Config,
    check_channel,
    load_config,
)
from rtrate.journal import setup_logging


def _configure_logging(level: str) -> None:
    """The config's log level (rtrate.cli.main set up the handler and, under systemd, the
    journal priorities; setup_logging only changes the levels when called again)."""
    setup_logging(level)


def _freeze_heap() -> None:
    """Move everything alive into the permanent generation: full collections take µs, not ms."""
    gc.unfreeze()
    gc.collect()
    gc.freeze()


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``run`` and ``demo``."""
    p = sub.add_parser("run", help="the live daemon: SocketCAN in, BRAKE_RATE and RTRATE_DIAG out")
    add_run_arguments(p)
    p.set_defaults(func=run_command)
    p = sub.add_parser("demo", help="the live daemon on a virtual bus fed by the simulator")
    add_demo_arguments(p)
    p.set_defaults(func=demo_command)


def add_run_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``rtrate run``."""
    p.add_argument("--config", metavar="FILE", default=str(DEFAULT_CONFIG_PATH),
                   help=f"YAML configuration (default {DEFAULT_CONFIG_PATH})")
    p.add_argument("--channel", metavar="NAME", help="CAN interface, overrides can.channel")
    p.add_argument("--log-level", choices=LOG_LEVELS, default=argparse.SUPPRESS,
                   help="overrides log_level of the config")


def _loader(path: Path, channel: str | None) -> Config:
    config = load_config(path)
    if channel is None:
        return config
    checked = check_channel(channel, config.can.interface, "--channel")
    return replace(config, can=replace(config.can, channel=checked))


def run_command(args: argparse.Namespace) -> int:
    """``rtrate run``: the daemon, until SIGTERM or SIGINT."""
    from rtrate.daemon.sdnotify import SdNotifier
    from rtrate.daemon.service import Service
    from rtrate.daemon.signals import Control, installed

    path = Path(args.config)
    channel: str | None = args.channel
    flag_level: str | None = getattr(args, "log_level", None)
    config = _loader(path, channel)
    _configure_logging(flag_level or config.log_level)

    def reload_config() -> Config:
        return _loader(path, channel)

    def apply(new: Config) -> None:
        _configure_logging(flag_level or new.log_level)
        _freeze_heap()

    control = Control()
    with SdNotifier() as notifier, installed(control):
        service = Service(config, load_config=reload_config, notifier=notifier, control=control,
                          on_config=apply, background_reload=True)
        _freeze_heap()  # the DBC, numpy and cantools objects: ~5 ms per full collection
        return service.run()


def _speed(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not 0.01 <= value <= 100.0:
        raise argparse.ArgumentTypeError(f"expected 0.01 to 100, got {text}")
    return value


def add_demo_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``rtrate demo``."""
    p.add_argument("--scenario", default="paper", metavar="NAME|FILE.yaml",
                   help="simulator scenario (default: paper)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario key, e.g. --set duration_s=0.5 (repeatable)")
    p.add_argument("--seed", type=seed, default=0, help="noise seed, 0 to 2**64 - 1 (default 0)")
    p.add_argument("--config", metavar="FILE", default=None,
                   help="rtrate configuration (default: the bundled one; the bus is replaced "
                        "by a private virtual bus)")
    p.add_argument("--out", metavar="DIR", default="out/demo", help="output directory (out/demo)")
    p.add_argument("--speed", type=_speed, default=1.0,
                   help="pace of the sensor ECU: 1.0 = real time, 0.5 = half speed (default 1.0)")
    p.add_argument("--no-plot", action="store_true", help="skip the PNG plot")
    p.add_argument("--estimator", choices=ESTIMATORS, default=None,
                   help="override estimator.kind of the configuration")


def demo_command(args: argparse.Namespace) -> int:
    """``rtrate demo``: the live daemon on a virtual bus fed by the simulator."""
    from rtrate.daemon.demo import DemoOptions, run_demo

    options = DemoOptions(
        scenario=args.scenario, overrides=tuple(args.overrides), seed=args.seed,
        config_path=Path(args.config) if args.config else BUNDLED_CONFIG_PATH,
        out_dir=Path(args.out), speed=args.speed, plot=not args.no_plot,
        estimator=args.estimator,
    )
    return run_demo(options, sys.stdout)
