"""A trial's ground-truth trajectory: a smooth driving line through the route and a speed profile.

Geometry: the driving line is the route centreline shifted sideways into a lane (plus a slow
wander and optional lane changes), fitted with a quintic spline P(u) over the centreline arc
length u, with z on the terrain. Timing: u(t) is piecewise polynomial with smoothstep speed
transitions (cruise, slow-downs for curves, stops with a dwell), so u is C3 in t and the position
C3. Orientation: forward = the 3-D tangent, up = the terrain normal made orthogonal: pitch follows
the grade and roll the cross-slope. Every derivative the IMU needs is exact: spline derivatives for
position, and a 5-point stencil in u (error O(du^4), about 1e-12 rad/s) for the body rate.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from pydantic import Field

from da4ad.io.config import StrictModel

from .route import Route, RouteConfig, build_route

if TYPE_CHECKING:  # DriveConfig loads without scipy (sim.config); the trajectory imports it where used
    from scipy.spatial.transform import Rotation

GRAVITY = 9.80665  # m/s^2, standard gravity; world gravity vector is (0, 0, -GRAVITY)


class DriveConfig(StrictModel):
    """How one trial drives the route (ranges are sampled per trial from its seed)."""

    cruise_speed_mps: tuple[float, float] = (8.0, 12.0)  # cruise speed range
    lateral_accel_mps2: float = Field(2.0, gt=0.1)  # speed limit in curves: v^2 * kappa <= this
    accel_mps2: float = Field(1.2, gt=0.1)  # mean acceleration/deceleration of a speed change
    stop_probability: float = Field(0.35, ge=0.0, le=1.0)  # chance of stopping at an intersection
    stop_dwell_s: tuple[float, float] = (1.5, 4.0)
    lane_change_probability: float = Field(0.3, ge=0.0, le=1.0)  # per trial
    wander_m: float = Field(0.25, ge=0.0)  # std of the slow lateral wander within the lane
    start_still_s: float = Field(2.0, ge=0.0)  # standing still at the start (static IMU alignment)
    end_margin_m: float = Field(30.0, ge=0.0)  # stop this far before the route's end


@dataclass(frozen=True)
class TrajectorySample:
    """Ground truth at N times. position, velocity, acceleration: (N, 3) world ENU (m, m/s, m/s^2);
    rotation: scipy Rotation of T_world_body (N); angular_velocity: (N, 3) body-frame rad/s;
    u: (N,) centreline arc length (m)."""

    t_ns: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    rotation: Rotation
    angular_velocity: np.ndarray
    u: np.ndarray

    @property
    def yaw(self) -> np.ndarray:
        return self.rotation.as_euler("ZYX")[:, 0]


class Trajectory:
    """The exact kinematics of one trial. ``sample(t_ns)`` evaluates it at any times in
    [start_ns, end_ns]; times outside are clamped."""

    def __init__(self, route: Route, lateral_offset: np.ndarray, phases: np.ndarray,
                 start_ns: int = 0) -> None:
        """lateral_offset: (M,) metres left of the centreline at route.s; phases: (P, 5) rows
        (t0 s, t1 s, u0 m, v0 m/s, v1 m/s) of the speed profile in u."""
        self.route = route
        self.start_ns = int(start_ns)
        self.phases = phases
        self.end_ns = self.start_ns + int(round(phases[-1, 1] * 1e9))
        off_xy = route.xy + route.normal * lateral_offset[:, None]
        z = route.ground_height(off_xy[:, 0], off_xy[:, 1])
        pts = np.column_stack([off_xy, z])
        from scipy.interpolate import make_interp_spline

        self._spline = make_interp_spline(route.s, pts, k=5)
        self._d1 = self._spline.derivative(1)
        self._d2 = self._spline.derivative(2)
        self.lateral_offset = lateral_offset

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) / 1e9

    def _progress(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """u, du/dt, d2u/dt2 at times t (s since start): smoothstep speed transitions."""
        ph = self.phases
        k = np.clip(np.searchsorted(ph[:, 0], t, side="right") - 1, 0, len(ph) - 1)
        t0, t1, u0, v0, v1 = (ph[k, i] for i in range(5))
        T = np.maximum(t1 - t0, 1e-9)
        tau = np.clip((t - t0) / T, 0.0, 1.0)
        dv = v1 - v0
        S = tau**3 * (10 - 15 * tau + 6 * tau**2)
        intS = tau**4 * (2.5 - 3 * tau + tau**2)
        dS = 30 * tau**2 * (1 - tau) ** 2
        u = u0 + v0 * tau * T + dv * T * intS
        return u, v0 + dv * S, dv * dS / T

    def _rotation(self, u: np.ndarray) -> np.ndarray:
        """(N, 3, 3) R_world_body at arc lengths u: x along the 3-D tangent, z near the terrain normal."""
        p, d = self._spline(u), self._d1(u)
        gx, gy = self.route.ground_gradient(p[:, 0], p[:, 1])
        n = np.column_stack([-gx, -gy, np.ones_like(gx)])
        f = d / np.linalg.norm(d, axis=1, keepdims=True)
        left = np.cross(n, f)
        left /= np.linalg.norm(left, axis=1, keepdims=True)
        up = np.cross(f, left)
        return np.stack([f, left, up], axis=-1)

    def sample(self, t_ns: np.ndarray | int) -> TrajectorySample:
        t_ns = np.atleast_1d(np.asarray(t_ns, dtype=np.int64))
        t = np.clip((t_ns - self.start_ns) / 1e9, 0.0, self.phases[-1, 1])
        u, ud, udd = self._progress(t)
        p, d1, d2 = self._spline(u), self._d1(u), self._d2(u)
        vel = d1 * ud[:, None]
        acc = d2 * (ud**2)[:, None] + d1 * udd[:, None]
        R = self._rotation(u)
        h = 0.01  # m of arc length; 5-point stencil error ~ h^4
        dR = (-self._rotation(u + 2 * h) + 8 * self._rotation(u + h)
              - 8 * self._rotation(u - h) + self._rotation(u - 2 * h)) / (12 * h)
        W = np.einsum("nji,njk->nik", R, dR)  # R^T dR/du, skew
        omega_u = np.column_stack([W[:, 2, 1] - W[:, 1, 2], W[:, 0, 2] - W[:, 2, 0],
                                   W[:, 1, 0] - W[:, 0, 1]]) / 2
        from scipy.spatial.transform import Rotation

        return TrajectorySample(t_ns, p, vel, acc, Rotation.from_matrix(R),
                                omega_u * ud[:, None], u)

    def pose_matrix(self, t_ns: int) -> np.ndarray:
        """T_world_body (4, 4) at one time."""
        s = self.sample(t_ns)
        T = np.eye(4)
        T[:3, :3] = s.rotation.as_matrix()[0]
        T[:3, 3] = s.position[0]
        return T


def _speed_phases(route: Route, offset: np.ndarray, cfg: DriveConfig, rng: np.random.Generator
                  ) -> np.ndarray:
    """Plan the speed profile over u: cruise, curve slow-downs, stops. Returns (P, 5) phases."""
    cruise = float(rng.uniform(*cfg.cruise_speed_mps))
    u_end = route.length_m - cfg.end_margin_m
    # Curvature of the driving line (offset shrinks/enlarges radii), smoothed, gives curve limits.
    kappa = np.abs(route.curvature / np.maximum(1 - route.curvature * offset, 0.2))
    from scipy.ndimage import gaussian_filter1d

    kappa = gaussian_filter1d(kappa, 5.0)
    v_lim = np.minimum(cruise, np.sqrt(cfg.lateral_accel_mps2 / np.maximum(kappa, 1e-6)))
    events: list[tuple[float, float, float, float]] = []  # (u_begin, u_end, v, dwell)
    slow = v_lim < cruise - 0.3
    edges = np.flatnonzero(np.diff(slow.astype(int)))
    starts = list(route.s[edges[::2] + 1]) if slow.size and not slow[0] else list(route.s[edges[1::2] + 1])
    for u0 in starts:
        i0 = int(np.searchsorted(route.s, u0))
        i1 = i0 + int(np.argmax(~slow[i0:])) if (~slow[i0:]).any() else len(slow) - 1
        events.append((float(route.s[i0]), float(route.s[i1]), float(v_lim[i0:i1 + 1].min()), 0.0))
    for inter in route.intersections[1:-1]:
        if rng.random() < cfg.stop_probability:
            u_stop = inter.s - route.road_half_width_m - 4.0  # at the stop line
            events.append((u_stop, u_stop, 0.0, float(rng.uniform(*cfg.stop_dwell_s))))
    events = sorted(e for e in events if cfg.end_margin_m < e[0] < u_end - 20)

    phases: list[list[float]] = []
    t, u, v = 0.0, 0.0, 0.0

    def add(duration: float, v_to: float) -> None:
        nonlocal t, u, v
        if duration <= 0:
            return
        phases.append([t, t + duration, u, v, v_to])
        u += duration * (v + v_to) / 2
        t += duration
        v = v_to

    def change_time(v_a: float, v_b: float) -> float:
        return max(abs(v_a - v_b) / cfg.accel_mps2, 1.0)

    add(cfg.start_still_s, 0.0)
    add(change_time(0.0, cruise), cruise)
    for u_b, u_e, v_e, dwell in events:
        if u_b < u:
            continue
        T = change_time(v, v_e)
        d = T * (v + v_e) / 2
        if u_b - d > u:
            add((u_b - d - u) / max(v, 1e-3), v)
        add(T, v_e)
        if v_e > 0:
            add(max(u_e - u, 0.0) / v_e, v_e)
        else:
            add(dwell, 0.0)
        add(change_time(v, cruise), cruise)
    T = change_time(v, 0.0)
    d = T * v / 2
    if u_end - d > u:
        add((u_end - d - u) / v, v)
    add(T, 0.0)
    add(1.0, 0.0)
    return np.array(phases)


def _lateral_offset(route: Route, cfg: DriveConfig, rng: np.random.Generator) -> np.ndarray:
    """Metres left of the centreline along route.s: a right-hand lane, wander, lane changes."""
    lane_w = route.config.lane_width_m
    n = route.config.lanes_per_direction
    lane = int(rng.integers(n))
    centre = -(lane + 0.5) * lane_w  # right-hand traffic: lanes right of the centreline
    off = np.full(route.s.shape, centre)
    if n > 1 and rng.random() < cfg.lane_change_probability:
        other = -((1 - lane if n == 2 else (lane + 1) % n) + 0.5) * lane_w
        u_c = rng.uniform(0.3, 0.7) * route.length_m
        ramp = np.clip((route.s - u_c) / 60.0, 0.0, 1.0)
        off += (other - centre) * ramp**3 * (10 - 15 * ramp + 6 * ramp**2)
    if cfg.wander_m > 0:
        from scipy.ndimage import gaussian_filter1d

        w = gaussian_filter1d(rng.standard_normal(route.s.shape), 40.0, mode="wrap")
        off += cfg.wander_m * w / max(w.std(), 1e-9)
    return off


def drive(route: Route, cfg: DriveConfig, seed: int, start_ns: int = 0) -> Trajectory:
    """One trial's trajectory over the route: lane, wander, speeds and stops drawn from ``seed``."""
    rng = np.random.default_rng(seed)
    offset = _lateral_offset(route, cfg, rng)
    return Trajectory(route, offset, _speed_phases(route, offset, cfg, rng), start_ns)


def demo_trajectory(duration_s: float = 60.0, seed: int = 0) -> Trajectory:
    """A town drive of about ``duration_s`` seconds (for tests and benchmarks of the estimator).
    The route is laid long enough; the trajectory is cut nowhere, so sample within start..end."""
    route = build_route(RouteConfig(length_m=max(duration_s * 12.0, 300.0)), seed)
    return drive(route, DriveConfig(), seed + 1)
