"""Synthetic DA4AD measurements from ground truth, for consistency tests, benchmarks and tuning
on simulated drives (no simulator import here: truth comes in as arrays).

Each measurement: a prior = truth perturbed (what the filter would have predicted), the offset
= the exact truth-minus-prior in the prior's body frame plus noise drawn from the claimed
covariance (so the claim is honest), a fraction marked N/A, a few gross outliers (a large
extra error the covariance does not claim), optional N/A gaps (stretches of N/A), and an
optional correlated share of the noise: per axis a fraction f of each measurement's claimed
variance comes from a unit-variance first-order Gauss-Markov process that persists over
consecutive measurements (what ``visual.error_state`` models), the rest is white; the claim
stays the measurement's variance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from da4ad.io.records import VisualMeasurement

from da4ad.core.so3 import wrap_angle, yaw_of


@dataclass(frozen=True, slots=True)
class SyntheticVisualOptions:
    """sigma_long / sigma_lat m and sigma_yaw rad: the claimed (and true) offset std in the
    prior's body frame; sigma_scale_jitter: per-measurement log-normal scale of the claim;
    prior_sigma m / prior_yaw_sigma rad: the prior's error; na_fraction: share marked N/A;
    outliers: how many gross outliers (outlier_m m horizontal, outlier_yaw rad);
    na_gaps: (start_s, duration_s) stretches (relative to the first stamp) that are all N/A;
    correlated_fraction (3,) in [0, 1) and correlation_time_s s: the persistent share of the
    noise per axis (zeros: white)."""

    sigma_long: float = 0.05
    sigma_lat: float = 0.03
    sigma_yaw: float = math.radians(0.1)
    sigma_scale_jitter: float = 0.3
    prior_sigma: float = 0.3
    prior_yaw_sigma: float = math.radians(0.5)
    na_fraction: float = 0.1
    outliers: int = 3
    outlier_m: float = 3.0
    outlier_yaw: float = math.radians(5.0)
    na_gaps: tuple[tuple[float, float], ...] = ()
    correlated_fraction: tuple[float, float, float] = (0.0, 0.0, 0.0)
    correlation_time_s: float = 1.0


@dataclass(frozen=True, slots=True)
class SyntheticVisual:
    """The measurements and which ones are outliers (indices)."""

    measurements: list[VisualMeasurement]
    outlier_indices: np.ndarray


def synthetic_visual(stamps_ns: np.ndarray, positions: np.ndarray, rotations: np.ndarray,
                     options: SyntheticVisualOptions, seed: int) -> SyntheticVisual:
    """Measurements at ``stamps_ns`` (N,) from truth positions (N, 3) m and rotations
    (N, 3, 3) (T_world_body); deterministic for a seed."""
    rng = np.random.default_rng(seed)
    o = options
    N = len(stamps_ns)
    yaw = np.asarray(yaw_of(rotations), dtype=float).reshape(N)
    truth = np.column_stack([positions[:, 0], positions[:, 1], yaw])
    prior = truth + rng.normal(0.0, 1.0, (N, 3)) * [o.prior_sigma, o.prior_sigma,
                                                    o.prior_yaw_sigma]
    prior[:, 2] = wrap_angle(prior[:, 2])
    scale = np.exp(o.sigma_scale_jitter * rng.normal(size=N))
    base = np.diag([o.sigma_long ** 2, o.sigma_lat ** 2, o.sigma_yaw ** 2])
    # A mild longitudinal / yaw correlation as the cost volume produces.
    rho = 0.3 * o.sigma_long * o.sigma_yaw
    base[0, 2] = base[2, 0] = rho
    L = np.linalg.cholesky(base)
    f = np.asarray(o.correlated_fraction, dtype=float)
    unit = rng.normal(size=(N, 3))
    if np.any(f):  # no extra draws for white noise: its stream stays as it was
        unit = np.sqrt(1.0 - f) * unit + np.sqrt(f) * gauss_markov(stamps_ns, o.correlation_time_s, rng)
    noise = (unit @ L.T) * np.sqrt(scale)[:, None]
    na = rng.random(N) < o.na_fraction
    t0 = int(stamps_ns[0]) if N else 0
    for start, duration in o.na_gaps:
        rel = (np.asarray(stamps_ns) - t0) * 1e-9
        na |= (rel >= start) & (rel < start + duration)
    candidates = np.flatnonzero(~na)
    outliers = np.sort(rng.choice(candidates, size=min(o.outliers, len(candidates)),
                                  replace=False)) if o.outliers else np.zeros(0, dtype=int)
    out: list[VisualMeasurement] = []
    for k in range(N):
        c, s = math.cos(prior[k, 2]), math.sin(prior[k, 2])
        d = truth[k, :2] - prior[k, :2]
        exact = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1],
                          wrap_angle(truth[k, 2] - prior[k, 2])])
        if na[k]:
            out.append(VisualMeasurement.unavailable(int(stamps_ns[k]), prior[k],
                                                     "synthetic N/A"))
            continue
        offset = exact + noise[k]
        if k in outliers:
            ang = rng.uniform(0, 2 * math.pi)
            offset = offset + np.array([o.outlier_m * math.cos(ang), o.outlier_m * math.sin(ang),
                                        o.outlier_yaw * rng.choice([-1.0, 1.0])])
        out.append(VisualMeasurement(int(stamps_ns[k]), prior[k].copy(), offset,
                                     base * scale[k]))
    return SyntheticVisual(out, outliers)


def gauss_markov(stamps_ns: np.ndarray, tau_s: float, rng: np.random.Generator) -> np.ndarray:
    """(N, 3) samples of a stationary first-order Gauss-Markov process at ``stamps_ns`` (N,):
    unit variance per axis, autocorrelation exp(-|dt| / tau_s); exact at any spacing."""
    N = len(stamps_ns)
    if N == 0:
        return np.zeros((0, 3))
    draws = rng.normal(size=(N, 3))
    a = np.exp(-np.diff(np.asarray(stamps_ns, dtype=np.int64)) * 1e-9 / tau_s)
    out = np.empty((N, 3))
    out[0] = draws[0]
    for k in range(1, N):  # a recursion over measurements (10 Hz), not a hot loop
        out[k] = a[k - 1] * out[k - 1] + math.sqrt(1.0 - a[k - 1] ** 2) * draws[k]
    return out
