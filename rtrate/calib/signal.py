"""Offline signal tools: centred Savitzky–Golay filters, runs of a mask, LS statistics.

Everything here is non-causal on purpose: a calibration looks at the whole record, so a
centred filter has no group delay and the smoothed signals stay aligned in time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
MAD_TO_SIGMA = 1.4826  # σ = 1.4826 · median|r − median r| for Gaussian noise


def savgol_coefficients(window: int, order: int, deriv: int) -> FloatArray:
    """Centred Savitzky–Golay weights for the ``deriv``-th derivative at the window centre (per sample^deriv)."""
    if window < 3 or window % 2 == 0:
        raise ValueError(f"expected an odd window of at least 3 samples, got {window}")
    if not 0 <= deriv <= order < window:
        raise ValueError(f"expected 0 <= deriv <= order < window, got {deriv}, {order}, {window}")
    half = window // 2
    j = np.arange(-half, half + 1, dtype=np.float64)
    # least-squares polynomial y(j) = Σ_q c_q j^q over the window; the centre's derivative
    # of order d is d! c_d, a fixed linear combination (row d of the pseudo-inverse)
    vander = np.vander(j, order + 1, increasing=True)
    pinv = np.linalg.pinv(vander)
    return np.asarray(pinv[deriv] * math.factorial(deriv), dtype=np.float64)


def savgol(x: FloatArray, window: int, order: int, deriv: int = 0, dt_s: float = 1.0) -> FloatArray:
    """Centred Savitzky–Golay smoothing (deriv 0) or derivative of a uniform series; NaN at the edges."""
    out = np.full(x.shape, np.nan)
    half = window // 2
    if x.size < window:
        return out
    c = savgol_coefficients(window, order, deriv)
    # y_k = Σ_j c_j x_{k+j} / dt^d
    out[half:x.size - half] = np.correlate(x, c, mode="valid") / dt_s**deriv
    return out


def spread_invalid(valid: BoolArray, half: int) -> BoolArray:
    """``valid`` with every invalid sample widened by ``half`` samples each side (a filter's reach)."""
    if half <= 0:
        return valid.copy()
    bad = (~valid).astype(np.int64)
    kernel = np.ones(2 * half + 1, dtype=np.int64)
    widened = np.convolve(bad, kernel, mode="same") > 0
    out = ~widened
    out[:half] = False
    out[valid.size - half:] = False
    return out


def runs(mask: BoolArray) -> list[tuple[int, int]]:
    """The [start, stop) index ranges where ``mask`` is True, in order."""
    if mask.size == 0:
        return []
    padded = np.concatenate(([False], mask, [False])).astype(np.int8)
    edges = np.flatnonzero(np.diff(padded))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2])]


def robust_sigma(r: FloatArray) -> float:
    """Noise level of ``r`` from its median absolute deviation (robust to outliers), same unit."""
    if r.size == 0:
        return math.nan
    return float(MAD_TO_SIGMA * np.median(np.abs(r - np.median(r))))


def autocorrelation_factor(r: FloatArray, max_lag: int) -> float:
    """Variance inflation 1 + 2 Σ ρ_k of a mean of correlated residuals (k ≤ max_lag, ≥ 1)."""
    n = r.size
    if n < 4 or max_lag < 1:
        return 1.0
    d = r - r.mean()
    var = float(d @ d)
    if var <= 0.0:
        return 1.0
    total = 1.0
    for k in range(1, min(max_lag, n // 4) + 1):
        rho = float(d[:-k] @ d[k:]) / var
        if rho <= 0.0:  # truncate at the first non-positive lag (Geyer's initial sequence)
            break
        total += 2.0 * rho
    return total


@dataclass(frozen=True, slots=True)
class LinearFit:
    """Weighted linear least squares y ≈ A·coef: estimates, standard errors and quality."""

    coef: FloatArray
    stderr: FloatArray
    cov: FloatArray
    rms: float  # weighted RMS residual, y's unit
    r_squared: float
    condition: float  # of A with unit-norm columns
    samples: int
    inflation: float  # variance factor from residual autocorrelation (≥ 1)


def weighted_lstsq(a: FloatArray, y: FloatArray, w: FloatArray | None = None,
                   max_lag: int = 0) -> LinearFit:
    """Solve min Σ w (y − A c)²; covariance s² (AᵀWA)⁻¹ · inflation, s² = Σ w r²/(N − p)."""
    n, p = a.shape
    if w is None:
        w = np.ones(n)
    sw = np.sqrt(w)
    aw = a * sw[:, None]
    yw = y * sw
    norms = np.linalg.norm(aw, axis=0)
    norms[norms == 0.0] = 1.0
    scaled = aw / norms
    coef_s, *_ = np.linalg.lstsq(scaled, yw, rcond=None)
    coef = coef_s / norms
    sv = np.linalg.svd(scaled, compute_uv=False)
    condition = float(sv[0] / sv[-1]) if sv[-1] > 0.0 else math.inf
    resid = yw - scaled @ coef_s
    dof = max(n - p, 1)
    s2 = float(resid @ resid) / dof
    inflation = autocorrelation_factor(resid, max_lag)
    if math.isfinite(condition):
        cov_s = np.linalg.inv(scaled.T @ scaled) * s2 * inflation
        cov = cov_s / np.outer(norms, norms)
    else:
        cov = np.full((p, p), math.inf)
    ybar = float(np.sum(w * y) / np.sum(w))
    sst = float(np.sum(w * (y - ybar) ** 2))
    r2 = 1.0 - float(resid @ resid) / sst if sst > 0.0 else math.nan
    rms = math.sqrt(float(resid @ resid) / float(np.sum(w)))
    return LinearFit(coef, np.sqrt(np.diag(cov)), cov, rms, r2, condition, n, inflation)
