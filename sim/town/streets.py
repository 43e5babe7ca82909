"""Street network and block outlines: streets as polylines, block outlines from the streets'
capsules, and the polygon helpers they need.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from da4ad.io.errors import InputError


@dataclass(frozen=True)
class Street:
    """One street between two grid nodes. centre: (P,2) polyline from node a to node b (route
    edges follow the route; others are straight); on_route: True for route edges."""

    a: tuple[int, int]
    b: tuple[int, int]
    centre: np.ndarray
    on_route: bool


def simplify_polygon(poly: np.ndarray, eps: float) -> np.ndarray:
    """Douglas-Peucker simplification of an open polyline (cv2 works in float32)."""
    if len(poly) < 3:
        return poly
    # Work in local coordinates so float32 keeps millimetres.
    o = poly[0]
    out = cv2.approxPolyDP((poly - o).astype(np.float32).reshape(-1, 1, 2), eps, False)
    return out.reshape(-1, 2).astype(np.float64) + o


def _ray_capsules(origin: np.ndarray, dirs: np.ndarray, seg_a: np.ndarray, seg_b: np.ndarray,
                  radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """First hit of rays o + t d (dirs (R,2) unit) with capsules of the segments (S,2)->(S,2).

    Returns t (R,) (inf if none), the hit segment (R,) and the hit kind (R,): +1/-1 the left/
    right offset line, 0 an end cap.
    """
    o = origin[None, None]
    d = dirs[:, None]
    u = seg_b - seg_a
    L = np.linalg.norm(u, axis=1)
    u = u / np.maximum(L, 1e-12)[:, None]
    n = np.stack([-u[:, 1], u[:, 0]], -1)
    best_t = np.full(len(dirs), np.inf)
    best_s = np.full(len(dirs), -1)
    best_k = np.zeros(len(dirs), int)
    det = d[..., 0] * (-u[None, :, 1]) - d[..., 1] * (-u[None, :, 0])  # det[d, -u]
    for side in (1, -1):
        q = seg_a + side * radius * n
        w = q[None] - o
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (w[..., 0] * (-u[None, :, 1]) - w[..., 1] * (-u[None, :, 0])) / det
            s = (d[..., 0] * w[..., 1] - d[..., 1] * w[..., 0]) / det
        ok = (np.abs(det) > 1e-12) & (s >= 0) & (s <= L[None]) & (t > 0)
        t = np.where(ok, t, np.inf)
        j = np.argmin(t, axis=1)
        tj = t[np.arange(len(dirs)), j]
        better = tj < best_t
        best_t[better], best_s[better], best_k[better] = tj[better], j[better], side
    for pts in (seg_a, seg_b):
        w = pts[None] - o
        b = (w * d).sum(-1)
        c = (w * w).sum(-1) - radius**2
        disc = b * b - c
        with np.errstate(invalid="ignore"):
            t = np.where(disc >= 0, b - np.sqrt(np.maximum(disc, 0)), np.inf)
        t = np.where(t > 0, t, np.inf)
        j = np.argmin(t, axis=1)
        tj = t[np.arange(len(dirs)), j]
        better = tj < best_t
        best_t[better], best_s[better], best_k[better] = tj[better], j[better], 0
    return best_t, best_s, best_k


def _line_intersection(p1: np.ndarray, d1: np.ndarray, p2: np.ndarray, d2: np.ndarray
                       ) -> np.ndarray | None:
    det = d1[0] * (-d2[1]) - d1[1] * (-d2[0])
    if abs(det) < 1e-9:
        return None
    w = p2 - p1
    t = (w[0] * (-d2[1]) - w[1] * (-d2[0])) / det
    return p1 + t * d1


def block_outline(centre: np.ndarray, seg_a: np.ndarray, seg_b: np.ndarray, radius: float,
                  rays: int) -> np.ndarray:
    """CCW outline (K,2) of the region around ``centre`` farther than ``radius`` from all
    segments: exact ray/capsule hits plus exact corners where two offset lines meet."""
    ang = np.arange(rays) * 2 * np.pi / rays
    dirs = np.stack([np.cos(ang), np.sin(ang)], -1)
    t, seg, kind = _ray_capsules(centre, dirs, seg_a, seg_b, radius)
    if not np.isfinite(t).all():
        raise InputError("town: a block outline is not closed by streets (grid cell without 4 sides)")
    pts = centre + dirs * t[:, None]
    u = seg_b - seg_a
    u = u / np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-12)
    nrm = np.stack([-u[:, 1], u[:, 0]], -1)
    out = []
    for k in range(rays):
        out.append(pts[k])
        k2 = (k + 1) % rays
        if kind[k] != 0 and kind[k2] != 0 and (seg[k] != seg[k2] or kind[k] != kind[k2]):
            x = _line_intersection(seg_a[seg[k]] + kind[k] * radius * nrm[seg[k]], u[seg[k]],
                                   seg_a[seg[k2]] + kind[k2] * radius * nrm[seg[k2]], u[seg[k2]])
            if x is None:
                continue
            a = np.arctan2(*(x - centre)[::-1]) % (2 * np.pi)
            a0, a1 = ang[k], ang[k] + 2 * np.pi / rays
            if a0 <= a <= a1 or a0 <= a + 2 * np.pi <= a1:
                # Keep it only if no other capsule covers it (it lies on the true outline).
                d = _point_segments_distance(x[None], seg_a, seg_b)[0]
                if d >= radius - 1e-6:
                    out.append(x)
    poly = np.array(out)
    simp = cv2.approxPolyDP((poly - centre).astype(np.float32).reshape(-1, 1, 2), 0.02, True)
    return simp.reshape(-1, 2).astype(np.float64) + centre


def _point_segments_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N,) distance from points p (N,2) to the nearest of segments a->b (S,2)."""
    ab = b - a
    L2 = np.maximum((ab * ab).sum(1), 1e-12)
    ap = p[:, None] - a[None]
    t = np.clip((ap * ab[None]).sum(-1) / L2[None], 0, 1)
    q = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(p[:, None] - q, axis=-1).min(1)


def subdivide_closed(poly: np.ndarray, max_len: float) -> np.ndarray:
    """Insert points so no edge of the closed polygon is longer than max_len."""
    out = []
    for k in range(len(poly)):
        a, b = poly[k], poly[(k + 1) % len(poly)]
        n = max(int(np.ceil(np.linalg.norm(b - a) / max_len)), 1)
        out.append(a + (b - a) * (np.arange(n) / n)[:, None])
    return np.concatenate(out)


def offset_closed(poly: np.ndarray, dist: float) -> np.ndarray:
    """Miter offset of a CCW closed polygon by ``dist`` inwards (to the left of its edges)."""
    e = np.roll(poly, -1, 0) - poly
    e /= np.maximum(np.linalg.norm(e, axis=1, keepdims=True), 1e-12)
    n = np.stack([-e[:, 1], e[:, 0]], -1)  # left normal of edge k (k -> k+1)
    n_prev = np.roll(n, 1, 0)
    m = n + n_prev
    m /= np.maximum(np.linalg.norm(m, axis=1, keepdims=True), 1e-12)
    cos_half = np.maximum((m * n).sum(1), 0.35)  # miter limit
    return poly + m * (dist / cos_half)[:, None]


def polygon_area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def points_in_polygon(pts: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """(N,) bool: even-odd test of points (N,2) in a closed polygon (K,2)."""
    x, y = pts[:, 0:1], pts[:, 1:2]
    x0, y0 = poly[None, :, 0], poly[None, :, 1]
    x1, y1 = np.roll(poly[:, 0], -1)[None], np.roll(poly[:, 1], -1)[None]
    cond = (y0 > y) != (y1 > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xi = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
    return (cond & (x < xi)).sum(1) % 2 == 1


def obb_overlap(a: np.ndarray, b: np.ndarray, margin: float = 0.0) -> bool:
    """Separating-axis test for two convex quads (4,2); ``margin`` keeps them that far apart.
    Plain floats: this runs thousands of times on 4-point polygons."""
    pa = [(float(x), float(y)) for x, y in a]
    pb = [(float(x), float(y)) for x, y in b]
    for poly in (pa, pb):
        for k in range(4):
            ex = poly[(k + 1) % 4][0] - poly[k][0]
            ey = poly[(k + 1) % 4][1] - poly[k][1]
            ln = (ex * ex + ey * ey) ** 0.5 or 1e-12
            ax, ay = -ey / ln, ex / ln
            da = [x * ax + y * ay for x, y in pa]
            db = [x * ax + y * ay for x, y in pb]
            if max(da) + margin < min(db) or max(db) + margin < min(da):
                return False
    return True
