"""The pure estimation pipeline shared by replay and the live daemon.

    CanFrame → FrameDecoder → Sample → Pairer → Measurement → Estimator → Estimate
             → BrakeRateEncoder → CanFrame (BRAKE_RATE), plus RTRATE_DIAG every diag period

No I/O and no clock: time comes from the frames' timestamps (and from ``advance(t)``,
which the daemon calls with the receive clock between frames), so the same frames give
the same output frames, bit for bit, live and in replay.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

from cantools.database.can import Database

from rtrate.codec import MessageLayout, compile_message, load_dbc
from rtrate.config import Config, InputConfig
from rtrate.errors import ConfigError, DbcError
from rtrate.decoder import FrameDecoder, SensorDecoder, Verdict
from rtrate.encoder import BrakeRateEncoder, DiagEncoder, DiagSnapshot
from rtrate.estimators import make_estimator
from rtrate.estimators.base import ESTIMATOR_CODES, Estimator
from rtrate.frames import CanFrame
from rtrate.pairing import Pairer
from rtrate.samples import (
    HEALTH_BUS_REOPENED,
    HEALTH_INPUTS_STALE,
    HEALTH_TX_DROPS,
    Estimate,
    Health,
    Measurement,
    Quantity,
    RateStatus,
)

_STATUS_OF_HEALTH = {
    Health.OK: RateStatus.VALID,
    Health.DEGRADED: RateStatus.DEGRADED,
    Health.INITIALISING: RateStatus.INITIALISING,
}
_KPA = 1e-3
_ZERO_C_K = 273.15


@dataclass(slots=True)
class PipelineCounters:
    """Running totals for the summary, RTRATE_DIAG and the systemd status line."""

    frames: int = 0
    sensor_frames: int = 0
    accepted: int = 0
    unpaired: int = 0
    implausible: int = 0
    resets: int = 0
    bus_errors: int = 0
    tx_dropped: int = 0
    bus_reopens: int = 0


class Pipeline:
    """Frames in, frames out; see the module docstring."""

    def __init__(self, config: Config, estimator: Estimator | None = None) -> None:
        self.config = config
        self.estimator = estimator if estimator is not None else make_estimator(config)
        db = load_dbc(config.can.dbc_path)
        self.decoder = _frame_decoder(db, config)
        can = config.can
        rate_layout = _output_layout(db, can.brake_rate.message, "can.outputs.brake_rate.message")
        diag_layout = _output_layout(db, can.diag.message, "can.outputs.diag.message")
        self._rate_id = rate_layout.frame_id
        self._rate_ext = rate_layout.is_extended
        self._diag_id = diag_layout.frame_id
        self._diag_ext = diag_layout.is_extended
        self.rate_encoder = BrakeRateEncoder(rate_layout, can.brake_rate.data_id, can.brake_rate.e2e)
        self.diag_encoder = DiagEncoder(diag_layout, can.diag.data_id, can.diag.e2e)
        timing = config.timing
        self.pairer = Pairer(timing.max_skew_s, timing.temperature_stale_s)
        self._stale_s = timing.stale_timeout_s
        self._keepalive_s = timing.keepalive_period_s
        self._diag_s = timing.diag_period_s
        self._jump_s = timing.timestamp_jump_s
        self._max_skew_s = timing.max_skew_s
        self._min_p_i_pa = config.estimator.isothermal.min_p_i_pa
        self._channel = can.channel
        self._estimator_code = ESTIMATOR_CODES.get(self.estimator.name, 15)
        self.counters = PipelineCounters()
        self.outputs_by_status: Counter[RateStatus] = Counter()
        self.last_estimate: Estimate | None = None
        self.last_measurement: Measurement | None = None
        self.last_data_frame: CanFrame | None = None  # the BRAKE_RATE frame last_measurement caused
        self._rate_layout = rate_layout
        self.last_status = RateStatus.INITIALISING
        self._started = False
        self._last_t = 0.0
        self._last_pair_t: float | None = None  # None: no valid pair since start/reset
        self._next_keepalive_t = 0.0
        self._next_diag_t = 0.0
        self._sticky_bits = 0
        self._idle_status = RateStatus.INITIALISING  # keep-alive status while no pairs flow

    # -- time -------------------------------------------------------------------------
    def start(self, t_s: float) -> list[CanFrame]:
        """Start the clocks at ``t_s`` (the daemon's start, or the first frame in replay)."""
        self._started = True
        self._last_t = t_s
        self._last_pair_t = None
        self._next_keepalive_t = t_s
        self._next_diag_t = t_s + self._diag_s
        return self.advance(t_s)

    def advance(self, t_s: float) -> list[CanFrame]:
        """Emit the periodic frames due up to ``t_s``: keep-alives and RTRATE_DIAG."""
        if not self._started:
            return self.start(t_s)
        out: list[CanFrame] = []
        while True:
            keepalive_due = self._keepalive_due()
            due = min(keepalive_due, self._next_diag_t)
            if due > t_s:
                break
            if keepalive_due <= self._next_diag_t:
                out.append(self._keepalive(keepalive_due))
            else:
                out.extend(self._diag_frames(self._next_diag_t))
                self._next_diag_t += self._diag_s
        return out

    def _keepalive_due(self) -> float:
        if self._last_pair_t is not None:
            # Pairs are flowing: the next keep-alive is due when they go stale.
            return self._last_pair_t + self._stale_s
        return self._next_keepalive_t

    def _keepalive(self, t_s: float) -> CanFrame:
        if self._last_pair_t is not None:
            # Inputs went stale: forget state so that nothing old is ever reused.
            self._reset_inputs()
            self._idle_status = RateStatus.INVALID_INPUT
        self._next_keepalive_t = t_s + self._keepalive_s
        return self._rate_frame(t_s, None, self._idle_status)

    def _reset_inputs(self) -> None:
        self._last_pair_t = None
        self.pairer.reset()
        self.decoder.reset_counters()
        self.estimator.reset()
        self.counters.resets += 1

    # -- frames -----------------------------------------------------------------------
    def process(self, frame: CanFrame) -> list[CanFrame]:
        """Consume one received frame; return the frames to send, in order."""
        t = frame.timestamp_s
        counters = self.counters
        counters.frames += 1
        if not self._started:
            out = self.start(t)
        elif t < self._last_t - self._max_skew_s or t - self._last_t > self._jump_s:
            # Time jumped (log concatenation, clock step): restart cleanly from here.
            if self._last_pair_t is not None:
                self._reset_inputs()
            self._idle_status = RateStatus.INITIALISING
            out = self.start(t)
        else:
            out = self.advance(t)
        if t > self._last_t:
            self._last_t = t
        result = self.decoder.decode(frame)
        verdict = result.verdict
        if verdict is Verdict.IGNORED:
            return out
        if verdict is Verdict.ERROR_FRAME:
            counters.bus_errors += 1
            return out
        counters.sensor_frames += 1
        sample = result.sample
        if sample is None:
            return out
        if sample.quantity is Quantity.P_I and not sample.value >= self._min_p_i_pa:
            counters.implausible += 1
            return out
        counters.accepted += 1
        measurement = self.pairer.add(sample)
        if measurement is None:
            if sample.quantity is Quantity.P_D:
                counters.unpaired += 1
            return out
        estimate = self.estimator.update(measurement)
        self.last_estimate = estimate
        self.last_measurement = measurement
        status = _STATUS_OF_HEALTH[estimate.health]
        if status is RateStatus.INITIALISING:
            # Still warming up; the inputs are fresh all the same.
            self._last_pair_t = t
            frame_out = self._rate_frame(t, None, status)
        elif not (math.isfinite(estimate.rate_pa_s) and math.isfinite(estimate.pressure_pa)
                  and math.isfinite(estimate.temperature_k)):
            frame_out = self._rate_frame(t, None, RateStatus.INVALID_INPUT)
        else:
            self._last_pair_t = t
            frame_out = self._rate_frame(t, estimate, status)
        self.last_data_frame = frame_out
        out.append(frame_out)
        return out

    @property
    def rate_frame_id(self) -> int:
        """Arbitration id of the BRAKE_RATE output."""
        return self._rate_id

    def describe_rate_frame(self, data: bytes) -> tuple[float | None, float | None, int, float | None]:
        """(rate kPa/s, pressure kPa, status, temperature °C) of a BRAKE_RATE payload; None for markers."""
        layout = self._rate_layout
        values: list[float | None] = []
        for name in ("RATE_DpDt", "RATE_Pressure", "RATE_Temperature"):
            sig = layout.signal(name)
            raw = sig.raw(data)
            reserved = sig.reserved_from
            values.append(None if reserved is not None and raw >= reserved else sig.physical(raw))
        status = layout.signal("RATE_Status").raw(data)
        return values[0], values[1], status, values[2]

    def csv_row(self, frame: CanFrame) -> str:
        """One replay CSV row for a BRAKE_RATE frame (columns of replay.CSV_HEADER)."""
        rate, pressure, status, temperature = self.describe_rate_frame(frame.data)
        m = self.last_measurement if frame is self.last_data_frame else None
        p_i = f"{m.p_i_pa * _KPA:.3f}" if m else ""
        p_d = f"{m.p_d_pa * _KPA:.4f}" if m else ""
        name = RateStatus(status).name if status in RateStatus._value2member_map_ else str(status)
        return (
            f"{frame.timestamp_s:.6f},{p_i},{p_d},{_fmt(pressure, 2)},{_fmt(rate, 0)},"
            f"{_fmt(temperature, 0)},{name}\n"
        )

    # -- daemon hooks -----------------------------------------------------------------
    def note_bus_error(self, count: int = 1) -> None:
        """Count CAN error frames / controller errors reported by the bus layer."""
        self.counters.bus_errors += count

    def note_tx_dropped(self, count: int = 1) -> None:
        """Count frames the sender dropped after bounded retries."""
        self.counters.tx_dropped += count
        self._sticky_bits |= HEALTH_TX_DROPS

    def note_bus_reopen(self) -> None:
        """Count a close-and-reopen of the bus after a fault."""
        self.counters.bus_reopens += 1
        self._sticky_bits |= HEALTH_BUS_REOPENED

    def stop_frame(self, t_s: float) -> CanFrame:
        """The last BRAKE_RATE frame on shutdown: NOT_AVAILABLE."""
        return self._rate_frame(t_s, None, RateStatus.NOT_AVAILABLE)

    # -- encoding ---------------------------------------------------------------------
    def _rate_frame(self, t_s: float, estimate: Estimate | None, status: RateStatus) -> CanFrame:
        if estimate is None:
            data = self.rate_encoder.encode(None, None, status, None)
        else:
            data, saturated = self.rate_encoder.encode_checked(
                estimate.rate_pa_s * _KPA,
                estimate.pressure_pa * _KPA,
                status,
                estimate.temperature_k - _ZERO_C_K,
            )
            if saturated and status is RateStatus.VALID:
                status = RateStatus.DEGRADED
                data = self.rate_encoder.reencode_status(data, status)
        self.last_status = status
        self.outputs_by_status[status] += 1
        return CanFrame(t_s, self._rate_id, data, self._rate_ext, self._channel)

    def _diag_frames(self, t_s: float) -> list[CanFrame]:
        estimate = self.last_estimate
        counters = self.counters
        rejected = self.decoder.rejected_frames
        bits = self._sticky_bits | (estimate.health_bits if estimate else 0)
        if self._last_pair_t is None:
            bits |= HEALTH_INPUTS_STALE
        self._sticky_bits = 0
        snapshot = DiagSnapshot(
            estimator_kind=self._estimator_code,
            health_bits=bits,
            reynolds=estimate.reynolds if estimate else 0.0,
            time_constant_s=estimate.time_constant_s if estimate else 0.0,
            rx_sensor_frames=counters.accepted,
            rx_rejected=rejected + counters.implausible,
            lost_frames=self.decoder.lost_frames,
            bus_errors=counters.bus_errors,
            tx_dropped=counters.tx_dropped,
            bus_reopens=counters.bus_reopens,
            pd_offset_pa=estimate.pd_offset_pa if estimate else 0.0,
            heat_transfer_w_k=estimate.heat_transfer_w_k if estimate else 0.0,
            temp_innovation_k=estimate.temp_innovation_k if estimate else 0.0,
        )
        return [
            CanFrame(t_s, self._diag_id, payload, self._diag_ext, self._channel)
            for payload in self.diag_encoder.encode(snapshot)
        ]


def _output_layout(db: Database, name: str, key: str) -> MessageLayout:
    try:
        return compile_message(db, name)
    except DbcError as err:
        raise ConfigError(key, str(err)) from err


def _fmt(value: float | None, decimals: int) -> str:
    return "" if value is None else f"{value:.{decimals}f}"


def _inputs(config: Config) -> list[InputConfig]:
    can = config.can
    return [inp for inp in (can.p_i, can.p_d, can.theta_i) if inp is not None]


_QUANTITY = {"p_i": Quantity.P_I, "p_d": Quantity.P_D, "theta_i": Quantity.THETA_I}


def _sensor_decoder(db: Database, inp: InputConfig) -> SensorDecoder:
    key = f"can.inputs.{inp.name}"
    try:
        layout = compile_message(db, inp.message)
        return SensorDecoder(
            _QUANTITY[inp.name], layout, inp.signal, inp.counter_signal, inp.crc_signal,
            inp.e2e, inp.data_id,
        )
    except (DbcError, ValueError) as err:
        raise ConfigError(key, str(err)) from err


def _frame_decoder(db: Database, config: Config) -> FrameDecoder:
    decoders = [_sensor_decoder(db, inp) for inp in _inputs(config)]
    try:
        return FrameDecoder(decoders)
    except ValueError as err:
        raise ConfigError("can.inputs", str(err)) from err
