"""A causal GTSAM reference for GNSS + IMU: iSAM2 over CombinedImuFactor + GPSFactorArm.

The oracle of the fault-matrix bench (issue 17, section 3): GNSS + IMU only, 1 Hz fixes with one
in five withheld, the ESKF's causal error at the withheld fixes against this reference's on the
same clip. Written with gtsam's Python API only (no project estimator code inside), so it is an
independent check of the ESKF's model.

Model. Keys X(k) (Pose3 T_world_body), V(k) (world velocity), B(k) (accelerometer and gyroscope
biases) at keyframes: one at every fed fix, plus IMU-only keyframes when fixes are more than
``1.5 x keyframe_interval_s`` apart (placed every ``keyframe_interval_s``), so a long gap is
bridged by a chain of bounded preintegrations. Between consecutive keyframes a
``CombinedImuFactor`` (``PreintegrationCombinedParams.MakeSharedU(gravity)``: world ENU z up,
body FLU, specific force in the body frame, continuous-time noise densities and bias random
walks). Each fix is a ``GPSFactorArm`` (antenna lever arm in the body frame) with the fix's own
covariance (``noiseModel.Gaussian.Covariance``), optionally wrapped in a Huber M-estimator.
The IMU is integrated by the midpoint rule: the measurement over a sub-interval is the linear
interpolation of the samples at its midpoint (the mean of two neighbouring samples over a full
sample interval), sub-intervals split at keyframe and query stamps.

Start. From the first ``init_fixes`` fixes no more than ``init_max_interval_s`` apart: position
from the newest (its own GPS factor; the pose prior's position is loose), velocity from the
difference of the first and the newest (its covariance from the fixes' covariances and an
acceleration allowance). Roll and pitch from the accelerometer mean over the last
``init_window_s`` (the centripetal term w x v removed in motion). A steady IMU (accelerometer std
and gyro under their thresholds) gives tight roll / pitch and the gyro mean as the gyroscope
bias's prior; steady with the fixes' velocity consistent with zero (chi-square) is a start at
rest: zero velocity, loose yaw. Otherwise heading from the velocity's direction when the speed
clears ``min_speed_for_heading`` by three sigma, else a loose yaw prior. iSAM2 uses QR (a loose
yaw makes Cholesky find the system indeterminate).

Causality. iSAM2 is updated at each keyframe as the data arrive; the state each keyframe gets
then (before any later data) is recorded. ``estimate_at(t)`` takes the newest keyframe at or
before t and predicts it forward to t by the preintegrated IMU from that keyframe's stamp, with
that keyframe's bias: it uses only data up to t. A withheld fix is never given to the graph
(``gps_factor_count`` counts the GPS factors added).

``lag_s`` swaps iSAM2 over the whole clip for gtsam's IncrementalFixedLagSmoother (iSAM2 over a
window, the rest marginalized): a bounded cost per keyframe on long or 5-10 Hz clips.

    .venv/bin/python bench/gtsam_reference.py LOG.mcap [--withhold-every 5] [--huber 2.0]
        [--lever-arm 0,0,1.5] [--start S --end S] [--lag S] [--json OUT]
    .venv/bin/python bench/gtsam_reference.py --simulate 120 [--seed 0]   # no log, sim arrays
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

from da4ad.fusion.dataset import Truth
from da4ad.io.errors import InputError, LogError
from da4ad.io.reader import LogReader
from da4ad.io.records import GnssFix, ImuSample, PoseStamped
from da4ad.io.topics import TopicConfig

GRAVITY = 9.80665  # m/s^2, world gravity (0, 0, -GRAVITY) in ENU


@dataclass(frozen=True)
class ReferenceOptions:
    """Noise model, start and graph settings of the reference (units in the comments)."""

    accelerometer_noise_density: float = 2.0e-3  # m/s^2/sqrt(Hz)
    gyroscope_noise_density: float = 1.7e-4  # rad/s/sqrt(Hz)
    accelerometer_random_walk: float = 3.0e-4  # m/s^3/sqrt(Hz)
    gyroscope_random_walk: float = 2.0e-5  # rad/s^2/sqrt(Hz)
    integration_covariance: float = 1.0e-8  # m^2/s, gtsam adds it x dt to the position
    gravity: float = GRAVITY  # m/s^2
    lever_arm: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m, antenna in the body frame (FLU)
    keyframe_interval_s: float = 1.0  # s between IMU-only keyframes in a gap between fixes
    huber_k: float | None = None  # Huber threshold in sigmas on the GPS factors; None: Gaussian
    fix_inflation: float = 1.0  # scale on every fix covariance
    fallback_fix_std: tuple[float, float, float] = (2.0, 2.0, 4.0)  # m, fixes without covariance
    init_fixes: int = 2  # fixes the start uses (>= 2)
    init_max_interval_s: float = 5.0  # s, longest span of the start's fixes
    init_window_s: float = 1.0  # s of accelerometer averaged for roll / pitch before the start
    init_accel_allowance: float = 1.5  # m/s^2, acceleration slack of the velocity from fixes
    min_speed_for_heading: float = 1.0  # m/s; heading from the velocity above this (3 sigma)
    static_accel_std: float = 0.05  # m/s^2; accel std below this (and gyro below) = steady
    static_gyro_max: float = 0.01  # rad/s
    sigma_roll_pitch_static: float = 0.01  # rad, steady start (gravity alone on the accel)
    sigma_roll_pitch_moving: float = 0.1  # rad, start in motion
    sigma_yaw_loose: float = math.pi  # rad, start without a heading
    sigma_yaw_floor: float = 0.02  # rad, added to the heading-from-velocity sigma
    sigma_position_prior: float = 100.0  # m; the start's newest fix is a GPS factor of its own
    sigma_velocity_z: float = 0.5  # m/s, start
    sigma_velocity_rest: float = 0.05  # m/s, a steady start whose fixes show no speed
    rest_chi2: float = 9.21  # chi-square (2 dof, 99 %) of the fixes' horizontal velocity at rest
    sigma_accel_bias: float = 0.05  # m/s^2, start
    sigma_gyro_bias: float = 2.0e-3  # rad/s, start
    sigma_gyro_bias_static: float = 5.0e-4  # rad/s, steady start (gyro mean as prior)
    relinearize_threshold: float = 0.01  # iSAM2 relinearization threshold (tangent units)
    extra_iterations: int = 1  # extra iSAM2 updates after each keyframe (a heading that is
                               # still converging, the Huber reweighting need them)
    lag_s: float | None = None  # s; None: iSAM2 over the whole clip; a number: gtsam's
                                # IncrementalFixedLagSmoother (iSAM2 inside) over this window
    factorization: str = "QR"  # QR | CHOLESKY (may find a loose start indeterminate)

    def __post_init__(self) -> None:
        if self.init_fixes < 2:
            raise InputError(f"init_fixes: expected >= 2, got {self.init_fixes}")
        if self.factorization not in ("CHOLESKY", "QR"):
            raise InputError(f"factorization: expected CHOLESKY or QR, got {self.factorization!r}")
        if self.keyframe_interval_s <= 0 or self.init_window_s <= 0:
            raise InputError("keyframe_interval_s and init_window_s must be > 0 s")
        if self.lag_s is not None and self.lag_s <= 0:
            raise InputError(f"lag_s: expected > 0 s or None, got {self.lag_s}")
        if self.huber_k is not None and self.huber_k <= 0:
            raise InputError(f"huber_k: expected > 0 sigmas or None, got {self.huber_k}")

    @staticmethod
    def from_noise(noise: Any, **overrides: Any) -> "ReferenceOptions":
        """Options with the IMU model of ``noise``: any object with the attributes
        accelerometer_noise_density, gyroscope_noise_density, accelerometer_random_walk and
        gyroscope_random_walk (the simulator's ImuNoise, the fusion config's ``imu``)."""
        names = ("accelerometer_noise_density", "gyroscope_noise_density",
                 "accelerometer_random_walk", "gyroscope_random_walk")
        return ReferenceOptions(**{n: float(getattr(noise, n)) for n in names}, **overrides)


@dataclass(frozen=True)
class Keyframe:
    """One keyframe as estimated at its own stamp (from data up to it)."""

    stamp_ns: int
    state: gtsam.NavState  # as estimated at stamp_ns, from data up to stamp_ns
    bias: gtsam.imuBias.ConstantBias
    has_fix: bool


def _check_imu(imu_t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t = np.asarray(imu_t_ns)
    if t.ndim != 1 or t.size < 2 or not np.issubdtype(t.dtype, np.integer):
        raise InputError(f"imu_t_ns: expected (N >= 2,) int ns, got shape {t.shape} {t.dtype}")
    g = np.asarray(gyro, dtype=float)
    a = np.asarray(accel, dtype=float)
    for name, x in (("gyro", g), ("accel", a)):
        if x.shape != (t.size, 3):
            raise InputError(f"{name}: expected ({t.size}, 3), got {x.shape}")
        bad = np.flatnonzero(~np.isfinite(x).all(axis=1))
        if bad.size:
            raise InputError(f"{name}: non-finite sample at index {bad[0]}")
    back = np.flatnonzero(np.diff(t) <= 0)
    if back.size:
        raise InputError(f"imu_t_ns: not strictly increasing at index {back[0] + 1}")
    return t.astype(np.int64), g, a


class GtsamReference:
    """iSAM2 over IMU and GNSS, run causally over arrays (see the module docstring).

    After :meth:`run`: ``keyframe_stamps_ns`` (K,), ``keyframe_positions`` (K, 3) (each as
    estimated at its own stamp), ``gps_factor_count``, ``imu_factor_count``, ``skipped_fixes``
    (no fix status, non-finite or outside the IMU span), ``fixes_without_covariance``.
    """

    def __init__(self, options: ReferenceOptions | None = None) -> None:
        self.options = options or ReferenceOptions()
        o = self.options
        p = gtsam.PreintegrationCombinedParams.MakeSharedU(o.gravity)
        p.setAccelerometerCovariance(np.eye(3) * o.accelerometer_noise_density ** 2)
        p.setGyroscopeCovariance(np.eye(3) * o.gyroscope_noise_density ** 2)
        p.setIntegrationCovariance(np.eye(3) * o.integration_covariance)
        p.setBiasAccCovariance(np.eye(3) * o.accelerometer_random_walk ** 2)
        p.setBiasOmegaCovariance(np.eye(3) * o.gyroscope_random_walk ** 2)
        self._params = p
        self._lever = np.asarray(o.lever_arm, dtype=float)
        self._keyframes: list[Keyframe] = []
        self._isam: gtsam.ISAM2 | gtsam.IncrementalFixedLagSmoother = gtsam.ISAM2()
        self.gps_factor_count = 0
        self.imu_factor_count = 0
        self.skipped_fixes = 0
        self.fixes_without_covariance = 0
        self.start_mode = ""  # "at rest" | "moving" | "no heading" once started
        self._t = np.zeros(0, np.int64)
        self._gyro = np.zeros((0, 3))
        self._accel = np.zeros((0, 3))

    # ---- results -------------------------------------------------------------------------
    @property
    def keyframes(self) -> list[Keyframe]:
        return list(self._keyframes)

    @property
    def graph(self) -> gtsam.NonlinearFactorGraph:
        """iSAM2's own factor graph (with ``lag_s``: the window's, with the marginals of what
        left it); removed slots are null."""
        return self._isam.getFactorsUnsafe() if isinstance(self._isam, gtsam.ISAM2) \
            else self._isam.getFactors()

    @property
    def graph_gps_factors(self) -> int:
        """GPS factors in :attr:`graph` (a check on ``gps_factor_count``)."""
        graph = self.graph
        return sum(isinstance(graph.at(i), gtsam.GPSFactorArm) for i in range(graph.size())
                   if graph.exists(i))

    @property
    def keyframe_stamps_ns(self) -> np.ndarray:
        return np.array([k.stamp_ns for k in self._keyframes], dtype=np.int64)

    @property
    def keyframe_positions(self) -> np.ndarray:
        return np.array([k.state.position() for k in self._keyframes]).reshape(-1, 3)

    @property
    def keyframe_has_fix(self) -> np.ndarray:
        return np.array([k.has_fix for k in self._keyframes], dtype=bool)

    # ---- the run -------------------------------------------------------------------------
    def run(self, imu_t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray,
            fixes: Iterable[GnssFix]) -> "GtsamReference":
        """Process the IMU arrays ((N,) int ns, (N, 3) rad/s, (N, 3) m/s^2 body FLU) and the
        fixes in time order, updating iSAM2 at each keyframe. Returns self."""
        self._t, self._gyro, self._accel = _check_imu(imu_t_ns, gyro, accel)
        o = self.options
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(o.relinearize_threshold)
        params.relinearizeSkip = 1
        if o.factorization == "QR":
            params.setFactorization("QR")
        self._isam = gtsam.ISAM2(params) if o.lag_s is None else \
            gtsam.IncrementalFixedLagSmoother(o.lag_s, params)
        self._keyframes = []
        self.gps_factor_count = self.imu_factor_count = 0
        self.skipped_fixes = self.fixes_without_covariance = 0
        usable = []
        for i, f in enumerate(sorted(fixes, key=lambda f: f.stamp_ns)):
            pos = np.asarray(f.position, dtype=float)
            if pos.shape != (3,):
                raise InputError(f"fixes[{i}] (stamp {f.stamp_ns} ns): position shape {pos.shape}"
                                 ", expected (3,)")
            if f.status < 0 or not np.isfinite(pos).all() or not (
                    self._t[0] <= f.stamp_ns <= self._t[-1]):
                self.skipped_fixes += 1
                continue
            usable.append((f.stamp_ns, pos, self._fix_covariance(f, i)))
        pending: list[tuple[int, np.ndarray, np.ndarray]] = []
        interval = int(round(o.keyframe_interval_s * 1e9))
        for stamp, pos, cov in usable:
            if not self._keyframes:
                pending = [p for p in pending
                           if 0 < stamp - p[0] <= o.init_max_interval_s * 1e9]
                pending.append((stamp, pos, cov))
                if len(pending) >= o.init_fixes:
                    self._start(pending)
                continue
            self._bridge(stamp, interval)
            self._add_keyframe(stamp, (pos, cov))
        if self._keyframes:
            self._bridge(int(self._t[-1]), interval)
        return self

    def _fix_covariance(self, f: GnssFix, i: int) -> np.ndarray:
        C = np.asarray(f.covariance, dtype=float)
        if C.shape != (3, 3):
            raise InputError(f"fixes[{i}] (stamp {f.stamp_ns} ns): covariance shape {C.shape}, "
                             "expected (3, 3)")
        C = 0.5 * (C + C.T)
        if not np.isfinite(C).all() or np.linalg.eigvalsh(C)[0] <= 0:
            self.fixes_without_covariance += 1
            C = np.diag(np.square(self.options.fallback_fix_std))
        return C * self.options.fix_inflation

    def _bridge(self, until_ns: int, interval: int) -> None:
        """IMU-only keyframes every ``interval`` ns while ``until_ns`` is more than 1.5
        intervals after the newest keyframe."""
        while until_ns - self._keyframes[-1].stamp_ns > 1.5 * interval:
            self._add_keyframe(self._keyframes[-1].stamp_ns + interval, None)

    def _gps_factor(self, k: int, pos: np.ndarray, cov: np.ndarray) -> gtsam.NonlinearFactor:
        model: gtsam.noiseModel.Base = gtsam.noiseModel.Gaussian.Covariance(cov)
        if self.options.huber_k is not None:
            model = gtsam.noiseModel.Robust.Create(
                gtsam.noiseModel.mEstimator.Huber.Create(self.options.huber_k), model)
        self.gps_factor_count += 1
        return gtsam.GPSFactorArm(X(k), pos, self._lever, model)

    def _start(self, fixes: list[tuple[int, np.ndarray, np.ndarray]]) -> None:
        o = self.options
        (t0, p0, C0), (t1, p1, C1) = fixes[0], fixes[-1]
        T = (t1 - t0) * 1e-9
        v = (p1 - p0) / T
        Cv = (C0 + C1) / T ** 2 + np.eye(3) * (o.init_accel_allowance * T / 2) ** 2
        w0 = int(t1 - round(o.init_window_s * 1e9))
        sel = (self._t >= w0) & (self._t <= t1)
        if sel.sum() < 2:
            sel = self._t <= t1
            sel[: max(0, int(sel.sum()) - 2)] = False
        acc, gyr = self._accel[sel], self._gyro[sel]
        # Steady: the IMU shows no dynamics (at rest, or a constant velocity on a straight).
        steady = bool(acc.std(axis=0).max() < o.static_accel_std
                      and np.abs(gyr).max() < o.static_gyro_max)
        speed = float(np.hypot(v[0], v[1]))
        # At rest: steady, and the fixes' horizontal velocity consistent with zero (chi-square).
        Cv_fix = (C0[:2, :2] + C1[:2, :2]) / T ** 2
        rest_nis = float(v[:2] @ np.linalg.solve(Cv_fix, v[:2]))
        # Heading: the velocity's direction, its sigma from the velocity's (horizontal) std.
        sv = math.sqrt(max(Cv[0, 0], Cv[1, 1]))
        if steady and rest_nis < o.rest_chi2:
            v, Cv = np.zeros(3), np.eye(3) * o.sigma_velocity_rest ** 2
            yaw, s_yaw = 0.0, o.sigma_yaw_loose
            self.start_mode = "at rest"
        elif speed > o.min_speed_for_heading + 3 * sv:
            yaw, s_yaw = math.atan2(v[1], v[0]), math.atan2(sv, speed) + o.sigma_yaw_floor
            self.start_mode = "moving"
        else:
            yaw, s_yaw = 0.0, o.sigma_yaw_loose
            self.start_mode = "no heading"
        f = acc.mean(axis=0)
        if not steady:  # centripetal w x v_body (a car moves along its x axis)
            f = f - np.cross(gyr.mean(axis=0), np.array([speed, 0.0, 0.0]))
        roll = math.atan2(f[1], f[2])
        pitch = math.atan2(-f[0], math.hypot(f[1], f[2]))
        R = gtsam.Rot3.Ypr(yaw, pitch, roll)
        s_rp = o.sigma_roll_pitch_static if steady else o.sigma_roll_pitch_moving
        pose = gtsam.Pose3(R, p1 - R.matrix() @ self._lever)
        bg = gyr.mean(axis=0) if steady else np.zeros(3)
        s_bg = o.sigma_gyro_bias_static if steady else o.sigma_gyro_bias
        bias = gtsam.imuBias.ConstantBias(np.zeros(3), bg)
        # Pose3 tangent order: rotation (body frame) then translation (body frame).
        Rm = R.matrix()
        rot_cov = Rm.T @ np.diag([s_rp ** 2, s_rp ** 2, s_yaw ** 2]) @ Rm  # world axes -> body
        pose_cov = np.zeros((6, 6))
        pose_cov[:3, :3] = rot_cov
        pose_cov[3:, 3:] = np.eye(3) * o.sigma_position_prior ** 2
        Cv = Cv.copy()
        Cv[2, 2] = max(Cv[2, 2], o.sigma_velocity_z ** 2)
        graph = gtsam.NonlinearFactorGraph()
        graph.add(gtsam.PriorFactorPose3(X(0), pose,
                                         gtsam.noiseModel.Gaussian.Covariance(pose_cov)))
        graph.add(gtsam.PriorFactorVector(V(0), v, gtsam.noiseModel.Gaussian.Covariance(Cv)))
        graph.add(gtsam.PriorFactorConstantBias(B(0), bias, gtsam.noiseModel.Diagonal.Sigmas(
            np.r_[np.full(3, o.sigma_accel_bias), np.full(3, s_bg)])))
        graph.add(self._gps_factor(0, p1, C1))
        values = gtsam.Values()
        values.insert(X(0), pose)
        values.insert(V(0), v)
        values.insert(B(0), bias)
        self._update(graph, values, 0, int(t1), True)

    def _update(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, k: int,
                stamp: int, has_fix: bool) -> None:
        if isinstance(self._isam, gtsam.ISAM2):
            self._isam.update(graph, values)
        else:
            t_s = (stamp - int(self._t[0])) * 1e-9
            self._isam.update(graph, values, {key: t_s for key in values.keys()})
        for _ in range(self.options.extra_iterations):
            self._isam.update()
        state = gtsam.NavState(self._isam.calculateEstimatePose3(X(k)),
                               self._isam.calculateEstimateVector(V(k)))
        self._keyframes.append(Keyframe(stamp, state, self._isam.calculateEstimateConstantBias(
            B(k)), has_fix))

    def _add_keyframe(self, stamp: int, fix: tuple[np.ndarray, np.ndarray] | None) -> None:
        last = self._keyframes[-1]
        k = len(self._keyframes)
        graph = gtsam.NonlinearFactorGraph()
        if stamp == last.stamp_ns:  # a second fix at the newest keyframe's stamp
            if fix is None:
                return
            graph.add(self._gps_factor(k - 1, *fix))
            self._keyframes.pop()
            self._update(graph, gtsam.Values(), k - 1, stamp, True)
            return
        pim = gtsam.PreintegratedCombinedMeasurements(self._params, last.bias)
        self._integrate(pim, last.stamp_ns, stamp)
        pred = pim.predict(last.state, last.bias)
        graph.add(gtsam.CombinedImuFactor(X(k - 1), V(k - 1), X(k), V(k), B(k - 1), B(k), pim))
        self.imu_factor_count += 1
        if fix is not None:
            graph.add(self._gps_factor(k, *fix))
        values = gtsam.Values()
        values.insert(X(k), pred.pose())
        values.insert(V(k), pred.velocity())
        values.insert(B(k), last.bias)
        self._update(graph, values, k, stamp, fix is not None)

    # ---- IMU integration -----------------------------------------------------------------
    def _segments(self, a: int, b: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(accel (M, 3), gyro (M, 3), dt (M,) s) over [a, b] ns: sub-intervals split at the
        sample stamps, each with the samples' linear interpolation at its midpoint."""
        t = self._t
        i0, i1 = np.searchsorted(t, a, "right"), np.searchsorted(t, b, "left")
        edges = np.concatenate([[a], t[i0:i1], [b]]).astype(np.int64)
        mid = ((edges[:-1] - t[0]) + (edges[1:] - t[0])) * 0.5
        tr = (t - t[0]).astype(float)
        acc = np.column_stack([np.interp(mid, tr, self._accel[:, j]) for j in range(3)])
        gyr = np.column_stack([np.interp(mid, tr, self._gyro[:, j]) for j in range(3)])
        return acc, gyr, np.diff(edges) * 1e-9

    def _integrate(self, pim: gtsam.PreintegratedCombinedMeasurements, a: int, b: int) -> None:
        if b <= a:
            return
        acc, gyr, dt = self._segments(a, b)
        for j in range(len(dt)):
            if dt[j] > 0:
                pim.integrateMeasurement(acc[j], gyr[j], dt[j])

    def estimate_at(self, query_stamps_ns: Sequence[int] | np.ndarray) -> np.ndarray:
        """Causal positions (N, 3) of the body origin at the query stamps (int ns): the newest
        keyframe at or before each stamp, predicted to it by the IMU. NaN before the start
        and after the last IMU sample."""
        q = np.asarray(query_stamps_ns, dtype=np.int64).reshape(-1)
        out = np.full((q.size, 3), np.nan)
        kf_t = self.keyframe_stamps_ns
        if not kf_t.size:
            return out
        k_of = np.searchsorted(kf_t, q, "right") - 1
        order = np.lexsort((q, k_of))
        j = 0
        while j < order.size:
            k = k_of[order[j]]
            group = [order[j]]
            while j + 1 < order.size and k_of[order[j + 1]] == k:
                j += 1
                group.append(order[j])
            j += 1
            if k < 0:
                continue
            kf = self._keyframes[k]
            pim = gtsam.PreintegratedCombinedMeasurements(self._params, kf.bias)
            at = kf.stamp_ns
            for i in group:
                if q[i] > self._t[-1]:
                    continue
                self._integrate(pim, at, int(q[i]))
                at = max(at, int(q[i]))
                out[i] = pim.predict(kf.state, kf.bias).position() if pim.deltaTij() > 0 \
                    else kf.state.position()
        return out


def run_reference(imu_t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray,
                  fixes: Iterable[GnssFix],
                  query_stamps_ns: Sequence[int] | np.ndarray | None = None,
                  *, options: ReferenceOptions | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Run the reference; (stamps (N,) int ns, causal positions (N, 3) m of the body origin)
    at ``query_stamps_ns``, or at its keyframes (each as estimated at its own stamp) when
    None."""
    ref = GtsamReference(options).run(imu_t_ns, gyro, accel, fixes)
    if query_stamps_ns is None:
        return ref.keyframe_stamps_ns, ref.keyframe_positions
    q = np.asarray(query_stamps_ns, dtype=np.int64).reshape(-1)
    return q, ref.estimate_at(q)


# ---- scoring at withheld fixes ---------------------------------------------------------------
@dataclass
class WithheldScore:
    """The reference at withheld fixes: stamps (N,) int ns of the scored withheld fixes (after
    the start, inside the truth span), errors (N, 3) m truth - estimate of the body origin, the
    withheld fixes' own errors (N, 3) m against the true antenna position, counts and time."""

    stamps_ns: np.ndarray
    errors: np.ndarray
    fix_errors: np.ndarray
    fed_fixes: int
    withheld_fixes: int
    gps_factors: int
    keyframes: int
    start_mode: str
    duration_s: float
    wall_s: float
    cpu_s: float
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def horizontal_rms(self) -> float:
        return float(np.sqrt(np.mean(np.sum(self.errors[:, :2] ** 2, axis=1))))

    @property
    def horizontal_max(self) -> float:
        return float(np.max(np.linalg.norm(self.errors[:, :2], axis=1)))

    @property
    def rms_3d(self) -> float:
        return float(np.sqrt(np.mean(np.sum(self.errors ** 2, axis=1))))

    @property
    def fix_horizontal_rms(self) -> float:
        return float(np.sqrt(np.mean(np.sum(self.fix_errors[:, :2] ** 2, axis=1))))

    @property
    def s_per_sim_minute(self) -> float:
        """Wall seconds of the reference (graph and predictions, not the log reading) per
        minute of data."""
        return self.wall_s / (self.duration_s / 60.0)

    @property
    def cpu_s_per_sim_minute(self) -> float:
        return self.cpu_s / (self.duration_s / 60.0)

    def summary(self) -> dict[str, Any]:
        return {"scored": int(self.stamps_ns.size), "fed_fixes": self.fed_fixes,
                "withheld_fixes": self.withheld_fixes, "gps_factors": self.gps_factors,
                "keyframes": self.keyframes, "start_mode": self.start_mode,
                "horizontal_rms_m": self.horizontal_rms, "horizontal_max_m": self.horizontal_max,
                "rms_3d_m": self.rms_3d, "withheld_fix_horizontal_rms_m": self.fix_horizontal_rms,
                "duration_s": self.duration_s, "wall_s": self.wall_s,
                "cpu_s": self.cpu_s, "s_per_sim_minute": self.s_per_sim_minute,
                "cpu_s_per_sim_minute": self.cpu_s_per_sim_minute, **self.extra}


def split_withheld(fixes: Sequence[GnssFix], withhold_every: int
                   ) -> tuple[list[GnssFix], list[GnssFix]]:
    """(fed, withheld): in stamp order, every ``withhold_every``-th fix (the 5th, 10th, ... for
    5) is withheld."""
    if withhold_every < 2:
        raise InputError(f"withhold_every: expected >= 2, got {withhold_every}")
    ordered = sorted(fixes, key=lambda f: f.stamp_ns)
    fed = [f for i, f in enumerate(ordered) if i % withhold_every != withhold_every - 1]
    held = [f for i, f in enumerate(ordered) if i % withhold_every == withhold_every - 1]
    return fed, held


def score_withheld(imu_t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray,
                   fixes: Sequence[GnssFix], truth: Truth, withhold_every: int = 5, *,
                   options: ReferenceOptions | None = None) -> WithheldScore:
    """Withhold every ``withhold_every``-th fix, run the reference on the rest, and score its
    causal estimate at the withheld fixes (after its start, inside the truth span)."""
    fed, held = split_withheld(fixes, withhold_every)
    t0, c0 = time.perf_counter(), time.process_time()
    ref = GtsamReference(options).run(imu_t_ns, gyro, accel, fed)
    q = np.array([f.stamp_ns for f in held], dtype=np.int64)
    est = ref.estimate_at(q)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    ok = np.isfinite(est).all(axis=1) & (q >= truth.stamps_ns[0]) & (q <= truth.stamps_ns[-1])
    if not ok.any():
        raise InputError("score_withheld: no withheld fix after the reference's start inside "
                         "the ground truth's span")
    tp, tR = truth.at(q[ok])
    lever = np.asarray(ref.options.lever_arm, dtype=float)
    antenna = tp + tR @ lever
    fix_pos = np.array([f.position for f, k in zip(held, ok) if k], dtype=float)
    t = np.asarray(imu_t_ns, dtype=np.int64)
    return WithheldScore(q[ok], tp - est[ok], fix_pos - antenna, len(fed), len(held),
                         ref.gps_factor_count, len(ref.keyframe_stamps_ns), ref.start_mode,
                         (t[-1] - t[0]) * 1e-9, wall, cpu)


# ---- MCAP logs -------------------------------------------------------------------------------
@dataclass
class LogInputs:
    """IMU arrays, GNSS fixes and ground truth read from one log."""

    imu_t_ns: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    fixes: list[GnssFix]
    truth: Truth


def read_log(log_path: str | Path, topics: TopicConfig | None = None,
             start_s: float | None = None, end_s: float | None = None) -> LogInputs:
    """IMU, GNSS and ground truth of an MCAP log (LogError when one of them is missing);
    start_s / end_s: a window, seconds after the log's first message."""
    topics = topics or TopicConfig()
    reader = LogReader(log_path)
    t0 = reader.summary().start_ns or 0
    start_ns = None if start_s is None else t0 + int(round(start_s * 1e9))
    end_ns = None if end_s is None else t0 + int(round(end_s * 1e9))
    channels = reader.channels()
    for what, topic in (("IMU", topics.imu), ("GNSS", topics.gnss),
                        ("ground truth", topics.ground_truth)):
        if topic not in channels:
            raise LogError(f"{log_path}: {what} topic {topic} not in the log; it has: "
                           f"{', '.join(sorted(channels))}")
    imu: list[ImuSample] = []
    fixes: list[GnssFix] = []
    poses: list[PoseStamped] = []
    for topic, rec in reader.messages([topics.imu, topics.gnss, topics.ground_truth],
                                      start_ns, end_ns):
        if topic == topics.imu:
            imu.append(rec)
        elif topic == topics.gnss:
            fixes.append(rec)
        else:
            poses.append(rec)
    if len(imu) < 2:
        raise LogError(f"{log_path}: topic {topics.imu}: {len(imu)} IMU samples, need >= 2")
    imu.sort(key=lambda s: s.stamp_ns)
    t = np.array([s.stamp_ns for s in imu], dtype=np.int64)
    keep = np.r_[True, np.diff(t) > 0]  # a repeated stamp: the first sample is kept
    gyro = np.array([s.angular_velocity for s in imu], dtype=float)[keep]
    accel = np.array([s.linear_acceleration for s in imu], dtype=float)[keep]
    return LogInputs(t[keep], gyro, accel, fixes, Truth.from_poses(poses))


def reference_on_log(log_path: str | Path, withhold_every: int = 5, *,
                     options: ReferenceOptions | None = None,
                     topics: TopicConfig | None = None, start_s: float | None = None,
                     end_s: float | None = None) -> WithheldScore:
    """The reference on one MCAP log (IMU + GNSS + ground truth), scored at withheld fixes;
    start_s / end_s: only this window (seconds after the log's first message); the fixes are
    counted for withholding from the window's first."""
    d = read_log(log_path, topics, start_s, end_s)
    score = score_withheld(d.imu_t_ns, d.gyro, d.accel, d.fixes, d.truth, withhold_every,
                           options=options)
    score.extra["log"] = str(log_path)
    return score


# ---- command line ----------------------------------------------------------------------------
def _simulated(duration_s: float, seed: int, rate_hz: float
               ) -> tuple[LogInputs, tuple[float, float, float], Any]:
    """A simulated drive's IMU (the simulator's default noise), 1 Hz GNSS and truth, without
    a log or images."""
    from da4ad.sim.gnss import GnssConfig, simulate_gnss
    from da4ad.sim.imu import ImuNoise, simulate_imu_arrays
    from da4ad.sim.trajectory import demo_trajectory
    traj = demo_trajectory(duration_s, seed)
    noise = ImuNoise()
    t, gyro, accel, _ = simulate_imu_arrays(traj, 200.0, noise, seed=seed + 1)
    cfg = GnssConfig(enabled=True, rate_hz=rate_hz)
    fixes = simulate_gnss(traj, cfg, seed + 2)
    tt = np.arange(traj.start_ns, traj.end_ns + 1, int(0.01e9))
    s = traj.sample(tt)
    return (LogInputs(t, gyro, accel, fixes, Truth(tt, s.position, s.rotation.as_quat())),
            cfg.lever_arm_m, noise)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("log", nargs="?", help="MCAP log with IMU, GNSS and ground truth")
    ap.add_argument("--simulate", type=float, metavar="SECONDS",
                    help="no log: a simulated drive of this length (sim python API)")
    ap.add_argument("--seed", type=int, default=0, help="seed of --simulate")
    ap.add_argument("--gnss-rate", type=float, default=1.0, help="Hz, fixes of --simulate")
    ap.add_argument("--withhold-every", type=int, default=5)
    ap.add_argument("--start", type=float, default=None, help="s after the log's first message")
    ap.add_argument("--end", type=float, default=None, help="s after the log's first message")
    ap.add_argument("--lag", type=float, default=None,
                    help="s: a fixed-lag iSAM2 window instead of the whole clip")
    ap.add_argument("--huber", type=float, default=None, help="Huber k (sigmas) on GPS factors")
    ap.add_argument("--lever-arm", type=str, default=None,
                    help="m, antenna in the body frame 'x,y,z' (log default 0,0,0; --simulate: "
                         "the simulator's)")
    ap.add_argument("--json", type=str, default=None, help="write the figures here")
    a = ap.parse_args(argv)
    if (a.log is None) == (a.simulate is None):
        ap.error("give a LOG or --simulate SECONDS")
    lever = None if a.lever_arm is None else tuple(float(x) for x in a.lever_arm.split(","))
    try:
        if a.simulate is not None:
            d, sim_lever, noise = _simulated(a.simulate, a.seed, a.gnss_rate)
            opts = ReferenceOptions.from_noise(noise, lever_arm=lever or sim_lever,
                                               huber_k=a.huber, lag_s=a.lag)
            score = score_withheld(d.imu_t_ns, d.gyro, d.accel, d.fixes, d.truth,
                                   a.withhold_every, options=opts)
            score.extra["simulated"] = {"seconds": a.simulate, "seed": a.seed,
                                        "gnss_rate_hz": a.gnss_rate}
        else:
            opts = ReferenceOptions(lever_arm=lever or (0.0, 0.0, 0.0), huber_k=a.huber,
                                    lag_s=a.lag)
            score = reference_on_log(a.log, a.withhold_every, options=opts, start_s=a.start,
                                     end_s=a.end)
    except InputError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except LogError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    out = score.summary()
    for key, val in out.items():
        print(f"{key:>32}: {val:.4f}" if isinstance(val, float) else f"{key:>32}: {val}")
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
