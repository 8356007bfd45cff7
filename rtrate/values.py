"""The values passing between the pipeline's steps (SI units, sample timestamps).

    CanFrame → Sample → Measurement → Estimate (with its Health) → RateStatus on the bus

CanFrame is what every step before decoding and after encoding exchanges; the decoder
turns a sensor frame into a Sample, the pairer two samples into a Measurement, the
estimator a Measurement into an Estimate, the encoder an Estimate into a BRAKE_RATE frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum, IntEnum
from typing import NamedTuple


class CanFrame(NamedTuple):
    """One CAN frame as received or sent (immutable; ``_replace`` makes a changed copy).

    ``timestamp_s`` is the receive timestamp (seconds, the log's or the kernel's clock);
    ``arbitration_id`` is the bare identifier (no DBC bit 31); ``data`` holds the payload.
    A named tuple rather than a frozen dataclass: one is built per output frame, and a
    tuple is built several times faster.
    """

    timestamp_s: float
    arbitration_id: int
    data: bytes
    is_extended_id: bool = True
    channel: str = "can0"
    is_error_frame: bool = False
    is_remote_frame: bool = False
    is_fd: bool = False


class Quantity(Enum):
    """Which physical input a sensor frame carries."""

    P_I = "p_i"  # container absolute pressure
    P_D = "p_d"  # differential pressure p_b - p_i
    THETA_I = "theta_i"  # container gas temperature


class Sample(NamedTuple):
    """One decoded, validated sensor value: ``value`` in Pa (pressures) or K (temperature)."""

    quantity: Quantity
    timestamp_s: float
    value: float


@dataclass(frozen=True, slots=True)
class Measurement:
    """A PD sample paired with the latest PI sample (never further apart than max_skew).

    ``timestamp_s`` is the PD sample's, ``p_i_timestamp_s`` the PI sample's (it may be up
    to max_skew older, or newer when frames arrive out of order); ``theta_sensor_k`` is
    the latest fresh container temperature reading, or None when none is configured or
    it is stale.

    Still a frozen dataclass (its callers use ``dataclasses.replace``): the pipeline
    builds one only for an estimator without ``update_values`` and for
    ``Pipeline.last_measurement``; per frame it passes ``MeasurementValues`` (rtrate.estimators.base).
    """

    timestamp_s: float
    p_i_pa: float
    p_d_pa: float
    theta_sensor_k: float | None = None
    p_i_timestamp_s: float | None = None


class Health(IntEnum):
    """Estimator health, mapped onto RATE_Status by the pipeline."""

    OK = 0  # → VALID
    DEGRADED = 1  # → DEGRADED (correction unavailable, laminar limit exceeded, diverging)
    INITIALISING = 3  # → INITIALISING


class RateStatus(IntEnum):
    """RATE_Status values of the CAN matrix."""

    VALID = 0
    DEGRADED = 1
    INVALID_INPUT = 2
    INITIALISING = 3
    NOT_AVAILABLE = 15


class Estimate(NamedTuple):
    """What an estimator makes of one measurement.

    ``rate_pa_s`` is what RATE_DpDt carries (dp_b/dt or dp_i/dt by configuration);
    ``pressure_pa`` is p_b = p_i + p_d (offset-corrected where the estimator does that).
    ``health_bits`` uses the DIAG_Health bit layout of dbc/rtrate.dbc. A named tuple, as
    CanFrame is: one is made per PD frame, and built with ``tuple.__new__`` it costs a
    third of a positional call, a tenth of a frozen slots dataclass (measured 0.18, 0.54
    and 2.0 µs); its first eight fields are ``EstimateValues`` (rtrate.estimators.base).
    """

    timestamp_s: float
    rate_pa_s: float
    pressure_pa: float
    temperature_k: float
    health: Health
    reynolds: float
    time_constant_s: float
    health_bits: int = 0
    pd_offset_pa: float = 0.0
    heat_transfer_w_k: float = 0.0
    temp_innovation_k: float = 0.0


# DIAG_Health bits (dbc/rtrate.dbc)
HEALTH_CORRECTION_UNAVAILABLE = 1 << 0
HEALTH_FILTER_RESET = 1 << 1
HEALTH_LAMINAR_LIMIT = 1 << 2
HEALTH_INPUTS_STALE = 1 << 3
HEALTH_OFFSET_AT_BOUND = 1 << 4
HEALTH_TEMP_SENSOR_USED = 1 << 5
HEALTH_BUS_REOPENED = 1 << 6
HEALTH_TX_DROPS = 1 << 7
