"""Noise-model tuning: search R inflation, IMU densities and gate probabilities that minimize
the horizontal error while keeping the filter consistent (NEES), on datasets with ground truth
(simulated drives or logs turned into :class:`Dataset`). ``da4ad tune`` calls :func:`tune`.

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
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import yaml
from scipy.spatial.transform import Rotation

from da4ad.io.config import deep_merge, validate
from da4ad.io.errors import ConfigError, InputError

from .config import FusionConfig
from .consistency import autocorrelation, pose2_errors
from .dataset import Dataset, evaluate, run_dataset, visual_poses
from .estimator import make_estimator
from .so3 import yaw_of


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


def tune(datasets: Sequence[Dataset], base_config: FusionConfig,
         space: TuneSpace | None = None, nees_tolerance: float = 2.0,
         start_s: float = 2.0) -> tuple[FusionConfig, TuneReport]:
    """Search the noise parameters on ``datasets`` (each with truth); returns the best config
    and the report. start_s: seconds after the first output left out of the scores."""
    if not datasets:
        raise InputError("tune: no datasets given")
    if nees_tolerance < 1.0:
        raise InputError(f"tune: nees_tolerance must be >= 1, got {nees_tolerance}")
    space = space or TuneSpace()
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
    best = baseline
    for _ in range(space.rounds):
        improved = False
        for name, values in grid.items():
            for value in values:
                cand = evaluate_params({**current, name: value})
                if cand.score < best.score - 1e-12:
                    best, improved = cand, True
            current = dict(best.params)
        if not improved:
            break
    tuned = _apply(base_config, dict(best.params))
    values = {"visual.inflation": tuned.visual.inflation,
              "visual.gate.probability": tuned.visual.gate.probability,
              "imu.accelerometer_noise_density": tuned.imu.accelerometer_noise_density,
              "imu.gyroscope_noise_density": tuned.imu.gyroscope_noise_density}
    for kind in _CORRELATED:
        if f"{kind}_correlated_fraction" in current:
            e = getattr(tuned, kind).error_state
            values[f"{kind}.error_state.correlated_fraction"] = \
                e.correlated_fraction[0] if e.enabled else 0.0
            values[f"{kind}.error_state.correlation_time_s"] = e.correlation_time_s
    report = TuneReport(baseline=baseline, best=best, evaluated=order,
                        datasets=[d.name for d in datasets], nees_tolerance=nees_tolerance,
                        tuned_values=values,
                        visual_autocorrelation=visual_error_autocorrelation(datasets))
    return tuned, report


AUTOCORRELATION_LAGS_S = (0.1, 0.5, 2.0)


def normalized_visual_errors(dataset: Dataset) -> tuple[np.ndarray, np.ndarray]:
    """(stamps (N,) ns, errors (N, 3)) of the dataset's available DA4AD measurements inside the
    truth span: truth minus measurement in the truth's body frame (longitudinal m, lateral m,
    yaw rad), each divided by its claimed std (the measurement's own covariance, rotated)."""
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


def save_config(config: FusionConfig, path: str | Path, header: str = "") -> Path:
    """Write a config as YAML (loadable by load_fusion_config); ``header`` becomes comments."""
    path = Path(path)
    text = "".join(f"# {line}\n" for line in header.splitlines())
    text += "# Units as in configs/fusion/default.yaml.\n"
    text += yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False)
    try:
        path.write_text(text, encoding="utf-8")
    except OSError as err:
        raise ConfigError(f"{path}: cannot write config ({err.strerror or err})") from None
    return path
