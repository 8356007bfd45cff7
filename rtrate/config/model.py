"""rtrate's configuration: one YAML file validated once into frozen objects.

Every error names the key path, the value and what was expected; unknown keys are
rejected; relative paths resolve against the config file's directory. SI units in keys.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rtrate import defaults
from rtrate.config.schema import Section, describe, load_yaml, shown
from rtrate.errors import ConfigError
from rtrate.physics import (
    Gas,
    Tube,
    ambient_density_kg_m3,
    flow_resistance,
    rate_coefficient,
    viscosity_pa_s,
)
from rtrate.textfiles import CONFIG_MAX_BYTES, decode_utf8, read_bounded

DEFAULT_CONFIG_PATH = Path("/etc/rtrate/rtrate.yaml")
BUNDLED_CONFIG_PATH = defaults.BUNDLED_CONFIG_PATH  # the checkout's, or the wheel's package data
ESTIMATORS = ("isothermal", "kalman")
RATE_OUTPUTS = ("dpi_dt", "dpb_dt")
LOG_LEVELS = ("debug", "info", "warning", "error")


@dataclass(frozen=True, slots=True)
class DeviceConfig:
    """The measuring device: container, laminar tube, sensors' ranges, design limits."""

    volume_m3: float
    tube: Tube
    heat_transfer_w_k: float  # h_i·S_i of the container
    pi_max_pa: float  # top of the p_i operating range (absolute)
    pd_full_scale_pa: float  # differential sensor range ±
    max_rate_pa_s: float  # design maximum brake pressure rate
    max_time_constant_s: float  # design limit on T
    max_reynolds: float  # design limit on Re


@dataclass(frozen=True, slots=True)
class AmbientConfig:
    """Ambient state; ``density_kg_m3`` derived from p_a and θ_a unless set explicitly."""

    pressure_pa: float
    temperature_k: float
    density_kg_m3: float
    density_is_explicit: bool


@dataclass(frozen=True, slots=True)
class InputConfig:
    """Which DBC message and signals carry one sensor input, and its E2E protection."""

    name: str  # "p_i", "p_d" or "theta_i"
    message: str
    signal: str
    counter_signal: str | None
    crc_signal: str | None
    e2e: bool
    data_id: int


@dataclass(frozen=True, slots=True)
class OutputConfig:
    """An output message and its E2E protection."""

    message: str
    e2e: bool
    data_id: int


@dataclass(frozen=True, slots=True)
class CanConfig:
    """Bus, DBC and the message mapping."""

    interface: str
    channel: str
    bitrate: int | None
    dbc_path: Path
    p_i: InputConfig
    p_d: InputConfig
    theta_i: InputConfig | None
    brake_rate: OutputConfig
    diag: OutputConfig
    receive_own_messages: bool = False
    # SocketCAN: idle keep-alives sent by the kernel's broadcast manager (rtrate.daemon.bcm),
    # not the loop (false: the loop always; without CAN_BCM the loop anyway)
    kernel_keepalives: bool = True


@dataclass(frozen=True, slots=True)
class TimingConfig:
    """Pairing and freshness limits, and output periods (s)."""

    max_skew_s: float
    stale_timeout_s: float
    keepalive_period_s: float
    diag_period_s: float
    temperature_stale_s: float
    timestamp_jump_s: float  # a gap or backwards step larger than this resets the pipeline
    # live only: a sensor frame older than this when the daemon reads it is shed (counted,
    # not processed): the daemon fell behind, and working through the backlog helps nobody
    shed_after_s: float = 0.1


@dataclass(frozen=True, slots=True)
class IsothermalConfig:
    """Parameters of the paper's isothermal estimator."""

    min_p_i_pa: float  # below this p_i the inputs are implausible (sensor fault)


@dataclass(frozen=True, slots=True)
class EstimatorConfig:
    """Estimator selection and parameters."""

    kind: str
    rate_output: str | None  # None: the estimator's own default
    isothermal: IsothermalConfig
    kalman: Any  # rtrate.estimators.kalman.params.KalmanConfig (parsed there)


@dataclass(frozen=True, slots=True)
class Config:
    """The whole validated configuration."""

    source: Path | None
    device: DeviceConfig
    gas: Gas
    ambient: AmbientConfig
    can: CanConfig
    timing: TimingConfig
    estimator: EstimatorConfig
    log_level: str = "info"
    extra: dict[str, Any] = field(default_factory=dict)

    def rate_coefficient_per_pa_s(self, theta_k: float | None = None) -> float:
        """K of dp_i/dt = K p_i p_d at gas temperature θ (ambient by default), 1/(Pa·s).

        K = R θ/(r_s V) with r_s of eq. 8 from the configured p_a and ρ_a; with ρ_a derived
        from p_a and θ_a this equals π n r⁴/(8 μ L V).
        """
        theta = self.ambient.temperature_k if theta_k is None else theta_k
        mu = viscosity_pa_s(theta, self.gas)
        r_s = flow_resistance(self.device.tube, mu, self.ambient.pressure_pa, self.ambient.density_kg_m3)
        return rate_coefficient(r_s, self.device.volume_m3, self.ambient.temperature_k, self.gas)


def load_config(path: Path | str) -> Config:
    """Read and validate a config file; raises ConfigError naming the key path.

    The file is read with a bounded read (at most :data:`~rtrate.textfiles.CONFIG_MAX_BYTES`)
    and must be UTF-8.
    """
    path = Path(path)
    try:
        data = read_bounded(path, CONFIG_MAX_BYTES, "a config file")
        text = decode_utf8(data)
    except OSError as err:
        raise ConfigError("", f"cannot read config file {path}: {err.strerror or err}") from err
    except ValueError as err:
        raise ConfigError("", f"cannot read config file {path}: {err}") from None
    return parse_config(text, source=path)


def parse_config(text: str, source: Path | None = None) -> Config:
    """Validate YAML text; relative paths resolve against ``source``'s directory (else cwd).

    An empty document (nothing but comments, or null) is an error, not "all defaults": a
    config that says nothing is more likely a truncated or wrong file than a choice.
    """
    where = str(source) if source else "<config>"
    try:
        document = load_yaml(text)
        if document is None:
            raise ConfigError("", "the config is empty (expected a mapping of sections, at "
                              "least 'version: 1')")
        base_dir = source.resolve().parent if source else Path.cwd()
        return _parse_root(Section(document, ""), base_dir, source)
    except ConfigError as err:
        raise ConfigError(err.key_path, f"{err.detail} (in {where})") from None


def _parse_root(root: Section, base_dir: Path, source: Path | None) -> Config:
    version = root.integer("version", 1, min_value=1, max_value=1)
    del version
    gas = _parse_gas(root.section("gas"))
    ambient = _parse_ambient(root.section("ambient"), gas)
    device = _parse_device(root.section("device"))
    can = _parse_can(root.section("can"), base_dir)
    timing = _parse_timing(root.section("timing"))
    estimator = _parse_estimator(root.section("estimator"))
    log_level = root.choice("log_level", LOG_LEVELS, "info")
    root.done()
    return Config(source, device, gas, ambient, can, timing, estimator, log_level)


def _parse_gas(s: Section) -> Gas:
    gas = Gas(
        # bounds of real gases (R: SF6 57 to H2 4124 J/(kg·K)), so that no product or
        # quotient of them under- or overflows
        gas_constant_j_kg_k=s.number("gas_constant_j_kg_k", 287.0, min_value=20.0, max_value=5000.0, unit="J/(kg·K)"),
        cv_j_kg_k=s.number("cv_j_kg_k", 718.0, min_value=100.0, max_value=20000.0, unit="J/(kg·K)"),
        sutherland_mu0_pa_s=s.number("sutherland_mu0_pa_s", 1.716e-5, min_value=1e-7, max_value=1e-3, unit="Pa·s"),
        sutherland_t0_k=s.number("sutherland_t0_k", 273.15, min_value=100.0, max_value=1000.0, unit="K"),
        sutherland_c_k=s.number("sutherland_c_k", 110.4, min_value=0.0, max_value=2000.0, unit="K"),
    )
    s.done()
    return gas


def _parse_ambient(s: Section, gas: Gas) -> AmbientConfig:
    pressure = s.number("pressure_pa", 101325.0, min_value=5e4, max_value=1.2e5, unit="Pa")
    temperature = s.number("temperature_k", 293.0, min_value=223.0, max_value=373.0, unit="K")
    explicit = s.optional_number("density_kg_m3", min_value=0.5, max_value=2.0, unit="kg/m³")
    s.done()
    derived = ambient_density_kg_m3(pressure, temperature, gas)
    return AmbientConfig(pressure, temperature, explicit if explicit else derived, explicit is not None)


def _parse_device(s: Section) -> DeviceConfig:
    volume = s.number("container_volume_m3", 4.0e-5, min_value=1e-7, max_value=1e-2, unit="m³")
    tube = Tube(
        channels=s.integer("tube_channels", 54, min_value=1, max_value=10000),
        radius_m=s.number("tube_radius_m", 0.4e-3, min_value=1e-5, max_value=5e-3, unit="m"),
        length_m=s.number("tube_length_m", 0.100, min_value=1e-3, max_value=2.0, unit="m"),
    )
    device = DeviceConfig(
        volume_m3=volume,
        tube=tube,
        # > 0: the Kalman filter's state holds ln(h_i·S_i); an adiabatic container is not one
        heat_transfer_w_k=s.number("heat_transfer_w_k", 1.12, min_value=1e-3, max_value=1e4, unit="W/K"),
        pi_max_pa=s.number("pi_max_pa", 8.0e5, min_value=1.2e5, max_value=1.285e6, unit="Pa"),
        pd_full_scale_pa=s.number("pd_full_scale_pa", 5000.0, min_value=10.0, max_value=32000.0, unit="Pa"),
        max_rate_pa_s=s.number("max_rate_pa_s", 2.0e6, min_value=1e3, max_value=3.2e7, unit="Pa/s"),
        max_time_constant_s=s.number("max_time_constant_s", 0.05, min_value=1e-5, max_value=10.0, unit="s"),
        max_reynolds=s.number("max_reynolds", 2000.0, min_value=1.0, max_value=1e5),
    )
    s.done()
    return device


_DEFAULT_INPUTS = {
    "p_i": ("PI_SENSOR", "PI_Pressure", "PI_Counter", "PI_CRC", 0xFF50),
    "p_d": ("PD_SENSOR", "PD_Pressure", "PD_Counter", "PD_CRC", 0xFF51),
    "theta_i": ("TI_SENSOR", "TI_Temperature", "TI_Counter", "TI_CRC", 0xFF52),
}


def _parse_input(s: Section, name: str) -> InputConfig:
    message, signal, counter, crc, data_id = _DEFAULT_INPUTS[name]
    e2e = s.boolean("e2e", True)
    parsed = InputConfig(
        name=name,
        message=s.string("message", message),
        signal=s.string("signal", signal),
        counter_signal=s.string("counter_signal", counter) if e2e else s.optional_string("counter_signal"),
        crc_signal=s.string("crc_signal", crc) if e2e else s.optional_string("crc_signal"),
        e2e=e2e,
        data_id=s.integer("data_id", data_id, min_value=0, max_value=0xFFFF),
    )
    s.done()
    return parsed


def _parse_output(s: Section, message: str, data_id: int) -> OutputConfig:
    out = OutputConfig(
        message=s.string("message", message),
        e2e=s.boolean("e2e", True),
        data_id=s.integer("data_id", data_id, min_value=0, max_value=0xFFFF),
    )
    s.done()
    return out


def _parse_can(s: Section, base_dir: Path) -> CanConfig:
    interface = s.string("interface", "socketcan")
    channel = check_channel(s.raw("channel", "can0"), interface, s.key_path("channel"))
    bitrate_raw = s.raw("bitrate")
    bitrate = None
    if bitrate_raw is not None:
        if isinstance(bitrate_raw, bool) or not isinstance(bitrate_raw, int) or not 10_000 <= bitrate_raw <= 1_000_000:
            raise ConfigError(s.key_path("bitrate"), f"expected an integer bit/s in 10000..1000000 or null, got {bitrate_raw!r}")
        bitrate = bitrate_raw
    dbc = Path(s.string("dbc", "../dbc/rtrate.dbc"))
    dbc_path = dbc if dbc.is_absolute() else (base_dir / dbc).resolve()
    inputs = s.section("inputs")
    p_i = _parse_input(inputs.section("p_i"), "p_i")
    p_d = _parse_input(inputs.section("p_d"), "p_d")
    theta_i = None
    theta_section = inputs.section("theta_i")
    if theta_section.boolean("enabled", False):
        theta_i = _parse_input(theta_section, "theta_i")
    else:
        for key in ("message", "signal", "counter_signal", "crc_signal", "e2e", "data_id"):
            theta_section.raw(key)
        theta_section.done()
    inputs.done()
    outputs = s.section("outputs")
    brake_rate = _parse_output(outputs.section("brake_rate"), "BRAKE_RATE", 0xFF60)
    diag = _parse_output(outputs.section("diag"), "RTRATE_DIAG", 0xFF61)
    outputs.done()
    receive_own = s.boolean("receive_own_messages", False)
    kernel_keepalives = s.boolean("kernel_keepalives", True)
    s.done()
    return CanConfig(interface, channel, bitrate, dbc_path, p_i, p_d, theta_i, brake_rate, diag,
                     receive_own, kernel_keepalives)


IFNAMSIZ = 16  # Linux network interface names: at most 15 bytes and the NUL


def check_channel(value: object, interface: str, key: str) -> str:
    """The channel name ``value`` given at ``key`` for python-can's ``interface``.

    A string (or a non-negative integer channel number, as some interfaces number them)
    without whitespace or control characters; for SocketCAN a valid Linux interface name
    (1 to 15 bytes, no ``/``, not ``.`` or ``..``). ConfigError naming ``key`` otherwise.
    """
    if isinstance(value, int) and not isinstance(value, bool) and value >= 0:
        value = str(value)
    if not isinstance(value, str):
        raise ConfigError(key, f"expected a channel name (a string), got {describe(value)}")
    if not value or len(value) > 64 or any(ch.isspace() or not ch.isprintable() for ch in value):
        raise ConfigError(key, "expected a channel name of 1 to 64 characters without spaces "
                          f"or control characters, got {shown(value)}")
    if interface == "socketcan" and (len(value.encode()) >= IFNAMSIZ or "/" in value
                                     or value in (".", "..")):
        raise ConfigError(key, "expected a network interface name (at most 15 bytes, no '/', "
                          f"not '.' or '..') for interface socketcan, got {shown(value)}")
    return value


def _parse_timing(s: Section) -> TimingConfig:
    timing = TimingConfig(
        max_skew_s=s.number("max_skew_s", 0.002, min_value=0.0, max_value=0.1, exclusive_min=True, unit="s"),
        stale_timeout_s=s.number("stale_timeout_s", 0.005, min_value=0.0, max_value=10.0, exclusive_min=True, unit="s"),
        keepalive_period_s=s.number("keepalive_period_s", 0.010, min_value=0.001, max_value=10.0, unit="s"),
        diag_period_s=s.number("diag_period_s", 0.100, min_value=0.01, max_value=60.0, unit="s"),
        temperature_stale_s=s.number("temperature_stale_s", 0.5, min_value=0.0, max_value=60.0, exclusive_min=True, unit="s"),
        timestamp_jump_s=s.number("timestamp_jump_s", 1.0, min_value=0.01, max_value=3600.0, unit="s"),
        shed_after_s=s.number("shed_after_s", 0.1, min_value=0.0, max_value=60.0, exclusive_min=True, unit="s"),
    )
    s.done()
    if timing.max_skew_s >= timing.stale_timeout_s:
        raise ConfigError("timing.max_skew_s", f"expected less than timing.stale_timeout_s ({timing.stale_timeout_s:g} s), got {timing.max_skew_s:g}")
    if not timing.stale_timeout_s < timing.shed_after_s < timing.timestamp_jump_s:
        raise ConfigError("timing.shed_after_s", f"expected more than timing.stale_timeout_s ({timing.stale_timeout_s:g} s) and less than timing.timestamp_jump_s ({timing.timestamp_jump_s:g} s), got {timing.shed_after_s:g}")
    return timing


def _parse_estimator(s: Section) -> EstimatorConfig:
    from rtrate.estimators.kalman.params import parse_kalman_config

    kind = s.choice("kind", ESTIMATORS, "isothermal")
    rate_output = s.optional_string("rate_output")
    if rate_output is not None and rate_output not in RATE_OUTPUTS:
        raise ConfigError(s.key_path("rate_output"), f"expected one of {', '.join(RATE_OUTPUTS)}, got {rate_output!r}")
    iso = s.section("isothermal")
    isothermal = IsothermalConfig(min_p_i_pa=iso.number("min_p_i_pa", 2.0e4, min_value=0.0, max_value=2e5, unit="Pa"))
    iso.done()
    kalman = parse_kalman_config(s.section("kalman"))
    s.done()
    return EstimatorConfig(kind, rate_output, isothermal, kalman)
