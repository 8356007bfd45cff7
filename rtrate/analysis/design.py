"""Device design check (`rtrate design`): the paper's design figures and limits (§2.2)."""

from __future__ import annotations

from dataclasses import asdict, dataclass

from rtrate.config.model import Config
from rtrate.physics import (
    differential_pressure_pa,
    flow_resistance,
    rate_at_reynolds,
    reynolds_at_rate,
    time_constant_s,
    viscosity_pa_s,
)

EXIT_DESIGN_OUT_OF_LIMITS = 3  # `rtrate design` exit status when a limit is violated


@dataclass(frozen=True, slots=True)
class DesignReport:
    """Figures of a device design at ambient temperature (SI units)."""

    volume_m3: float
    tube_channels: int
    tube_radius_m: float
    tube_length_m: float
    viscosity_pa_s: float
    flow_resistance_rs: float  # r_s of eq. 8, Pa²·s/kg
    rate_coefficient_k: float  # K of dp_i/dt = K p_i p_d, 1/(Pa·s)
    time_constant_at_pa_s: float  # T at p_i = p_a (largest)
    time_constant_at_pi_max_s: float
    pi_max_pa: float
    max_rate_pa_s: float
    reynolds_at_max_rate: float
    pd_at_max_rate_pa_at_pa: float  # p_d at the maximum rate and p_i = p_a (largest)
    pd_at_max_rate_pa_at_pi_max: float
    rate_at_laminar_limit_pa_s: float  # rate at which Re reaches the limit
    time_constant_ok: bool
    reynolds_ok: bool
    pd_range_ok: bool
    limits: dict[str, float]

    @property
    def ok(self) -> bool:
        """True when every limit is met."""
        return self.time_constant_ok and self.reynolds_ok and self.pd_range_ok

    def to_dict(self) -> dict[str, object]:
        """JSON-ready dictionary, with the verdict."""
        data = asdict(self)
        data["ok"] = self.ok
        return data


def design_report(config: Config, max_rate_pa_s: float | None = None) -> DesignReport:
    """Compute the design figures of ``config``'s device."""
    device = config.device
    ambient = config.ambient
    gas = config.gas
    theta = ambient.temperature_k
    rate = device.max_rate_pa_s if max_rate_pa_s is None else max_rate_pa_s
    mu = viscosity_pa_s(theta, gas)
    r_s = flow_resistance(device.tube, mu, ambient.pressure_pa, ambient.density_kg_m3)
    k = config.rate_coefficient_per_pa_s()
    t_pa = time_constant_s(ambient.pressure_pa, k)
    t_top = time_constant_s(device.pi_max_pa, k)
    re = reynolds_at_rate(rate, device.tube, device.volume_m3, theta, gas)
    pd_pa = differential_pressure_pa(rate, ambient.pressure_pa, k)
    pd_top = differential_pressure_pa(rate, device.pi_max_pa, k)
    rate_limit = rate_at_reynolds(device.max_reynolds, device.tube, device.volume_m3, theta, gas)
    return DesignReport(
        volume_m3=device.volume_m3,
        tube_channels=device.tube.channels,
        tube_radius_m=device.tube.radius_m,
        tube_length_m=device.tube.length_m,
        viscosity_pa_s=mu,
        flow_resistance_rs=r_s,
        rate_coefficient_k=k,
        time_constant_at_pa_s=t_pa,
        time_constant_at_pi_max_s=t_top,
        pi_max_pa=device.pi_max_pa,
        max_rate_pa_s=rate,
        reynolds_at_max_rate=re,
        pd_at_max_rate_pa_at_pa=pd_pa,
        pd_at_max_rate_pa_at_pi_max=pd_top,
        rate_at_laminar_limit_pa_s=rate_limit,
        time_constant_ok=t_pa < device.max_time_constant_s,
        reynolds_ok=re < device.max_reynolds,
        pd_range_ok=abs(pd_pa) <= device.pd_full_scale_pa,
        limits={
            "max_time_constant_s": device.max_time_constant_s,
            "max_reynolds": device.max_reynolds,
            "pd_full_scale_pa": device.pd_full_scale_pa,
        },
    )


def format_report(report: DesignReport) -> str:
    """Human-readable design summary (kPa, kPa/s, ms on the screen)."""

    def verdict(ok: bool) -> str:
        return "ok" if ok else "VIOLATED"

    lines = [
        "rtrate device design",
        f"  container V            {report.volume_m3 * 1e6:.3f} cm³",
        (f"  tube                   n = {report.tube_channels}, "
         f"r = {report.tube_radius_m * 1e3:.3f} mm, L = {report.tube_length_m * 1e3:.1f} mm"),
        f"  viscosity μ(θ_a)       {report.viscosity_pa_s:.4e} Pa·s",
        f"  flow resistance r_s    {report.flow_resistance_rs:.4e} Pa²·s/kg   (eq. 8)",
        f"  rate coefficient K     {report.rate_coefficient_k:.4e} 1/(Pa·s)  (dp_i/dt = K p_i p_d)",
        (f"  time constant T        {report.time_constant_at_pa_s * 1e3:.3f} ms at p_a, "
         f"{report.time_constant_at_pi_max_s * 1e3:.3f} ms at {report.pi_max_pa / 1e3:.0f} kPa"
         f"   limit {report.limits['max_time_constant_s'] * 1e3:.1f} ms: "
         f"{verdict(report.time_constant_ok)}"),
        f"  at max rate            {report.max_rate_pa_s / 1e3:.0f} kPa/s:",
        (f"    Reynolds number      {report.reynolds_at_max_rate:.0f}"
         f"   limit {report.limits['max_reynolds']:.0f}: {verdict(report.reynolds_ok)}"),
        (f"    differential p_d     {report.pd_at_max_rate_pa_at_pa / 1e3:.3f} kPa at p_a, "
         f"{report.pd_at_max_rate_pa_at_pi_max / 1e3:.3f} kPa at {report.pi_max_pa / 1e3:.0f} kPa"
         f"   sensor ±{report.limits['pd_full_scale_pa'] / 1e3:.3f} kPa: "
         f"{verdict(report.pd_range_ok)}"),
        (f"  laminar up to          {report.rate_at_laminar_limit_pa_s / 1e3:.0f} kPa/s "
         f"(Re = {report.limits['max_reynolds']:.0f})"),
        f"  verdict                {'within limits' if report.ok else 'OUTSIDE LIMITS'}",
    ]
    return "\n".join(lines)
