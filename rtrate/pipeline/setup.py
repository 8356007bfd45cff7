"""The pipeline's start-up: compile the configured inputs and outputs from the DBC once.

DBC and layout errors are raised as ConfigError naming the config key that chose the
message (``can.inputs.<name>``, ``can.outputs.<name>.message``).
"""

from __future__ import annotations

from cantools.database.can import Database

from rtrate.config.model import Config, InputConfig
from rtrate.errors import ConfigError, DbcError
from rtrate.matrix.decode import FrameDecoder, SensorDecoder
from rtrate.matrix.layout import MessageLayout, compile_message
from rtrate.values import Quantity

_QUANTITY = {"p_i": Quantity.P_I, "p_d": Quantity.P_D, "theta_i": Quantity.THETA_I}


def output_layout(db: Database, name: str, key: str) -> MessageLayout:
    """The compiled layout of output message ``name``, chosen by config key ``key``."""
    try:
        return compile_message(db, name)
    except DbcError as err:
        raise ConfigError(key, str(err)) from err


def frame_decoder(db: Database, config: Config) -> FrameDecoder:
    """The decoder of the configured inputs (PI, PD and the optional TI_SENSOR)."""
    decoders = [_sensor_decoder(db, inp) for inp in _inputs(config)]
    try:
        return FrameDecoder(decoders)
    except ValueError as err:
        raise ConfigError("can.inputs", str(err)) from err


def _inputs(config: Config) -> list[InputConfig]:
    can = config.can
    return [inp for inp in (can.p_i, can.p_d, can.theta_i) if inp is not None]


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
