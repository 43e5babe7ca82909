"""Per-trial dynamic scene: parked cars, moving cars and pedestrians (:meth:`Town.trial_scene
<da4ad.sim.town.build.Town.trial_scene>`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from da4ad.io.errors import InputError

from ..conditions import Condition
from ..route import Route
from ..trajectory import Trajectory
from .objects import CAR_KINDS, PERSON_KIND
from .records import CHANGED_MAP, CHANGED_NOW, Instance, ParkingSpot

if TYPE_CHECKING:
    from .build import Town


@dataclass
class _Mover:
    """Objects moving along the route at a lateral offset: u(t) = u0 + v t (reflected inside
    [lo, hi] for pedestrians), t in seconds since the scene's start."""

    kind: np.ndarray  # (N,) object kind names
    u0: np.ndarray
    v: np.ndarray  # m/s along +u (negative: against the route)
    lat: np.ndarray  # m left of the centreline
    lo: np.ndarray
    hi: np.ndarray
    bounce: bool
    color: np.ndarray  # (N,3)
    color2: np.ndarray  # (N,3)
    scale: np.ndarray  # (N,)
    uid0: int
    z_offset: float = 0.0  # m above the terrain (pedestrians walk on the raised sidewalk)


@dataclass(frozen=True)
class MapTrial:
    """The mapping trial, as a later trial with map changes needs it: its seed, condition and ego."""

    seed: int
    condition: Condition
    ego: Trajectory | None = None


class Scene:
    """The objects of one trial. Build with :meth:`Town.trial_scene`.

    In a changed town (``town.change``), ``parked`` holds this trial's parked cars (the map's where
    kept, its own draw where re-drawn, flagged CHANGED_NOW) and the changes' fences and new signs;
    ``map_parked`` the mapping trial's parked cars, flagged CHANGED_MAP where they are gone."""

    def __init__(self, town: Town, trial_seed: int, condition: Condition,
                 ego: Trajectory | None, map_trial: MapTrial | None = None) -> None:
        self.town = town
        self.condition = condition
        self.ego = ego
        self.start_ns = ego.start_ns if ego is not None else 0
        rng = np.random.default_rng([town.seed, trial_seed, 23])
        route = town.route
        h = route.road_half_width_m
        lw = route.config.lane_width_m
        self.horizon_s = ego.duration_s if ego is not None else route.length_m / 4.0
        self.lights_on = condition.night
        self.parked = self._parked(rng, condition, ego)
        self.map_parked: list[Instance] | None = None
        if town.change is not None:
            if map_trial is None:
                raise InputError("trial scene: a changed town needs the mapping trial (map_trial)")
            map_cars = self._parked(np.random.default_rng([town.seed, map_trial.seed, 23]), map_trial.condition,
                                    map_trial.ego)
            self.parked, self.map_parked = self._changed_parked(trial_seed, map_cars, ego)
        n_km = route.length_m / 1000.0
        # Oncoming traffic in the inner left lane (the outer left lane holds parked cars).
        n_on = rng.poisson(condition.traffic_density_per_km * (n_km + self.horizon_s * 10 / 1000))
        speeds = -rng.uniform(7.0, 12.0, n_on)
        span_hi = route.length_m + self.horizon_s * 12.0
        self.oncoming = _Mover(rng.choice(CAR_KINDS, n_on, p=[0.4, 0.3, 0.2, 0.1]),
                               rng.uniform(0, span_hi, n_on), speeds,
                               lw * 0.5 + rng.normal(0, 0.15, n_on), np.zeros(n_on),
                               np.full(n_on, route.length_m), False, _car_colors(rng, n_on),
                               np.zeros((n_on, 3)), np.ones(n_on), 100_000)
        # Pedestrians on both route sidewalks, pacing a stretch between two intersections.
        n_p = rng.poisson(condition.pedestrian_density_per_km * n_km)
        s_nodes = np.array([it.s for it in route.intersections])
        k = rng.integers(0, max(len(s_nodes) - 1, 1), n_p)
        lo = s_nodes[k] + h + 10
        hi = s_nodes[np.minimum(k + 1, len(s_nodes) - 1)] - h - 10
        ok = hi - lo > 10
        lo, hi = lo[ok], hi[ok]
        n_p = len(lo)
        side = rng.choice([-1.0, 1.0], n_p)
        sidewalk = route.config.sidewalk_width_m
        self.peds = _Mover(np.full(n_p, PERSON_KIND), rng.uniform(lo, hi),
                           rng.choice([-1.0, 1.0], n_p) * rng.uniform(1.0, 1.6, n_p),
                           side * (h + sidewalk * rng.uniform(0.55, 0.85, n_p)), lo, hi, True,
                           _cloth_colors(rng, n_p), _cloth_colors(rng, n_p) * 0.6,
                           rng.uniform(0.92, 1.08, n_p), 200_000, route.config.curb_height_m)
        self.leaders = self._leaders(rng, condition, ego)
        self.cross = self._cross_traffic(rng, condition, ego)
        self._parked_xy = np.array([p.T_world_object[:2, 3] for p in self.parked]).reshape(-1, 2)
        self._map_xy = np.array([p.T_world_object[:2, 3] for p in self.map_parked or []]).reshape(-1, 2)

    # -- parked cars -------------------------------------------------------------------------
    def _parked(self, rng: np.random.Generator, cond: Condition, ego: Trajectory | None
                ) -> list[Instance]:
        route = self.town.route
        out = []
        density = cond.parked_car_density * self.town.config.parked_car_share
        for k, spot in enumerate(self.town.parking):
            r = rng.random()
            kind = CAR_KINDS[int(rng.choice(4, p=[0.4, 0.3, 0.2, 0.1]))]
            color = _car_colors(rng, 1)[0]
            jitter = rng.normal(0, [0.08, 0.05])
            if r >= density:
                continue
            if not self._spot_free(spot, ego):
                continue
            yaw = spot.yaw + jitter[1]
            fx, fy = np.cos(spot.yaw), np.sin(spot.yaw)
            x = spot.x + jitter[0] * fx
            y = spot.y + jitter[0] * fy
            out.append(Instance(kind, _ground_pose(route, x, y, yaw), tuple(color), uid=k))
        return out

    def _spot_free(self, spot: ParkingSpot, ego: Trajectory | None) -> bool:
        """False on the ego's kerb (route_side < 0) where its lane leaves no room (always without an ego)."""
        if spot.route_side >= 0:
            return True
        if ego is None:
            return False
        route = self.town.route
        m = np.abs(route.s - spot.route_u) < 12.0
        return bool(m.any() and ego.lateral_offset[m].min() > -route.road_half_width_m + 3.3)

    def _changed_parked(self, trial_seed: int, map_cars: list[Instance], ego: Trajectory | None
                        ) -> tuple[list[Instance], list[Instance]]:
        """(this trial's parked cars and the changes' fixtures, the map's parked cars with their
        change bits): per spot the map's car stays unless the spot is re-drawn (this trial's own
        draw), closed by a fence, or where this ego leaves it no room."""
        change = self.town.change
        assert change is not None
        own = {c.uid: c for c in self.parked}
        mapped = {c.uid: c for c in map_cars}
        redraw = np.random.default_rng([self.town.seed, trial_seed, 29]).random(len(self.town.parking)) < \
            change.changes.moved_parked_cars
        now: list[Instance] = []
        was: list[Instance] = []
        for k, spot in enumerate(self.town.parking):
            m, o = mapped.get(k), own.get(k)
            if k in change.closed_spots:
                cur = None
            elif redraw[k]:
                cur = None if o is None else replace(o, changed=CHANGED_NOW)
            else:
                cur = m if (m is not None and self._spot_free(spot, ego)) else None
            if cur is not None:
                now.append(cur)
            if m is not None:
                was.append(m if cur is m else replace(m, changed=CHANGED_MAP))
        return now + list(change.added), was

    def map_points_changed(self, points: np.ndarray, tol_m: float = 0.05) -> np.ndarray:
        """(N,) bool: which world points (N, 3), e.g. the map's keypoints, lie on something the map
        saw that has changed or gone in this trial (a repainted facade, a removed sign, a parked car
        of the map not there now), within ``tol_m`` (m). A changed town's scene only."""
        from .changes import points_on_changed
        if self.map_parked is None:
            raise InputError("trial scene: map_points_changed needs a changed town (Town.changed)")
        return points_on_changed(points, self.town, self.map_parked, tol_m)

    # -- cars leading the ego ----------------------------------------------------------------
    def _leaders(self, rng: np.random.Generator, cond: Condition, ego: Trajectory | None
                 ) -> list[tuple[float, float, float, float, str, np.ndarray]]:
        """Episodes (t0, t1, gap_near, gap_far, kind, colour): a car ahead of the ego in its lane,
        gap(t) varying smoothly between gap_far and gap_near (m of route arc length)."""
        if ego is None or cond.traffic_density_per_km <= 0:
            return []
        T = ego.duration_s
        rate = cond.traffic_density_per_km / 60.0  # episodes per second of driving
        out = []
        t = rng.exponential(1 / max(rate, 1e-9))
        while t < T:
            dur = rng.uniform(15, 45)
            out.append((t, min(t + dur, T), rng.uniform(12, 25), rng.uniform(60, 110),
                        CAR_KINDS[int(rng.integers(4))], _car_colors(rng, 1)[0]))
            t += dur + rng.exponential(1 / max(rate, 1e-9))
        return out

    # -- cross traffic -----------------------------------------------------------------------
    def _cross_traffic(self, rng: np.random.Generator, cond: Condition, ego: Trajectory | None
                       ) -> list[tuple[np.ndarray, np.ndarray, float, float, str, np.ndarray]]:
        """Cars crossing straight-through intersections: (start xy, unit dir, t_cross s,
        speed, kind, colour); t_cross is when the car is at the node, chosen so the ego is
        farther than 30 m from the node meanwhile."""
        if ego is None or cond.traffic_density_per_km <= 0:
            return []
        route = self.town.route
        samp_t = np.arange(0, ego.duration_s, 0.5)
        u_ego = ego.sample(ego.start_ns + (samp_t * 1e9).astype(np.int64)).u
        out = []
        lw = route.config.lane_width_m
        for it in route.intersections[1:-1]:
            if it.turn != 0 or len(it.arms) < 2:
                continue
            n = rng.poisson(cond.traffic_density_per_km * ego.duration_s / 300.0)
            for _ in range(n):
                ang = it.arms[int(rng.integers(len(it.arms)))]
                d = -np.array([np.cos(ang), np.sin(ang)])  # driving from that arm through the node
                v = rng.uniform(7, 11)
                for _try in range(10):
                    tc = rng.uniform(0, ego.duration_s)
                    near = np.abs(samp_t - tc) < 40.0 / v + 1.0
                    if near.any() and np.abs(u_ego[near] - it.s).min() > 30.0:
                        right = np.array([d[1], -d[0]])
                        start = it.xy + right * lw * 0.5
                        out.append((start, d, float(tc), float(v), CAR_KINDS[int(rng.integers(4))],
                                    _car_colors(rng, 1)[0]))
                        break
        return out

    # -- evaluation --------------------------------------------------------------------------
    def instances_at(self, t_ns: int, near_xy: np.ndarray | None = None,
                     radius_m: float | None = None, map_world: bool = False) -> list[Instance]:
        """All objects at time t_ns; with near_xy (2,) and radius_m only those within radius_m
        of near_xy (much faster: pass the camera position and the render radius). ``map_world``
        (a changed town only): the map's parked cars instead of this trial's and no fixtures of
        the changes, the same moving objects: what this trial would see had nothing changed."""
        t = (int(t_ns) - self.start_ns) / 1e9
        c = None if near_xy is None or radius_m is None else np.asarray(near_xy, float)[:2]
        if map_world and self.map_parked is None:
            raise InputError("trial scene: map_world needs a changed town (Town.changed)")
        parked, xy = (self.map_parked or [], self._map_xy) if map_world else (self.parked, self._parked_xy)
        if c is None or radius_m is None:  # c is None whenever radius_m is
            out = list(parked)
        else:
            d = np.hypot(xy[:, 0] - c[0], xy[:, 1] - c[1]) if len(parked) else np.zeros(0)
            out = [parked[k] for k in np.flatnonzero(d < radius_m)]
        out += self._movers_at(self.oncoming, t, c, radius_m)
        out += self._movers_at(self.peds, t, c, radius_m)
        out += self._leaders_at(t)
        out += self._cross_at(t)
        if c is not None:
            out = [o for o in out if np.hypot(*(o.T_world_object[:2, 3] - c)) < radius_m]
        return out

    def _movers_at(self, m: _Mover, t: float, near: np.ndarray | None = None,
                   radius: float | None = None) -> list[Instance]:
        route = self.town.route
        u = m.u0 + m.v * t
        if m.bounce:  # pace back and forth inside [lo, hi]
            span = m.hi - m.lo
            ph = np.mod(u - m.lo, 2 * span)
            forward = ph < span
            u = m.lo + np.where(forward, ph, 2 * span - ph)
            direction = np.where(forward, np.sign(m.v), -np.sign(m.v))
        else:
            direction = np.sign(m.v)
        ok = (u > 1.0) & (u < route.length_m - 1.0)
        if not ok.any():
            return []
        idx = np.flatnonzero(ok)
        xy, head, nrm = route.at(u[idx])
        p = xy + nrm * m.lat[idx, None]
        if near is not None and radius is not None:
            sel = np.hypot(p[:, 0] - near[0], p[:, 1] - near[1]) < radius
            idx, p, head = idx[sel], p[sel], head[sel]
        yaw = head + np.where(direction[idx] < 0, np.pi, 0.0)
        Ts = ground_poses(route, p[:, 0], p[:, 1], yaw, m.scale[idx])
        Ts[:, 2, 3] += m.z_offset
        out = []
        for n, k in enumerate(idx):
            T = Ts[n]
            phase = float(u[k] / 0.75 * np.pi) if m.bounce else 0.0  # one stride = 1.5 m
            out.append(Instance(str(m.kind[k]), T, tuple(m.color[k]), tuple(m.color2[k]), phase,
                                self.lights_on and not m.bounce, m.uid0 + int(k)))
        return out

    def _leaders_at(self, t: float) -> list[Instance]:
        active = [(n, ep) for n, ep in enumerate(self.leaders) if ep[0] <= t <= ep[1]]
        if not active or self.ego is None:  # leaders exist only with an ego
            return []
        route = self.town.route
        u_e = float(self.ego.sample(self.start_ns + int(round(t * 1e9))).u[0])  # once per call
        out = []
        for n, (t0, t1, g_near, g_far, kind, color) in active:
            w = np.sin(np.pi * (t - t0) / max(t1 - t0, 1e-9)) ** 2  # far -> near -> far
            u = u_e + g_far + (g_near - g_far) * w
            if u > route.length_m - 2:
                continue
            xy, head, nrm = route.at(np.array([u]))
            p = xy[0] + nrm[0] * float(np.interp(u, route.s, self.ego.lateral_offset))
            T = _ground_pose(route, p[0], p[1], float(head[0]))
            out.append(Instance(kind, T, tuple(color), lights=self.lights_on, uid=300_000 + n))
        return out

    def _cross_at(self, t: float) -> list[Instance]:
        if not self.cross:
            return []
        if not hasattr(self, "_cross_arr"):
            self._cross_arr = (np.array([c[0] for c in self.cross]), np.array([c[1] for c in self.cross]),
                               np.array([c[2] for c in self.cross]), np.array([c[3] for c in self.cross]))
        start, d, tc, v = self._cross_arr
        dist = (t - tc) * v
        idx = np.flatnonzero(np.abs(dist) <= 120.0)
        if not len(idx):
            return []
        p = start[idx] + d[idx] * dist[idx, None]
        Ts = ground_poses(self.town.route, p[:, 0], p[:, 1], np.arctan2(d[idx, 1], d[idx, 0]))
        return [Instance(self.cross[k][4], Ts[n], tuple(self.cross[k][5]), lights=self.lights_on,
                         uid=400_000 + int(k)) for n, k in enumerate(idx)]


def ground_poses(route: Route, x: np.ndarray | float, y: np.ndarray | float, yaw: np.ndarray | float,
                 scale: np.ndarray | float = 1.0) -> np.ndarray:
    """(N,4,4) object poses standing on the terrain at (x, y) heading yaw, tilted with it."""
    x, y, yaw = (np.atleast_1d(np.asarray(v, float)) for v in (x, y, yaw))
    gx, gy = route.ground_gradient(x, y)
    up = np.stack([-gx, -gy, np.ones_like(gx)], -1)
    up /= np.linalg.norm(up, axis=1, keepdims=True)
    f = np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)], -1)
    f -= up * (f * up).sum(1, keepdims=True)
    f /= np.linalg.norm(f, axis=1, keepdims=True)
    left = np.cross(up, f)
    T = np.zeros((len(x), 4, 4))
    T[:, :3, :3] = np.stack([f, left, up], -1) * np.reshape(np.asarray(scale, float), (-1, 1, 1))
    T[:, :3, 3] = np.stack([x, y, route.ground_height(x, y)], -1)
    T[:, 3, 3] = 1.0
    return T


def _ground_pose(route: Route, x: float, y: float, yaw: float, scale: float = 1.0) -> np.ndarray:
    """One pose of :func:`ground_poses` (4,4)."""
    return ground_poses(route, x, y, yaw, scale)[0]


def _car_colors(rng: np.random.Generator, n: int) -> np.ndarray:
    """Linear-RGB paint colours with a realistic mix (many greys/whites/blacks)."""
    palette = np.array([[0.9, 0.9, 0.9], [0.05, 0.05, 0.06], [0.45, 0.46, 0.48], [0.7, 0.7, 0.72],
                        [0.6, 0.05, 0.04], [0.05, 0.12, 0.45], [0.1, 0.25, 0.12], [0.8, 0.6, 0.1],
                        [0.35, 0.2, 0.1], [0.2, 0.35, 0.6]])
    p = np.array([0.2, 0.18, 0.15, 0.12, 0.08, 0.08, 0.05, 0.04, 0.05, 0.05])
    k = rng.choice(len(palette), n, p=p / p.sum())
    return np.clip(palette[k] * rng.uniform(0.9, 1.1, (n, 1)), 0, 1)


def _cloth_colors(rng: np.random.Generator, n: int) -> np.ndarray:
    return np.clip(rng.uniform(0.05, 0.8, (n, 3)) * rng.uniform(0.5, 1.0, (n, 1)), 0, 1)
