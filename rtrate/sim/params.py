"""The simulator's parameters: one frozen dataclass per part, SI units in the key names.

Defaults are the paper's final device (Hu et al. 2022, §4: V = 4.0e-5 m³, n = 54,
r = 0.4 mm, L = 100 mm, h_i·S_i = 10 × 0.112 W/K) and its Table 1 brake chamber; the
choices the paper leaves open are marked "chosen" and justified in docs/SIMULATOR.md.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from rtrate.config.schema import (
    check_number,
    choice,
    custom,
    fail,
    flag,
    integer,
    number,
    section,
    text,
)
from rtrate.errors import ScenarioError

DEFAULT_T0_S = 1_700_000_000.0  # log timestamp of simulation time 0 (fixed: same bytes)
VALVE_STATES = ("hold", "apply", "exhaust")
HOLD, APPLY, EXHAUST = 0, 1, 2  # valve state codes, indices into VALVE_STATES
MAX_EXTENDED_ID = 0x1FFFFFFF
TUBE_GAS_MODES = ("upstream", "ambient", "ntu")  # gas temperature in and out of the tube


def scenario_error(path: str, message: str) -> ScenarioError:
    """The schema's errors for scenarios (rtrate.config.schema.ErrorFactory)."""
    return ScenarioError(f"{path}: {message}" if path else message)


def _fail(path: str, value: Any, expected: str) -> Exception:
    return fail(path, value, expected, scenario_error)


def _number(value: Any, path: str, meta: dict[str, Any]) -> float | None:
    return check_number(value, path, meta, scenario_error)


def _pairs(value: Any, path: str, what: str) -> list[Any]:
    if not isinstance(value, list):
        raise _fail(path, value, f"a list of {what}")
    for index, item in enumerate(value):
        if not isinstance(item, list) or len(item) != 2:
            raise _fail(f"{path}[{index}]", item, f"a pair {what}")
    return value


def parse_schedule(value: Any, path: str) -> tuple[tuple[float, str], ...]:
    """A valve schedule: list of [time_s, state], times strictly increasing."""
    out: list[tuple[float, str]] = []
    for index, (t_raw, state) in enumerate(_pairs(value, path, "[time_s, state]")):
        item = f"{path}[{index}]"
        t_s = _number(t_raw, f"{item}[0]", {"lo": 0.0, "unit": "s"})
        assert t_s is not None
        if out and t_s <= out[-1][0]:
            raise _fail(f"{item}[0]", t_raw, f"a time after {out[-1][0]:g} s (strictly increasing)")
        if not isinstance(state, str) or state not in VALVE_STATES:
            raise _fail(f"{item}[1]", state, f"one of {', '.join(VALVE_STATES)}")
        out.append((t_s, state))
    return tuple(out)


def parse_outages(value: Any, path: str) -> tuple[tuple[float, float], ...]:
    """Outage windows: list of [start_s, duration_s]."""
    out: list[tuple[float, float]] = []
    for index, (start, duration) in enumerate(_pairs(value, path, "[start_s, duration_s]")):
        item = f"{path}[{index}]"
        s = _number(start, f"{item}[0]", {"lo": 0.0, "unit": "s"})
        d = _number(duration, f"{item}[1]", {"lo": 0.0, "lo_open": True, "unit": "s"})
        assert s is not None and d is not None
        out.append((s, d))
    return tuple(out)


def parse_messages(value: Any, path: str) -> tuple[tuple[int, float], ...]:
    """Background messages: list of [29-bit id, period_s]."""
    out: list[tuple[int, float]] = []
    for index, (can_id, period) in enumerate(_pairs(value, path, "[id, period_s]")):
        item = f"{path}[{index}]"
        if isinstance(can_id, bool) or not isinstance(can_id, int) or not (
            0 <= can_id <= MAX_EXTENDED_ID
        ):
            raise _fail(f"{item}[0]", can_id, "a 29-bit identifier 0..0x1FFFFFFF")
        p = _number(period, f"{item}[1]", {"lo": 1e-3, "hi": 10.0, "unit": "s"})
        assert p is not None
        out.append((can_id, p))
    return tuple(out)


@dataclass(frozen=True, slots=True)
class GasParams:
    """Working gas (dry air): ideal gas constants and Sutherland viscosity."""

    r_j_kg_k: float = number(287.0, 100.0, 5000.0, unit="J/(kg K)")  # Table 1
    cv_j_kg_k: float = number(718.0, 100.0, 20000.0, unit="J/(kg K)")  # Table 1
    mu_ref_pa_s: float = number(1.716e-5, 1e-6, 1e-4, unit="Pa s")  # Sutherland, air
    t_ref_k: float = number(273.15, 100.0, 500.0, unit="K")
    sutherland_k: float = number(110.4, 0.0, 1000.0, unit="K")


@dataclass(frozen=True, slots=True)
class AmbientParams:
    """Atmosphere around the brake and the device (exhaust sink, heat sink)."""

    pressure_pa: float = number(101325.0, 5e4, 1.2e5, unit="Pa")
    temperature_k: float = number(293.0, 230.0, 360.0, unit="K")  # Table 1 θ_a


@dataclass(frozen=True, slots=True)
class SupplyParams:
    """Air supply upstream of the apply valve (absolute pressure; paper: 0.6 MPa gauge)."""

    pressure_pa: float = number(701325.0, 1.1e5, 1.25e6, unit="Pa")
    temperature_k: float = number(293.0, 230.0, 360.0, unit="K")


@dataclass(frozen=True, slots=True)
class PortParams:
    """One valve path by ISO 6358: sonic conductance C and critical pressure ratio b."""

    conductance_m3_s_pa: float = number(2.2e-8, 0.0, 1e-6, lo_open=True, unit="m3/(s Pa)")
    critical_ratio: float = number(0.38, 0.0, 0.95)


@dataclass(frozen=True, slots=True)
class ValveParams:
    """The brake valve: apply path (supply→chamber), exhaust path, and its schedule."""

    apply: PortParams = section(PortParams)
    exhaust: PortParams = section(PortParams)
    ref_density_kg_m3: float = number(1.185, 0.5, 2.0, unit="kg/m3")  # ISO 6358 ANR ρ0
    ref_temperature_k: float = number(293.15, 200.0, 400.0, unit="K")  # ISO 6358 T0
    laminar_ratio: float = number(0.999, 0.95, 0.99999)  # chosen: linear law above it
    schedule: tuple[tuple[float, str], ...] = custom(
        ((0.05, "apply"), (0.65, "hold"), (0.8, "exhaust")), parse_schedule)


@dataclass(frozen=True, slots=True)
class ChamberParams:
    """Brake chamber (Table 1) plus the push-rod load the paper leaves open (chosen)."""

    d_outer_m: float = number(0.21, 0.01, 1.0, unit="m")  # D_b
    d_inner_m: float = number(0.16, 0.0, 1.0, unit="m")  # d_b
    x0_m: float = number(0.0027, 0.0, 0.1, lo_open=True, unit="m")  # x_b0
    stroke_m: float = number(0.08, 0.0, 0.3, lo_open=True, unit="m")  # s_b
    mass_kg: float = number(0.53, 0.0, 20.0, lo_open=True, unit="kg")  # m_b
    spring_n_m: float = number(3000.0, 0.0, 1e6, unit="N/m")  # k_b
    preload_n: float = number(10.0, 0.0, 1e4, unit="N")  # F_b0
    h_w_m2_k: float = number(30.0, 0.0, 1e4, unit="W/(m2 K)")  # h_b
    area_m2: float = number(0.08, 0.0, 10.0, unit="m2")  # S_b, chosen
    piston_area_m2: float | None = number(None, 0.0, 1.0, lo_open=True, unit="m2",
                                          optional=True)  # A_bp; null: π A_b/3
    damping_n_s_m: float = number(200.0, 0.0, 1e5, unit="N s/m")  # chosen
    slack_m: float = number(0.02, 0.0, 0.3, unit="m")  # chosen: free stroke
    contact_stiffness_n_m: float = number(2.0e6, 0.0, 1e8, unit="N/m")  # chosen
    contact_damping_n_s_m: float = number(1000.0, 0.0, 1e6, unit="N s/m")  # chosen
    contact_smoothing_m: float = number(0.03, 0.0, 0.05, unit="m")  # chosen: soft engagement


@dataclass(frozen=True, slots=True)
class TubeParams:
    """Laminar flow resistance tube: n capillaries of radius r and length L."""

    channels: int = integer(54, 1, 10000)
    radius_m: float = number(4.0e-4, 0.0, 0.01, lo_open=True, unit="m")
    length_m: float = number(0.1, 0.0, 10.0, lo_open=True, unit="m")
    gas_temperature: str = choice("ntu", TUBE_GAS_MODES)
    nusselt: float = number(3.66, 0.0, 100.0, lo_open=True)  # laminar, constant wall θ
    gas_conductivity_w_m_k: float = number(0.0257, 0.001, 1.0, unit="W/(m K)")  # air, 293 K


@dataclass(frozen=True, slots=True)
class ContainerParams:
    """Isothermal container: volume and finite heat exchange h_i·S_i."""

    volume_m3: float = number(4.0e-5, 0.0, 0.1, lo_open=True, unit="m3")
    hs_w_k: float = number(1.12, 0.0, 1e5, unit="W/K")  # 10 W/(m2 K) x 0.112 m2
    isothermal: bool = flag(False)  # ideal container: θ_i held at θ_a


@dataclass(frozen=True, slots=True)
class InitialParams:
    """Initial state: chamber and container at one pressure, ambient temperature."""

    pressure_pa: float | None = number(None, 5e4, 1.25e6, unit="Pa", optional=True)


@dataclass(frozen=True, slots=True)
class IntegrationParams:
    """Fixed-step RK4 step and the truth output resolution."""

    step_s: float = number(2.0e-5, 1e-7, 1e-4, unit="s")
    truth_step_s: float = number(1.0e-4, 1e-6, 0.01, unit="s")


@dataclass(frozen=True, slots=True)
class PressureSensorParams:
    """A pressure sensor sending one CAN frame per sample (defaults: PD sensor)."""

    period_s: float = number(1e-3, 1e-4, 1.0, unit="s")
    phase_s: float | None = number(None, 0.0, 1.0, unit="s", optional=True)  # null: random
    latency_s: float = number(2.0e-4, 0.0, 0.1, unit="s")
    jitter_s: float = number(5.0e-5, 0.0, 0.1, unit="s")
    clock_ppm: float = number(0.0, -1e4, 1e4, unit="ppm")
    noise_pa: float = number(2.0, 0.0, 1e5, unit="Pa")
    adc_bits: int = integer(16, 4, 32)
    adc_min_pa: float = number(-35000.0, -2e6, 2e6, unit="Pa")
    adc_max_pa: float = number(35000.0, -2e6, 2e6, unit="Pa")
    offset_pa: float = number(0.0, -1e5, 1e5, unit="Pa")
    drift_pa_s: float = number(0.0, -1e4, 1e4, unit="Pa/s")
    loss_probability: float = number(0.0, 0.0, 1.0)
    outages: tuple[tuple[float, float], ...] = custom((), parse_outages)


@dataclass(frozen=True, slots=True)
class TemperatureSensorParams:
    """The optional slow container gas temperature sensor (TI_SENSOR)."""

    enabled: bool = flag(True)
    period_s: float = number(0.1, 1e-3, 10.0, unit="s")
    phase_s: float | None = number(None, 0.0, 10.0, unit="s", optional=True)
    latency_s: float = number(2.0e-4, 0.0, 0.1, unit="s")
    jitter_s: float = number(5.0e-5, 0.0, 0.1, unit="s")
    time_constant_s: float = number(2.0, 0.0, 100.0, unit="s")
    noise_k: float = number(0.05, 0.0, 10.0, unit="K")
    offset_k: float = number(0.0, -50.0, 50.0, unit="K")
    loss_probability: float = number(0.0, 0.0, 1.0)
    outages: tuple[tuple[float, float], ...] = custom((), parse_outages)


@dataclass(frozen=True, slots=True)
class SensorsParams:
    """The three sensors of the device."""

    pi: PressureSensorParams = section(PressureSensorParams, noise_pa=30.0, adc_min_pa=0.0,
                                       adc_max_pa=1.2e6)
    pd: PressureSensorParams = section(PressureSensorParams)
    ti: TemperatureSensorParams = section(TemperatureSensorParams)


DEFAULT_BACKGROUND = (
    (0x0CF00400, 0.01),  # EEC1 from the engine (SA 0x00), 10 ms
    (0x0CF00203, 0.01),  # ETC1 from the transmission (SA 0x03), 10 ms
    (0x18F0010B, 0.1),  # EBC1 from the brake controller (SA 0x0B), 100 ms
    (0x18FEF100, 0.1),  # CCVS (SA 0x00), 100 ms
    (0x18FEBF0B, 0.1),  # EBC2 wheel speeds (SA 0x0B), 100 ms
)


@dataclass(frozen=True, slots=True)
class BackgroundParams:
    """Unrelated traffic on other identifiers (random payloads)."""

    enabled: bool = flag(True)
    messages: tuple[tuple[int, float], ...] = custom(DEFAULT_BACKGROUND, parse_messages)


@dataclass(frozen=True, slots=True)
class NominalParams:
    """What the estimator under test is configured with (null: the true value)."""

    volume_m3: float | None = number(None, 0.0, 0.1, lo_open=True, unit="m3", optional=True)
    channels: int | None = integer(None, 1, 10000, optional=True)
    radius_m: float | None = number(None, 0.0, 0.01, lo_open=True, unit="m", optional=True)
    length_m: float | None = number(None, 0.0, 10.0, lo_open=True, unit="m", optional=True)
    hs_w_k: float | None = number(None, 0.0, 1e5, unit="W/K", optional=True)


@dataclass(frozen=True, slots=True)
class Scenario:
    """A complete, validated simulation scenario."""

    name: str = text("custom")
    description: str = text("")
    duration_s: float = number(2.0, 0.0, 600.0, lo_open=True, unit="s")
    gas: GasParams = section(GasParams)
    ambient: AmbientParams = section(AmbientParams)
    supply: SupplyParams = section(SupplyParams)
    valve: ValveParams = section(ValveParams)
    chamber: ChamberParams = section(ChamberParams)
    tube: TubeParams = section(TubeParams)
    container: ContainerParams = section(ContainerParams)
    initial: InitialParams = section(InitialParams)
    integration: IntegrationParams = section(IntegrationParams)
    sensors: SensorsParams = section(SensorsParams)
    background: BackgroundParams = section(BackgroundParams)
    nominal: NominalParams = section(NominalParams)
