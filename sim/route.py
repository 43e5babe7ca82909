"""The road network of the synthetic town and the route driven through it.

The town is a street grid with irregular block sizes; the route is a self-avoiding walk over the
grid's nodes (so it has long straights, right-angle turns and straight-through intersections),
with gentle S-bends on some blocks, filleted corners, and a smoothed centreline whose curvature is
continuous (the trajectory built on it is C2 or better). The ground is a smooth height field
``ground_height(x, y)`` so the road has grades and cross-slopes. Everything is in world ENU metres
and deterministic from a seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import Field

from da4ad.core.so3 import wrap_angle
from da4ad.io.config import StrictModel
from da4ad.io.errors import ConfigError


class RouteConfig(StrictModel):
    """Geometry of the town's streets and of the route (all metres)."""

    length_m: float = Field(2200.0, gt=50.0)  # minimum length of the driven route
    block_min_m: float = Field(70.0, gt=20.0)  # block edge length range
    block_max_m: float = Field(130.0, gt=20.0)
    max_straight_blocks: int = Field(4, ge=1)  # longest straight run before a turn is considered
    corner_radius_m: float = Field(18.0, gt=5.0)  # fillet radius of turns (centreline)
    bend_probability: float = Field(0.3, ge=0.0, le=1.0)  # chance a block carries an S-bend
    bend_amplitude_m: tuple[float, float] = (2.0, 5.0)  # lateral amplitude range of a bend
    smoothing_m: float = Field(4.0, gt=0.0)  # Gaussian smoothing of the centreline (curvature continuity)
    lanes_per_direction: int = Field(2, ge=1)
    lane_width_m: float = Field(3.5, gt=2.0)
    sidewalk_width_m: float = Field(3.0, ge=0.0)
    curb_height_m: float = Field(0.15, ge=0.0)
    hill_amplitude_m: float = Field(1.5, ge=0.0)  # terrain height amplitude
    hill_wavelength_m: float = Field(700.0, gt=50.0)


@dataclass(frozen=True)
class Intersection:
    """A grid node on the route. s: arc length along the centreline (m); xy: (2,) position;
    arms: headings (rad, ENU, 0 = east) of the cross streets leaving it that the route does not use;
    turn: -1 right, 0 straight, +1 left."""

    s: float
    xy: np.ndarray
    arms: tuple[float, ...]
    turn: int


@dataclass(frozen=True)
class Route:
    """The route's centreline sampled every ``spacing`` metres of arc length.

    s: (M,) arc length m; xy: (M, 2) world ENU m; heading: (M,) rad; curvature: (M,) 1/m (left
    positive); normal: (M, 2) unit left normal. The terrain is ``ground_height``.
    """

    config: RouteConfig
    seed: int
    s: np.ndarray
    xy: np.ndarray
    heading: np.ndarray
    curvature: np.ndarray
    normal: np.ndarray
    intersections: tuple[Intersection, ...]
    grid_x: np.ndarray  # (cols,) x of the grid's north-south streets
    grid_y: np.ndarray  # (rows,) y of the grid's east-west streets
    terrain_phase: tuple[float, float]

    @property
    def length_m(self) -> float:
        return float(self.s[-1])

    @property
    def road_half_width_m(self) -> float:
        return self.config.lanes_per_direction * self.config.lane_width_m

    def at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Centreline (xy (N,2), heading (N,), normal (N,2)) at arc lengths s (N,), linear interp."""
        s = np.clip(np.asarray(s, float), self.s[0], self.s[-1])
        x = np.interp(s, self.s, self.xy[:, 0])
        y = np.interp(s, self.s, self.xy[:, 1])
        h = np.interp(s, self.s, np.unwrap(self.heading))
        return np.stack([x, y], -1), h, np.stack([-np.sin(h), np.cos(h)], -1)

    def ground_height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Terrain height z (m) at world (x, y); smooth (C-infinity), a few metres of relief."""
        a, k = self.config.hill_amplitude_m, 2 * np.pi / self.config.hill_wavelength_m
        px, py = self.terrain_phase
        return a * np.sin(k * np.asarray(x) + px) * np.cos(0.8 * k * np.asarray(y) + py)

    def ground_gradient(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(dz/dx, dz/dy) of :meth:`ground_height`."""
        a, k = self.config.hill_amplitude_m, 2 * np.pi / self.config.hill_wavelength_m
        px, py = self.terrain_phase
        x, y = np.asarray(x), np.asarray(y)
        gx = a * k * np.cos(k * x + px) * np.cos(0.8 * k * y + py)
        gy = -a * 0.8 * k * np.sin(k * x + px) * np.sin(0.8 * k * y + py)
        return gx, gy


_DIRS = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]])  # E, N, W, S as grid steps


def _grid_walk(cfg: RouteConfig, rng: np.random.Generator, gx: np.ndarray, gy: np.ndarray
               ) -> list[tuple[int, int]]:
    """A self-avoiding walk on grid nodes (i, j) whose polyline is at least cfg.length_m long."""
    ci, cj = len(gx) // 2, len(gy) // 2
    for _attempt in range(200):
        nodes = [(ci, cj)]
        visited = {(ci, cj)}
        d = int(rng.integers(4))
        length = 0.0
        while length < cfg.length_m:
            run = int(rng.integers(1, cfg.max_straight_blocks + 1))
            options = [d, (d + 1) % 4, (d + 3) % 4]  # straight, left, right (never a U-turn)
            rng.shuffle(options)
            if len(nodes) > 1:
                options.sort(key=lambda o: o != d)  # prefer going straight after a turn half the time
                if rng.random() < 0.5:
                    options.reverse()
            moved = False
            for nd in options:
                i, j = nodes[-1]
                path = [(i + _DIRS[nd][0] * k, j + _DIRS[nd][1] * k) for k in range(1, run + 1)]
                if all(0 <= a < len(gx) and 0 <= b < len(gy) and (a, b) not in visited
                       and not _near_visited((a, b), visited, nodes[-1]) for a, b in path):
                    for p in path:
                        length += float(np.hypot(gx[p[0]] - gx[nodes[-1][0]], gy[p[1]] - gy[nodes[-1][1]]))
                        nodes.append(p)
                        visited.add(p)
                    d = nd
                    moved = True
                    break
            if not moved:
                break
        if length >= cfg.length_m:
            return nodes
    raise ConfigError(f"route: could not lay out a {cfg.length_m:.0f} m route on the grid; lower length_m")


def _near_visited(p: tuple[int, int], visited: set[tuple[int, int]], last: tuple[int, int]) -> bool:
    """True if p neighbours a visited node other than where we come from: keeps parallel route
    streets at least two blocks apart, so buildings fit between them."""
    for di, dj in _DIRS:
        q = (p[0] + di, p[1] + dj)
        if q != last and q in visited:
            return True
    return False


def build_route(cfg: RouteConfig, seed: int) -> Route:
    """Lay out the town grid and the route (deterministic in ``seed``)."""
    if cfg.block_max_m < cfg.block_min_m:
        raise ConfigError("route: block_max_m must be >= block_min_m")
    rng = np.random.default_rng(seed)
    n = int(2 * cfg.length_m / cfg.block_min_m) // 4 + 8
    gx = np.cumsum(rng.uniform(cfg.block_min_m, cfg.block_max_m, n))
    gy = np.cumsum(rng.uniform(cfg.block_min_m, cfg.block_max_m, n))
    gx -= gx[n // 2]
    gy -= gy[n // 2]
    nodes = _grid_walk(cfg, rng, gx, gy)
    pts = np.array([[gx[i], gy[j]] for i, j in nodes], float)

    # Dense polyline (0.5 m) with S-bends on some blocks and fillets at turns.
    step = 0.5
    dense: list[np.ndarray] = []
    node_index_s: list[int] = []
    for k in range(len(pts) - 1):
        a, b = pts[k], pts[k + 1]
        seg = b - a
        L = float(np.linalg.norm(seg))
        t = np.arange(0.0, L, step) / L
        lat = np.zeros_like(t)
        if rng.random() < cfg.bend_probability:
            amp = rng.uniform(*cfg.bend_amplitude_m) * rng.choice([-1.0, 1.0])
            lat = amp * np.sin(np.pi * t) ** 2 * np.sin(2 * np.pi * t)  # zero value and slope at ends
        nrm = np.array([-seg[1], seg[0]]) / L
        node_index_s.append(sum(len(x) for x in dense))
        dense.append(a[None] + t[:, None] * seg[None] + lat[:, None] * nrm[None])
    node_index_s.append(sum(len(x) for x in dense))
    dense.append(pts[-1][None])
    poly = np.concatenate(dense)
    poly = _fillet(poly, node_index_s, cfg.corner_radius_m, step)

    sigma = cfg.smoothing_m / step
    from scipy.ndimage import gaussian_filter1d  # here: RouteConfig loads without scipy (sim.config)

    poly = np.stack([gaussian_filter1d(poly[:, 0], sigma, mode="nearest"),
                     gaussian_filter1d(poly[:, 1], sigma, mode="nearest")], -1)
    # Resample by arc length at 1 m.
    seglen = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    s_poly = np.concatenate([[0.0], np.cumsum(seglen)])
    s = np.arange(0.0, s_poly[-1], 1.0)
    xy = np.stack([np.interp(s, s_poly, poly[:, 0]), np.interp(s, s_poly, poly[:, 1])], -1)
    d1 = np.gradient(xy, s, axis=0)
    d2 = np.gradient(d1, s, axis=0)
    heading = np.arctan2(d1[:, 1], d1[:, 0])
    curvature = (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / np.maximum(
        np.linalg.norm(d1, axis=1) ** 3, 1e-9)
    normal = np.stack([-np.sin(heading), np.cos(heading)], -1)

    intersections = []
    for k, (i, j) in enumerate(nodes):
        node = pts[k]
        near = int(np.argmin(np.linalg.norm(xy - node, axis=1)))
        used = set()
        if k > 0:
            used.add(tuple(np.sign(pts[k - 1] - node).astype(int)))
        if k < len(nodes) - 1:
            used.add(tuple(np.sign(pts[k + 1] - node).astype(int)))
        arms = tuple(float(np.arctan2(dj, di)) for di, dj in _DIRS if (di, dj) not in used)
        turn = 0
        if 0 < k < len(nodes) - 1:
            v0, v1 = node - pts[k - 1], pts[k + 1] - node
            turn = int(np.sign(v0[0] * v1[1] - v0[1] * v1[0]))
        intersections.append(Intersection(float(s[near]), node.copy(), arms, turn))
    p0, p1 = rng.uniform(0, 2 * np.pi, 2)
    phase = (float(p0), float(p1))
    return Route(cfg, seed, s, xy, heading, curvature, normal, tuple(intersections), gx, gy, phase)


def _fillet(poly: np.ndarray, node_idx: list[int], radius: float, step: float) -> np.ndarray:
    """Replace the corner at each turning node with a circular arc of ``radius`` (clipped to fit)."""
    out = [poly[: node_idx[1]]] if len(node_idx) > 2 else [poly]
    if len(node_idx) <= 2:
        return poly
    pieces = [poly[node_idx[k]: node_idx[k + 1]] for k in range(len(node_idx) - 1)]
    pieces.append(poly[node_idx[-1]:])
    result = [pieces[0]]
    for k in range(1, len(pieces) - 1):
        corner = pieces[k][0]
        prev_dir = corner - pieces[k - 1][0]
        next_dir = pieces[k][-1] - corner
        cross = prev_dir[0] * next_dir[1] - prev_dir[1] * next_dir[0]
        if abs(cross) < 1e-6 * np.linalg.norm(prev_dir) * np.linalg.norm(next_dir):
            result.append(pieces[k])
            continue
        r = min(float(radius), 0.45 * float(np.linalg.norm(prev_dir)), 0.45 * float(np.linalg.norm(next_dir)))
        u0 = prev_dir / np.linalg.norm(prev_dir)
        u1 = next_dir / np.linalg.norm(next_dir)
        # Cut r (90-degree turns: tangent length = r) from both sides and join with an arc.
        prev = result[-1]
        keep = np.linalg.norm(prev - corner, axis=1) >= r
        result[-1] = prev[keep] if keep.any() else prev[:1]
        sgn = np.sign(cross)
        centre = corner - u0 * r + sgn * np.array([-u0[1], u0[0]]) * r
        a0 = np.arctan2(*(corner - u0 * r - centre)[::-1])
        a1 = np.arctan2(*(corner + u1 * r - centre)[::-1])
        da = float(wrap_angle(a1 - a0))
        n_arc = max(int(abs(da) * r / step), 2)
        ang = a0 + da * np.arange(n_arc) / n_arc
        result.append(centre + r * np.stack([np.cos(ang), np.sin(ang)], -1))
        cur = pieces[k]
        keep = np.linalg.norm(cur - corner, axis=1) >= r
        result.append(cur[keep])
    result.append(pieces[-1])
    del out
    return np.concatenate([p for p in result if len(p)])
