"""Consistency statistics (Bar-Shalom): NEES, NIS, their chi-square bounds, Monte-Carlo ANEES.

NEES e^T P^-1 e ~ chi2(n) when the filter is consistent (needs truth); NIS r^T S^-1 r ~ chi2(m)
(needs none). Over M Monte-Carlo runs the average NEES times M is chi2(M n), so the two-sided
bounds of the ANEES are chi2.ppf((1 -+ p) / 2, M n) / M. Without truth a filter is judged by
its NIS per sensor (:func:`nis_summary`) and the whiteness of its normalized innovations
(:func:`whiteness`: a consistent filter's innovation sequence is white).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np
from scipy.stats import chi2

from .so3 import wrap_angle


def nees(errors: np.ndarray, covariances: np.ndarray) -> np.ndarray:
    """e^T P^-1 e for errors (N, n) and covariances (N, n, n) -> (N,)."""
    errors = np.asarray(errors, dtype=float)
    sol = np.linalg.solve(np.asarray(covariances, dtype=float), errors[..., None])[..., 0]
    return np.einsum("ni,ni->n", errors, sol)


def nis(residuals: np.ndarray, innovation_covariances: np.ndarray) -> np.ndarray:
    """r^T S^-1 r, same shapes as :func:`nees`."""
    return nees(residuals, innovation_covariances)


def chi2_interval(dof: int, probability: float = 0.95) -> tuple[float, float]:
    """Two-sided interval holding ``probability`` of a chi2(dof) variable."""
    lo = float(chi2.ppf(0.5 * (1.0 - probability), dof))
    hi = float(chi2.ppf(0.5 * (1.0 + probability), dof))
    return lo, hi


def anees_bounds(dof: int, runs: int, probability: float = 0.95) -> tuple[float, float]:
    """Bounds of the average NEES over ``runs`` Monte-Carlo runs (e.g. n = 3, M = 50:
    [2.36, 3.72])."""
    lo, hi = chi2_interval(dof * runs, probability)
    return lo / runs, hi / runs


def gate(dof: int, probability: float) -> float:
    """The chi-square gate chi2.ppf(probability, dof) (m = 3: 7.81 / 11.34 / 16.27 at
    95 / 99 / 99.9 %)."""
    return float(chi2.ppf(probability, dof))


def pose2_errors(est_xy: np.ndarray, est_yaw: np.ndarray, true_xy: np.ndarray,
                 true_yaw: np.ndarray) -> np.ndarray:
    """(x, y, yaw) errors (N, 3) = truth - estimate (yaw wrapped), in the world frame."""
    e = np.empty((len(est_yaw), 3))
    e[:, :2] = np.asarray(true_xy) - np.asarray(est_xy)
    e[:, 2] = wrap_angle(np.asarray(true_yaw) - np.asarray(est_yaw))
    return e


def autocorrelation(sequences: Sequence[tuple[np.ndarray, np.ndarray]], lags_s: Sequence[float],
                    tolerance: float = 0.25) -> np.ndarray:
    """Sample autocorrelation per column at each lag, pooled over sequences.

    sequences: (values (N, k), stamps (N,) int ns increasing) each, e.g. one log's normalized
    measurement errors; each value pairs with the value whose stamp is nearest to its own plus
    ``lag``, when that is within ``tolerance`` x the smallest lag (stamps may jitter; gaps leave
    pairs out; sequences never pair with each other). The mean and variance are those of all
    values. Returns (len(lags), k); nan where fewer than 3 pairs or a column is constant."""
    if not lags_s or min(lags_s) <= 0.0:
        raise ValueError(f"autocorrelation: lags must be positive, got {list(lags_s)}")
    seqs = [(np.asarray(v, dtype=float).reshape(len(v), -1), np.asarray(t, dtype=np.int64))
            for v, t in sequences if len(v)]
    if sum(len(v) for v, _ in seqs) < 2:
        raise ValueError("autocorrelation: need at least two values")
    pooled = np.concatenate([v for v, _ in seqs])
    mu, var = pooled.mean(axis=0), pooled.var(axis=0)
    tol_ns = tolerance * min(lags_s) * 1e9
    out = np.full((len(lags_s), pooled.shape[1]), np.nan)
    for li, lag in enumerate(lags_s):
        products, count = np.zeros(pooled.shape[1]), 0
        for v, t in seqs:
            target = t + int(round(lag * 1e9))
            hi = np.minimum(np.searchsorted(t, target), len(t) - 1)
            lo = np.maximum(hi - 1, 0)
            j = np.where(np.abs(t[lo] - target) <= np.abs(t[hi] - target), lo, hi)  # the nearest
            ok = (np.abs(t[j] - target) <= tol_ns) & (j != np.arange(len(t)))
            products += ((v[ok] - mu) * (v[j[ok]] - mu)).sum(axis=0)
            count += int(ok.sum())
        if count >= 3:
            with np.errstate(divide="ignore", invalid="ignore"):
                out[li] = np.where(var > 0.0, products / count / np.where(var > 0.0, var, 1.0), np.nan)
    return out


def pose2_nees(estimates: np.ndarray, truth: np.ndarray, covariances: np.ndarray) -> np.ndarray:
    """NEES (N,) of (x m, y m, yaw rad) estimates (N, 3) against truth (N, 3) under the
    estimates' own covariances (N, 3, 3), errors and covariances both in the world frame (yaw
    wrapped); nan where a covariance is singular or not finite."""
    est, tru = np.asarray(estimates, dtype=float), np.asarray(truth, dtype=float)
    P = np.asarray(covariances, dtype=float)
    e = pose2_errors(est[:, :2], est[:, 2], tru[:, :2], tru[:, 2])
    out = np.full(len(e), np.nan)
    ok = np.isfinite(e).all(axis=1) & np.isfinite(P).all(axis=(1, 2))
    if not ok.any():
        return out
    try:
        out[ok] = nees(e[ok], P[ok])
    except np.linalg.LinAlgError:  # one singular matrix: each on its own
        for i in np.flatnonzero(ok):
            try:
                out[i] = nees(e[i:i + 1], P[i:i + 1])[0]
            except np.linalg.LinAlgError:
                pass
    return out


@dataclass(frozen=True)
class NisSummary:
    """NIS of one sensor against chi-square: count; mean NIS per degree of freedom (1 when
    consistent) with the 95 % band of that mean; the share of results inside their own
    two-sided band (probability, e.g. 95 %: about that share when consistent) and below /
    above it; windows of ``window`` consecutive results, each summed against the band of its
    summed dof, and the share of windows inside."""

    count: int
    mean: float
    mean_per_dof: float
    mean_band: tuple[float, float]
    inside_pct: float
    below_pct: float
    above_pct: float
    probability: float
    window: int
    windows: int
    windows_inside_pct: float
    dof: tuple[int, ...]

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


def nis_summary(values: np.ndarray, dof: np.ndarray, probability: float = 0.95,
                window: int = 10) -> NisSummary:
    """:class:`NisSummary` of NIS ``values`` (N,) with their dof (N,) in time order; results
    with a non-finite NIS or dof 0 are left out."""
    v, d = np.asarray(values, dtype=float), np.asarray(dof, dtype=int)
    keep = np.isfinite(v) & (d > 0)
    v, d = v[keep], d[keep]
    nan = float("nan")
    if not len(v):
        return NisSummary(0, nan, nan, (nan, nan), nan, nan, nan, probability, window, 0, nan, ())
    lo = chi2.ppf(0.5 * (1.0 - probability), d)
    hi = chi2.ppf(0.5 * (1.0 + probability), d)
    total = int(d.sum())
    band = chi2_interval(total, probability)
    windows, inside = 0, 0
    for start in range(0, len(v) - window + 1, window):
        ws, wd = v[start:start + window].sum(), int(d[start:start + window].sum())
        wlo, whi = chi2_interval(wd, probability)
        windows += 1
        inside += int(wlo <= ws <= whi)
    return NisSummary(len(v), float(v.mean()), float(v.sum() / total),
                      (band[0] / total, band[1] / total), float(100.0 * np.mean((v >= lo) & (v <= hi))),
                      float(100.0 * np.mean(v < lo)), float(100.0 * np.mean(v > hi)), probability,
                      window, windows, float(100.0 * inside / windows) if windows else nan,
                      tuple(sorted({int(x) for x in d})))


@dataclass(frozen=True)
class Whiteness:
    """Sample autocorrelation of a sequence at lags 1..L (in samples) per column, against the
    band +-z / sqrt(N) of a white sequence (z = 1.96 at 95 %). ``white``: the share of
    (lag, column) values outside the band is at most what a white sequence gives by chance
    (1 - probability, plus 1.96 binomial standard deviations over the number of values)."""

    count: int
    lags: tuple[int, ...]
    autocorrelation: tuple[tuple[float, ...], ...]  # (L, columns)
    bound: float
    outside_pct: float
    allowed_pct: float
    white: bool

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


def whiteness(values: np.ndarray, lags: int = 5, probability: float = 0.95) -> Whiteness:
    """:class:`Whiteness` of ``values`` (N,) or (N, k) in time order (rows with a non-finite
    value left out); with N <= lags + 2 there is no autocorrelation and ``white`` is False."""
    x = np.asarray(values, dtype=float)
    x = x.reshape(len(x), -1)
    x = x[np.isfinite(x).all(axis=1)]
    n = len(x)
    z = float(chi2.ppf(probability, 1) ** 0.5)
    if n <= lags + 2 or lags < 1:
        return Whiteness(n, tuple(range(1, lags + 1)), (), float("nan"), float("nan"),
                         float("nan"), False)
    d = x - x.mean(axis=0)
    denom = (d * d).sum(axis=0)
    rho = np.full((lags, x.shape[1]), np.nan)
    for lag in range(1, lags + 1):
        with np.errstate(divide="ignore", invalid="ignore"):
            rho[lag - 1] = np.where(denom > 0.0, (d[:-lag] * d[lag:]).sum(axis=0) / denom, np.nan)
    bound = z / np.sqrt(n)
    finite = rho[np.isfinite(rho)]
    p_out = 1.0 - probability
    allowed = p_out + z * np.sqrt(p_out * probability / max(len(finite), 1))
    outside = float(np.mean(np.abs(finite) > bound)) if len(finite) else float("nan")
    return Whiteness(n, tuple(range(1, lags + 1)), tuple(tuple(float(v) for v in r) for r in rho),
                     float(bound), 100.0 * outside, 100.0 * float(allowed),
                     bool(len(finite)) and outside <= allowed)


def whiteness_excess(w: Whiteness) -> float:
    """How far a sequence is from white: the mean over lags and columns of the autocorrelation's
    magnitude beyond the white band (0 when every value is inside; nan without values)."""
    rho = np.asarray(w.autocorrelation, dtype=float)
    if not rho.size or not np.isfinite(w.bound):
        return float("nan")
    return float(np.nanmean(np.maximum(np.abs(rho) - w.bound, 0.0)))
