"""Initialization: a first pose (a DA4AD or GNSS fix, or given) plus static or in-motion
alignment from the IMU.

An IMU alone cannot tell rest from driving straight at constant speed, so (unless
``init.alignment`` is forced to static) the first state waits for a second fix: the IMU window
must look static *and* the fixes must not move for a static start; otherwise the velocity comes
from the two fixes.

Static alignment (the vehicle at rest over the window): roll and pitch from the mean specific
force f = R^T (0, 0, g) = g (-sin(pitch), cos(pitch) sin(roll), cos(pitch) cos(roll)), the gyro
bias from the mean rate, the velocity zero. In-motion alignment: roll and pitch from the same
mean (biased by the vehicle's own acceleration, hence a looser sigma), the velocity from two
fixes a short interval apart, and for GNSS-only starts the yaw from the direction of motion.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from da4ad.io.errors import InputError
from da4ad.io.records import GnssFix, VisualMeasurement

from .config import FusionConfig, InitConfig
from .history import ImuLog
from .so3 import rotation_from_quaternion, rotation_from_rpy
from .state import (BASE_DIM, GRAVITY_DIM, IDX_BA, IDX_BG, IDX_G, IDX_TH, IDX_V,
                    State)
from .updaters.height import HeightMap, road_at
from .updaters.visual import VisualUpdater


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


def initial_state(fix: Fix, previous: Fix | None, alignment: Alignment, config: FusionConfig,
                  height_map: HeightMap | None) -> State | None:
    """The first state at ``fix.stamp_ns``, or None when the alignment needs another fix
    (moving without a recent previous fix, or a GNSS start without a heading yet)."""
    ic = config.init
    sig = ic.sigmas
    velocity = np.zeros(3)
    static = alignment.static
    if ic.alignment != "static":
        # An IMU cannot tell rest from cruising straight: two fixes decide (and give v).
        if previous is None:
            return None
        dt = (fix.stamp_ns - previous.stamp_ns) * 1e-9
        if not 0.0 < dt <= ic.max_fix_interval_s:
            return None
        dp = fix.position[:2] - previous.position[:2]
        noise = math.sqrt(max(float(np.trace(fix.position_cov[:2, :2]) +
                                    np.trace(previous.position_cov[:2, :2])), 0.0))
        if not math.isfinite(noise):
            noise = 2.0 * sig.position_xy
        if float(np.linalg.norm(dp)) > ic.static_max_speed * dt + 3.0 * noise:
            static = False
        if not static:
            velocity[:2] = dp / dt
    alignment = Alignment(static, alignment.roll, alignment.pitch, alignment.mean_gyro,
                          alignment.accel_std, alignment.gyro_max)
    yaw = fix.yaw
    if yaw is None:  # GNSS: heading from the motion
        speed = float(np.linalg.norm(velocity[:2]))
        if alignment.static or speed < ic.min_speed_for_heading:
            return None
        yaw = math.atan2(velocity[1], velocity[0])
    R = rotation_from_rpy(alignment.roll, alignment.pitch, yaw)

    x, y = float(fix.position[0]), float(fix.position[1])
    z = float(fix.position[2])
    z_var = float(fix.position_cov[2, 2])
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

    n = GRAVITY_DIM if config.propagation.estimate_gravity else BASE_DIM
    P = np.zeros((n, n))
    yaw_axis = R.T @ np.array([0.0, 0.0, 1.0])  # a world-z rotation in the local error
    if fix.pose_cov is not None and np.isfinite(fix.pose_cov).all():
        C = np.asarray(fix.pose_cov, dtype=float)
    else:
        C = np.zeros((3, 3))
        pc = np.asarray(fix.position_cov, dtype=float)[:2, :2]
        C[:2, :2] = pc if np.isfinite(pc).all() else sig.position_xy ** 2 * np.eye(2)
        C[2, 2] = sig.yaw ** 2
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
    P[IDX_BA, IDX_BA] = sig.accel_bias ** 2 * np.eye(3)
    if alignment.static:
        bg = alignment.mean_gyro.copy()
        P[IDX_BG, IDX_BG] = sig.gyro_bias_static ** 2 * np.eye(3)
    else:
        bg = np.zeros(3)
        P[IDX_BG, IDX_BG] = sig.gyro_bias ** 2 * np.eye(3)
    g = np.array([0.0, 0.0, -config.propagation.gravity])
    if n == GRAVITY_DIM:
        P[IDX_G, IDX_G] = config.propagation.gravity_sigma ** 2 * np.eye(3)
    return State(int(fix.stamp_ns), np.array([x, y, z]), velocity, R, np.zeros(3), bg, g,
                 0.5 * (P + P.T))


def visual_fix(updater: VisualUpdater, meas: VisualMeasurement) -> Fix | None:
    """A DA4AD result as a start fix (x, y, yaw with its world covariance), None if unusable."""
    zr = updater.measurement(meas)
    if zr is None:
        return None
    z, C = zr
    return Fix(int(meas.stamp_ns), np.array([z[0], z[1], math.nan]),
               np.diag([C[0, 0], C[1, 1], math.nan]), float(z[2]), C, "visual")


def gnss_fix(fix: GnssFix) -> Fix | None:
    """A GNSS fix as a start fix (no yaw), None if unusable."""
    pos = np.asarray(fix.position, dtype=float)
    cov = np.asarray(fix.covariance, dtype=float)
    if pos.shape != (3,) or cov.shape != (3, 3) or not np.isfinite(pos).all():
        return None
    return Fix(int(fix.stamp_ns), pos.copy(), cov.copy(), None, None, "gnss")


class Initializer:
    """Collects start fixes and, once the IMU covers them, produces the first state."""

    def __init__(self, config: FusionConfig, height_map: HeightMap | None) -> None:
        self.config = config
        self.height_map = height_map
        self.fixes: list[Fix] = []

    def clear(self) -> None:
        self.fixes.clear()

    def add(self, fix: Fix) -> None:
        """Keep a fix (time-sorted, the newest few)."""
        self.fixes.append(fix)
        self.fixes.sort(key=lambda f: f.stamp_ns)
        del self.fixes[:-max(self.config.init.fixes, 2) - 2]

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
            return None
        fixes = usable[-need:]
        if not consistent(fixes, ic):
            self._drop(fixes[0])  # an outlier or a stale fix: wait for the next one
            return None
        fix = fixes[-1]
        t = imu.times
        sel = (t >= fix.stamp_ns - int(round(ic.alignment_window_s * 1e9))) & (t <= fix.stamp_ns)
        if int(sel.sum()) < 2:
            return None
        rd = imu.readings[sel]
        alignment = align(rd[:, :3], rd[:, 3:], ic)
        previous = fixes[-2] if len(fixes) > 1 else None
        state = initial_state(fix, previous, alignment, self.config, self.height_map)
        if state is None:
            self._drop(fixes[0])
            return None
        self.fixes.clear()
        return state


def given_state(config: FusionConfig, stamp_ns: int, position: np.ndarray,
                orientation: np.ndarray, velocity: np.ndarray | None = None,
                covariance: np.ndarray | None = None) -> State:
    """The first state from a given pose: position (3,) m world, orientation (4,) quaternion
    (x, y, z, w) of T_world_body, velocity (3,) m/s world (default 0), covariance (15, 15) or
    (18, 18) when gravity is estimated (default from init.sigmas). InputError when malformed."""
    position = np.asarray(position, dtype=float)
    orientation = np.asarray(orientation, dtype=float)
    if position.shape != (3,) or orientation.shape != (4,) or \
            not (np.isfinite(position).all() and np.isfinite(orientation).all()):
        raise InputError("initialize: position must be 3 finite numbers and orientation a "
                         "finite quaternion (x, y, z, w)")
    v = np.zeros(3) if velocity is None else np.asarray(velocity, dtype=float)
    R = rotation_from_quaternion(orientation / np.linalg.norm(orientation))
    dim = GRAVITY_DIM if config.propagation.estimate_gravity else BASE_DIM
    gravity_var = config.propagation.gravity_sigma ** 2
    if covariance is None:
        s = config.init.sigmas
        sig = [s.position_xy] * 2 + [s.position_z] + [s.velocity_moving] * 3 + \
            [s.roll_pitch_moving] * 2 + [s.yaw] + [s.accel_bias] * 3 + [s.gyro_bias] * 3
        P = np.diag(np.square(sig + [math.sqrt(gravity_var)] * (dim - BASE_DIM)))
    else:
        P = np.array(covariance, dtype=float)
        if P.shape == (BASE_DIM, BASE_DIM) and dim == GRAVITY_DIM:
            P = np.pad(P, (0, 3))
            P[IDX_G, IDX_G] = gravity_var * np.eye(3)
        if P.shape != (dim, dim) or not np.isfinite(P).all():
            raise InputError(f"initialize: covariance must be finite ({dim}, {dim}), got "
                             f"{P.shape}")
    g = np.array([0.0, 0.0, -config.propagation.gravity])
    return State(int(stamp_ns), position.copy(), v, R, np.zeros(3), np.zeros(3), g,
                 0.5 * (P + P.T))
