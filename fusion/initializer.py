"""Initialization: a first pose (a DA4AD or GNSS fix, or given) plus static or in-motion
alignment from the IMU.

An IMU alone cannot tell rest from driving straight at constant speed, so (unless
``init.alignment`` is forced to static) the first state waits for a second fix: the IMU window
must look static *and* the fixes must not move for a static start; otherwise the velocity comes
from the fixes. Zero velocity (with its tight static sigma) needs fixes that prove the car slow;
fixes too noisy to tell give their fitted velocity with the fit's covariance.

Static alignment (the vehicle at rest over the window): roll and pitch from the mean specific
force f = R^T (0, 0, g) = g (-sin(pitch), cos(pitch) sin(roll), cos(pitch) cos(roll)), the gyro
bias from the mean rate, the velocity zero. In-motion alignment: roll and pitch from the same
mean (biased by the vehicle's own acceleration, hence a looser sigma) or, on a mapped road, from
the road's slope under the car; the horizontal velocity from a weighted least-squares fit through
the start fixes (the IMU's acceleration removed when the road gives the attitude), with the fit's
covariance; for GNSS-only starts the yaw from the direction of motion.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from da4ad.io.errors import InputError
from da4ad.io.records import GnssFix, VisualMeasurement

from .config import FusionConfig, InitConfig
from .estimator import Diagnostics, log_event
from .history import ImuLog
from da4ad.core.so3 import rotation_from_quaternion, rotation_from_rpy, rpy_of
from .state import (BASE_DIM, IDX_BA, IDX_BG, IDX_G, IDX_TH, IDX_V, error_dim,
                    State)
from .updaters.height import HeightMap, road_at
from .updaters import UpdateResult
from .updaters.visual import VisualUpdater


_MAX_START_FIXES = 64  # start fixes kept at most (a 10 Hz receiver over the start window)


@dataclass(frozen=True, slots=True)
class Fix:
    """An absolute fix for initialization.

    position (3,) world ENU m (z NaN when the source has none); position_cov (3, 3) m^2 (NaN
    where unknown); yaw rad and the (x, y, yaw) covariance ``pose_cov`` (3, 3) when the source
    measures yaw (DA4AD), else None.
    """

    stamp_ns: int
    position: np.ndarray
    position_cov: np.ndarray
    yaw: float | None = None
    pose_cov: np.ndarray | None = None
    source: str = "visual"


@dataclass(frozen=True, slots=True)
class Alignment:
    """The IMU window's verdict: at rest or not, roll / pitch (rad), the mean gyro (rad/s), the
    accel std (m/s^2, norm of the per-axis std) and the largest gyro rate norm (rad/s)."""

    static: bool
    roll: float
    pitch: float
    mean_gyro: np.ndarray
    accel_std: float
    gyro_max: float


def align(gyro: np.ndarray, accel: np.ndarray, config: InitConfig) -> Alignment:
    """Alignment from an IMU window: gyro, accel (M, 3) body readings, M >= 2."""
    f = accel.mean(axis=0)
    roll = math.atan2(f[1], f[2])
    pitch = math.atan2(-f[0], math.hypot(f[1], f[2]))
    accel_std = float(np.linalg.norm(accel.std(axis=0)))
    gyro_max = float(np.linalg.norm(gyro, axis=1).max())
    static = accel_std < config.static_accel_std and gyro_max < config.static_gyro_max
    if config.alignment == "static":
        static = True
    elif config.alignment == "moving":
        static = False
    return Alignment(static, roll, pitch, gyro.mean(axis=0), accel_std, gyro_max)


def consistent(fixes: list[Fix], config: InitConfig) -> bool:
    """True when consecutive fixes agree with smooth motion: each position within 3 sigma
    (plus max_init_acceleration dt^2 slack) of the constant-velocity extrapolation of the
    previous two, each yaw within 3 sigma plus max_init_yaw_rate dt of the previous one, and
    all intervals at most max_fix_interval_s. One gross outlier among them fails the test."""
    for a, b in zip(fixes[:-1], fixes[1:]):
        dt = (b.stamp_ns - a.stamp_ns) * 1e-9
        if not 0.0 < dt <= config.max_fix_interval_s:
            return False
        if a.yaw is not None and b.yaw is not None:
            var = sum(float(f.pose_cov[2, 2]) for f in (a, b) if f.pose_cov is not None)
            dyaw = math.remainder(b.yaw - a.yaw, 2.0 * math.pi)
            if abs(dyaw) > 3.0 * math.sqrt(var) + config.max_init_yaw_rate * dt:
                return False
    for a, b, c in zip(fixes[:-2], fixes[1:-1], fixes[2:]):
        dt1 = (b.stamp_ns - a.stamp_ns) * 1e-9
        dt2 = (c.stamp_ns - b.stamp_ns) * 1e-9
        predicted = b.position[:2] + (b.position[:2] - a.position[:2]) * (dt2 / dt1)
        var = sum(float(np.trace(f.position_cov[:2, :2])) * w for f, w in
                  ((a, (dt2 / dt1) ** 2), (b, (1 + dt2 / dt1) ** 2), (c, 1.0)))
        if not math.isfinite(var):
            var = 3.0 * (2.0 * config.sigmas.position_xy) ** 2
        slack = config.max_init_acceleration * (dt1 + dt2) * dt2
        if float(np.linalg.norm(c.position[:2] - predicted)) > 3.0 * math.sqrt(var) + slack:
            return False
    return True


def road_attitude(height_map: HeightMap, x: float, y: float, yaw: float) -> tuple[float, float]:
    """(roll, pitch) rad of a body with heading ``yaw`` resting on the road at (x, y): body z
    along the road normal, body x in the road plane above the heading (ZYX Euler angles, so the
    yaw stays ``yaw``)."""
    _, grad = road_at(height_map, x, y)
    z = np.array([-grad[0], -grad[1], 1.0])
    z /= np.linalg.norm(z)
    c, s = math.cos(yaw), math.sin(yaw)
    xb = np.array([c, s, c * grad[0] + s * grad[1]])  # climbs the road's slope along the heading
    xb /= np.linalg.norm(xb)
    roll, pitch, _ = rpy_of(np.column_stack([xb, np.cross(z, xb), z]))
    return float(roll), float(pitch)


class OutlierFix(Exception):
    """A start fix off the smooth motion of the others (raised inside the initializer only)."""

    def __init__(self, fix: Fix) -> None:
        super().__init__("start fix off the fitted motion")
        self.fix = fix


@dataclass(frozen=True, slots=True)
class VelocityFit:
    """Horizontal velocity (2,) m/s world at the newest fix and its covariance (2, 2); the fix
    that fits worst (index) and its residual in sigmas (position noise plus the acceleration
    uncertainty over its time offset)."""

    velocity: np.ndarray
    covariance: np.ndarray
    worst: int
    worst_sigmas: float


def _line_fit(tau: np.ndarray, q: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                                    float, float, float]:
    """Weighted LS line q = c + v (tau - tau_bar): (c (2,), v (2,), tau_bar, sum w, Sxx)."""
    sw = float(w.sum())
    tau_bar = float(w @ tau) / sw
    c = w @ q / sw
    sxx = float(w @ (tau - tau_bar) ** 2)
    return c, ((w * (tau - tau_bar)) @ (q - c)) / sxx, tau_bar, sw, sxx


def fit_velocity(fixes: list[Fix], acceleration: np.ndarray, acceleration_sigma: float,
                 fallback_sigma: float) -> VelocityFit:
    """Weighted least squares of the fixes' horizontal positions against time, the known
    horizontal acceleration (2,) m/s^2 world removed (p_i - a tau_i^2 / 2 = p0 + v tau_i with
    tau_i = t_i - t_newest), so v is the velocity at the newest fix. Its variance: the fit's
    1 / sum w (tau - mean tau)^2 per axis plus the acceleration error times its lever on the
    slope, sum w (tau - mean tau) tau^2 / (2 sum w (tau - mean tau)^2). Outliers: each fix against the line through the others (leave-one-out, so one
    bad fix cannot hide by tilting the fit), in sigmas of its own noise, the prediction's and
    the acceleration error's. Fixes without a covariance weigh as ``fallback_sigma`` (m).
    Needs >= 2 fixes (>= 3 for the outlier score, else 0)."""
    t_new = fixes[-1].stamp_ns
    tau = np.array([(f.stamp_ns - t_new) * 1e-9 for f in fixes])
    var = np.array([0.5 * float(np.trace(f.position_cov[:2, :2])) for f in fixes])
    var = np.where(np.isfinite(var) & (var > 0.0), var, fallback_sigma ** 2)
    w = 1.0 / var
    q = np.array([f.position[:2] for f in fixes]) - 0.5 * np.outer(tau ** 2, acceleration)
    _, velocity, tau_bar, _, sxx = _line_fit(tau, q, w)
    lever = 0.5 * float((w * (tau - tau_bar)) @ tau ** 2) / sxx
    v_var = 1.0 / sxx + (acceleration_sigma * lever) ** 2
    sigmas = np.zeros(len(fixes))
    if len(fixes) >= 3:
        for i in range(len(fixes)):
            keep = np.arange(len(fixes)) != i
            c, v, tb, sw, sx = _line_fit(tau[keep], q[keep], w[keep])
            predicted_var = var[i] + 1.0 / sw + (tau[i] - tb) ** 2 / sx
            miss = float(np.linalg.norm(q[i] - c - v * (tau[i] - tb)))
            spread = float(np.ptp(tau[keep]) + abs(tau[i] - tb))
            sigmas[i] = miss / (math.sqrt(2.0 * predicted_var) +
                                0.5 * acceleration_sigma * spread ** 2)
    worst = int(np.argmax(sigmas))
    return VelocityFit(velocity, v_var * np.eye(2), worst, float(sigmas[worst]))


def initial_state(fixes: list[Fix], alignment: Alignment, config: FusionConfig,
                  height_map: HeightMap | None,
                  mean_accel: np.ndarray | None = None) -> State | None:
    """The first state at the newest fix's stamp, or None when the alignment needs another
    fix (moving with a single fix, or a GNSS start without a heading yet).

    fixes: consistent start fixes, oldest first; mean_accel (3,) m/s^2: the mean body
    accelerometer reading over their span (compensates the velocity fit for acceleration;
    None: zero acceleration assumed, with max_init_acceleration as its uncertainty)."""
    ic = config.init
    sig = ic.sigmas
    fix = fixes[-1]
    velocity = np.zeros(3)
    velocity_cov: np.ndarray | None = None
    static = alignment.static
    roll, pitch = alignment.roll, alignment.pitch
    if ic.alignment != "static":
        # An IMU cannot tell rest from cruising straight: the fixes decide (and give v).
        if len(fixes) < 2:
            return None
        span = (fix.stamp_ns - fixes[0].stamp_ns) * 1e-9
        if not 0.0 < span <= ic.max_fix_interval_s * (len(fixes) - 1):
            return None
        yaw_guess = fix.yaw if fix.yaw is not None else math.atan2(
            *(fix.position[:2] - fixes[0].position[:2])[::-1])
        accel = np.zeros(2)
        accel_sigma = ic.max_init_acceleration
        if height_map is not None and mean_accel is not None:
            # In motion the accelerometer mean mixes gravity with the car's acceleration; on a
            # mapped road the road gives roll and pitch, and then the IMU gives the acceleration.
            r_road, p_road = road_attitude(height_map, float(fix.position[0]),
                                           float(fix.position[1]), yaw_guess)
            R_road = rotation_from_rpy(r_road, p_road, yaw_guess)
            accel = (R_road @ mean_accel)[:2]  # gravity is vertical: no horizontal part
            accel_sigma = ic.acceleration_sigma
        elif mean_accel is not None:
            # No map: take the road as level; the unknown grade and tilt leak gravity into
            # the horizontal (g sin(tilt)), which joins the acceleration's uncertainty.
            R_level = rotation_from_rpy(0.0, 0.0, yaw_guess)
            f = R_level @ mean_accel
            accel = f[:2]
            accel_sigma = ic.acceleration_sigma_unmapped
        fitted = fit_velocity(fixes, accel, accel_sigma, 2.0 * sig.position_xy)
        if len(fixes) > 2 and fitted.worst_sigmas > 3.0:
            raise OutlierFix(fixes[fitted.worst])
        noise = math.sqrt(float(np.trace(fitted.covariance)))
        speed = float(np.linalg.norm(fitted.velocity))
        if speed > ic.static_max_speed + 3.0 * noise:
            static = False
        if not static or speed + 3.0 * noise > ic.static_max_speed:
            # Moving, or fixes too noisy to tell rest from cruising straight (which the IMU
            # cannot tell either): the fitted velocity with its covariance. Zero velocity with
            # the tight static sigma is for a start the fixes prove slow.
            velocity[:2] = fitted.velocity
            velocity_cov = fitted.covariance
        if not static and height_map is not None:
            roll, pitch = road_attitude(height_map, float(fix.position[0]),
                                        float(fix.position[1]), yaw_guess)
        elif not static:
            # In motion the accelerometer mean tilts by the car's own acceleration (a / g);
            # a car's body stays near level (road grades within roll_pitch_moving).
            roll, pitch = 0.0, 0.0
    alignment = Alignment(static, roll, pitch, alignment.mean_gyro,
                          alignment.accel_std, alignment.gyro_max)
    start_heading = heading(fixes, velocity[:2], velocity_cov, alignment, config)
    if start_heading is None:
        return None
    yaw, yaw_var = start_heading
    R = rotation_from_rpy(alignment.roll, alignment.pitch, yaw)

    x, y = float(fix.position[0]), float(fix.position[1])
    z = float(fix.position[2])
    z_var = float(fix.position_cov[2, 2])
    grad = None  # the road's slope (dz/dx, dz/dy) under the car
    if height_map is not None:
        z_road, grad = road_at(height_map, x, y)
        z = z_road + config.height.body_height
        z_var = config.height.sigma ** 2 + sig.position_z ** 2
        velocity[2] = float(grad @ velocity[:2])  # along the road surface
    elif not math.isfinite(z):
        z = ic.initial_height
        z_var = sig.position_z ** 2
    if not math.isfinite(z_var):
        z_var = sig.position_z ** 2

    n = BASE_DIM
    P = np.zeros((n, n))
    yaw_axis = R.T @ np.array([0.0, 0.0, 1.0])  # a world-z rotation in the local error
    if fix.pose_cov is not None and np.isfinite(fix.pose_cov).all():
        C = np.asarray(fix.pose_cov, dtype=float)
    else:
        C = np.zeros((3, 3))
        pc = np.asarray(fix.position_cov, dtype=float)[:2, :2]
        C[:2, :2] = pc if np.isfinite(pc).all() else sig.position_xy ** 2 * np.eye(2)
        C[2, 2] = yaw_var
    T = np.zeros((n, 3))  # (dx, dy, dyaw) -> error state
    T[0, 0] = 1.0
    T[1, 1] = 1.0
    T[IDX_TH, 2] = yaw_axis
    P += T @ C @ T.T
    P[2, 2] = z_var
    rp = sig.roll_pitch_static if alignment.static else sig.roll_pitch_moving
    P[IDX_TH, IDX_TH] += R.T @ np.diag([rp ** 2, rp ** 2, 0.0]) @ R
    sv = sig.velocity_static if alignment.static else sig.velocity_moving
    P[IDX_V, IDX_V] = sv ** 2 * np.eye(3)
    if velocity_cov is not None:  # fitted horizontal velocity; vertical follows the road
        vxy = slice(IDX_V.start, IDX_V.start + 2)
        P[vxy, vxy] = velocity_cov
        if grad is not None:  # v_z = grad . v_xy carries the fit's uncertainty too
            vz = IDX_V.start + 2
            P[vz, vxy] = P[vxy, vz] = grad @ velocity_cov
            P[vz, vz] += float(grad @ velocity_cov @ grad)
    P[IDX_BA, IDX_BA] = sig.accel_bias ** 2 * np.eye(3)
    if alignment.static:
        bg = alignment.mean_gyro.copy()
        P[IDX_BG, IDX_BG] = sig.gyro_bias_static ** 2 * np.eye(3)
    else:
        bg = np.zeros(3)
        P[IDX_BG, IDX_BG] = sig.gyro_bias ** 2 * np.eye(3)
    g = np.array([0.0, 0.0, -config.propagation.gravity])
    P, ce = augment(P, config)
    return State(int(fix.stamp_ns), np.array([x, y, z]), velocity, R, np.zeros(3), bg, g,
                 0.5 * (P + P.T), ce)


def heading(fixes: list[Fix], velocity: np.ndarray, velocity_cov: np.ndarray | None,
            alignment: Alignment, config: FusionConfig) -> tuple[float, float] | None:
    """(yaw rad, its variance rad^2) at the newest fix, or None when nothing gives one yet.

    The newest fix with a yaw (DA4AD) among them, carried forward to the newest fix by the gyro
    (the mean rate of the alignment window, its error the gyro-bias sigma over the time
    between; nothing when it is the newest); else (GNSS only) the direction of the fitted
    velocity (2,) m/s, only once the speed exceeds init.min_speed_for_heading by 3 sigma of its
    fit, with the variance the fit gives it across the motion (fixes 0.6 m apart at 5 Hz make
    a standing car look as if it drove at several m/s in a random direction)."""
    fix = fixes[-1]
    with_yaw = [(f, f.yaw) for f in fixes if f.yaw is not None]
    if with_yaw:
        f, f_yaw = with_yaw[-1]
        dt = (fix.stamp_ns - f.stamp_ns) * 1e-9
        var = float(f.pose_cov[2, 2]) if f.pose_cov is not None else config.init.sigmas.yaw ** 2
        yaw = f_yaw + float(alignment.mean_gyro[2]) * dt
        return math.remainder(yaw, 2.0 * math.pi), var + (config.init.sigmas.gyro_bias * dt) ** 2
    if alignment.static or velocity_cov is None:
        return None
    speed = float(np.linalg.norm(velocity))
    if speed - 3.0 * math.sqrt(float(np.trace(velocity_cov))) < config.init.min_speed_for_heading:
        return None
    across = np.array([-velocity[1], velocity[0]]) / speed
    return math.atan2(velocity[1], velocity[0]), float(across @ velocity_cov @ across) / speed ** 2


def augment(P: np.ndarray, config: FusionConfig) -> tuple[np.ndarray, np.ndarray | None]:
    """A (15, 15) start covariance, or one with gravity (18, 18) when it is estimated, extended by
    the optional blocks the config asks for and it lacks, each at its prior (gravity:
    propagation.gravity_sigma; the correlated measurement errors: their stationary unit
    variance, uncorrelated), and the start's ce (zeros, or None without)."""
    k = config.correlated_error_count()
    n = error_dim(config.propagation.estimate_gravity, k)
    m = P.shape[0]
    out = np.zeros((n, n))
    out[:m, :m] = P
    if config.propagation.estimate_gravity and m == BASE_DIM:
        out[IDX_G, IDX_G] = config.propagation.gravity_sigma ** 2 * np.eye(3)
    if not k:
        return out, None
    out[n - k:, n - k:] = np.eye(k)
    return out, np.zeros(k)


def visual_fix(updater: VisualUpdater, meas: VisualMeasurement) -> Fix | None:
    """A DA4AD result as a start fix (x, y, yaw with its world covariance), None if unusable."""
    prepared = updater.prepare(meas)
    if isinstance(prepared, UpdateResult):  # N/A or unusable
        return None
    z, C = prepared.z, prepared.whole_R  # a start fix carries the whole error
    return Fix(int(meas.stamp_ns), np.array([z[0], z[1], math.nan]),
               np.diag([C[0, 0], C[1, 1], math.nan]), float(z[2]), C, "visual")


def gnss_fix(fix: GnssFix) -> Fix | None:
    """A GNSS fix as a start fix (no yaw), None if unusable."""
    pos = np.asarray(fix.position, dtype=float)
    cov = np.asarray(fix.covariance, dtype=float)
    if pos.shape != (3,) or cov.shape != (3, 3) or not np.isfinite(pos).all():
        return None
    return Fix(int(fix.stamp_ns), pos.copy(), cov.copy(), None, None, "gnss")


def admit_visual(meas: VisualMeasurement, updater: VisualUpdater, diag: Diagnostics,
                 init: "Initializer", started: bool, try_start: Callable[[], None]) -> bool:
    """The intake of a DA4AD result common to both estimators: counted (N/A too); before the
    start an available one is offered as a start fix (``try_start`` called when kept). True when
    the started estimator should take it (N/A ones included: each estimator decides)."""
    diag.visual_received += 1
    if not meas.available:
        diag.visual_not_available += 1
    if started:
        return True
    if meas.available:
        diag.measurements_before_init += 1
        if init.offer(visual_fix(updater, meas)):
            try_start()
    return False


def admit_gnss(fix: GnssFix, diag: Diagnostics, init: "Initializer", started: bool,
               try_start: Callable[[], None]) -> bool:
    """The intake of a GNSS fix common to both estimators: counted; without a fix (status < 0)
    dropped; before the start offered as a start fix (``try_start`` called when kept). True when
    the started estimator should use it."""
    diag.gnss_received += 1
    if fix.status < 0:
        diag.gnss_not_available += 1
        if diag.gnss_not_available == 1:
            log_event(diag, "gnss_no_fix", f"GNSS fix at {fix.stamp_ns} ns has no fix (status "
                      f"{fix.status}): not used; later ones are counted in gnss_not_available",
                      logging.WARNING, int(fix.stamp_ns))
        return False
    if not started:
        diag.measurements_before_init += 1
        if init.offer(gnss_fix(fix)):
            try_start()
        return False
    return True


class Initializer:
    """Collects start fixes and, once the IMU covers them, produces the first state."""

    def __init__(self, config: FusionConfig, height_map: HeightMap | None) -> None:
        self.config = config
        self.height_map = height_map
        self.fixes: list[Fix] = []
        self.reason = "no absolute fix yet (DA4AD or GNSS)"  # why the last try did not start

    def clear(self) -> None:
        self.fixes.clear()
        self.reason = "no absolute fix yet (DA4AD or GNSS)"

    def offer(self, fix: Fix | None) -> bool:
        """A start fix that arrived before initialization: kept when init.mode is auto ("given"
        waits for an explicit initialize()); True when kept, i.e. worth trying to start now."""
        if fix is None or self.config.init.mode != "auto":
            return False
        self.add(fix)
        return True

    def _window_ns(self) -> int:
        """The span of start fixes used together: init.fixes - 1 intervals of at most
        init.max_fix_interval_s (fast receivers give more fixes in it, and a better fit)."""
        ic = self.config.init
        return int(round(ic.max_fix_interval_s * max(ic.fixes - 1, 1) * 1e9))

    def add(self, fix: Fix) -> None:
        """Keep a fix (time-sorted; those of the newest window, at most _MAX_START_FIXES)."""
        self.fixes.append(fix)
        if len(self.fixes) > 1 and fix.stamp_ns < self.fixes[-2].stamp_ns:
            self.fixes.sort(key=lambda f: f.stamp_ns)
        keep = max(self.config.init.fixes, 2) + 2
        horizon = self.fixes[-1].stamp_ns - self._window_ns()
        old = 0
        while old < len(self.fixes) - keep and self.fixes[old].stamp_ns < horizon:
            old += 1
        del self.fixes[:max(old, len(self.fixes) - _MAX_START_FIXES)]

    def _drop(self, fix: Fix) -> None:
        self.fixes = [f for f in self.fixes if f is not fix]

    def try_start(self, imu: ImuLog) -> State | None:
        """The first state from the newest consistent fixes the IMU has reached, or None."""
        newest = imu.newest
        if not self.fixes or newest is None:
            return None
        ic = self.config.init
        need = max(ic.fixes, 1 if ic.alignment == "static" else 2)
        usable = [f for f in self.fixes if f.stamp_ns <= newest]
        if len(usable) < need:
            self.reason = f"{len(usable)} of init.fixes = {need} start fixes"
            return None
        horizon = usable[-1].stamp_ns - self._window_ns()
        fixes = [f for f in usable if f.stamp_ns >= horizon]
        if len(fixes) < need:
            fixes = usable[-need:]
        if not consistent(fixes, ic):
            gaps = np.diff([f.stamp_ns for f in fixes]) * 1e-9
            self.reason = (f"start fixes {gaps.max():.2f} s apart, over init.max_fix_interval_s "
                           f"= {ic.max_fix_interval_s:g} s" if gaps.max() > ic.max_fix_interval_s
                           else "start fixes not consistent with smooth motion (an outlier)")
            self._drop(fixes[0])  # an outlier or a stale fix: wait for the next one
            return None
        fix = fixes[-1]
        t = imu.times
        sel = (t >= fix.stamp_ns - int(round(ic.alignment_window_s * 1e9))) & (t <= fix.stamp_ns)
        if int(sel.sum()) < 2:
            return None
        rd = imu.readings[sel]
        alignment = align(rd[:, :3], rd[:, 3:], ic)
        span = (t >= fixes[0].stamp_ns) & (t <= fix.stamp_ns)
        mean_accel = imu.readings[span, 3:].mean(axis=0) if span.any() else None
        try:
            state = initial_state(fixes, alignment, self.config, self.height_map, mean_accel)
        except OutlierFix as out:  # drop it and wait for the next fix
            self.reason = "a start fix off the fitted motion (dropped)"
            self._drop(out.fix)
            return None
        if state is None:
            self.reason = ("GNSS only and the fitted speed not yet above "
                           f"init.min_speed_for_heading = {ic.min_speed_for_heading:g} m/s by 3 "
                           "sigma (no heading)")
            return None  # the window keeps filling: more fixes, a tighter fit
        self.fixes.clear()
        return state


def given_state(config: FusionConfig, stamp_ns: int, position: np.ndarray,
                orientation: np.ndarray, velocity: np.ndarray | None = None,
                covariance: np.ndarray | None = None) -> State:
    """The first state from a given pose: position (3,) m world, orientation (4,) quaternion
    (x, y, z, w) of T_world_body, velocity (3,) m/s world (default 0), covariance (15, 15)
    (the optional blocks at their priors) or over the full error state (default from
    init.sigmas). InputError when malformed."""
    position = np.asarray(position, dtype=float)
    orientation = np.asarray(orientation, dtype=float)
    if position.shape != (3,) or orientation.shape != (4,) or \
            not (np.isfinite(position).all() and np.isfinite(orientation).all()):
        raise InputError("initialize: position must be 3 finite numbers and orientation a "
                         "finite quaternion (x, y, z, w)")
    v = np.zeros(3) if velocity is None else np.asarray(velocity, dtype=float)
    R = rotation_from_quaternion(orientation / np.linalg.norm(orientation))
    k = config.correlated_error_count()
    dim = error_dim(config.propagation.estimate_gravity, k)
    if covariance is None:
        s = config.init.sigmas
        sig = [s.position_xy] * 2 + [s.position_z] + [s.velocity_moving] * 3 + \
            [s.roll_pitch_moving] * 2 + [s.yaw] + [s.accel_bias] * 3 + [s.gyro_bias] * 3
        P, ce = augment(np.diag(np.square(sig)), config)
    else:
        P = np.array(covariance, dtype=float)
        base = dim - k  # 15, or 18 with gravity
        if P.shape in ((BASE_DIM, BASE_DIM), (base, base)) and np.isfinite(P).all():
            P, ce = augment(P, config)
        else:
            ce = np.zeros(k) if k else None
        if P.shape != (dim, dim) or not np.isfinite(P).all():
            raise InputError(f"initialize: covariance must be finite ({BASE_DIM}, {BASE_DIM}), "
                             f"({base}, {base}) or ({dim}, {dim}), got {P.shape}")
    g = np.array([0.0, 0.0, -config.propagation.gravity])
    return State(int(stamp_ns), position.copy(), v, R, np.zeros(3), np.zeros(3), g,
                 0.5 * (P + P.T), ce)
