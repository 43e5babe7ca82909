"""Covariance calibration of the DA4AD measurement: NEES, a scalar factor, consistency reports.

The probability volume of the matcher is a softmax of learned costs: its spread has the right
shape but not the right size (and collapses to a single node when the net is very sure). The
localizer therefore reports ``k * (C + floor)`` with C the 3x3 covariance of the final volume,
a quantization floor, and a factor k fitted here on TRAINING data, so that on held-out data the
normalized estimation error squared

    NEES = e^T P^-1 e,   e = (dx_err, dy_err, dyaw_err) in the prior's body frame (m, m, rad)

follows chi-square with 3 degrees of freedom (Bar-Shalom). Fits (``method``):

- "mean":     k = mean(NEES_raw) / 3, so that the average NEES is 3 (the ANEES criterion);
  sensitive to a few gross errors.
- "median":   k = median(NEES_raw) / median(chi2(3)) = median / 2.366; robust, but the tail may stay
  overconfident.
- "quantile": k = q95(NEES_raw) / chi2.ppf(0.95, 3) = q95 / 7.815, so that 95 % of the training
  frames pass the 95 % gate a filter applies.

Scaling P by k scales every NEES by 1/k, so each of these fits is one closed-form statistic.

Frames the network was trained on give optimistic errors (on our data the training-segment fit
shrinks the volume covariance five-fold while held-out frames need about none), so the factor
should come from frames it never saw: a calibration data set of its own (another simulated town,
``da4ad calibrate --calibration-data``). With "spread", the shape of the model (its slope) is
then fitted on the many training-segment frames and only the base factor on the calibration
data (:func:`rescale`).

The same frames choose the N/A limits (the paper's variance check, per cascade level):
:func:`na_rule_rows` scores a grid of candidate limits on them, and :func:`rank_na_rules` ranks
those that keep as many frames as the configured one, most accurate first. With the search applied,
the factor is then fitted on the frames the first one accepts.

- "spread" (default): a per-frame factor k_i = k (s_i / s_ref)^b, s_i the geometric mean of the
  per-axis standard deviations of C_i (m, m, rad) and s_ref their training median, the ratio
  clipped to the training range (no extrapolation). On our data the volume's spread ranks the
  frames well but is compressed: held-out errors grow about like s^3.5 while s itself spans a
  factor 3, so one factor over-covers the sharp frames and under-covers the wide ones. (log k, b)
  maximize the Gaussian likelihood of the training errors, sum_i -(3 log k_i + NEES_raw_i / k_i),
  which is convex in them and makes the mean calibrated NEES exactly 3 on the fitting frames.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from scipy.optimize import minimize
from scipy.stats import chi2

from da4ad.core.consistency import nees as consistency_nees
from da4ad.core.so3 import wrap_angle
from da4ad.io.errors import ConfigError, InputError

from .config import DEFAULT_NA_MAX_STD, AccuracyScales, StdLimit

METHODS = ("mean", "median", "quantile", "spread")
DOF = 3


def offset_errors(estimated: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(N, 3) estimated minus true offsets (m, m, rad), yaw wrapped; inputs (N, 3) in the same
    (prior body) frame."""
    e = np.asarray(estimated, dtype=np.float64) - np.asarray(truth, dtype=np.float64)
    if e.ndim != 2 or e.shape[1] != 3:
        raise InputError(f"offset_errors: expected (N, 3) offsets, got {e.shape}")
    e[:, 2] = wrap_angle(e[:, 2])
    return e


def nees(errors: np.ndarray, covariances: np.ndarray) -> np.ndarray:
    """e_i^T P_i^-1 e_i for errors (N, n) and covariances (N, n, n), checked first: finite, the
    right shapes, symmetric positive definite (InputError otherwise). Returns (N,)."""
    e = np.asarray(errors, dtype=np.float64)
    P = np.asarray(covariances, dtype=np.float64)
    if e.ndim != 2 or P.shape != (e.shape[0], e.shape[1], e.shape[1]):
        raise InputError(f"nees: errors (N, n) and covariances (N, n, n) expected, got {e.shape} and {P.shape}")
    if not (np.all(np.isfinite(e)) and np.all(np.isfinite(P))):
        raise InputError("nees: non-finite errors or covariances")
    P = 0.5 * (P + np.swapaxes(P, 1, 2))
    if len(P) and np.min(np.linalg.eigvalsh(P)) <= 0.0:
        raise InputError("nees: a covariance is not positive definite")
    return consistency_nees(e, P)


def fit_factor(errors: np.ndarray, covariances: np.ndarray, method: str = "quantile",
               dof: int = DOF) -> float:
    """The factor k for which NEES of (errors, k * covariances) meets the method's target
    (module docstring). errors (N, n), covariances (N, n, n); N >= 1."""
    if method not in METHODS or method == "spread":
        raise ValueError(f"calibration method {method!r} is not one of {METHODS[:-1]} (spread: fit_spread)")
    raw = nees(errors, covariances)
    if raw.size == 0:
        raise InputError("fit_factor: no samples")
    if method == "mean":
        k = float(np.mean(raw)) / dof
    elif method == "median":
        k = float(np.median(raw)) / float(chi2.median(dof))
    else:
        k = float(np.quantile(raw, 0.95)) / float(chi2.ppf(0.95, dof))
    return max(k, 1e-12)


@dataclass(frozen=True)
class NeesReport:
    """Consistency of NEES samples against chi2(dof).

    n: samples; mean (ANEES) and median; anees_bounds: the two-sided 95 % interval of the mean of
    n chi2(dof) samples; inside_95_pct: share of samples in the two-sided 95 % interval of one
    chi2(dof) sample (ideal 95 %); below_gate_pct: share under the one-sided 95 % gate
    chi2.ppf(0.95) (ideal 95 %); consistent: ANEES inside its bounds."""

    n: int
    dof: int
    mean: float
    median: float
    anees_bounds: tuple[float, float]
    sample_bounds: tuple[float, float]
    inside_95_pct: float
    below_gate_pct: float
    consistent: bool

    def as_dict(self) -> dict:
        """JSON-ready."""
        return asdict(self)

    def text(self) -> str:
        """One line."""
        lo, hi = self.anees_bounds
        return (f"NEES n={self.n}: mean {self.mean:.2f} (95 % bounds {lo:.2f}..{hi:.2f}, "
                f"{'consistent' if self.consistent else 'NOT consistent'}), median {self.median:.2f}, "
                f"{self.inside_95_pct:.1f} % inside [{self.sample_bounds[0]:.3f}, {self.sample_bounds[1]:.2f}], "
                f"{self.below_gate_pct:.1f} % under the 95 % gate")


def nees_report(values: np.ndarray, dof: int = DOF) -> NeesReport:
    """:class:`NeesReport` of NEES values (N,)."""
    v = np.asarray(values, dtype=np.float64)
    n = int(v.size)
    if n == 0:
        nan = float("nan")
        return NeesReport(0, dof, nan, nan, (nan, nan), (nan, nan), nan, nan, False)
    lo, hi = chi2.ppf(0.025, dof), chi2.ppf(0.975, dof)
    a_lo, a_hi = chi2.ppf(0.025, n * dof) / n, chi2.ppf(0.975, n * dof) / n
    mean = float(np.mean(v))
    return NeesReport(n, dof, mean, float(np.median(v)), (float(a_lo), float(a_hi)), (float(lo), float(hi)),
                      float(100 * np.mean((v >= lo) & (v <= hi))),
                      float(100 * np.mean(v <= chi2.ppf(0.95, dof))), bool(a_lo <= mean <= a_hi))


def spread(covariances: np.ndarray) -> np.ndarray:
    """(N,) geometric mean of the per-axis standard deviations of covariances (N, 3, 3)."""
    d = np.diagonal(np.asarray(covariances, dtype=np.float64), axis1=1, axis2=2)
    if np.any(~np.isfinite(d)) or np.any(d <= 0.0):
        raise InputError("spread: covariances need finite positive diagonals")
    return np.exp(0.5 * np.mean(np.log(d), axis=1))


@dataclass(frozen=True)
class SpreadModel:
    """k_i = factor * clip(s_i / reference, low, high) ** slope (see the module docstring)."""

    slope: float
    reference: float
    low: float
    high: float

    def scale(self, covariances: np.ndarray) -> np.ndarray:
        """(N,) multipliers of the base factor for covariances (N, 3, 3)."""
        ratio = np.clip(spread(covariances) / self.reference, self.low, self.high)
        return ratio ** self.slope

    def as_dict(self) -> dict:
        return asdict(self)


def fit_spread(errors: np.ndarray, covariances: np.ndarray, dof: int = DOF,
               clip_quantiles: tuple[float, float] = (0.01, 0.99)) -> tuple[float, SpreadModel]:
    """Maximum-likelihood (factor, SpreadModel) on errors (N, 3) and uncalibrated covariances
    (N, 3, 3), N >= 2; the ratio range comes from the samples' own quantiles."""
    raw = nees(errors, covariances)
    if raw.size < 2:
        raise InputError("fit_spread: need at least two samples")
    s = spread(covariances)
    ref = float(np.median(s))
    low, high = (float(q) for q in np.quantile(s / ref, clip_quantiles))
    x = np.log(np.clip(s / ref, low, high))

    def negative_log_likelihood(p: np.ndarray) -> tuple[float, np.ndarray]:
        logk = p[0] + p[1] * x
        r = raw * np.exp(-logk)
        g = dof - r  # d/dlogk of dof log k + raw / k
        return float(np.sum(dof * logk + r)), np.array([g.sum(), (g * x).sum()])

    start = np.array([np.log(max(np.mean(raw) / dof, 1e-12)), 0.0])
    res = minimize(negative_log_likelihood, start, jac=True, method="BFGS")
    a, b = (float(v) for v in res.x)
    return float(np.exp(a)), SpreadModel(b, ref, low, high)


@dataclass(frozen=True)
class Calibration:
    """A fitted factor (and, for "spread", its per-frame model) with the NEES of the fitting
    samples before and after it."""

    factor: float
    method: str
    samples: int
    before: NeesReport
    after: NeesReport
    spread: SpreadModel | None = None

    def factors(self, covariances: np.ndarray) -> np.ndarray:
        """(N,) per-frame factors for uncalibrated covariances (N, 3, 3)."""
        base = np.full(len(covariances), self.factor)
        return base if self.spread is None else base * self.spread.scale(covariances)

    def as_dict(self) -> dict:
        """JSON-ready (the weights' JSON stores it under "calibration")."""
        out = {"factor": self.factor, "method": self.method, "samples": self.samples,
               "nees_before": self.before.as_dict(), "nees_after": self.after.as_dict()}
        if self.spread is not None:
            out["spread"] = self.spread.as_dict()
        return out


def calibrate(errors: np.ndarray, covariances: np.ndarray, method: str = "spread") -> Calibration:
    """Fit the calibration on (errors (N, 3), uncalibrated covariances (N, 3, 3)) and report NEES
    before and after."""
    raw = nees(errors, covariances)
    if method == "spread":
        k, model = fit_spread(errors, covariances)
        return Calibration(k, method, int(raw.size), nees_report(raw),
                           nees_report(raw / (k * model.scale(covariances))), model)
    k = fit_factor(errors, covariances, method)
    return Calibration(k, method, int(raw.size), nees_report(raw), nees_report(raw / k))


def rescale(errors: np.ndarray, covariances: np.ndarray, model: SpreadModel, dof: int = DOF) -> Calibration:
    """A "spread" calibration with the shape of ``model`` kept (slope, reference, clip range:
    how the error grows with the volume's spread) and only its base factor fitted on (errors
    (N, 3), uncalibrated covariances (N, 3, 3)): the maximum-likelihood k with the slope fixed,
    k = mean(NEES_raw_i / scale_i) / dof (the generalization gap, from frames never trained on)."""
    raw = nees(errors, covariances)
    if raw.size == 0:
        raise InputError("rescale: no samples")
    sc = model.scale(covariances)
    k = max(float(np.mean(raw / sc)) / dof, 1e-12)
    return Calibration(k, "spread", int(raw.size), nees_report(raw), nees_report(raw / (k * sc)), model)


def calibration_from_dict(d: dict) -> tuple[float, SpreadModel | None]:
    """(factor, spread model or None) from a weights JSON's "calibration" entry ({}: factor 1)."""
    sp = d.get("spread")
    model = None if sp is None else SpreadModel(float(sp["slope"]), float(sp["reference"]),
                                                float(sp["low"]), float(sp["high"]))
    return float(d.get("factor", 1.0)), model


# ---- the N/A limits -------------------------------------------------------------------------------


def resolve_na_limits(configured: list[StdLimit] | None, weights_info: dict[str, Any], levels: int
                      ) -> tuple[list[StdLimit], str]:
    """The N/A limits a localizer checks and where they come from: the config's (``configured``,
    "config"), else the weights' JSON (calibration.na_max_std, "weights"), else
    DEFAULT_NA_MAX_STD ("default"). ConfigError when there are more than the matcher's
    ``levels``; InputError when the JSON's entry is malformed."""
    if configured is not None:
        limits, source = list(configured), "config"
    elif (chosen := weights_info.get("calibration", {}).get("na_max_std")) is not None:
        try:
            limits, source = [StdLimit(**(level or {})) for level in chosen], "weights"  # null: level unchecked
        except (TypeError, ValueError) as err:
            raise InputError(f"weights JSON: calibration.na_max_std is not a list of "
                             f"{{x_m, y_m, yaw_deg}} limits ({str(err).splitlines()[0]})") from None
    else:
        limits, source = list(DEFAULT_NA_MAX_STD), "default"
    if len(limits) > levels:
        raise ConfigError(f"na_max_std ({source}): {len(limits)} entries, the matcher has {levels} levels")
    return limits, source


def over_limits(std_levels: np.ndarray, limits: Sequence[np.ndarray]) -> np.ndarray:
    """The paper's N/A check: which raw marginal stds exceed their level's limit.

    std_levels (..., levels, 3) (m, m, rad), coarse first; limits: one (3,) per checked level
    (coarse first, inf: unchecked axis; fewer than the levels: the finer ones unchecked).
    Returns bool (..., len(limits), 3); a frame is N/A when any entry is True (a NaN std too)."""
    stds = np.asarray(std_levels, dtype=float)
    n = len(limits)
    if n > stds.shape[-2]:
        raise ValueError(f"N/A check: {n} level limits for {stds.shape[-2]} cascade levels")
    if n == 0:
        return np.zeros((*stds.shape[:-2], 0, 3), dtype=bool)
    return ~(stds[..., :n, :] <= np.stack(limits))


def na_rule_rows(errors: np.ndarray, std_levels: np.ndarray, rules: np.ndarray) -> list[dict[str, float]]:
    """What each candidate N/A rule keeps of a set of frames.

    errors (N, 3) estimated minus true offsets (m, m, rad) of every frame that reached the
    matcher; std_levels (N, L, 3) their raw marginal stds per cascade level (m, m, rad);
    rules (M, L, 3) std limits per level (inf: unchecked). A frame is kept when every std is at
    most its limit (a NaN std fails). Returns per rule: available_pct, rms_m (horizontal),
    lateral_rms_m, yaw_rms_deg, max_m (NaN where a rule keeps nothing)."""
    e = np.asarray(errors, dtype=np.float64)
    s = np.asarray(std_levels, dtype=np.float64)
    r = np.asarray(rules, dtype=np.float64)
    if s.ndim != 3 or r.ndim != 3 or s.shape[1:] != r.shape[1:] or e.shape != (s.shape[0], 3):
        raise ValueError(f"na_rule_rows: errors (N, 3), stds (N, L, 3) and rules (M, L, 3) expected, "
                         f"got {e.shape}, {s.shape}, {r.shape}")
    keep = np.all(s[None] <= r[:, None], axis=(2, 3)).astype(np.float64)  # (M, N); NaN <= x is False
    count = keep.sum(axis=1)
    h2 = e[:, 0] ** 2 + e[:, 1] ** 2
    with np.errstate(invalid="ignore", divide="ignore"):
        rms = np.sqrt(keep @ np.stack([h2, e[:, 1] ** 2, e[:, 2] ** 2], axis=1) / count[:, None])
    worst = np.where(keep > 0, np.sqrt(h2)[None], -np.inf).max(axis=1)
    return [{"available_pct": float(100.0 * c / max(len(e), 1)), "rms_m": float(q[0]), "lateral_rms_m": float(q[1]),
             "yaw_rms_deg": float(np.degrees(q[2])), "max_m": float(w) if c else math.nan}
            for c, q, w in zip(count, rms, worst)]


def rank_na_rules(rows: list[dict[str, float]], scales: AccuracyScales, min_available_pct: float) -> list[int]:
    """Indices of the rules that keep at least ``min_available_pct`` % of the frames (and some),
    most accurate first (lowest :meth:`AccuracyScales.score`; ties: the lower index)."""
    scores = [scales.score(r) for r in rows]
    eligible = [i for i, r in enumerate(rows) if r["available_pct"] >= min_available_pct and np.isfinite(scores[i])]
    return sorted(eligible, key=lambda i: scores[i])
