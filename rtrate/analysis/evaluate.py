"""Accuracy of published estimates against a simulator's truth (`rtrate evaluate`, demo, bench).

Errors are taken at each BRAKE_RATE frame's timestamp (what the EBS controller sees,
latency included) against the true dp_b/dt interpolated there, and expressed as % of
the scenario's peak |dp_b/dt| outside the switching transients. The ``masked`` figures leave out the ``mask_s`` after
each valve switching instant, where the true rate jumps faster than a 1 kHz sensor pair
can follow.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from rtrate.errors import RtrateError

PUBLISHED = ("VALID", "DEGRADED")


@dataclass(frozen=True, slots=True)
class Truth:
    """The simulator's truth table (log clock) and its valve switching instants."""

    t_s: np.ndarray
    dpb_dt_pa_s: np.ndarray
    dpi_dt_pa_s: np.ndarray
    p_b_pa: np.ndarray
    theta_i_k: np.ndarray
    switch_times_s: np.ndarray


@dataclass(frozen=True, slots=True)
class Accuracy:
    """Error figures of one estimate series, in % of peak |dp_b/dt| unless stated."""

    samples: int
    published: int
    availability: float  # share of estimate rows that are VALID or DEGRADED
    rms_pct: float
    p99_pct: float
    max_pct: float
    rms_masked_pct: float
    p99_masked_pct: float
    peak_rate_kpa_s: float
    pressure_rms_kpa: float
    mask_ms: float = 5.0  # what the masked figures leave out after each valve switch

    def to_dict(self) -> dict[str, float]:
        """JSON-ready figures."""
        return asdict(self)

    def format(self) -> str:
        """One human paragraph."""
        return (
            f"accuracy against truth (peak |dp_b/dt| = {self.peak_rate_kpa_s:.0f} kPa/s):\n"
            f"  RMS error      {self.rms_pct:6.2f} % of peak   ({self.rms_masked_pct:.2f} % "
            f"without the {self.mask_ms:g} ms after valve switching)\n"
            f"  p99 |error|    {self.p99_pct:6.2f} % of peak   ({self.p99_masked_pct:.2f} % masked)\n"
            f"  max |error|    {self.max_pct:6.2f} % of peak\n"
            f"  pressure RMS   {self.pressure_rms_kpa:6.3f} kPa\n"
            f"  availability   {self.availability * 100:6.2f} % of {self.samples} estimates"
        )


_TRUTH_COLUMNS = ("t_s", "dpb_dt_pa_s", "dpi_dt_pa_s", "p_b_pa", "theta_i_k")


def load_truth(truth_csv: Path) -> Truth:
    """Read a truth CSV written by `rtrate simulate` and its ``.meta.json`` sidecar.

    RtrateError naming the file (and line) for an unreadable or empty file, a missing
    column, a row that is not finite numbers, times that do not increase, a bad sidecar.
    """
    columns: list[list[float]] = [[] for _ in _TRUTH_COLUMNS]
    try:
        with truth_csv.open(newline="", encoding="utf-8") as fh:
            reader = csv.reader(fh)
            header = [name.strip() for name in next(reader, [])]
            if not header:
                raise RtrateError(f"{truth_csv}: empty file (expected a truth CSV written by "
                                  f"rtrate simulate, with columns {', '.join(_TRUTH_COLUMNS)})")
            missing = [n for n in _TRUTH_COLUMNS if n not in header]
            if missing:
                raise RtrateError(f"{truth_csv}: truth CSV lacks column(s) {', '.join(missing)}")
            where = [header.index(n) for n in _TRUTH_COLUMNS]
            for row in reader:
                if not row:
                    continue
                try:
                    values = [float(row[i]) for i in where]
                except (IndexError, ValueError):
                    values = []
                if len(values) != len(where) or not all(map(math.isfinite, values)):
                    raise RtrateError(f"{truth_csv}:{reader.line_num}: expected finite numbers in "
                                      f"{', '.join(_TRUTH_COLUMNS)}, got {','.join(row)[:80]!r}")
                if columns[0] and values[0] <= columns[0][-1]:
                    raise RtrateError(f"{truth_csv}:{reader.line_num}: t_s {values[0]!r} does not "
                                      f"increase (previous row {columns[0][-1]!r})")
                for column, value in zip(columns, values):
                    column.append(value)
    except OSError as err:
        raise RtrateError(f"{truth_csv}: cannot read truth CSV: {err.strerror or err}") from err
    except (UnicodeDecodeError, csv.Error) as err:
        raise RtrateError(f"{truth_csv}: cannot read truth CSV: {err}") from err
    if not columns[0]:
        raise RtrateError(f"{truth_csv}: truth CSV has a header but no data rows")
    t_s, dpb, dpi, p_b, theta = (np.asarray(c, dtype=float) for c in columns)
    return Truth(t_s, dpb, dpi, p_b, theta, _switch_times(truth_csv))


def _switch_times(truth_csv: Path) -> np.ndarray:
    """The valve switching instants of the truth's sidecar (none without one)."""
    meta_path = truth_csv.with_name(truth_csv.stem + ".meta.json")
    if not meta_path.exists():
        return np.zeros(0)
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
        switches = sorted(float(s["t_s"]) for s in meta.get("valve_switches", []))
    except OSError as err:
        raise RtrateError(f"{meta_path}: cannot read the truth's sidecar: {err.strerror}") from err
    except (ValueError, TypeError, KeyError, AttributeError) as err:
        raise RtrateError(f"{meta_path}: not a truth sidecar of rtrate simulate (expected "
                          f"valve_switches: [{{t_s: ...}}, ...]): {err!r}") from err
    if not all(map(math.isfinite, switches)):
        raise RtrateError(f"{meta_path}: valve_switches: expected finite times")
    return np.asarray(switches, dtype=float)


@dataclass(frozen=True, slots=True)
class Estimates:
    """Estimate rows of a replay CSV (keep-alive rows without a measurement left out)."""

    t_s: np.ndarray
    rate_pa_s: np.ndarray  # NaN where no value was published
    pressure_pa: np.ndarray
    published: np.ndarray  # bool: VALID or DEGRADED


REPLAY_COLUMNS = ("t_s", "p_i_kpa", "p_d_kpa", "p_b_kpa", "dpdt_kpa_s", "temperature_c", "status")


def load_estimates(replay_csv: Path) -> Estimates:
    """Read a replay CSV (`rtrate replay --csv`); RtrateError naming the file and line."""
    t, rate, pressure, ok = [], [], [], []
    try:
        with replay_csv.open(newline="", encoding="utf-8") as fh:
            reader = csv.DictReader(fh)
            missing = [c for c in REPLAY_COLUMNS if c not in (reader.fieldnames or ())]
            if missing:
                raise RtrateError(
                    f"{replay_csv}: not a replay CSV (`rtrate replay --csv`): line 1 lacks the "
                    f"column{'s' if len(missing) > 1 else ''} {', '.join(missing)}")
            for row in reader:
                if None in row or None in row.values():  # a long row's rest / a short row's gaps
                    raise RtrateError(f"{replay_csv}:{reader.line_num}: expected "
                                      f"{len(reader.fieldnames or ())} columns as in line 1")
                try:
                    if not row["p_d_kpa"]:
                        continue  # keep-alive: no measurement behind it
                    t.append(float(row["t_s"]))
                    rate.append(float(row["dpdt_kpa_s"]) * 1e3 if row["dpdt_kpa_s"] else np.nan)
                    pressure.append(float(row["p_b_kpa"]) * 1e3 if row["p_b_kpa"] else np.nan)
                    ok.append(row["status"] in PUBLISHED)
                except ValueError as err:
                    raise RtrateError(f"{replay_csv}:{reader.line_num}: expected numbers in "
                                      f"t_s, dpdt_kpa_s, p_b_kpa ({err})") from err
    except (OSError, UnicodeDecodeError) as err:
        raise RtrateError(f"{replay_csv}: cannot read replay CSV: {err}") from err
    return Estimates(np.asarray(t), np.asarray(rate), np.asarray(pressure), np.asarray(ok, dtype=bool))


def switch_mask(t_s: np.ndarray, switch_times_s: np.ndarray, mask_s: float) -> np.ndarray:
    """True where ``t_s`` lies within ``mask_s`` after a switching instant."""
    if switch_times_s.size == 0:
        return np.zeros(t_s.shape, dtype=bool)
    idx = np.searchsorted(switch_times_s, t_s, side="right") - 1
    last = np.where(idx >= 0, switch_times_s[np.clip(idx, 0, None)], -np.inf)
    return (t_s - last) < mask_s


def accuracy(estimates: Estimates, truth: Truth, mask_s: float = 0.005) -> Accuracy:
    """Error figures of ``estimates`` against ``truth`` (``mask_s``: finite, >= 0)."""
    if not (math.isfinite(mask_s) and mask_s >= 0.0):
        raise RtrateError(f"mask: expected a finite time >= 0 s, got {mask_s!r}")
    # the peak outside the switching transients: right at a valve switch the chamber's
    # rate spikes for a fraction of a millisecond, which is no fair scale for the error
    settled = ~switch_mask(truth.t_s, truth.switch_times_s, mask_s)
    peak = float(np.max(np.abs(truth.dpb_dt_pa_s[settled if np.any(settled) else slice(None)])))
    if peak <= 0.0:
        raise RtrateError("truth has no pressure change (peak |dp_b/dt| = 0): nothing to compare")
    inside = (estimates.t_s >= truth.t_s[0]) & (estimates.t_s <= truth.t_s[-1])
    use = estimates.published & inside & np.isfinite(estimates.rate_pa_s)
    if not np.any(use):
        raise RtrateError("no published estimate lies within the truth's time span")
    t = estimates.t_s[use]
    err = (estimates.rate_pa_s[use] - np.interp(t, truth.t_s, truth.dpb_dt_pa_s)) / peak * 100.0
    keep = ~switch_mask(t, truth.switch_times_s, mask_s)
    err_masked = err[keep] if np.any(keep) else err
    p_err = estimates.pressure_pa[use] - np.interp(t, truth.t_s, truth.p_b_pa)
    total = int(np.count_nonzero(inside))
    return Accuracy(
        samples=total,
        published=int(use.sum()),
        availability=float(use.sum()) / total if total else 0.0,
        rms_pct=float(np.sqrt(np.mean(err**2))),
        p99_pct=float(np.percentile(np.abs(err), 99)),
        max_pct=float(np.max(np.abs(err))),
        rms_masked_pct=float(np.sqrt(np.mean(err_masked**2))),
        p99_masked_pct=float(np.percentile(np.abs(err_masked), 99)),
        peak_rate_kpa_s=peak / 1e3,
        pressure_rms_kpa=float(np.sqrt(np.mean(p_err**2))) / 1e3,
        mask_ms=mask_s * 1e3,
    )
