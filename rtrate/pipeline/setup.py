"""The pipeline's start-up: compile the configured inputs and outputs from the DBC once.

DBC and layout errors are raised as ConfigError naming the config key that chose the
message (``can.inputs.<name>``, ``can.outputs.<name>.message``).

Plausibility: each pressure input is also limited to its sensor's configured range, widened
by ``SENSOR_RANGE_MARGIN`` (5 %) of that range::

    p_i  <= device.pi_max_pa · (1 + margin)                (840 kPa for the bundled 800 kPa)
    |p_d| <= device.pd_full_scale_pa · (1 + margin)        (5.25 kPa for the bundled ±5 kPa)

A sample beyond is rejected as ``beyond_sensor_range`` (counted, never used: no estimate,
so the output goes INVALID_INPUT once no valid pair is left), like a value outside the
DBC's range. Why 5 %: a pressure transducer reads up to its accuracy class past its range
end while the pressure is still there (typically 0.25–1 % of full scale, with temperature
error up to about 2 %), and many keep a linear output a few per cent beyond it (NAMUR NE 43,
for example, counts a 4–20 mA signal up to 20.5 mA, 103 % of span, as a measurement); a
reading further out is a faulty or mis-scaled sensor, not a pressure. p_d between full
scale and the margin is still used but DEGRADED (the estimators: a reading there may be
clipped). The lower end of p_i is ``estimator.isothermal.min_p_i_pa`` (counted
``implausible_p_i`` by the pipeline).
"""

from __future__ import annotations

import math

from cantools.database.can import Database

from rtrate.config.model import Config, DeviceConfig, InputConfig
from rtrate.errors import ConfigError, DbcError
from rtrate.matrix.decode import FrameDecoder, SensorDecoder
from rtrate.matrix.layout import MessageLayout, compile_message
from rtrate.values import Quantity

_QUANTITY = {"p_i": Quantity.P_I, "p_d": Quantity.P_D, "theta_i": Quantity.THETA_I}
SENSOR_RANGE_MARGIN = 0.05  # of a sensor's range, beyond its configured end (module doc)


def output_layout(db: Database, name: str, key: str) -> MessageLayout:
    """The compiled layout of output message ``name``, chosen by config key ``key``."""
    try:
        return compile_message(db, name)
    except DbcError as err:
        raise ConfigError(key, str(err)) from err


def frame_decoder(db: Database, config: Config) -> FrameDecoder:
    """The decoder of the configured inputs (PI, PD and the optional TI_SENSOR)."""
    decoders = [_sensor_decoder(db, inp, sensor_range(config.device, inp.name))
                for inp in _inputs(config)]
    try:
        return FrameDecoder(decoders)
    except ValueError as err:
        raise ConfigError("can.inputs", str(err)) from err


def _inputs(config: Config) -> list[InputConfig]:
    can = config.can
    return [inp for inp in (can.p_i, can.p_d, can.theta_i) if inp is not None]


def sensor_range(device: DeviceConfig, name: str) -> tuple[float, float] | None:
    """The plausible values (Pa) of input ``name`` with the margin, or None (no limit)."""
    widen = 1.0 + SENSOR_RANGE_MARGIN
    if name == "p_i":
        return (-math.inf, device.pi_max_pa * widen)
    if name == "p_d":
        return (-device.pd_full_scale_pa * widen, device.pd_full_scale_pa * widen)
    return None


def _sensor_decoder(db: Database, inp: InputConfig,
                    limits: tuple[float, float] | None) -> SensorDecoder:
    key = f"can.inputs.{inp.name}"
    try:
        layout = compile_message(db, inp.message)
        return SensorDecoder(
            _QUANTITY[inp.name], layout, inp.signal, inp.counter_signal, inp.crc_signal,
            inp.e2e, inp.data_id, limits,
        )
    except (DbcError, ValueError) as err:
        raise ConfigError(key, str(err)) from err
