"""Noise-model tuning: search R inflation, IMU densities and gate probabilities that minimize
the horizontal error while keeping the filter consistent (NEES), on datasets with ground truth
(simulated drives or logs turned into :class:`Dataset`). ``da4ad tune`` calls :func:`tune`;
``da4ad tune --no-truth`` calls :func:`tune_no_truth`, which needs no truth: it scores the same
parameters by each sensor's NIS against its chi-square band and the whiteness of its normalized
innovations (:func:`no_truth_objective`), and checks the result on datasets that have truth.

Objective of a candidate: the mean over datasets of the fused horizontal RMS, times a penalty
when the mean (x, y, yaw) NEES per degree of freedom leaves [1 / nees_tolerance,
nees_tolerance] (a consistent filter has 1; real data often needs a wide tolerance, Monte-Carlo
simulation a tight one). Search: coordinate descent over log-spaced multipliers, a few rounds,
every configuration evaluated at most once, deterministic.

The report also gives the autocorrelation of DA4AD's own errors (normalized by their claimed
std, in the truth's body frame) at a few lags: white errors have none, and what they have is
why the filter needs the inflation of R, or, better, DA4AD's correlated error in the state
(``visual.error_state``, and the same for GNSS, ``gnss.error_state``: each one's correlated
fraction, one for all axes, and correlation time join the search with
:meth:`TuneSpace.with_error_state`; fraction 0 is that state off).

A constant camera latency (exposure to stamp) can be estimated first (``latency=`` of
:func:`tune` and :func:`tune_no_truth`, :func:`estimate_latency`): the recorded DA4AD
measurements re-stamped by each candidate and replayed, a 1-D search scored with truth by the
tune's objective and without by the pooled NIS; the estimate is adopted only when the
objective resolves it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import yaml
from scipy.spatial.transform import Rotation
from scipy.optimize import minimize_scalar
from scipy.stats import chi2

from da4ad.io.config import deep_merge, validate
from da4ad.io.errors import ConfigError, InputError
from da4ad.io.outputs import atomic_write_text

from .config import FusionConfig
from da4ad.core.consistency import autocorrelation, pose2_errors, whiteness, whiteness_excess
from .dataset import Dataset, evaluate, run_dataset, visual_poses
from .estimator import make_estimator
from da4ad.core.so3 import yaw_of


@dataclass(frozen=True)
class TuneSpace:
    """Values tried per parameter: multipliers of the base config's visual inflation and IMU
    noise densities, absolute gate probabilities (visual gate), and the number of rounds."""

    inflation: tuple[float, ...] = (0.5, 0.7, 1.0, 1.4, 2.0, 3.0, 4.5, 7.0, 10.0)
    accelerometer_noise_scale: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0)
    gyroscope_noise_scale: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0)
    gate_probability: tuple[float, ...] = (0.99, 0.999, 0.9999)
    rounds: int = 2
    # () : visual.error_state / gnss.error_state left as in the base config
    visual_correlated_fraction: tuple[float, ...] = ()
    visual_correlation_time_s: tuple[float, ...] = ()
    gnss_correlated_fraction: tuple[float, ...] = ()
    gnss_correlation_time_s: tuple[float, ...] = ()

    def keeping_imu(self) -> "TuneSpace":
        """This space with the IMU densities held at the base config's (x1)."""
        return replace(self, accelerometer_noise_scale=(1.0,), gyroscope_noise_scale=(1.0,))

    def with_error_state(self) -> "TuneSpace":
        """This space plus DA4AD's and GNSS's correlated error states: fractions (0: off) and
        times (s)."""
        return replace(self, visual_correlated_fraction=(0.0, 0.3, 0.5, 0.7, 0.85),
                       visual_correlation_time_s=(0.5, 1.0, 2.0, 4.0),
                       gnss_correlated_fraction=(0.0, 0.1, 0.25, 0.5),
                       gnss_correlation_time_s=(20.0, 60.0, 120.0))


@dataclass(frozen=True)
class Candidate:
    """One evaluated setting: parameters, mean horizontal RMS (m), mean NEES per dof, score."""

    params: tuple[tuple[str, float], ...]
    horizontal_rms: float
    nees_per_dof: float
    score: float
    consistent: bool


@dataclass
class TuneReport:
    """What the search did: baseline, best, every evaluation, the datasets' names."""

    baseline: Candidate
    best: Candidate
    evaluated: list[Candidate] = field(default_factory=list)
    datasets: list[str] = field(default_factory=list)
    nees_tolerance: float = 2.0
    tuned_values: dict[str, float] = field(default_factory=dict)
    # lag s -> autocorrelation of DA4AD's normalized (longitudinal, lateral, yaw) errors
    visual_autocorrelation: dict[float, tuple[float, ...]] = field(default_factory=dict)
    latency: "LatencyEstimate | None" = None  # the camera latency estimate (None: not searched)

    def text(self) -> str:
        """A short human-readable report (parameters as multipliers of the base config, the
        gate as a probability; then the tuned config's values)."""
        def fmt(c: Candidate) -> str:
            p = ", ".join(f"{k} x{v:g}" if k in _MULTIPLIERS else f"{k}={v:g}"
                          for k, v in c.params)
            return (f"{p}: horizontal RMS {c.horizontal_rms:.4f} m, NEES/dof "
                    f"{c.nees_per_dof:.2f}{'' if c.consistent else ' (inconsistent)'}")
        lines = [f"tuned on {len(self.datasets)} dataset(s): {', '.join(self.datasets)}",
                 f"consistency band: NEES/dof in [{1 / self.nees_tolerance:.2f}, "
                 f"{self.nees_tolerance:.2f}]",
                 f"baseline  {fmt(self.baseline)}", f"best      {fmt(self.best)}",
                 f"evaluations: {len(self.evaluated)}"]
        lines += [f"tuned {k}: {v:g}" for k, v in self.tuned_values.items()]
        if self.visual_autocorrelation:
            lines.append("DA4AD errors / their std (longitudinal, lateral, yaw), autocorrelation "
                         "(white: 0): " + "; ".join(
                             f"{lag:g} s: " + ", ".join(f"{v:.2f}" for v in r)
                             for lag, r in self.visual_autocorrelation.items()))
        if self.latency is not None:
            lines.append(self.latency.text())
        return "\n".join(lines)


_MULTIPLIERS = ("inflation", "accelerometer_noise_scale", "gyroscope_noise_scale")
_CORRELATED = ("visual", "gnss")  # measurement types with an error_state


def _apply(base: FusionConfig, params: dict[str, float]) -> FusionConfig:
    """The base config with the candidate's parameters."""
    imu = base.imu
    override: dict[str, Any] = {
        "visual": {"inflation": base.visual.inflation * params["inflation"],
                   "gate": {"probability": params["gate_probability"]}},
        "imu": {"accelerometer_noise_density":
                imu.accelerometer_noise_density * params["accelerometer_noise_scale"],
                "gyroscope_noise_density":
                imu.gyroscope_noise_density * params["gyroscope_noise_scale"]},
    }
    for kind in _CORRELATED:
        if f"{kind}_correlated_fraction" in params:
            f = params[f"{kind}_correlated_fraction"]
            override.setdefault(kind, {})["error_state"] = {
                "enabled": f > 0.0, "correlation_time_s": params[f"{kind}_correlation_time_s"],
                **({"correlated_fraction": [f] * 3} if f > 0.0 else {})}
    return validate(FusionConfig, deep_merge(base.model_dump(), override), "tuning candidate")


def score_config(config: FusionConfig, datasets: Sequence[Dataset], start_s: float,
                 nees_tolerance: float) -> tuple[float, float, float, bool]:
    """(score, mean horizontal RMS m, mean NEES per dof, consistent) of a config, run with the
    estimator it names (``estimator``: the ESKF, or the smoother, 5-10x slower)."""
    rms, nees = [], []
    for ds in datasets:
        if ds.truth is None:
            raise InputError(f"tune: {ds.name} has no ground truth (tune it with --no-truth)")
        res = run_dataset(make_estimator(config, ds.height_map), ds)
        if not res.outputs:
            return math.inf, math.inf, math.inf, False
        start = res.outputs[0].stamp_ns + int(round(start_s * 1e9))
        ev = evaluate(res.outputs, ds.truth, start_ns=start)
        rms.append(ev.horizontal_rms)
        nees.append(ev.mean_nees / 3.0)
    h = sum(rms) / len(rms)
    n = sum(nees) / len(nees)
    excess = abs(math.log(n)) - math.log(nees_tolerance) if n > 0 and math.isfinite(n) else math.inf
    consistent = excess <= 0.0
    score = h * (1.0 + 10.0 * max(excess, 0.0))
    return score, h, n, consistent


def search_grid(space: TuneSpace, base_config: FusionConfig
                ) -> tuple[dict[str, tuple[float, ...]], dict[str, float]]:
    """(values tried per parameter, in search order; the base config's starting point)."""
    grid: dict[str, tuple[float, ...]] = {
        "inflation": space.inflation,
        "accelerometer_noise_scale": space.accelerometer_noise_scale,
        "gyroscope_noise_scale": space.gyroscope_noise_scale,
        "gate_probability": space.gate_probability,
    }
    current = {"inflation": 1.0, "accelerometer_noise_scale": 1.0,
               "gyroscope_noise_scale": 1.0,
               "gate_probability": base_config.visual.gate.probability}
    first: dict[str, tuple[float, ...]] = {}
    for kind in _CORRELATED:
        fractions = getattr(space, f"{kind}_correlated_fraction")
        times = getattr(space, f"{kind}_correlation_time_s")
        if (fractions or times) and base_config.estimator == "smoother":
            raise ConfigError("tune: the smoother has no correlated-error states to search "
                              "(--error-state); tune an ESKF config, or leave --error-state out")
        if fractions or times:
            es = getattr(base_config, kind).error_state
            first[f"{kind}_correlated_fraction"] = fractions
            first[f"{kind}_correlation_time_s"] = times
            current[f"{kind}_correlated_fraction"] = \
                float(np.mean(es.correlated_fraction)) if es.enabled else 0.0
            current[f"{kind}_correlation_time_s"] = es.correlation_time_s
    # First: whether the errors persist decides how far R must be inflated at all.
    grid = {**first, **grid}
    for name, values in grid.items():
        if not values:
            raise InputError(f"tune: the search space for {name} is empty")
    return grid, current


def coordinate_descent(grid: dict[str, tuple[float, ...]], start: dict[str, float],
                       evaluate: Callable[[dict[str, float]], Any], rounds: int,
                       order: Callable[[int], list[str]] | None = None) -> Any:
    """Coordinate descent over ``grid`` from ``start``: each round tries every value of each
    parameter (in ``order(round)``, default the grid's) with the others at the best so far;
    stops after ``rounds`` or a round without improvement. ``evaluate`` returns a candidate
    with ``score`` and ``params`` (lower is better); returns the best."""
    best = evaluate(start)
    current = dict(start)
    for k in range(rounds):
        improved = False
        for name in (order(k) if order is not None else list(grid)):
            for value in grid[name]:
                cand = evaluate({**current, name: value})
                if cand.score < best.score - 1e-12:
                    best, improved = cand, True
            current = dict(best.params)
        if not improved:
            break
    return best


def tuned_values(tuned: FusionConfig, params: dict[str, float]) -> dict[str, float]:
    """The tuned config's searched values, by config key."""
    values = {"visual.inflation": tuned.visual.inflation,
              "visual.gate.probability": tuned.visual.gate.probability,
              "imu.accelerometer_noise_density": tuned.imu.accelerometer_noise_density,
              "imu.gyroscope_noise_density": tuned.imu.gyroscope_noise_density}
    for kind in _CORRELATED:
        if f"{kind}_correlated_fraction" in params:
            e = getattr(tuned, kind).error_state
            values[f"{kind}.error_state.correlated_fraction"] = \
                e.correlated_fraction[0] if e.enabled else 0.0
            values[f"{kind}.error_state.correlation_time_s"] = e.correlation_time_s
    return values


def tune(datasets: Sequence[Dataset], base_config: FusionConfig,
         space: TuneSpace | None = None, nees_tolerance: float = 2.0,
         start_s: float = 2.0, latency: LatencySearch | None = None
         ) -> tuple[FusionConfig, TuneReport]:
    """Search the noise parameters on ``datasets`` (each with truth); returns the best config
    and the report. start_s: seconds after the first output left out of the scores. latency:
    first estimate a constant camera latency with the base config (:func:`estimate_latency`,
    the same objective) and search the noise on the measurements re-stamped by it when it is
    adopted (the report's ``latency``)."""
    if not datasets:
        raise InputError("tune: no datasets given")
    if nees_tolerance < 1.0:
        raise InputError(f"tune: nees_tolerance must be >= 1, got {nees_tolerance}")
    lat = None
    if latency is not None:
        lat = estimate_latency(datasets, base_config, latency, truth=True, start_s=start_s,
                               nees_tolerance=nees_tolerance)
        datasets = [restamp_visual(d, lat.applied_s) for d in datasets]
    grid, current = search_grid(space or TuneSpace(), base_config)
    cache: dict[tuple[tuple[str, float], ...], Candidate] = {}
    order: list[Candidate] = []

    def evaluate_params(params: dict[str, float]) -> Candidate:
        key = tuple(sorted(params.items()))
        if key not in cache:
            s, h, n, ok = score_config(_apply(base_config, params), datasets, start_s,
                                       nees_tolerance)
            cache[key] = Candidate(key, h, n, s, ok)
            order.append(cache[key])
        return cache[key]

    baseline = evaluate_params(current)
    best = coordinate_descent(grid, current, evaluate_params, (space or TuneSpace()).rounds)
    tuned = _apply(base_config, dict(best.params))
    values = tuned_values(tuned, dict(best.params))
    report = TuneReport(baseline=baseline, best=best, evaluated=order,
                        datasets=[d.name for d in datasets], nees_tolerance=nees_tolerance,
                        tuned_values=values,
                        visual_autocorrelation=visual_error_autocorrelation(datasets), latency=lat)
    return tuned, report


AUTOCORRELATION_LAGS_S = (0.1, 0.5, 2.0)


def normalized_visual_errors(dataset: Dataset) -> tuple[np.ndarray, np.ndarray]:
    """(stamps (N,) ns, errors (N, 3)) of the dataset's available DA4AD measurements inside the
    truth span: truth minus measurement in the truth's body frame (longitudinal m, lateral m,
    yaw rad), each divided by its claimed std (the measurement's own covariance, rotated)."""
    if dataset.truth is None:
        raise InputError(f"{dataset.name}: no ground truth to measure DA4AD's errors against")
    t, z, C = visual_poses(dataset.visual, dataset.truth)
    tp, tR = dataset.truth.at(t)
    yaw = yaw_of(tR)
    e = pose2_errors(z[:, :2], z[:, 2], tp[:, :2], yaw)
    rot = Rotation.from_euler("z", yaw[:, None]).as_matrix()  # blockdiag(Rz(yaw), 1) on (x, y, yaw): body -> world
    e_body = np.einsum("nji,nj->ni", rot, e)  # Rz^T e
    C_body = np.einsum("nji,njk,nkl->nil", rot, C, rot)
    return t, e_body / np.sqrt(np.diagonal(C_body, axis1=1, axis2=2))


def visual_error_autocorrelation(datasets: Sequence[Dataset],
                                 lags_s: Sequence[float] = AUTOCORRELATION_LAGS_S
                                 ) -> dict[float, tuple[float, ...]]:
    """lag s -> autocorrelation (longitudinal, lateral, yaw) of :func:`normalized_visual_errors`
    pooled over datasets; {} when they hold fewer than two available measurements."""
    seqs = []
    for ds in datasets:
        try:
            t, e = normalized_visual_errors(ds)
        except InputError:  # no available measurement inside the truth
            continue
        seqs.append((e, t))
    if sum(len(e) for e, _ in seqs) < 2:
        return {}
    ac = autocorrelation(seqs, lags_s)
    return {float(lag): tuple(float(v) for v in row) for lag, row in zip(lags_s, ac)}


# ---- tuning without ground truth ------------------------------------------------------------

NO_TRUTH_KINDS = ("visual", "gnss")  # the sensors whose NIS the no-truth objective scores
NIS_PROBABILITY = 0.95  # two-sided band of the no-truth objective's per-result NIS
NIS_WINSOR_PROBABILITY = 0.999  # each NIS clipped at this chi-square point (outliers bounded)
OUTSIDE_WEIGHT = 2.0  # objective weight of the share outside the band beyond 1 - probability
WHITENESS_WEIGHT = 5.0  # objective weight of the innovations' autocorrelation beyond the band
WHITENESS_LAGS = 5  # lags (in results) of the whiteness term
MIN_RESULTS = 10  # a sensor with fewer gated results in a dataset is not scored there


@dataclass(frozen=True)
class SensorScore:
    """One sensor's no-truth figures over the datasets: results, mean NIS per dof (each NIS
    clipped at its NIS_WINSOR_PROBABILITY point), the share outside the per-result band (%),
    the whiteness excess of its normalized innovations, and its objective term."""

    count: int
    nis_per_dof: float
    outside_pct: float
    whiteness_excess: float
    term: float


@dataclass(frozen=True)
class NoTruthCandidate:
    """One evaluated setting of the no-truth search: parameters, score (lower is better; 0 is a
    perfectly consistent, white filter) and the per-sensor figures."""

    params: tuple[tuple[str, float], ...]
    score: float
    sensors: tuple[tuple[str, SensorScore], ...]


@dataclass(frozen=True)
class CheckRow:
    """A log with truth scored with the base and the tuned config: horizontal RMS m and
    mean (x, y, yaw) NEES per dof (1 when consistent)."""

    dataset: str
    rms_before: float
    rms_after: float
    nees_per_dof_before: float
    nees_per_dof_after: float


@dataclass
class NoTruthReport:
    """What the no-truth search did, and the tuned model on the check logs (with truth)."""

    baseline: NoTruthCandidate
    best: NoTruthCandidate
    evaluated: list[NoTruthCandidate] = field(default_factory=list)
    datasets: list[str] = field(default_factory=list)
    seed: int = 0
    tuned_values: dict[str, float] = field(default_factory=dict)
    check: list[CheckRow] = field(default_factory=list)
    latency: "LatencyEstimate | None" = None  # the camera latency estimate (None: not searched)

    def text(self) -> str:
        """A short human-readable report."""
        def fmt(c: NoTruthCandidate) -> str:
            p = ", ".join(f"{k} x{v:g}" if k in _MULTIPLIERS else f"{k}={v:g}" for k, v in c.params)
            per = "; ".join(f"{k}: NIS/dof {v.nis_per_dof:.2f}, outside {v.outside_pct:.1f} %, "
                            f"whiteness excess {v.whiteness_excess:.3f}" for k, v in c.sensors)
            return f"{p}: score {c.score:.3f} ({per or 'no sensor scored'})"
        lines = [f"tuned without truth (NIS and innovation whiteness) on {len(self.datasets)} "
                 f"dataset(s): {', '.join(self.datasets)}; seed {self.seed}",
                 f"objective per sensor: |ln(NIS/dof)| + {OUTSIDE_WEIGHT:g} x (share outside the "
                 f"{100 * NIS_PROBABILITY:.0f} % band - {100 * (1 - NIS_PROBABILITY):.0f} %) + "
                 f"{WHITENESS_WEIGHT:g} x whiteness excess (lags 1..{WHITENESS_LAGS})",
                 f"baseline  {fmt(self.baseline)}", f"best      {fmt(self.best)}",
                 f"evaluations: {len(self.evaluated)}"]
        lines += [f"tuned {k}: {v:g}" for k, v in self.tuned_values.items()]
        for row in self.check:
            lines.append(f"check on {row.dataset} (truth): horizontal RMS {row.rms_before:.4f} -> "
                         f"{row.rms_after:.4f} m, NEES/dof {row.nees_per_dof_before:.2f} -> "
                         f"{row.nees_per_dof_after:.2f}")
        if self.latency is not None:
            lines.append(self.latency.text())
        return "\n".join(lines)


def sensor_score(results: Sequence[Any], kind: str, start_ns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(NIS (N,), dof (N,), normalized innovations (N, dof_max)) of the gated results of one
    kind at or after ``start_ns``, in time order."""
    sel = [r for r in results if r.kind == kind and r.dof > 0 and r.stamp_ns >= start_ns
           and math.isfinite(r.nis)]
    sel.sort(key=lambda r: r.stamp_ns)
    dof = np.array([r.dof for r in sel], dtype=int)
    width = int(dof.max()) if len(dof) else 0
    inn = np.full((len(sel), width), np.nan)
    for i, r in enumerate(sel):
        inn[i, :len(r.innovation[:width])] = r.innovation[:width]
    return np.array([r.nis for r in sel], dtype=float), dof, inn


def no_truth_objective(per_dataset: Sequence[Sequence[Any]], start_ns: Sequence[int],
                       kinds: Sequence[str] = NO_TRUTH_KINDS
                       ) -> tuple[float, tuple[tuple[str, SensorScore], ...]]:
    """(score, per-sensor figures) of update results (one list per dataset, each scored from
    its ``start_ns`` on): per sensor |ln(mean clipped NIS / dof)| + OUTSIDE_WEIGHT x the share
    of results outside their two-sided band beyond 1 - NIS_PROBABILITY + WHITENESS_WEIGHT x the
    whiteness excess of the normalized innovations (per dataset, weighted by results), the
    mean over the sensors scored; inf when none is."""
    out: list[tuple[str, SensorScore]] = []
    for kind in kinds:
        nis_all, dof_all, excess, weights = [], [], [], []
        for results, t0 in zip(per_dataset, start_ns):
            nis, dof, inn = sensor_score(results, kind, t0)
            if len(nis) < MIN_RESULTS:
                continue
            nis_all.append(np.minimum(nis, chi2.ppf(NIS_WINSOR_PROBABILITY, dof)))
            dof_all.append(dof)
            w = whiteness(inn, WHITENESS_LAGS, NIS_PROBABILITY)
            e = whiteness_excess(w)
            if math.isfinite(e):
                excess.append(e)
                weights.append(len(nis))
        if not nis_all:
            continue
        nis, dof = np.concatenate(nis_all), np.concatenate(dof_all)
        ratio = float(nis.sum() / dof.sum())
        lo = chi2.ppf(0.5 * (1 - NIS_PROBABILITY), dof)
        hi = chi2.ppf(0.5 * (1 + NIS_PROBABILITY), dof)
        outside = float(np.mean((nis < lo) | (nis > hi)))
        white = float(np.average(excess, weights=weights)) if excess else 0.0
        term = abs(math.log(max(ratio, 1e-12))) + OUTSIDE_WEIGHT * max(outside - (1 - NIS_PROBABILITY), 0.0) \
            + WHITENESS_WEIGHT * white
        out.append((kind, SensorScore(len(nis), ratio, 100.0 * outside, white, term)))
    if not out:
        return math.inf, ()
    return float(np.mean([s.term for _, s in out])), tuple(out)


def score_config_no_truth(config: FusionConfig, datasets: Sequence[Dataset], start_s: float,
                          kinds: Sequence[str] = NO_TRUTH_KINDS
                          ) -> tuple[float, tuple[tuple[str, SensorScore], ...]]:
    """:func:`no_truth_objective` of a config run on ``datasets`` (truth never read)."""
    per, starts = [], []
    for ds in datasets:
        res = run_dataset(make_estimator(config, ds.height_map), ds)
        if not res.outputs:
            return math.inf, ()
        per.append(res.update_results)
        starts.append(res.outputs[0].stamp_ns + int(round(start_s * 1e9)))
    return no_truth_objective(per, starts, kinds)


def tune_no_truth(datasets: Sequence[Dataset], base_config: FusionConfig,
                  space: TuneSpace | None = None, seed: int = 0, start_s: float = 2.0,
                  kinds: Sequence[str] = NO_TRUTH_KINDS, check: Sequence[Dataset] = (),
                  latency: LatencySearch | None = None) -> tuple[FusionConfig, NoTruthReport]:
    """Search the noise parameters of :func:`tune` on ``datasets`` without their truth, from
    NIS and innovation whiteness alone (:func:`no_truth_objective`): coordinate descent over
    the same grid, the parameters visited in an order drawn from ``seed`` each round (every
    setting evaluated once; the same seed gives the same result). ``check``: datasets with
    truth on which the base and the tuned config are scored (RMS, NEES) for the report.
    latency: first estimate a constant camera latency from the pooled NIS with the base config
    (:func:`estimate_latency` without truth) and search the noise on the measurements
    re-stamped by it when it is adopted; the check scores the base config at the recorded
    stamps and the tuned one at the re-stamped ones."""
    if not datasets:
        raise InputError("tune --no-truth: no datasets given")
    lat = None
    if latency is not None:
        lat = estimate_latency(datasets, base_config, latency, truth=False, start_s=start_s,
                               kinds=kinds)
        datasets = [restamp_visual(d, lat.applied_s) for d in datasets]
    space = space or TuneSpace()
    grid, current = search_grid(space, base_config)
    rng = np.random.default_rng(seed)
    orders = [list(rng.permutation(list(grid))) for _ in range(space.rounds)]
    cache: dict[tuple[tuple[str, float], ...], NoTruthCandidate] = {}
    evaluated: list[NoTruthCandidate] = []

    def evaluate_params(params: dict[str, float]) -> NoTruthCandidate:
        key = tuple(sorted(params.items()))
        if key not in cache:
            score, sensors = score_config_no_truth(_apply(base_config, params), datasets, start_s, kinds)
            cache[key] = NoTruthCandidate(key, score, sensors)
            evaluated.append(cache[key])
        return cache[key]

    baseline = evaluate_params(current)
    best = coordinate_descent(grid, current, evaluate_params, space.rounds,
                              order=lambda k: [str(n) for n in orders[k]])
    tuned = _apply(base_config, dict(best.params))
    rows = []
    for ds in check:
        _, h0, n0, _ = score_config(base_config, [ds], start_s, 2.0)
        _, h1, n1, _ = score_config(tuned, [restamp_visual(ds, lat.applied_s if lat else 0.0)],
                                    start_s, 2.0)
        rows.append(CheckRow(ds.name, h0, h1, n0, n1))
    return tuned, NoTruthReport(baseline, best, evaluated, [d.name for d in datasets], seed,
                                tuned_values(tuned, dict(best.params)), rows, lat)


# ---- a constant camera latency ---------------------------------------------------------------

LATENCY_RISE = 0.1  # with truth: the resolution is the latency change that raises the score this much (share)


@dataclass(frozen=True)
class LatencySearch:
    """How :func:`estimate_latency` searches: a grid from lo_s to hi_s in steps of step_s (s),
    then scipy's bounded Brent minimization (golden section with parabolic steps) within one
    step either side of the grid's best, down to tol_s; the curvature is taken from the scores
    half a step either side of the estimate. max_resolution_s: the widest resolution (s) an
    estimate may have and still be adopted."""

    lo_s: float = -0.2
    hi_s: float = 0.2
    step_s: float = 0.02
    tol_s: float = 0.001
    max_resolution_s: float = 0.01

    def __post_init__(self) -> None:
        if not (self.lo_s < self.hi_s and self.step_s > 0.0 and self.tol_s > 0.0
                and self.max_resolution_s > 0.0):
            raise InputError(f"latency search: need lo_s < hi_s and step_s, tol_s, max_resolution_s > 0, "
                             f"got {self}")
        if self.step_s > self.hi_s - self.lo_s:
            raise InputError(f"latency search: step_s {self.step_s} s is wider than the range "
                             f"{self.lo_s}..{self.hi_s} s")

    def grid(self) -> np.ndarray:
        """The coarse latencies (s), 0 among them when the range holds it."""
        n = int(math.floor((self.hi_s - self.lo_s) / self.step_s + 1e-9))
        g = self.lo_s + self.step_s * np.arange(n + 1)
        if self.lo_s <= 0.0 <= self.hi_s:
            g = np.union1d(g, [0.0])
        return g


@dataclass(frozen=True)
class LatencyEstimate:
    """A constant camera latency estimated from the recorded DA4AD measurements.

    latency_s: the latency (s) found on top of the one the measurements were stamped with (the
    profile's ``latency_s``): a measurement stamped t shows the scene at t - latency_s; adopted:
    whether the tune used it (False: not identifiable, 0 used); objective: ``truth`` (the tune's
    score: horizontal RMS with the NEES penalty) or ``nis`` (pooled NIS per dof,
    :func:`pooled_nis`); score and score_at_zero: the objective at the estimate and at 0;
    curvature: its second difference there (objective per s^2); resolution_s: the latency
    change that moves the objective by what is significant (``nis``: a change of 1 in the
    summed NIS, the likelihood's one sigma; ``truth``: a rise of LATENCY_RISE); evaluated:
    (latency s, score) in evaluation order; warning: '' or one line saying why not adopted."""

    latency_s: float
    adopted: bool
    objective: str
    score: float
    score_at_zero: float
    curvature: float
    resolution_s: float
    evaluated: tuple[tuple[float, float], ...] = ()
    warning: str = ""

    @property
    def applied_s(self) -> float:
        """The latency the tune applied (s): the estimate when adopted, else 0."""
        return self.latency_s if self.adopted else 0.0

    def text(self) -> str:
        """Report lines (ms)."""
        what = "horizontal RMS with NEES penalty" if self.objective == "truth" else "pooled NIS/dof"
        line = (f"camera latency (on top of the profile's): {1e3 * self.latency_s:+.1f} ms, resolution "
                f"{1e3 * self.resolution_s:.1f} ms, {what} {self.score_at_zero:.4g} at 0 -> "
                f"{self.score:.4g}, {len(self.evaluated)} evaluations: "
                f"{'adopted' if self.adopted else 'not adopted (0 used)'}")
        return line + (f"\nwarning: {self.warning}" if self.warning else "")


def restamp_visual(dataset: Dataset, latency_s: float) -> Dataset:
    """``dataset`` with every DA4AD measurement stamped ``latency_s`` earlier (the time its image
    was taken when the camera stamps its frames that late) and arriving when it did (the delay
    grows by the latency, never below 0).

    Re-stamping is exact for the measured pose (prior composed with offset, in the world) and
    its covariance, which is all the fusion uses: the prior, computed by the recording pass's
    filter at the original stamp, only centred the localizer's search, so a latency that moves
    the true pose far beyond the search window would have changed the measurements themselves,
    which this does not model."""
    d = int(round(latency_s * 1e9))
    if d == 0:
        return dataset
    return replace(dataset, visual=[replace(m, stamp_ns=m.stamp_ns - d) for m in dataset.visual],
                   visual_delay_ns=max(dataset.visual_delay_ns + d, 0))


def pooled_nis(config: FusionConfig, datasets: Sequence[Dataset], start_s: float,
               kinds: Sequence[str] = NO_TRUTH_KINDS) -> tuple[float, int]:
    """(summed NIS / summed dof, summed dof) of the ``kinds`` results of a config run on
    ``datasets`` (truth never read), each NIS clipped at its NIS_WINSOR_PROBABILITY point, from
    ``start_s`` after the first output; a sensor with fewer than MIN_RESULTS results in a
    dataset is left out there. With the noise model fixed, the summed NIS is -2 log of the
    innovations' likelihood up to a constant: what a parameter that only moves measurements (a
    latency) should minimize; the no-truth objective's |ln(NIS/dof)| would instead prefer a
    latency whose errors offset another sensor's unmodelled bias. (inf, 0) when none scored."""
    total, dof_sum = 0.0, 0
    for ds in datasets:
        res = run_dataset(make_estimator(config, ds.height_map), ds)
        if not res.outputs:
            return math.inf, 0
        t0 = res.outputs[0].stamp_ns + int(round(start_s * 1e9))
        for kind in kinds:
            nis, dof, _ = sensor_score(res.update_results, kind, t0)
            if len(nis) < MIN_RESULTS:
                continue
            total += float(np.minimum(nis, chi2.ppf(NIS_WINSOR_PROBABILITY, dof)).sum())
            dof_sum += int(dof.sum())
    return (total / dof_sum, dof_sum) if dof_sum else (math.inf, 0)


def estimate_latency(datasets: Sequence[Dataset], config: FusionConfig,
                     search: LatencySearch | None = None, truth: bool = True, start_s: float = 2.0,
                     nees_tolerance: float = 2.0,
                     kinds: Sequence[str] = NO_TRUTH_KINDS) -> LatencyEstimate:
    """A constant camera latency common to ``datasets``: the DA4AD measurements re-stamped by
    each candidate (:func:`restamp_visual`) and replayed with ``config``, scored with truth by
    :func:`score_config` (the tune's objective) or without by :func:`pooled_nis`; a grid, then
    Brent's method around its best (:class:`LatencySearch`; deterministic).

    What identifies it: at speed v a latency moves the measured pose by v x latency along the
    track, and by the yaw rate x latency in yaw. Truth sees that shift directly; without truth
    only its changes do (with speed, heading, yaw rate) against the IMU's propagation, and its
    whole size against GNSS fixes. On a drive at constant speed and yaw rate without GNSS the
    shift is constant and the IMU cannot tell it: the objective is flat there, the resolution
    wide, and the estimate is not adopted (the warning says so)."""
    search = search or LatencySearch()
    if not datasets:
        raise InputError("latency estimate: no datasets given")
    cache: dict[int, tuple[float, int]] = {}
    order: list[tuple[float, float]] = []

    def f(latency_s: float) -> float:
        key = int(round(latency_s * 1e9))
        if key not in cache:
            shifted = [restamp_visual(d, key * 1e-9) for d in datasets]
            if truth:
                val, dof = score_config(config, shifted, start_s, nees_tolerance)[0], 0
            else:
                val, dof = pooled_nis(config, shifted, start_s, kinds)
            cache[key] = (float(val), dof)
            order.append((key * 1e-9, float(val)))
        return cache[key][0]

    grid = search.grid()
    scores = np.array([f(float(x)) for x in grid])
    objective = "truth" if truth else "nis"
    at_zero = f(0.0)
    if not np.isfinite(scores).any():
        return LatencyEstimate(0.0, False, objective, math.inf, at_zero, math.nan, math.inf,
                               tuple(order), "camera latency: no latency gave a finite objective "
                               "(no fused output or no scored sensor): not estimated")
    g = float(grid[int(np.nanargmin(np.where(np.isfinite(scores), scores, np.inf)))])
    lo, hi = max(search.lo_s, g - search.step_s), min(search.hi_s, g + search.step_s)
    minimize_scalar(f, bounds=(lo, hi), method="bounded", options={"xatol": search.tol_s})
    best_key = min(cache, key=lambda k: cache[k][0])
    x, f0 = best_key * 1e-9, cache[best_key][0]
    h = 0.5 * search.step_s
    curvature = (f(x + h) + f(x - h) - 2.0 * f0) / h ** 2
    if not math.isfinite(curvature) or curvature <= 0.0:
        resolution = math.inf
    elif truth:
        resolution = math.sqrt(2.0 * LATENCY_RISE * f0 / curvature)
    else:
        resolution = math.sqrt(2.0 / (curvature * max(cache[best_key][1], 1)))
    warning = ""
    if resolution > search.max_resolution_s:
        warning = (f"camera latency only weakly identifiable: resolution {1e3 * resolution:.0f} ms > "
                   f"{1e3 * search.max_resolution_s:.0f} ms (the objective barely changes with it; it "
                   f"needs speed or heading changes, or GNSS, or truth): {1e3 * x:+.1f} ms not adopted")
    elif min(x - search.lo_s, search.hi_s - x) < 2.0 * search.tol_s:
        warning = (f"camera latency: the best, {1e3 * x:+.1f} ms, is at the edge of the search range "
                   f"{1e3 * search.lo_s:+.0f}..{1e3 * search.hi_s:+.0f} ms: not adopted")
    return LatencyEstimate(x, not warning, objective, f0, at_zero, curvature, resolution,
                           tuple(order), warning)


def save_config(config: FusionConfig, path: str | Path, header: str = "") -> Path:
    """Write a config as YAML (loadable by load_fusion_config); ``header`` becomes comments."""
    path = Path(path)
    text = "".join(f"# {line}\n" for line in header.splitlines())
    text += "# Units as in configs/fusion/default.yaml.\n"
    text += yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False)
    return atomic_write_text(path, text)  # temp name, fsync, rename; OS failures: OutputError
