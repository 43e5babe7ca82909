"""The fault matrix (issue 17, section 3): every sensor fault class x 3 severities x (ESKF,
smoother), with DA4AD and with GNSS + IMU only, scored against the issue's targets.

Data. Each run is one trial of the default sim config (``--seeds``: trial indices; each trial
its own drive, IMU noise and fault draws) built without rendering: the trial's trajectory, its
IMU (``simulate_imu_arrays``) and GNSS track (``simulate_gnss_track``) with the seeds
``da4ad simulate`` uses, the fault schedule drawn by ``draw_schedule`` and written into them by
``apply_imu_faults`` / ``apply_gnss_faults`` exactly as into a log (header stamps, arrival times,
values). The scored window is the held-out part of the drive (the last HELD_OUT_FRACTION of
the route); it is extended back where a preset's events need more time than it holds (the
events, their quiet margins, as the sim places them). The clip starts ``--warmup-s`` before
the window so that the estimator has started when the faults begin; faults are drawn inside
the window only.

Sensor setups. ``da4ad``: DA4AD at the camera rate + GNSS at the sim's rate + IMU, the default
fusion config (road height map from the route); ``gnss1`` / ``gnss5``: GNSS + IMU only at 1 Hz
/ 5 Hz, ``configs/fusion/gnss_imu.yaml``. The smoother runs its preset on top
(``configs/fusion/smoother.yaml``). The antenna lever arm is the sim receiver's.

DA4AD is synthetic (``fusion.synthetic``): truth at the exposure plus noise drawn from the
covariance it claims times the default config's inflation (the tuned under-claim of the real
localizer), a persistent (Gauss-Markov) share as the config models, N/A and gross outliers;
it arrives ``--visual-delay-s`` after its stamp. Camera faults act on this stream: latency:
each result is stamped ``latency`` after the exposure whose pose it measures; drops: the
dropped frames give no result at all; exposure jumps: a frame inside a jump is N/A with
probability ``exposure_na_per_stop`` x |stops| (at most EXPOSURE_NA_MAX), and the others carry
(1 + |stops|) x the noise their covariance claims. Camera faults do not apply without DA4AD.

Per run: fused horizontal RMS and max over the window, the share of epochs emitted, silent
failure (epochs with status VALID or OK whose true horizontal error exceeds 3 sigma and
SILENT_MIN_M; sigma: the square root of the larger eigenvalue of the horizontal covariance) as
a share of the epochs, time to recover after each fault event ends (from the schedule's truth:
the epoch from which the error stays within max(3 sigma, SILENT_MIN_M) until the next fault
starts or the window ends, the estimator emitting all the while; a permanent fault such as a
bias step is thus judged to the window's end), never-recovered (in the window's last END_S: the estimator
emitted for less than half of it, or more than half of its epochs are over that bound), the
estimator's event counts. References per configuration: the ``ideal`` preset and the
``realistic`` one (no fault events). GNSS + IMU at 1 Hz with one fix in five withheld: the
ESKF's causal error at the withheld fixes (the FusedState emitted at the newest IMU epoch at or
before the fix's stamp, moved by its velocity to the stamp) against the GTSAM iSAM2 reference of
``bench/gtsam_reference.py`` on the same clip.

Runs go one per forked child (a timeout per run, a crash is a result), each appended to a
JSON-lines checkpoint as it ends; ``--resume`` skips the runs already there.

    .venv/bin/python bench/fault_matrix.py [--quick] [--seeds 1,2] [--out docs/results/fault_matrix.json]
        [--resume] [--jobs 2] [--presets a,b] [--severities low,high] [--estimators eskf]
        [--sensors gnss1] [--window-s S] [--warmup-s S] [--quiet-s S] [--no-references]
        [--no-gtsam] [--gtsam-presets a,b] [--gtsam-seeds 1,2]
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import multiprocessing as mp
import sys
import time
import traceback
from dataclasses import asdict, dataclass, field, replace
from functools import lru_cache
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from provenance import provenance  # noqa: E402  (bench/provenance.py)
from da4ad.fusion.config import FusionConfig, load_fusion_config  # noqa: E402
from da4ad.fusion.dataset import Truth  # noqa: E402
from da4ad.fusion.estimator import Estimator, make_estimator  # noqa: E402
from da4ad.fusion.synthetic import SyntheticVisualOptions, synthetic_visual  # noqa: E402
from da4ad.fusion.updaters.height import FunctionHeightMap, HeightMap  # noqa: E402
from da4ad.io.config import deep_merge, packaged_config, read_yaml  # noqa: E402
from da4ad.io.errors import ConfigError, Da4adError, InputError  # noqa: E402
from da4ad.io.records import FilterStatus, FusedState, GnssFix, VisualMeasurement  # noqa: E402
from da4ad.sim.config import SimConfig, load_sim_config  # noqa: E402
from da4ad.sim.drive import segment_times  # noqa: E402
from da4ad.sim.faults import (FaultEvent, FaultsConfig, FaultSchedule, apply_gnss_faults,  # noqa: E402
                              apply_imu_faults, camera_plan, draw_schedule, fault_preset_names,
                              load_fault_preset, SEVERITIES)
from da4ad.sim.gnss import simulate_gnss_track  # noqa: E402
from da4ad.sim.imu import simulate_imu_arrays  # noqa: E402
from da4ad.sim.route import Route, build_route  # noqa: E402
from da4ad.sim.trajectory import Trajectory, drive  # noqa: E402

import gtsam_reference as gref  # noqa: E402  (bench/gtsam_reference.py)

ROOT = Path(__file__).resolve().parents[1]
HELD_OUT_FRACTION = 0.3  # the held-out part: the last 30 % of the route (the shipped split)
REFERENCE_PRESETS = ("ideal", "realistic")
ESTIMATORS = ("eskf", "smoother")
SILENT_MIN_M = 0.5  # m, a silent failure's error is over 3 sigma and over this
MAX_GAP_S = 0.1  # s between emitted epochs beyond which the estimator counts as not emitting
STOP_LAG_S = 0.5  # s before the next fault (or the window's end) whose epochs may be missing
END_S = 1.0  # s at the window's end judged for never-recovered
RECOVERY_LIMIT_S = 10.0  # s, the recovery target after a fault ends
LONG_OUTAGE_S = 100.0  # s; a GNSS outage at least this long (the 120 s) gets:
LONG_OUTAGE_LIMIT_S = 20.0  # s to recover
SILENT_LIMIT = 0.005  # share of epochs, every run (0 with the ideal preset)
EXPOSURE_NA_MAX = 0.95  # the most a frame in an exposure jump is N/A
WITHHOLD_EVERY = 5  # GNSS + IMU comparison: one fix in five withheld, scored there


@dataclass(frozen=True)
class SensorSetup:
    """What the estimator gets: DA4AD (at the camera rate) or not, GNSS at ``gnss_rate_hz``."""

    name: str
    visual: bool
    gnss_rate_hz: float


SENSORS = {
    "da4ad": SensorSetup("da4ad", True, 5.0),
    "gnss1": SensorSetup("gnss1", False, 1.0),
    "gnss5": SensorSetup("gnss5", False, 5.0),
}


@dataclass(frozen=True)
class BenchOptions:
    """Settings shared by every run (units in the comments); part of the checkpoint's header."""

    warmup_s: float = 20.0  # s of driving before the scored window (the estimator starts there)
    window_s: float | None = None  # s, scored window length (None: the held-out part)
    quiet_s: float | None = None  # s, both quiet margins of the faults (None: the preset's)
    visual_delay_s: float = 0.05  # s from a DA4AD result's stamp to its arrival
    visual_na_fraction: float = 0.15  # DA4AD N/A share outside faults
    visual_outliers_per_min: float = 2.0  # gross DA4AD outliers per minute
    visual_sigma: tuple[float, float, float] = (0.08, 0.05, math.radians(0.15))  # m, m, rad:
    # true DA4AD error std (longitudinal, lateral, yaw) before the persistent share is split off
    exposure_na_per_stop: float = 0.35  # N/A probability per EV of an exposure jump
    run_timeout_s: float = 900.0  # s of wall time per run before it counts as hung

    def key(self) -> dict[str, Any]:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}


@dataclass(frozen=True)
class RunSpec:
    """One cell of the matrix."""

    sensors: str
    estimator: str
    preset: str
    severity: str
    trial: int

    @property
    def key(self) -> str:
        return f"{self.sensors}/{self.estimator}/{self.preset}/{self.severity}/t{self.trial}"


# --------------------------------------------------------------------------- clips

@dataclass
class Clip:
    """One run's inputs: the IMU as the driver delivers it (header stamps, arrival times,
    gyro, accel), GNSS fixes, DA4AD results, truth, the schedule and the windows (int ns)."""

    imu_stamp_ns: np.ndarray
    imu_arrival_ns: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    gnss: list[GnssFix]
    visual: list[VisualMeasurement]
    truth: Truth
    height_map: HeightMap | None
    schedule: FaultSchedule
    clip_ns: tuple[int, int]
    window_ns: tuple[int, int]
    imu_rate_hz: float
    lever_arm: tuple[float, float, float]


@lru_cache(maxsize=1)
def sim_config() -> SimConfig:
    return load_sim_config()


@lru_cache(maxsize=1)
def sim_route() -> Route:
    cfg = sim_config()
    return build_route(cfg.route, cfg.seed)


@lru_cache(maxsize=16)
def trial_drive(trial: int) -> Trajectory:
    """Trial ``trial``'s drive (as ``sim.drive.trial_trajectory``, without building the town)."""
    cfg = sim_config()
    if not 0 <= trial < len(cfg.trials):
        raise ConfigError(f"--seeds: no trial {trial}; the sim config has {len(cfg.trials)} "
                          f"(0..{len(cfg.trials) - 1})")
    start = cfg.start_utc_ns + int(cfg.trials[trial].days_after_first * 86400e9)
    return drive(sim_route(), cfg.drive, cfg.trial_seed(trial), start_ns=start)


@lru_cache(maxsize=None)
def preset_faults(preset: str, severity: str, options: BenchOptions) -> FaultsConfig:
    faults = load_fault_preset(preset, severity)
    if options.quiet_s is not None:
        faults = faults.model_copy(update={"quiet_start_s": options.quiet_s,
                                           "quiet_end_s": options.quiet_s})
    return faults


def needed_window_s(faults: FaultsConfig) -> float:
    """Seconds the preset's events need (quiet margins plus the longest events one after
    another, one second of slack each): the sim shortens events that do not fit."""
    specs: list[tuple[int, float]] = []
    for spec in (faults.imu.dropouts, faults.imu.stuck, faults.gnss.multipath, faults.gnss.outages,
                 faults.gnss.overoptimistic, faults.camera.drop_bursts, faults.camera.exposure_jumps):
        specs.append((spec.count, spec.duration_s[1]))
    busiest = max((n * (d + 1.0) for n, d in specs), default=0.0)
    return faults.quiet_start_s + faults.quiet_end_s + busiest


def windows(traj: Trajectory, faults: FaultsConfig, options: BenchOptions
            ) -> tuple[tuple[int, int], tuple[int, int]]:
    """(clip, scored window) int ns: the window is the held-out part (or its last window_s),
    extended back when the faults need more; the clip starts warmup_s before it."""
    h0, h1 = segment_times(traj, (1.0 - HELD_OUT_FRACTION, 1.0))
    length = (h1 - h0) * 1e-9 if options.window_s is None else options.window_s
    length = max(length, needed_window_s(faults))
    w0 = max(traj.start_ns, h1 - int(round(length * 1e9)))
    c0 = max(traj.start_ns, w0 - int(round(options.warmup_s * 1e9)))
    return (c0, h1), (w0, h1)


def visual_stream(traj: Trajectory, cam_t: np.ndarray, schedule: FaultSchedule,
                  options: BenchOptions, inflation: float, correlated: tuple[float, float, float],
                  correlation_time_s: float, seed: int) -> list[VisualMeasurement]:
    """Synthetic DA4AD results for the exposures ``cam_t`` under the schedule's camera faults
    (see the module docstring)."""
    plan = camera_plan(cam_t, schedule)
    keep = plan.keep
    t_exp = cam_t[keep]
    if t_exp.size == 0:
        return []
    s = traj.sample(t_exp)
    minutes = (t_exp[-1] - t_exp[0]) * 1e-9 / 60.0
    sl, sa, sy = options.visual_sigma
    opts = SyntheticVisualOptions(sigma_long=sl, sigma_lat=sa, sigma_yaw=sy,
                                  na_fraction=options.visual_na_fraction,
                                  outliers=int(round(options.visual_outliers_per_min * minutes)),
                                  correlated_fraction=correlated,
                                  correlation_time_s=correlation_time_s)
    stamps = t_exp + schedule.camera_latency_ns
    meas = synthetic_visual(stamps, s.position, s.rotation.as_matrix(), opts, seed).measurements
    gain = plan.gain[keep]
    rng = np.random.default_rng(np.random.SeedSequence([seed, 17, 1]))
    out = []
    for m, g in zip(meas, gain):
        stops = abs(math.log2(g)) if g > 0 else 0.0
        if stops > 0 and m.available:
            if rng.random() < min(EXPOSURE_NA_MAX, options.exposure_na_per_stop * stops):
                m = VisualMeasurement.unavailable(m.stamp_ns, m.prior, "exposure jump (synthetic)")
            else:
                extra = math.sqrt((1.0 + stops) ** 2 - 1.0)
                L = np.linalg.cholesky(m.covariance)
                m = replace(m, offset=m.offset + extra * (L @ rng.normal(size=3)))
        if m.available:  # the claim: the true covariance / the config's inflation
            m = replace(m, covariance=m.covariance / inflation)
        out.append(m)
    return out


def build_clip(trial: int, preset: str, severity: str, sensors: SensorSetup,
               options: BenchOptions, visual_model: FusionConfig | None = None) -> Clip:
    """The inputs of one run (see the module docstring); ``visual_model``: the config whose
    DA4AD inflation and correlated-error model the synthetic results follow."""
    cfg = sim_config()
    seed = cfg.trial_seed(trial)
    traj = trial_drive(trial)
    faults = preset_faults(preset, severity, options)
    (c0, c1), (w0, w1) = windows(traj, faults, options)
    period = int(round(1e9 / cfg.imu.rate_hz))
    cam_period = int(round(1e9 / cfg.camera_rate_hz))
    cam_t = np.arange(c0 + cam_period // 2, c1 + 1, cam_period, dtype=np.int64)
    in_window = (cam_t >= w0) & (cam_t <= w1)
    schedule = draw_schedule(faults, seed, (w0, w1), traj.start_ns, period, cam_t[in_window])
    dropped = np.zeros(cam_t.size, bool)
    dropped[in_window] = schedule.dropped_frames
    schedule = replace(schedule, dropped_frames=dropped)
    imu_t, gyro, accel, _ = simulate_imu_arrays(traj, cfg.imu.rate_hz, cfg.imu.noise, seed + 1)
    imu = apply_imu_faults(imu_t, gyro, accel, schedule)
    keep = (imu.true_ns >= c0) & (imu.true_ns <= c1)
    gcfg = cfg.gnss.model_copy(update={"enabled": True, "rate_hz": sensors.gnss_rate_hz})
    track = apply_gnss_faults(simulate_gnss_track(traj, gcfg, seed + 2), schedule)
    fixes = [f for f in track.fixes() if c0 <= f.stamp_ns <= c1]
    visual: list[VisualMeasurement] = []
    height_map: HeightMap | None = None
    if sensors.visual:
        vm = visual_model or load_fusion_config()
        es = vm.visual.error_state
        corr = tuple(es.correlated_fraction) if es.enabled else (0.3, 0.3, 0.3)
        visual = visual_stream(traj, cam_t, schedule, options, vm.visual.inflation, corr,
                               es.correlation_time_s, seed + 3)
        height_map = FunctionHeightMap(traj.route.ground_height, traj.route.ground_gradient)
    tt = np.arange(traj.start_ns, traj.end_ns + 1, 10_000_000, dtype=np.int64)
    ts = traj.sample(tt)
    return Clip(imu.stamp_ns[keep], imu.log_ns[keep], imu.gyro[keep], imu.accel[keep], fixes,
                visual, Truth(tt, ts.position, ts.rotation.as_quat()), height_map, schedule,
                (c0, c1), (w0, w1), cfg.imu.rate_hz, tuple(cfg.gnss.lever_arm_m))


# --------------------------------------------------------------------------- estimators

@lru_cache(maxsize=None)
def fusion_config(sensors: SensorSetup, estimator: str, lever_arm: tuple[float, ...]) -> FusionConfig:
    """The shipped preset of the setup, as a replay takes it: default.yaml with DA4AD (the
    smoother preset on top for the smoother), gnss_imu.yaml without (gnss_imu_smoother.yaml
    for the smoother); the sim receiver's lever arm."""
    over: dict[str, Any] = {}
    if estimator not in ("eskf", "smoother"):
        raise ConfigError(f"--estimators: unknown estimator {estimator!r}; valid: {', '.join(ESTIMATORS)}")
    if estimator == "smoother" and sensors.visual:
        over = read_yaml(packaged_config("fusion/smoother.yaml"))
    over = deep_merge(over, {"gnss": {"lever_arm": [float(x) for x in lever_arm]}})
    path = None if sensors.visual else packaged_config(
        "fusion/gnss_imu_smoother.yaml" if estimator == "smoother" else "fusion/gnss_imu.yaml")
    return load_fusion_config(path, overrides=over)


def feed(est: Estimator, clip: Clip, gnss: list[GnssFix] | None = None,
         visual_delay_ns: int = 0) -> list[FusedState]:
    """Feed the clip in arrival order (IMU at its arrival time, DA4AD at stamp + delay, GNSS at
    its stamp; ties: IMU first), the IMU between two measurement arrivals as one batch; flush;
    return every emitted epoch."""
    outputs: list[FusedState] = []
    est.add_callback(outputs.append)
    fixes = clip.gnss if gnss is None else gnss
    arrivals = [(int(m.stamp_ns) + visual_delay_ns, 1, i) for i, m in enumerate(clip.visual)]
    arrivals += [(int(f.stamp_ns), 2, i) for i, f in enumerate(fixes)]
    arrivals.sort()
    imu_at = clip.imu_arrival_ns
    start = 0
    for t, kind, i in arrivals:
        end = int(np.searchsorted(imu_at, t, side="right"))
        if end > start:
            est.feed_imu_batch(clip.imu_stamp_ns[start:end], clip.gyro[start:end], clip.accel[start:end],
                               imu_at[start:end])
            start = end
        if kind == 1:
            est.feed_visual(clip.visual[i])
        else:
            est.feed_gnss(fixes[i])
    if start < imu_at.size:
        est.feed_imu_batch(clip.imu_stamp_ns[start:], clip.gyro[start:], clip.accel[start:],
                           imu_at[start:])
    est.flush()
    return outputs


# --------------------------------------------------------------------------- scoring

@dataclass
class Epochs:
    """Outputs inside the scored window: stamps (N,) ns sorted, horizontal error (N,) m, its
    bound max(3 sigma, SILENT_MIN_M) (N,) m, 3 sigma (N,) m, status (N,)."""

    t: np.ndarray
    err: np.ndarray
    bound: np.ndarray
    three_sigma: np.ndarray
    status: np.ndarray

    @property
    def bad(self) -> np.ndarray:
        return self.err > self.bound


def epochs_in(outputs: list[FusedState], truth: Truth, window_ns: tuple[int, int]) -> Epochs:
    w0, w1 = window_ns
    lo, hi = max(w0, int(truth.stamps_ns[0])), min(w1, int(truth.stamps_ns[-1]))
    outs = sorted((o for o in outputs if lo <= o.stamp_ns <= hi), key=lambda o: o.stamp_ns)
    if not outs:
        z = np.zeros(0)
        return Epochs(np.zeros(0, np.int64), z, z, z, np.zeros(0, int))
    t = np.array([o.stamp_ns for o in outs], dtype=np.int64)
    p = np.array([o.position[:2] for o in outs])
    tp, _ = truth.at(t)
    err = np.linalg.norm(p - tp[:, :2], axis=1)
    cov = np.array([o.covariance[:2, :2] for o in outs])
    sigma = np.sqrt(np.maximum(np.linalg.eigvalsh(cov)[:, -1], 0.0))
    status = np.array([int(o.status) for o in outs])
    return Epochs(t, err, np.maximum(3.0 * sigma, SILENT_MIN_M), 3.0 * sigma, status)


def recovery_s(ep: Epochs, end_ns: int, stop_ns: int) -> float | None:
    """Seconds from ``end_ns`` to the epoch from which the error stays within its bound up to
    ``stop_ns`` (the next fault's start, or the window's end), the estimator emitting all the
    while (a gap over MAX_GAP_S between epochs counts as over the bound, the last STOP_LAG_S
    before ``stop_ns`` may be missing: outputs lag the input by a processing batch, which a
    reset at the next fault may drop); 0 when it never left the bound; None when it is not
    back by ``stop_ns``."""
    gap = int(MAX_GAP_S * 1e9)
    i0, i1 = int(np.searchsorted(ep.t, end_ns)), int(np.searchsorted(ep.t, stop_ns, side="right"))
    if i0 >= i1 or stop_ns - int(ep.t[i1 - 1]) > int(STOP_LAG_S * 1e9):
        return None  # nothing emitted after the end, or not emitting before the stop
    t = ep.t[i0:i1]
    bad = ep.bad[i0:i1] | (np.diff(np.concatenate([[end_ns], t])) > gap)
    last = np.flatnonzero(bad)
    if last.size == 0:
        return 0.0
    k = int(last[-1]) + 1
    if k >= t.size:
        return None
    return (int(t[k]) - end_ns) * 1e-9


def fault_events(schedule: FaultSchedule) -> list[FaultEvent]:
    """The events whose end starts a recovery: every scheduled event but RTK fixed spells and
    a mode spell that runs to the window's end."""
    out = []
    for e in schedule.events:
        if e.kind == "rtk_mode" and (e.params.get("mode") == "fixed" or e.end_ns > schedule.window_ns[1]):
            continue
        out.append(e)
    return out


def recovery_limit_s(e: FaultEvent) -> float:
    if e.kind == "outage" and (e.end_ns - e.start_ns) * 1e-9 >= LONG_OUTAGE_S:
        return LONG_OUTAGE_LIMIT_S
    return RECOVERY_LIMIT_S


COUNTERS = ("initializations", "recoveries", "full_reinitializations", "divergence_resets",
            "time_jumps", "clock_steps", "inconsistent_windows", "visual_standdowns",
            "status_changes", "imu_out_of_range", "imu_spikes", "imu_stuck", "imu_interpolated",
            "imu_gaps", "imu_duplicates", "imu_step_overlap", "imu_nonfinite",
            "measurements_too_old")


def score_epochs(ep: Epochs, events: list[tuple[str, int, int, float]], window_ns: tuple[int, int],
                 rate_hz: float) -> dict[str, Any]:
    """The per-run figures from the window's epochs and the fault events (kind, start ns,
    end ns, recovery limit s); see the module docstring."""
    w0, w1 = window_ns
    n = int(ep.t.size)
    out: dict[str, Any] = {"epochs": n, "emitted_share": min(1.0, n / max((w1 - w0) * 1e-9 * rate_hz, 1.0))}
    if n:
        vouch = ep.status >= int(FilterStatus.OK)
        silent = vouch & (ep.err > ep.three_sigma) & (ep.err > SILENT_MIN_M)
        out.update(rms_m=float(np.sqrt(np.mean(ep.err ** 2))), max_m=float(ep.err.max()),
                   silent_share=float(silent.mean()), silent_epochs=int(silent.sum()),
                   valid_ok_share=float(vouch.mean()), over_bound_share=float(ep.bad.mean()))
    else:
        out.update(rms_m=None, max_m=None, silent_share=0.0, silent_epochs=0, valid_ok_share=0.0,
                   over_bound_share=None)
    end0 = w1 - int(END_S * 1e9)
    last = ep.t >= end0
    emitted_end = int(last.sum()) >= 0.5 * END_S * rate_hz
    out["never_recovered"] = bool(not emitted_end or ep.bad[last].mean() > 0.5)
    starts = np.array(sorted(e[1] for e in events), dtype=np.int64)
    gap = int(MAX_GAP_S * 1e9)
    rows = []
    for kind, start, end, limit in events:
        later = starts[starts >= max(end, start + 1)]
        stop = int(later[0]) if later.size else w1
        continued = stop - end < gap or any(a < end < b for _, a, b, _ in events)
        if end > end0 or continued:
            continue  # too close to the window's end, or another fault goes on at its end
        r = recovery_s(ep, end, stop)
        rows.append({"kind": kind, "start_s": (start - w0) * 1e-9, "duration_s": (end - start) * 1e-9,
                     "recovery_s": r, "limit_s": limit, "met": r is not None and r <= limit})
    kinds: dict[str, int] = {}
    for ev in rows:
        kinds[ev["kind"]] = kinds.get(ev["kind"], 0) + 1
    out["faults"] = {"events": len(rows),
                     "recovery_max_s": max((ev["recovery_s"] for ev in rows if ev["recovery_s"] is not None),
                                           default=None),
                     "unrecovered": sum(ev["recovery_s"] is None for ev in rows),
                     "late": sum(not ev["met"] for ev in rows), "kinds": kinds,
                     # the slowest few in full (frame drops are many: not each one)
                     "slowest": sorted(rows, key=lambda ev: -1e18 if ev["recovery_s"] is None
                                       else -ev["recovery_s"])[:5]}
    return out


def run_events(schedule: FaultSchedule) -> list[tuple[str, int, int, float]]:
    return [(e.kind, int(e.start_ns), int(e.end_ns), recovery_limit_s(e)) for e in fault_events(schedule)]


def counts_of(diagnostics: Any) -> dict[str, Any]:
    """The estimator's counters and event counts of one run."""
    d = diagnostics
    counts: dict[str, Any] = {k: int(getattr(d, k)) for k in COUNTERS}
    counts["rejected"] = {k: int(v) for k, v in d.rejected.items() if v}
    counts["accepted"] = {k: int(v) for k, v in d.accepted.items() if v}
    return {"counts": counts, "events": {k: int(v) for k, v in sorted(d.events.items())}}


def save_epochs(path: Path, ep: Epochs, events: list[tuple[str, int, int, float]],
                window_ns: tuple[int, int], rate_hz: float) -> None:
    """What :func:`score_epochs` needs, so that a run can be scored again without running it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, t=ep.t, err=ep.err.astype(np.float32), three_sigma=ep.three_sigma.astype(np.float32),
                        status=ep.status.astype(np.int8), window=np.array(window_ns, np.int64),
                        rate=np.array(rate_hz), ev_kind=np.array([e[0] for e in events], dtype=str),
                        ev_t=np.array([[e[1], e[2]] for e in events], np.int64).reshape(-1, 2),
                        ev_limit=np.array([e[3] for e in events], float))
    tmp.replace(path)


def rescore(path: Path) -> dict[str, Any]:
    """:func:`score_epochs` again from a file of :func:`save_epochs`."""
    z = np.load(path)
    err, ts = z["err"].astype(float), z["three_sigma"].astype(float)
    ep = Epochs(z["t"], err, np.maximum(ts, SILENT_MIN_M), ts, z["status"].astype(int))
    events = [(str(k), int(a), int(b), float(lim)) for k, (a, b), lim in zip(z["ev_kind"], z["ev_t"], z["ev_limit"])]
    return score_epochs(ep, events, (int(z["window"][0]), int(z["window"][1])), float(z["rate"]))


def clip_info(clip: Clip) -> dict[str, Any]:
    c0, _ = clip.clip_ns
    w0, w1 = clip.window_ns
    sched = clip.schedule
    return {"window_s": (w1 - w0) * 1e-9, "warmup_s": (w0 - c0) * 1e-9,
            "imu_samples": int(clip.imu_stamp_ns.size), "gnss_fixes": len(clip.gnss),
            "visual": len(clip.visual),
            "visual_na": sum(not m.available for m in clip.visual),
            "camera_latency_ms": sched.camera_latency_ns * 1e-6,
            "schedule_events": len(sched.events)}


def run_one(spec: RunSpec, options: BenchOptions, epochs_dir: Path | None = None) -> dict[str, Any]:
    """Build, run and score one cell (its epochs saved under ``epochs_dir`` when given)."""
    sensors = SENSORS[spec.sensors]
    lever = tuple(sim_config().gnss.lever_arm_m)
    config = fusion_config(sensors, spec.estimator, lever)
    clip = build_clip(spec.trial, spec.preset, spec.severity, sensors, options,
                      fusion_config(sensors, "eskf", lever))
    t0 = time.perf_counter()
    est = make_estimator(config, clip.height_map)
    outputs = feed(est, clip, visual_delay_ns=int(round(options.visual_delay_s * 1e9)))
    wall = time.perf_counter() - t0
    ep = epochs_in(outputs, clip.truth, clip.window_ns)
    events = run_events(clip.schedule)
    if epochs_dir is not None:
        save_epochs(epochs_file(epochs_dir, spec.key), ep, events, clip.window_ns, clip.imu_rate_hz)
    row = {"key": spec.key, **asdict(spec), "clip": clip_info(clip), "wall_s": wall}
    row.update(score_epochs(ep, events, clip.window_ns, clip.imu_rate_hz))
    row.update(counts_of(est.diagnostics))
    return row


def epochs_file(epochs_dir: Path, key: str) -> Path:
    return epochs_dir / (key.replace("/", "__") + ".npz")


# --------------------------------------------------------------------------- GTSAM reference

def causal_at(outputs: list[FusedState], stamps_ns: np.ndarray) -> np.ndarray:
    """(N, 3) positions: the output at the newest epoch at or before each stamp, moved by its
    velocity to the stamp; NaN before the first output or when that epoch is more than 0.1 s
    older (the estimator was not running)."""
    outs = sorted(outputs, key=lambda o: o.stamp_ns)
    t = np.array([o.stamp_ns for o in outs], dtype=np.int64)
    out = np.full((len(stamps_ns), 3), np.nan)
    if not outs:
        return out
    k = np.searchsorted(t, stamps_ns, side="right") - 1
    for i, j in enumerate(k):
        if j < 0 or stamps_ns[i] - t[j] > 100_000_000:
            continue
        o = outs[j]
        out[i] = o.position + o.velocity * ((stamps_ns[i] - t[j]) * 1e-9)
    return out


def gtsam_comparison(trial: int, preset: str, severity: str, options: BenchOptions) -> dict[str, Any]:
    """GNSS + IMU at 1 Hz, one fix in WITHHOLD_EVERY withheld: the ESKF's and the GTSAM
    reference's causal errors at the withheld fixes inside the window (both started)."""
    sensors = SENSORS["gnss1"]
    lever = tuple(sim_config().gnss.lever_arm_m)
    config = fusion_config(sensors, "eskf", lever)
    clip = build_clip(trial, preset, severity, sensors, options)
    fed, held = gref.split_withheld(clip.gnss, WITHHOLD_EVERY)
    q = np.array([f.stamp_ns for f in held], dtype=np.int64)
    t0 = time.perf_counter()
    est = make_estimator(config, None)
    eskf_pos = causal_at(feed(est, clip, gnss=fed), q)
    eskf_wall = time.perf_counter() - t0
    opts = gref.ReferenceOptions.from_noise(config.imu, lever_arm=lever)
    t0 = time.perf_counter()
    ref = gref.GtsamReference(opts).run(clip.imu_stamp_ns, clip.gyro, clip.accel, fed)
    ref_pos = ref.estimate_at(q)
    ref_wall = time.perf_counter() - t0
    w0, w1 = clip.window_ns
    ok = (q >= w0) & (q <= w1) & np.isfinite(eskf_pos).all(axis=1) & np.isfinite(ref_pos).all(axis=1)
    inside = int(((q >= w0) & (q <= w1)).sum())
    out: dict[str, Any] = {"trial": trial, "preset": preset, "severity": severity,
                           "withheld_in_window": inside, "scored": int(ok.sum()),
                           "fed_fixes": len(fed), "gps_factors": ref.gps_factor_count,
                           "eskf_wall_s": eskf_wall, "gtsam_wall_s": ref_wall,
                           "gtsam_start": ref.start_mode}
    if not ok.any():
        out.update(eskf_rms_m=None, gtsam_rms_m=None)
        return out
    tp, _ = clip.truth.at(q[ok])
    e_eskf = np.linalg.norm(eskf_pos[ok, :2] - tp[:, :2], axis=1)
    e_ref = np.linalg.norm(ref_pos[ok, :2] - tp[:, :2], axis=1)
    out.update(eskf_rms_m=float(np.sqrt(np.mean(e_eskf ** 2))), eskf_max_m=float(e_eskf.max()),
               gtsam_rms_m=float(np.sqrt(np.mean(e_ref ** 2))), gtsam_max_m=float(e_ref.max()))
    return out


# --------------------------------------------------------------------------- the matrix

def fault_classes() -> list[str]:
    return [p for p in fault_preset_names() if p not in REFERENCE_PRESETS]


def applies(preset: str, sensors: SensorSetup) -> bool:
    """Camera faults act on DA4AD only."""
    return sensors.visual or not preset.startswith("camera_")


def matrix(trials: Sequence[int], presets: Sequence[str], severities: Sequence[str],
           estimators: Sequence[str], sensors: Sequence[str], references: bool) -> list[RunSpec]:
    specs = []
    for trial in trials:
        for s in sensors:
            for est in estimators:
                if references:
                    specs += [RunSpec(s, est, p, "medium", trial) for p in REFERENCE_PRESETS]
                for p in presets:
                    if not applies(p, SENSORS[s]):
                        continue
                    specs += [RunSpec(s, est, p, sev, trial) for sev in severities]
    return specs


def _child(target: Any, args: tuple, conn: Any) -> None:
    logging.getLogger("da4ad").setLevel(logging.ERROR)
    try:
        conn.send(("ok", target(*args)))
    except Exception as err:  # a crash of the estimator is a result of the bench
        conn.send(("error", f"{type(err).__name__}: {err}", traceback.format_exc(limit=6)))
    finally:
        conn.close()


class Runner:
    """Runs jobs in forked children, ``jobs`` at a time, each with a timeout."""

    def __init__(self, jobs: int, timeout_s: float) -> None:
        self.jobs, self.timeout_s = max(1, jobs), timeout_s
        self.ctx = mp.get_context("fork")

    def run(self, tasks: Iterable[tuple[str, Any, tuple]]) -> Iterable[tuple[str, dict[str, Any]]]:
        """Yield (name, result) as each finishes; a crash or timeout gives {'error': ...}."""
        pending = list(tasks)
        live: list[tuple[str, Any, Any, float]] = []
        while pending or live:
            while pending and len(live) < self.jobs:
                name, target, args = pending.pop(0)
                recv, send = self.ctx.Pipe(duplex=False)
                proc = self.ctx.Process(target=_child, args=(target, args, send), daemon=True)
                proc.start()
                send.close()
                live.append((name, proc, recv, time.perf_counter()))
            for item in list(live):
                name, proc, recv, began = item
                result: dict[str, Any] | None = None
                if recv.poll(0.05):
                    try:
                        msg = recv.recv()
                    except EOFError:
                        msg = ("error", "the run's process died without a result", "")
                    result = msg[1] if msg[0] == "ok" else {"error": msg[1], "trace": msg[2]}
                elif not proc.is_alive():
                    result = {"error": f"the run's process ended (exit code {proc.exitcode}) "
                                       f"without a result"}
                elif time.perf_counter() - began > self.timeout_s:
                    proc.kill()
                    result = {"error": f"timed out after {self.timeout_s:g} s"}
                if result is not None:
                    proc.join(5)
                    recv.close()
                    live.remove(item)
                    yield name, result


# --------------------------------------------------------------------------- checkpoint

def read_checkpoint(path: Path, header: dict[str, Any]) -> tuple[dict[str, dict[str, Any]], list[dict[str, Any]]]:
    """The finished entries of a checkpoint written with the same header (else ConfigError),
    and the provenance of each session that ran some of them (with its wall time when it
    ended)."""
    done: dict[str, dict[str, Any]] = {}
    sessions: list[dict[str, Any]] = []
    with path.open() as f:
        for n, line in enumerate(f, 1):
            line = line.strip()
            if not line:
                continue
            try:
                entry = json.loads(line)
            except json.JSONDecodeError:
                if n > 1:  # a line cut by a kill: the run is done again
                    continue
                raise ConfigError(f"{path}: line {n}: not JSON (not a fault-matrix checkpoint)")
            if n == 1:
                if entry.get("header") != header:
                    raise ConfigError(f"{path}: written with other settings ({entry.get('header')}); "
                                      f"drop --resume or give another --checkpoint")
                continue
            if "provenance" in entry:
                sessions.append(dict(entry["provenance"]))
            elif "session_wall_s" in entry and sessions:
                sessions[-1]["wall_s"] = entry["session_wall_s"]
            elif "name" in entry:
                done[entry["name"]] = entry["result"]
    return done, sessions


# --------------------------------------------------------------------------- report

def _f(x: Any, digits: int = 2) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def table(rows: list[dict[str, Any]]) -> str:
    lines = ["| setup | estimator | preset | severity | trial | RMS m | max m | emitted % | "
             "silent % | recovery max s | late / events | never recovered | recoveries | "
             "full reinit | divergence resets | time jumps |",
             "|---|---|---|---|---:|---:|---:|---:|---:|---:|---:|---|---:|---:|---:|---:|"]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['sensors']} | {r['estimator']} | {r['preset']} | {r['severity']} | "
                         f"{r['trial']} | error: {r['error'][:80]} | | | | | | yes | | | | |")
            continue
        c, fa = r["counts"], r["faults"]
        lines.append(
            f"| {r['sensors']} | {r['estimator']} | {r['preset']} | {r['severity']} | {r['trial']} | "
            f"{_f(r['rms_m'], 3)} | {_f(r['max_m'], 2)} | {100 * r['emitted_share']:.1f} | "
            f"{100 * r['silent_share']:.2f} | {_f(fa['recovery_max_s'], 1)} | "
            f"{fa['late']} / {fa['events']} | {'yes' if r['never_recovered'] else 'no'} | "
            f"{c['recoveries']} | {c['full_reinitializations']} | {c['divergence_resets']} | "
            f"{c['time_jumps']} |")
    return "\n".join(lines)


def gtsam_table(rows: list[dict[str, Any]]) -> str:
    lines = ["| trial | preset | severity | scored fixes | ESKF RMS m | ESKF max m | GTSAM RMS m | "
             "GTSAM max m | ESKF / GTSAM |", "|---:|---|---|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r.get('trial')} | {r.get('preset')} | {r.get('severity')} | "
                         f"error: {r['error'][:80]} | | | | | |")
            continue
        ratio = None if not r.get("gtsam_rms_m") or r.get("eskf_rms_m") is None else \
            r["eskf_rms_m"] / r["gtsam_rms_m"]
        lines.append(f"| {r['trial']} | {r['preset']} | {r['severity']} | {r['scored']} | "
                     f"{_f(r.get('eskf_rms_m'), 3)} | {_f(r.get('eskf_max_m'), 3)} | "
                     f"{_f(r.get('gtsam_rms_m'), 3)} | {_f(r.get('gtsam_max_m'), 3)} | {_f(ratio, 3)} |")
    return "\n".join(lines)


def targets(rows: list[dict[str, Any]], comparisons: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """PASS / FAIL per target of the issue, with the runs that fail it."""
    out = []

    def add(name: str, failing: list[str], detail: str, measured: bool = True) -> None:
        out.append({"target": name, "pass": measured and not failing,
                    "status": "PASS" if measured and not failing else
                    ("FAIL" if measured else "NOT MEASURED"),
                    "detail": detail, "failing": failing})

    lost = [r["key"] for r in rows if "error" in r or r["never_recovered"]]
    add("never-recovered: 0 of all runs", lost, f"{len(lost)} of {len(rows)} runs")
    late, n_events = [], 0
    for r in rows:
        if "error" in r:
            continue
        n_events += r["faults"]["events"]
        if r["faults"]["late"]:
            late.append(r["key"])
    long_outages = sum(ev["kind"] == "outage" and ev["limit_s"] == LONG_OUTAGE_LIMIT_S
                       for r in rows if "error" not in r for ev in r["faults"]["slowest"])
    add(f"recovery within {RECOVERY_LIMIT_S:g} s after a fault ends (an outage of "
        f">= {LONG_OUTAGE_S:g} s: within {LONG_OUTAGE_LIMIT_S:g} s)", late,
        f"{len(late)} runs with a late or missing recovery, {n_events} fault events, "
        f"{long_outages} outages >= {LONG_OUTAGE_S:g} s among the slowest listed")
    silent = [r["key"] for r in rows if "error" not in r and (
        r["silent_share"] > SILENT_LIMIT or (r["preset"] == "ideal" and r["silent_epochs"] > 0))]
    worst = max((r["silent_share"] for r in rows if "error" not in r), default=0.0)
    add(f"silent failure <= {100 * SILENT_LIMIT:g} % of epochs in every run, 0 with ideal", silent,
        f"{len(silent)} runs over; worst {100 * worst:.2f} %")
    pooled = pooled_comparison(comparisons)
    worse = [f"{p['preset']}/{p['severity']}" for p in pooled if p["eskf_rms_m"] > p["gtsam_rms_m"]]
    per_trial = [f"t{c['trial']} {c['preset']}" for c in comparisons
                 if "error" not in c and c.get("gtsam_rms_m") is not None
                 and c["eskf_rms_m"] > c["gtsam_rms_m"]]
    add("GNSS + IMU 1 Hz, 1 in 5 withheld: ESKF causal error no worse than GTSAM iSAM2 "
        "(RMS pooled over the trials, per preset)", worse,
        "; ".join(f"{p['preset']}/{p['severity']} ({p['trials']} trials, {p['scored']} fixes): ESKF "
                  f"{p['eskf_rms_m']:.3f} m vs GTSAM {p['gtsam_rms_m']:.3f} m" for p in pooled)
        + (f"; single trials where the ESKF is worse: {', '.join(per_trial)}" if per_trial else "")
        if pooled else "no comparison ran", measured=bool(pooled))
    return out


def pooled_comparison(comparisons: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (preset, severity): RMS over every scored withheld fix of all trials."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for c in comparisons:
        if "error" not in c and c.get("gtsam_rms_m") is not None and c["scored"]:
            groups.setdefault((c["preset"], c["severity"]), []).append(c)
    out = []
    for (preset, severity), cs in groups.items():
        n = sum(c["scored"] for c in cs)

        def pool(key: str) -> float:
            return math.sqrt(sum(c["scored"] * c[key] ** 2 for c in cs) / n)
        out.append({"preset": preset, "severity": severity, "trials": len(cs), "scored": n,
                    "eskf_rms_m": pool("eskf_rms_m"), "gtsam_rms_m": pool("gtsam_rms_m"),
                    "eskf_max_m": max(c["eskf_max_m"] for c in cs),
                    "gtsam_max_m": max(c["gtsam_max_m"] for c in cs),
                    "errors": sum("error" in c for c in comparisons
                                  if (c.get("preset"), c.get("severity")) == (preset, severity))})
    return out


def matrix_table(rows: list[dict[str, Any]]) -> str:
    """One line per preset and severity, one cell per (setup, estimator): horizontal RMS m /
    silent % / slowest recovery s; 'LOST' when never recovered, 'error' for a crash."""
    configs = sorted({(r["sensors"], r["estimator"]) for r in rows},
                     key=lambda c: (list(SENSORS).index(c[0]), ESTIMATORS.index(c[1])))
    cells: dict[tuple[str, str], dict[tuple[str, str], str]] = {}
    for r in rows:
        if "error" in r:
            cell = "error"
        else:
            rec = r["faults"]["recovery_max_s"]
            miss = r["faults"]["unrecovered"]
            cell = f"{_f(r['rms_m'], 2)} / {100 * r['silent_share']:.1f} / " + (
                f"{rec:.1f}" if rec is not None else "-") + (f" ({miss} unrec.)" if miss else "")
            if r["never_recovered"]:
                cell = "LOST " + cell
        key = (r["preset"], r["severity"] if r["preset"] not in REFERENCE_PRESETS else "-")
        cells.setdefault(key, {})[(r["sensors"], r["estimator"])] = cell
    head = "| preset | severity | " + " | ".join(f"{s} {e}" for s, e in configs) + " |"
    lines = [head, "|---|---|" + "---|" * len(configs)]
    for (preset, sev), row in cells.items():
        lines.append(f"| {preset} | {sev} | " + " | ".join(row.get(c, "n/a") for c in configs) + " |")
    return "\n".join(lines)


def _csv(value: str | None, valid: Sequence[str], what: str) -> list[str]:
    if value is None:
        return list(valid)
    items = [v.strip() for v in value.split(",") if v.strip()]
    for v in items:
        if v not in valid:
            raise ConfigError(f"{what}: unknown {v!r}; valid: {', '.join(valid)}")
    return items


def kind_of(name: str) -> str:
    """'setup/estimator' of a run, 'gtsam' for a comparison (runs of a kind cost alike)."""
    parts = name.split("/")
    return "gtsam" if parts[0] == "gtsam" else "/".join(parts[:2])


def _trials(value: str, what: str) -> list[int]:
    try:
        trials = [int(x) for x in value.split(",") if x.strip()]
    except ValueError:
        raise ConfigError(f"{what}: expected trial indices like 1,2,3, got {value!r}") from None
    if not trials:
        raise ConfigError(f"{what}: no trial given")
    return trials


QUICK = {"presets": ["imu_dropout_interp", "gnss_multipath", "camera_latency"],
         "severities": ["high"], "estimators": ["eskf"], "sensors": ["da4ad", "gnss1"]}


def parse(argv: Sequence[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true",
                    help=f"a small subset (presets {','.join(QUICK['presets'])}, severity high, "
                         f"eskf, setups da4ad and gnss1, the references; one trial)")
    ap.add_argument("--seeds", default="1", help="sim trials to run, e.g. 1,2,3 (default 1)")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "results" / "fault_matrix.json")
    ap.add_argument("--checkpoint", type=Path, default=None,
                    help="JSON-lines file of finished runs (default: /tmp/fault_matrix/<out stem>.runs.jsonl)")
    ap.add_argument("--resume", action="store_true", help="skip the runs the checkpoint holds")
    ap.add_argument("--report-only", action="store_true",
                    help="run nothing: the table and JSON from what the checkpoint holds")
    ap.add_argument("--rescore", action="store_true",
                    help="with --resume / --report-only: score the finished runs again from their "
                         "saved epochs (<checkpoint>.epochs/)")
    ap.add_argument("--jobs", type=int, default=2, help="runs at a time (forked processes)")
    ap.add_argument("--presets", help="fault classes (default: every preset but ideal, realistic)")
    ap.add_argument("--severities", help="default: low,medium,high")
    ap.add_argument("--estimators", help="default: eskf,smoother")
    ap.add_argument("--sensors", help="default: da4ad,gnss1,gnss5")
    ap.add_argument("--window-s", type=float, default=None, help="s, scored window (default: the held-out part)")
    ap.add_argument("--warmup-s", type=float, default=BenchOptions.warmup_s)
    ap.add_argument("--quiet-s", type=float, default=None, help="s, both quiet margins of the faults")
    ap.add_argument("--timeout-s", type=float, default=BenchOptions.run_timeout_s, help="s per run")
    ap.add_argument("--no-references", action="store_true", help="skip the ideal / realistic runs")
    ap.add_argument("--no-gtsam", action="store_true", help="skip the GTSAM comparison")
    ap.add_argument("--gtsam-presets", default="ideal,realistic,imu_dropout_interp",
                    help="presets of the GTSAM comparison (ideal and realistic at medium, the "
                         "others at high)")
    ap.add_argument("--gtsam-seeds", default=None,
                    help="sim trials of the GTSAM comparison (default: 1-9, the nine online "
                         "trials; with --quick: --seeds)")
    return ap.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse(argv)
    argv_list = list(sys.argv[1:] if argv is None else argv)
    try:
        return _main(args, argv_list)
    except Da4adError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2


def _main(args: argparse.Namespace, argv: list[str]) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("da4ad.fusion").setLevel(logging.ERROR)
    from da4ad.fusion import eskf, smoother  # noqa: F401  (loaded once: every run forks this code)
    # at the start: the code the runs fork (edits and new files under the folders it runs)
    prov = provenance(__file__, argv, paths=("fusion", "sim", "bench", "configs"), untracked=True)
    names = fault_classes()
    if args.quick:
        presets, severities = QUICK["presets"], QUICK["severities"]
        estimators, sensors = QUICK["estimators"], QUICK["sensors"]
    else:
        presets, severities = names, list(SEVERITIES)
        estimators, sensors = list(ESTIMATORS), list(SENSORS)
    presets = _csv(args.presets, names, "--presets") if args.presets else presets
    severities = _csv(args.severities, SEVERITIES, "--severities") if args.severities else severities
    estimators = _csv(args.estimators, ESTIMATORS, "--estimators") if args.estimators else estimators
    sensors = _csv(args.sensors, list(SENSORS), "--sensors") if args.sensors else sensors
    trials = _trials(args.seeds, "--seeds")
    gtsam_trials = _trials(args.gtsam_seeds or (args.seeds if args.quick else "1,2,3,4,5,6,7,8,9"),
                           "--gtsam-seeds")
    gtsam_presets = [] if args.no_gtsam else _csv(args.gtsam_presets, fault_preset_names(),
                                                    "--gtsam-presets")
    options = BenchOptions(warmup_s=args.warmup_s, window_s=args.window_s, quiet_s=args.quiet_s,
                           run_timeout_s=args.timeout_s)
    for t in sorted(set(trials) | set(gtsam_trials)):
        trial_drive(t)  # built once here, shared by the forked runs
    specs = matrix(trials, presets, severities, estimators, sensors, not args.no_references)
    comps = [(t, p, "medium" if p in REFERENCE_PRESETS else "high") for p in gtsam_presets
             for t in gtsam_trials]
    # every config read once here too: the runs fork this code and these configs, whatever
    # changes on disk while the bench runs
    lever = tuple(sim_config().gnss.lever_arm_m)
    for spec in specs:
        fusion_config(SENSORS[spec.sensors], spec.estimator, lever)
        fusion_config(SENSORS[spec.sensors], "eskf", lever)
        preset_faults(spec.preset, spec.severity, options)
    for _, p, sev in comps:
        fusion_config(SENSORS["gnss1"], "eskf", lever)
        preset_faults(p, sev, options)
    # the cheap comparisons first, then the ESKF runs, then the smoother's (slowest)
    tasks: list[tuple[str, Any, tuple]] = [(f"gtsam/{p}/{sev}/t{t}", gtsam_comparison,
                                            (t, p, sev, options)) for t, p, sev in comps]
    ckpt = args.checkpoint or Path("/tmp/fault_matrix") / f"{args.out.stem}.runs.jsonl"
    epochs_dir = ckpt.with_suffix(".epochs")
    tasks += [(s.key, run_one, (s, options, epochs_dir)) for e in ESTIMATORS for s in specs
              if s.estimator == e]

    header = {"options": options.key(), "bench": "fault_matrix", "version": 1}
    done: dict[str, dict[str, Any]] = {}
    sessions: list[dict[str, Any]] = []
    if args.report_only and not ckpt.exists():
        raise ConfigError(f"--report-only: no checkpoint {ckpt}")
    if (args.resume or args.report_only) and ckpt.exists():
        done, sessions = read_checkpoint(ckpt, header)
        if args.rescore:
            n = 0
            for name in list(done):
                f = epochs_file(epochs_dir, name)
                if "error" not in done[name] and f.exists():
                    done[name] = {**done[name], **rescore(f)}
                    n += 1
            print(f"rescored {n} runs from {epochs_dir}")
    else:
        ckpt.parent.mkdir(parents=True, exist_ok=True)
        ckpt.write_text(json.dumps({"header": header}) + "\n")
    todo = [] if args.report_only else [t for t in tasks if t[0] not in done]
    print(f"fault matrix: {len(specs)} runs + {len(comps)} GTSAM comparisons, "
          f"{sum(t[0] in done for t in tasks)} already in {ckpt}; {len(todo)} to run, "
          f"{args.jobs} at a time", flush=True)
    began = time.perf_counter()
    runner = Runner(args.jobs, options.run_timeout_s)
    cost: dict[str, list[float]] = {}  # wall s of the finished runs per kind (for the eta)
    with ckpt.open("a") as f:
        if todo:
            f.write(json.dumps({"provenance": prov}) + "\n")
            sessions.append(dict(prov))
        for k, (name, result) in enumerate(runner.run(todo), 1):
            done[name] = result
            f.write(json.dumps({"name": name, "result": result}) + "\n")
            f.flush()
            el = time.perf_counter() - began
            brief = result.get("error") or (
                f"RMS {_f(result.get('rms_m'), 3)} m, silent {100 * result.get('silent_share', 0):.2f} %, "
                f"never recovered {result.get('never_recovered')}" if "rms_m" in result else
                f"ESKF {_f(result.get('eskf_rms_m'), 3)} m, GTSAM {_f(result.get('gtsam_rms_m'), 3)} m")
            kind = kind_of(name)
            cost.setdefault(kind, []).append(float(result.get("wall_s") or el / k))
            left = [kind_of(t[0]) for t in todo[k:]]
            mean = el / k
            eta = sum(np.mean(cost[c]) if c in cost else mean for c in left) / args.jobs
            print(f"[{k}/{len(todo)} {el:.0f} s, eta {eta:.0f} s] {name}: {brief}", flush=True)
    rows = []
    for s in specs:
        if s.key in done:
            r = dict(done[s.key])
            r.update({k: v for k, v in asdict(s).items()}, key=s.key)
            rows.append(r)
    comparisons = []
    for t, p, sev in comps:
        if f"gtsam/{p}/{sev}/t{t}" in done:
            c = dict(done[f"gtsam/{p}/{sev}/t{t}"])
            c.update(trial=t, preset=p, severity=sev)
            comparisons.append(c)
    missing = len(specs) - len(rows) + len(comps) - len(comparisons)
    if missing:
        print(f"note: {missing} runs of the matrix are not in {ckpt} (a partial report)")
    verdicts = targets(rows, comparisons)
    if rows:
        print("\nRMS m / silent % / slowest recovery s per run (LOST: never recovered):\n")
        print(matrix_table(rows))
        print("\n" + table(rows))
    if comparisons:
        print("\nGNSS + IMU 1 Hz, one fix in five withheld, scored there (horizontal):\n")
        print(gtsam_table(comparisons))
        pooled = pooled_comparison(comparisons)
        print("\npooled over the trials:\n")
        print(gtsam_table([{**p, "trial": "all"} for p in pooled]))
    print()
    for v in verdicts:
        print(f"{v['status']}: {v['target']} ({v['detail']})")
        for key in v["failing"][:20]:
            print(f"    {key}")
        if len(v["failing"]) > 20:
            print(f"    ... {len(v['failing']) - 20} more")
    if todo:
        with ckpt.open("a") as f:
            f.write(json.dumps({"session_wall_s": time.perf_counter() - began}) + "\n")
        sessions[-1]["wall_s"] = time.perf_counter() - began
    # the runs' provenance: the first session that ran them (all sessions listed)
    doc = {**(sessions[0] if sessions else {}), "sessions": sessions, "report": prov,
           "options": options.key(),
           "definitions": definitions(), "runs": rows, "gtsam_comparison": comparisons,
           "gtsam_pooled": pooled_comparison(comparisons),
           "targets": verdicts, "missing_runs": missing,
           "wall_s": sum(x.get("wall_s", 0.0) for x in sessions)}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(args.out.suffix + ".tmp")
    tmp.write_text(json.dumps(doc, indent=1) + "\n")
    tmp.replace(args.out)
    print(f"\nwrote {args.out}")
    return 0


def definitions() -> dict[str, str]:
    """What the figures mean (written into the JSON)."""
    return {
        "window": f"the held-out part (the last {100 * HELD_OUT_FRACTION:.0f} % of the route), extended "
                  "back where a preset's events need more time; faults only inside it",
        "sigma": "square root of the larger eigenvalue of the output's horizontal covariance",
        "silent_failure": f"epochs with status VALID or OK, horizontal error > 3 sigma and > "
                          f"{SILENT_MIN_M} m, as a share of the window's emitted epochs",
        "recovery": f"from a fault event's end (schedule truth) to the epoch from which the "
                    f"error stays <= max(3 sigma, {SILENT_MIN_M} m) until the next fault event starts "
                    f"or the window ends, the estimator emitting (no gap over {MAX_GAP_S} s); RTK "
                    f"fixed spells are not faults; a permanent fault (bias step) is judged to the "
                    f"window's end; limit {RECOVERY_LIMIT_S:g} s, {LONG_OUTAGE_LIMIT_S:g} s after an "
                    f"outage of >= {LONG_OUTAGE_S:g} s",
        "never_recovered": f"in the window's last {END_S} s the estimator emitted less than half "
                           f"of the epochs, or more than half were over max(3 sigma, {SILENT_MIN_M} m); "
                           "a crashed or hung run counts too",
        "camera_faults": "applied to the synthetic DA4AD stream: latency = the result stamped later "
                         "than the exposure whose pose it measures; drops = no result; exposure "
                         "jumps = N/A with probability exposure_na_per_stop x |stops| (at most "
                         f"{EXPOSURE_NA_MAX}), else (1 + |stops|) x the claimed noise; not run "
                         "without DA4AD",
        "da4ad": "synthetic: truth plus noise of the claimed covariance x the config's inflation "
                 "(a persistent Gauss-Markov share as the config's error state models), N/A and "
                 "gross outliers",
        "gtsam_comparison": "GNSS + IMU at 1 Hz, every 5th fix withheld; the ESKF's output at the "
                            "newest IMU epoch at or before each withheld stamp moved by its velocity "
                            "to the stamp, the GTSAM iSAM2 reference's causal estimate there; "
                            "horizontal error of the body origin inside the window",
    }


if __name__ == "__main__":
    sys.exit(main())
