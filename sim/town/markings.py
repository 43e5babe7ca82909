"""Lane markings and intersection furniture."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ..route import Route
from ..textures import LAYER, TILE_M
from .batching import Collector
from .config import TownConfig
from .mesh import AUX_INTERSECTION, box_chunk, Material, prism_chunk, quad_chunk, tri_chunk, yaw_pose
from .streets import simplify_polygon, Street


def _street_frame(st: Street, step: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Arc length (P,), points (P,2), unit left normals (P,2) along a street's centreline,
    resampled every ``step`` m."""
    c = st.centre
    seg = np.linalg.norm(np.diff(c, axis=0), axis=1)
    s = np.concatenate([[0], np.cumsum(seg)])
    L = s[-1]
    ss = np.linspace(0, L, max(int(np.ceil(L / step)), 1) + 1)
    p = np.stack([np.interp(ss, s, c[:, 0]), np.interp(ss, s, c[:, 1])], -1)
    d = np.gradient(p, axis=0)
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    return ss, p, np.stack([-d[:, 1], d[:, 0]], -1)


def _clear_m(node_kind: dict, nd: tuple[int, int], on_route: bool, h: float, r: float) -> float:
    """Distance from a node at which lane markings start (past crosswalk and stop line)."""
    if on_route and node_kind[nd][0] == "turn":
        return max(h + 9.0, r + 3.0)
    return h + 9.0


def _strip(route: Route, col: Collector, p: np.ndarray, n: np.ndarray, lat: float,
           width: float, tint: tuple, seg_mask: np.ndarray | None = None,
           lift: float = 0.012) -> None:
    """A painted strip along points p (P,2) with left normals n at lateral offset lat (m);
    seg_mask (P-1,) keeps only some segments (dashes)."""
    if len(p) < 2:
        return
    l = p + n * (lat + width / 2)
    r = p + n * (lat - width / 2)
    zl = route.ground_height(l[:, 0], l[:, 1]) + lift
    zr = route.ground_height(r[:, 0], r[:, 1]) + lift
    P = np.stack([np.c_[r[:-1], zr[:-1]], np.c_[r[1:], zr[1:]], np.c_[l[1:], zl[1:]],
                  np.c_[l[:-1], zl[:-1]]], 1)
    along = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    tu, tv = TILE_M["paint"]
    m = len(p) - 1
    UV = np.stack([np.stack([along[:-1] / tu, np.zeros(m)], -1),
                   np.stack([along[1:] / tu, np.zeros(m)], -1),
                   np.stack([along[1:] / tu, np.full(m, width / tv)], -1),
                   np.stack([along[:-1] / tu, np.full(m, width / tv)], -1)], 1)
    if seg_mask is not None:
        P, UV = P[seg_mask], UV[seg_mask]
    if len(P):
        col.quad(P, UV, LAYER["paint"], Material.PAINT, tint, lat, detail=True)


def _local_poly(route: Route, col: Collector, origin: np.ndarray, fwd: np.ndarray,
                pts: np.ndarray, tint: tuple, lat: float, lift: float = 0.013) -> None:
    """A flat painted polygon given as triangles in local (along, left) coords (M,3,2)."""
    left = np.array([-fwd[1], fwd[0]])
    xy = origin + pts[..., :1] * fwd + pts[..., 1:2] * left
    z = route.ground_height(xy[..., 0], xy[..., 1]) + lift
    col.add(tri_chunk(np.concatenate([xy, z[..., None]], -1), xy / TILE_M["paint"][0],
                      LAYER["paint"], Material.PAINT, tint, lat), detail=True)


_ARROWS = {
    "straight": np.array([[[0, -0.08], [2.2, -0.08], [2.2, 0.08]], [[0, -0.08], [2.2, 0.08], [0, 0.08]],
                          [[2.2, -0.35], [3.2, 0.0], [2.2, 0.35]]]),
    "left": np.array([[[0, -0.08], [1.6, -0.08], [1.6, 0.08]], [[0, -0.08], [1.6, 0.08], [0, 0.08]],
                      [[1.45, -0.08], [1.75, -0.08], [1.75, 0.7]], [[1.45, -0.08], [1.75, 0.7], [1.45, 0.7]],
                      [[1.25, 0.7], [1.95, 0.7], [1.6, 1.3]]]),
    "right": np.array([[[0, -0.08], [1.6, -0.08], [1.6, 0.08]], [[0, -0.08], [1.6, 0.08], [0, 0.08]],
                       [[1.45, -0.7], [1.75, -0.7], [1.75, 0.08]], [[1.45, -0.7], [1.75, 0.08], [1.45, 0.08]],
                       [[1.95, -0.7], [1.25, -0.7], [1.6, -1.3]]]),
}


def _fix_winding(tris: np.ndarray) -> np.ndarray:
    """Make local 2-D triangles (M,3,2) counter-clockwise."""
    a, b, c = tris[:, 0], tris[:, 1], tris[:, 2]
    cross = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    out = tris.copy()
    flip = cross < 0
    out[flip] = tris[flip][:, [0, 2, 1]]
    return out


def lane_markings(route: Route, col: Collector, streets: list[Street], node_kind: dict, h: float,
                  rng: np.random.Generator) -> None:
    """Centre lines, lane dividers, edge lines, crosswalks, stop lines and arrows."""
    lanes = route.config.lanes_per_direction
    lw = route.config.lane_width_m
    r = route.config.corner_radius_m
    white = (1.0, 1.0, 1.0)
    yellow = (1.0, 0.78, 0.2)
    for st in streets:
        s, p, n = _street_frame(st)
        L = s[-1]
        ca = _clear_m(node_kind, st.a, st.on_route, h, r)
        cb = _clear_m(node_kind, st.b, st.on_route, h, r)
        if L < ca + cb + 5:
            continue
        # Solid lines: vertices where the centreline bends (Douglas-Peucker, 1 cm) and at least
        # every 6 m (a 6 m chord of the smooth terrain stays within 0.5 mm of it).
        keep = s[(s >= ca) & (s <= L - cb)] if st.on_route else np.array([ca, L - cb])
        if st.on_route and len(keep) > 2:
            pts = np.stack([np.interp(keep, s, p[:, 0]), np.interp(keep, s, p[:, 1])], -1)
            simp = simplify_polygon(pts, 0.01)
            _, idx = cKDTree(pts).query(simp)
            keep = keep[np.unique(idx)]
        ss = np.unique(np.r_[keep, np.arange(ca, L - cb, 6.0), L - cb])
        ss = ss[(ss >= ca) & (ss <= L - cb)]
        pm = np.stack([np.interp(ss, s, p[:, 0]), np.interp(ss, s, p[:, 1])], -1)
        nm = np.stack([np.interp(ss, s, n[:, 0]), np.interp(ss, s, n[:, 1])], -1)
        _strip(route, col, pm, nm, 0.1, 0.12, yellow)
        _strip(route, col, pm, nm, -0.1, 0.12, yellow)
        # Dashes: 3 m painted, 6 m gap; one quad per dash from exact end points.
        d0 = np.arange(ca, L - cb - 3.0, 9.0)
        de = np.stack([d0, d0 + 3.0], -1).ravel()
        pd = np.stack([np.interp(de, s, p[:, 0]), np.interp(de, s, p[:, 1])], -1)
        nd_ = np.stack([np.interp(de, s, n[:, 0]), np.interp(de, s, n[:, 1])], -1)
        dash = np.arange(len(de) - 1) % 2 == 0
        for sign in (1, -1):
            _strip(route, col, pm, nm, sign * (h - 0.35), 0.15, white)
            for k in range(1, lanes):
                _strip(route, col, pd, nd_, sign * k * lw, 0.12, white, dash)
        # Street ends: crosswalk, stop line, lane arrows (for traffic approaching the node).
        for end, clear in ((0, ca), (1, cb)):
            def at(d: float, end: int = end) -> int:
                return int(np.clip(np.searchsorted(s, d if end == 0 else L - d), 0, len(s) - 1))
            k0 = at(clear - 6.5)
            nn = n[k0]
            # Direction of the traffic approaching this end's node.
            fwd = np.array([nn[1], -nn[0]]) * (-1.0 if end == 0 else 1.0)
            stripes = [np.array([[[-1.5, lat], [1.5, lat], [1.5, lat + 0.5]],
                                 [[-1.5, lat], [1.5, lat + 0.5], [-1.5, lat + 0.5]]])
                       for lat in np.arange(-h + 0.6, h - 0.4, 1.0)]
            _local_poly(route, col, p[k0], fwd, _fix_winding(np.concatenate(stripes)), white,
                        AUX_INTERSECTION)
            q = np.array([[[-0.2, -h + 0.4], [0.2, -h + 0.4], [0.2, -0.25]],
                          [[-0.2, -h + 0.4], [0.2, -0.25], [-0.2, -0.25]]])
            _local_poly(route, col, p[at(clear - 4.0)], fwd, _fix_winding(q), white,
                        AUX_INTERSECTION)
            if rng.random() < 0.7:
                c2 = p[at(clear + 2.0)]
                for lane in range(lanes):
                    lat = -(lane + 0.5) * lw
                    kind = "straight"
                    if lane == 0 and rng.random() < 0.4:
                        kind = "left"
                    elif lane == lanes - 1 and lanes > 1 and rng.random() < 0.4:
                        kind = "right"
                    shape = _ARROWS[kind].copy()
                    shape[..., 0] -= 3.2  # the arrow head ends at the anchor (towards the node)
                    shape[..., 1] += lat
                    _local_poly(route, col, c2, fwd, _fix_winding(shape), white, lat)


ROADSIDE_SIGNS = (2, 3, 4, 5, 6, 7, 8)  # atlas cells of speed limit, warning and parking signs


def intersection_furniture(route: Route, cfg: TownConfig, col: Collector,
                           streets: list[Street], nodes_xy: dict, h: float,
                           rng: np.random.Generator, templates: dict[str, np.ndarray]) -> None:
    """Traffic lights at some intersections, stop/yield signs at the others, street-name plates.
    Signs stand on the sidewalk on the approaching traffic's right, facing it."""
    sw = route.config.sidewalk_width_m
    ch = route.config.curb_height_m
    if "traffic_light" not in templates:
        templates["traffic_light"] = _traffic_light(h)
    arms_of: dict[tuple[int, int], list[np.ndarray]] = {nd: [] for nd in nodes_xy}
    for st in streets:
        for nd in (st.a, st.b):
            c = st.centre if st.a == nd else st.centre[::-1]
            dist = np.linalg.norm(c - nodes_xy[nd], axis=1)
            k = int(np.argmax(dist > h + 6)) if (dist > h + 6).any() else len(c) - 1
            v = c[k] - nodes_xy[nd]
            arms_of[nd].append(v / np.linalg.norm(v))
    for nd in sorted(nodes_xy):
        xy, arms = nodes_xy[nd], arms_of[nd]
        if len(arms) < 3:
            continue
        signal = rng.random() < cfg.traffic_light_probability
        for v in arms:
            fwd = -v  # traffic approaching the node along this arm drives along -v
            right = np.array([fwd[1], -fwd[0]])  # its right-hand side
            yaw = float(np.arctan2(fwd[1], fwd[0]))  # local +x = fwd: plates face the traffic
            p = xy + v * (h + 3.5) + right * (h + 0.5)
            T = yaw_pose(p[0], p[1], float(route.ground_height(p[0], p[1])) + ch, yaw)
            if signal:
                col.place("traffic_light", T)
            else:
                col.place(f"sign_{0 if rng.random() < 0.6 else 1}", T, obj=col.new_object("sign"))
            if rng.random() < 0.5:  # street-name plate on the corner, facing across the arm
                q = xy + v * (h + 1.0) - right * (h + sw * 0.5)
                T = yaw_pose(q[0], q[1], float(route.ground_height(q[0], q[1])) + ch, yaw + np.pi / 2)
                col.place(f"sign_{10 + int(rng.integers(6))}", T, obj=col.new_object("sign"))
            if rng.random() < cfg.sign_probability:  # a speed limit / warning / parking sign further along
                q = xy + v * (h + rng.uniform(20, 35)) + right * (h + 0.5)
                T = yaw_pose(q[0], q[1], float(route.ground_height(q[0], q[1])) + ch, yaw)
                col.place(f"sign_{int(rng.choice(list(ROADSIDE_SIGNS)))}", T, obj=col.new_object("sign"))


def _traffic_light(h: float) -> np.ndarray:
    """A mast with a signal head facing -x (the approaching traffic) at the pole and one on an
    arm over the road. The lamps are SIGNAL material; aux encodes the lamp (0 red, 1 amber,
    2 green) and tint its colour."""
    pole = prism_chunk(0.11, 0.08, -0.05, 5.8, 6, LAYER["metal"], Material.METAL, (0.3, 0.32, 0.3))
    arm = box_chunk(np.array([-0.06, 0.0, 5.55]), np.array([0.06, h * 0.6, 5.7]), LAYER["metal"],
                    Material.METAL, (0.3, 0.32, 0.3))
    parts = [pole, arm]
    for y, z in ((0.0, 2.6), (h * 0.5, 4.6)):
        parts.append(box_chunk(np.array([0.0, y - 0.18, z]), np.array([0.3, y + 0.18, z + 1.0]),
                               LAYER["metal"], Material.METAL, (0.08, 0.08, 0.08), faces="xXyYZ"))
        for k, c in enumerate([(1.0, 0.08, 0.05), (1.0, 0.6, 0.05), (0.1, 1.0, 0.35)]):
            zc = z + 0.8 - k * 0.3
            P = np.array([[[-0.01, y + 0.11, zc - 0.11], [-0.01, y - 0.11, zc - 0.11],
                           [-0.01, y - 0.11, zc + 0.11], [-0.01, y + 0.11, zc + 0.11]]])
            parts.append(quad_chunk(P, np.zeros((1, 4, 2)), LAYER["metal"], Material.SIGNAL,
                                    c, float(k)))
    return np.concatenate(parts)
