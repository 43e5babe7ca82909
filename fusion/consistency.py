"""Consistency statistics (Bar-Shalom): NEES, NIS, their chi-square bounds, Monte-Carlo ANEES.

NEES e^T P^-1 e ~ chi2(n) when the filter is consistent (needs truth); NIS r^T S^-1 r ~ chi2(m)
(needs none). Over M Monte-Carlo runs the average NEES times M is chi2(M n), so the two-sided
bounds of the ANEES are chi2.ppf((1 -+ p) / 2, M n) / M.
"""

from __future__ import annotations

from collections.abc import Sequence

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
