"""A recorded log → validated sensor samples → a uniform time series (SI, log clock).

Frames are decoded by the pipeline's :class:`~rtrate.matrix.decode.FrameDecoder`, built from the
config's inputs by the pipeline's own setup (DBC layouts, E2E counter and CRC, J1939 markers,
the DBC's and the sensors' ranges; the outputs and the estimator are not needed here), and p_i below
``estimator.isothermal.min_p_i_pa`` is dropped as replay drops it, so a calibration sees
exactly the samples the estimator would. The two pressure streams are not synchronised;
both are put on one uniform grid (their median period) by linear interpolation, and a
grid point is valid only where each stream has samples no further apart than
``max_gap_periods`` periods around it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rtrate.calib.signal import BoolArray, FloatArray
from rtrate.config.model import Config
from rtrate.errors import CalibrationError, ConfigError, DbcError
from rtrate.logs.files import BadLine, LogReader
from rtrate.matrix.decode import FrameDecoder
from rtrate.matrix.layout import load_dbc
from rtrate.pipeline.setup import frame_decoder as pipeline_frame_decoder
from rtrate.values import CanFrame, Quantity

MIN_GRID_SAMPLES = 200  # fewer grid points than this: too short to calibrate anything


@dataclass(frozen=True, slots=True)
class SampleSeries:
    """One quantity's valid samples: receive timestamps (s, log clock) and values (Pa or K)."""

    t_s: FloatArray
    value: FloatArray


@dataclass(frozen=True, slots=True)
class LogSamples:
    """What a log held for the device's inputs."""

    source: str
    p_i: SampleSeries
    p_d: SampleSeries
    theta_i: SampleSeries | None
    frames: int
    bad_lines: int
    rejected: int  # input frames the decoder rejected (CRC, counter, range, ...)
    implausible: int  # p_i samples below min_p_i_pa


@dataclass(frozen=True, slots=True)
class Grid:
    """Inputs on a uniform time grid; ``valid`` where both pressures were actually sampled."""

    source: str
    t_s: FloatArray  # log clock, s
    dt_s: float
    p_i_pa: FloatArray  # absolute
    p_d_pa: FloatArray  # p_b − p_i as measured (offset not removed)
    valid: BoolArray
    has_pd: bool
    pi_noise_pa: float  # sensor noise σ from the raw samples (the grid's interpolation hides some)
    pd_noise_pa: float

    @property
    def duration_s(self) -> float:
        """Length of the grid, s."""
        return float(self.t_s[-1] - self.t_s[0]) if self.t_s.size else 0.0


_QUANTITY = {"p_i": Quantity.P_I, "p_d": Quantity.P_D, "theta_i": Quantity.THETA_I}


def frame_decoder(config: Config) -> FrameDecoder:
    """The sensor decoders of ``config``'s inputs, the pipeline's own (rtrate.pipeline.setup):
    the same E2E, J1939, DBC-range and sensor-range verdicts as replay."""
    return pipeline_frame_decoder(load_dbc(config.can.dbc_path), config)


def read_samples(path: Path, config: Config) -> LogSamples:
    """Decode every sensor frame of ``path`` as replay does; LogFormatError on an unreadable file."""
    decoder = frame_decoder(config)
    min_p_i = config.estimator.isothermal.min_p_i_pa
    cols: dict[Quantity, tuple[list[float], list[float]]] = {q: ([], []) for q in Quantity}
    frames = bad = implausible = 0
    with LogReader(path) as reader:
        for item in reader:
            if isinstance(item, BadLine):
                bad += 1
                continue
            if not isinstance(item, CanFrame):
                continue
            frames += 1
            sample = decoder.decode(item).sample
            if sample is None:
                continue
            if sample.quantity is Quantity.P_I and not sample.value >= min_p_i:
                implausible += 1
                continue
            ts, vs = cols[sample.quantity]
            ts.append(sample.timestamp_s)
            vs.append(sample.value)

    def series(q: Quantity) -> SampleSeries:
        ts, vs = cols[q]
        t = np.asarray(ts, dtype=np.float64)
        order = np.argsort(t, kind="stable")
        return SampleSeries(t[order], np.asarray(vs, dtype=np.float64)[order])

    theta = series(Quantity.THETA_I) if cols[Quantity.THETA_I][0] else None
    return LogSamples(str(path), series(Quantity.P_I), series(Quantity.P_D), theta, frames, bad,
                      decoder.rejected_frames, implausible)


def noise_sigma(x: FloatArray) -> float:
    """Sensor noise σ of a sampled signal from its second differences (robust), x's unit."""
    # x_{k+1} − 2 x_k + x_{k−1} removes a smooth signal's slope; white noise gives variance 6σ²
    d = np.diff(x[np.isfinite(x)], 2)
    if d.size <= 10:
        return math.nan
    return float(1.4826 * np.median(np.abs(d - np.median(d)))) / math.sqrt(6.0)


def _period(t: FloatArray) -> float:
    d = np.diff(t)
    d = d[d > 0.0]
    return float(np.median(d)) if d.size else math.nan


def _coverage(t_grid: FloatArray, t_samples: FloatArray, max_gap_s: float) -> BoolArray:
    """True where the samples either side of a grid point are at most ``max_gap_s`` apart."""
    idx = np.searchsorted(t_samples, t_grid, side="right")
    lo = np.clip(idx - 1, 0, t_samples.size - 1)
    hi = np.clip(idx, 0, t_samples.size - 1)
    span = t_samples[hi] - t_samples[lo]
    inside = (idx > 0) & (idx < t_samples.size)
    exact = np.isclose(t_samples[lo], t_grid, rtol=0.0, atol=1e-9)
    return (inside & (span <= max_gap_s)) | exact


def to_grid(samples: LogSamples, *, need_pd: bool = True, max_gap_periods: float = 3.0,
            max_jump_s: float = 1.0) -> Grid:
    """Put p_i and p_d on one uniform grid; CalibrationError if there is too little data."""
    src = samples.source
    p_i, p_d = samples.p_i, samples.p_d
    if p_i.t_s.size < MIN_GRID_SAMPLES:
        raise CalibrationError(
            f"{src}: only {p_i.t_s.size} valid p_i samples ({samples.frames} frames, "
            f"{samples.rejected} rejected, {samples.implausible} implausible); expected at "
            f"least {MIN_GRID_SAMPLES} (check --config's can.inputs and the log's identifiers)")
    has_pd = p_d.t_s.size >= MIN_GRID_SAMPLES
    if need_pd and not has_pd:
        raise CalibrationError(
            f"{src}: only {p_d.t_s.size} valid p_d samples; expected at least "
            f"{MIN_GRID_SAMPLES} (a calibration of K needs the differential pressure)")
    streams = [p_i, p_d] if has_pd else [p_i]
    for name, s in zip(("p_i", "p_d"), streams):
        gaps = np.diff(s.t_s)
        if gaps.size and gaps.max() > max_jump_s:
            k = int(np.argmax(gaps))
            raise CalibrationError(
                f"{src}: {name} has a {gaps[k]:.3f} s gap after t = {s.t_s[k]:.6f} s "
                f"(more than timing.timestamp_jump_s = {max_jump_s:g} s); expected one "
                "continuous run: split the log and calibrate each part")
    dt = _period(p_d.t_s) if has_pd else _period(p_i.t_s)
    if not dt > 0.0:
        raise CalibrationError(f"{src}: cannot determine the sample period")
    dt = round(dt, 6) or dt  # receive clocks print µs
    start = max(s.t_s[0] for s in streams)
    stop = min(s.t_s[-1] for s in streams)
    count = math.floor((stop - start) / dt) + 1
    if count < MIN_GRID_SAMPLES:
        raise CalibrationError(
            f"{src}: the log covers {max(stop - start, 0.0):.3f} s of both inputs, "
            f"{max(count, 0)} samples at {dt * 1e3:.3g} ms; expected at least "
            f"{MIN_GRID_SAMPLES} samples")
    t = start + dt * np.arange(count, dtype=np.float64)
    valid = _coverage(t, p_i.t_s, max_gap_periods * dt)
    pi = np.interp(t, p_i.t_s, p_i.value)
    if has_pd:
        valid &= _coverage(t, p_d.t_s, max_gap_periods * dt)
        pd = np.interp(t, p_d.t_s, p_d.value)
    else:
        pd = np.zeros_like(t)
    pd_noise = noise_sigma(p_d.value) if has_pd else math.nan
    return Grid(src, t, dt, pi, pd, valid, has_pd, noise_sigma(p_i.value), pd_noise)


def load_grid(path: Path, config: Config, *, need_pd: bool = True) -> Grid:
    """:func:`read_samples` then :func:`to_grid` with the config's time-jump limit."""
    return to_grid(read_samples(path, config), need_pd=need_pd,
                   max_jump_s=config.timing.timestamp_jump_s)


# -- the reference pressure sensor ------------------------------------------------------
_CSV_COLUMNS = {"p_b_pa": 1.0, "p_b_kpa": 1e3}


def read_reference(path: Path, config: Config, *, message: str | None = None,
                   signal: str | None = None, dbc: Path | None = None) -> SampleSeries:
    """Chamber-side reference pressure: a CSV (t_s, p_b_pa|p_b_kpa) or a log's MESSAGE.SIGNAL."""
    header = _csv_header(path)
    if header is not None and any(c in header for c in _CSV_COLUMNS):
        return _reference_csv(path, header)
    if message is None or signal is None:
        raise CalibrationError(
            f"{path}: not a reference CSV (expected a header with t_s and p_b_pa or p_b_kpa); "
            "for a CAN log name the reference with --reference-signal MESSAGE.SIGNAL")
    if dbc is None:
        return _reference_log(path, config.can.dbc_path, message, signal, "can.dbc")
    return _reference_log(path, dbc, message, signal, "--reference-dbc")


def _csv_header(path: Path) -> list[str] | None:
    if path.suffix.lower() != ".csv":
        return None
    try:
        with path.open(encoding="utf-8") as fh:
            first = fh.readline()
    except OSError as err:
        raise CalibrationError(f"{path}: cannot read: {err.strerror or err}") from err
    return [c.strip() for c in first.strip().split(",")]


def _reference_csv(path: Path, header: list[str]) -> SampleSeries:
    if "t_s" not in header:
        raise CalibrationError(f"{path}:1: expected a column t_s (log clock, s), got {header}")
    column = next(c for c in _CSV_COLUMNS if c in header)
    it, ip, scale = header.index("t_s"), header.index(column), _CSV_COLUMNS[column]
    ts: list[float] = []
    ps: list[float] = []
    with path.open(encoding="utf-8") as fh:
        next(fh)
        for number, line in enumerate(fh, start=2):
            if not line.strip() or line.startswith("#"):
                continue
            cells = line.split(",")
            try:
                t, p = float(cells[it]), float(cells[ip]) * scale
            except (IndexError, ValueError):
                raise CalibrationError(
                    f"{path}:{number}: expected numbers in columns t_s and {column}, "
                    f"got {line.strip()!r}") from None
            if math.isfinite(t) and math.isfinite(p):
                ts.append(t)
                ps.append(p)
    if len(ts) < MIN_GRID_SAMPLES:
        raise CalibrationError(f"{path}: {len(ts)} reference rows; expected at least {MIN_GRID_SAMPLES}")
    t_arr = np.asarray(ts)
    order = np.argsort(t_arr, kind="stable")
    return SampleSeries(t_arr[order], np.asarray(ps)[order])


def _reference_log(path: Path, dbc_path: Path, message_name: str, signal_name: str,
                   dbc_key: str) -> SampleSeries:
    from rtrate.matrix.layout import UnitKind, si_conversion

    db = load_dbc(dbc_path, key=dbc_key)
    try:
        message = db.get_message_by_name(message_name)
    except KeyError:
        raise ConfigError("--reference-signal", f"{dbc_path}: no message {message_name!r}") from None
    sig = next((s for s in message.signals if s.name == signal_name), None)
    if sig is None:
        names = ", ".join(s.name for s in message.signals)
        raise ConfigError("--reference-signal",
                          f"message {message_name} has no signal {signal_name!r} (has: {names})")
    where = f"{message_name}.{signal_name}"
    try:
        scale, offset = si_conversion(sig.unit or "", UnitKind.PRESSURE, where)
    except DbcError as err:
        raise ConfigError("--reference-signal", str(err)) from None
    ts: list[float] = []
    ps: list[float] = []
    with LogReader(path) as reader:
        for item in reader:
            if not isinstance(item, CanFrame) or item.arbitration_id != message.frame_id:
                continue
            if item.is_error_frame or item.is_remote_frame or len(item.data) != message.length:
                continue
            try:
                decoded: Any = message.decode(item.data, decode_choices=False)
                value = decoded[signal_name]
            except Exception as err:  # third-party boundary: cantools' DecodeError and kin
                raise CalibrationError(f"{path}: cannot decode {where} at t = "
                                       f"{item.timestamp_s:.6f} s: {err}") from err
            ts.append(item.timestamp_s)
            ps.append(float(value) * scale + offset)
    if len(ts) < MIN_GRID_SAMPLES:
        raise CalibrationError(f"{path}: {len(ts)} frames of {where} (id 0x{message.frame_id:X}); "
                               f"expected at least {MIN_GRID_SAMPLES}")
    return SampleSeries(np.asarray(ts), np.asarray(ps))
