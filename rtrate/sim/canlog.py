"""Sensor streams to CAN frames per dbc/rtrate.dbc (E2E counter and CRC), plus background.

The DBC is read once with cantools (through :func:`rtrate.matrix.layout.load_dbc`) and the three sensor layouts are compiled into
(start bit, length, SI factor, SI offset); frames are then packed directly (Intel byte
order, unsigned). Readings outside a signal's valid raw range 0x0000–0xFAFF saturate, so
a valid reading never produces a J1939 reserved, error or not-available value. Timestamps
are rounded to the microsecond candump prints, and frames are merged in time order.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType

import cantools
import numpy as np

from rtrate.defaults import BUNDLED_DBC_PATH
from rtrate.errors import DbcError
from rtrate.matrix.e2e import e2e_crc
from rtrate.matrix.layout import load_dbc
from rtrate.sim.params import BackgroundParams
from rtrate.sim.sensors import SensorStream
from rtrate.values import CanFrame

DEFAULT_DBC_PATH = BUNDLED_DBC_PATH  # checkout or wheel: rtrate.defaults
MAX_VALID_RAW = 0xFAFF
SENSOR_MESSAGES = MappingProxyType({
    "pi": ("PI_SENSOR", "PI_Pressure", "PI_Counter", "PI_CRC"),
    "pd": ("PD_SENSOR", "PD_Pressure", "PD_Counter", "PD_CRC"),
    "ti": ("TI_SENSOR", "TI_Temperature", "TI_Counter", "TI_CRC"),
})
_UNIT_TO_SI = MappingProxyType(
    {"kPa": (1000.0, 0.0), "Pa": (1.0, 0.0), "degC": (1.0, 273.15), "K": (1.0, 0.0)})
BACKGROUND_JITTER_S = 1e-4


@dataclass(frozen=True, slots=True)
class SensorLayout:
    """Where one sensor message keeps its value and E2E fields; value = raw·factor + offset (SI)."""

    frame_id: int
    data_id: int
    value_start: int
    value_length: int
    factor_si: float
    offset_si: float
    counter_start: int


def _signal(message: cantools.database.Message, name: str) -> cantools.database.Signal:
    try:
        signal = message.get_signal_by_name(name)
    except KeyError as err:
        raise DbcError(f"DBC message {message.name} has no signal {name}") from err
    if signal.byte_order != "little_endian" or signal.is_signed:
        raise DbcError(f"DBC signal {name}: expected unsigned Intel byte order")
    return signal


def load_layouts(dbc_path: Path | None = None) -> dict[str, SensorLayout]:
    """Compile the PI, PD and TI sensor layouts of the DBC (default: the project's)."""
    path = DEFAULT_DBC_PATH if dbc_path is None else dbc_path
    db = load_dbc(path, key="--dbc")  # bounded read; DbcError naming the option and the path
    layouts: dict[str, SensorLayout] = {}
    for key, (msg_name, value_name, counter_name, crc_name) in SENSOR_MESSAGES.items():
        try:
            message = db.get_message_by_name(msg_name)
        except KeyError as err:
            raise DbcError(f"{path}: no message {msg_name}") from err
        value, counter, crc = (_signal(message, n) for n in (value_name, counter_name, crc_name))
        if crc.start != 56 or crc.length != 8 or counter.length != 4 or message.length != 8:
            raise DbcError(f"{path}: {msg_name}: expected an 8-byte frame with a 4-bit counter "
                           f"and the CRC in byte 7")
        attribute = (message.dbc.attributes if message.dbc else {}).get("E2EDataID")
        if attribute is None:
            raise DbcError(f"{path}: {msg_name}: no E2EDataID attribute")
        unit = value.unit or ""
        if unit not in _UNIT_TO_SI:
            raise DbcError(f"{path}: {value_name}: unit {unit!r} is not one of "
                           f"{', '.join(_UNIT_TO_SI)}")
        scale, shift = _UNIT_TO_SI[unit]
        layouts[key] = SensorLayout(
            frame_id=message.frame_id, data_id=int(attribute.value),
            value_start=value.start, value_length=value.length,
            factor_si=float(value.scale) * scale,
            offset_si=float(value.offset) * scale + shift, counter_start=counter.start)
    return layouts


def raw_values(values: np.ndarray, layout: SensorLayout) -> np.ndarray:
    """Physical SI values → raw signal values, rounded and saturated to 0..0xFAFF."""
    raw = np.rint((values - layout.offset_si) / layout.factor_si)
    top = min(MAX_VALID_RAW, (1 << layout.value_length) - 1)
    return np.clip(raw, 0, top).astype(np.int64)


def timestamps_us(t_s: np.ndarray, t0_s: float) -> np.ndarray:
    """Log-clock timestamps t0 + t as integer microseconds."""
    return np.rint((t0_s + t_s) * 1e6).astype(np.int64)


def encode_stream(
    stream: SensorStream, layout: SensorLayout, t0_s: float
) -> list[tuple[int, int, bytes]]:
    """The frames of the sent samples as (timestamp µs, id, payload)."""
    raws = raw_values(stream.value, layout)
    stamps = timestamps_us(stream.timestamp_s, t0_s)
    frames: list[tuple[int, int, bytes]] = []
    for index in np.flatnonzero(stream.sent):
        word = (int(raws[index]) << layout.value_start) | (
            int(stream.counter[index]) << layout.counter_start)
        head = word.to_bytes(8, "little")[:7]
        frames.append((int(stamps[index]), layout.frame_id,
                       head + bytes((e2e_crc(layout.data_id, head),))))
    return frames


def background_frames(
    params: BackgroundParams, duration_s: float, rng: np.random.Generator, t0_s: float
) -> list[tuple[int, int, bytes]]:
    """Unrelated periodic traffic with random payloads, as (timestamp µs, id, payload)."""
    frames: list[tuple[int, int, bytes]] = []
    if not params.enabled:
        return frames
    for can_id, period in params.messages:
        phase = rng.uniform(0.0, period)
        times = phase + period * np.arange(int((duration_s - phase) // period) + 1)
        times = times + rng.uniform(0.0, min(BACKGROUND_JITTER_S, 0.5 * period), times.size)
        payloads = rng.integers(0, 256, size=(times.size, 8), dtype=np.uint8)
        stamps = timestamps_us(times, t0_s)
        frames.extend((int(stamp), can_id, payload.tobytes())
                      for stamp, payload in zip(stamps, payloads))
    return frames


def merge_frames(parts: list[list[tuple[int, int, bytes]]], channel: str) -> list[CanFrame]:
    """All frames in time order (ties by identifier) as CanFrame values."""
    merged = sorted((item for part in parts for item in part), key=lambda f: (f[0], f[1]))
    return [CanFrame(timestamp_s=stamp / 1e6, arbitration_id=can_id, data=data,
                     is_extended_id=True, channel=channel) for stamp, can_id, data in merged]
