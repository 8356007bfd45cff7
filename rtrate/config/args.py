"""The ``--config`` and ``--estimator`` options the offline commands share."""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

from rtrate.config.model import BUNDLED_CONFIG_PATH, ESTIMATORS, Config, load_config


def add_config_argument(p: argparse.ArgumentParser, *, estimator: bool = False) -> None:
    """``--config FILE`` (default: the bundled config) and, if asked, ``--estimator KIND``."""
    p.add_argument(
        "--config", metavar="FILE",
        help=f"YAML configuration (default: the bundled {BUNDLED_CONFIG_PATH.name})",
    )
    if estimator:
        p.add_argument("--estimator", choices=ESTIMATORS, help="override estimator.kind")


def config_from_args(args: argparse.Namespace) -> Config:
    """The config ``--config`` names (or the bundled one), with ``--estimator`` applied."""
    path = Path(args.config) if args.config else BUNDLED_CONFIG_PATH
    config = load_config(path)
    estimator = getattr(args, "estimator", None)
    if estimator:
        config = replace(config, estimator=replace(config.estimator, kind=estimator))
    return config
