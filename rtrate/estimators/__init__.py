"""Estimators: pure objects turning paired measurements into rate estimates."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from rtrate.config.model import Config
    from rtrate.estimators.base import Estimator


def make_estimator(config: Config) -> Estimator:
    """The estimator ``config.estimator.kind`` names: ``isothermal`` or ``kalman``."""
    kind = config.estimator.kind
    if kind == "kalman":
        from rtrate.estimators.kalman.estimator import KalmanEstimator

        return KalmanEstimator(config)
    if kind == "isothermal":
        from rtrate.estimators.isothermal import IsothermalEstimator

        return IsothermalEstimator(config)
    raise ValueError(f"unknown estimator kind {kind!r} (expected isothermal or kalman)")
