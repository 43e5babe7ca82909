"""The procedural town around a :class:`~da4ad.sim.route.Route`: static geometry, textures,
street lights, parking spots, and per-trial dynamic scenes (parked cars, traffic, pedestrians).

Layout (all world ENU metres, deterministic in the seed):

* Streets: every edge of the route's street grid near the route. Route edges follow the
  route's own (bent, filleted) centreline; other edges are straight. Each street is
  ``2 * lanes * lane_width`` wide (half width ``h``).
* Road surface: the terrain height field ``route.ground_height`` tessellated on a regular grid
  (``road_grid_m``), kept where a street is near; asphalt, with lane markings as decals.
* Blocks: each grid cell is a slab raised by the curb height whose outline is the set of points
  at distance ``h`` from every street centreline (rays from the cell centre are intersected
  exactly with the streets' capsules, corners are inserted where two offset lines meet). The
  slab carries a curb stone ring, the sidewalk, and a courtyard.
* Buildings line the sidewalks (varied width, depth, setback, storeys, facade style) with shop
  fronts, signs, awnings, cornices; street lights, trees, signs, traffic lights, benches, bins
  and hedges stand on the sidewalks.
* Trials: :meth:`Town.trial_scene` draws parked cars, moving cars and pedestrians from a trial
  seed and a :class:`~da4ad.sim.conditions.Condition`.

Geometry is stored as non-indexed triangles, one row per vertex with the :data:`VERTEX_FORMAT`
columns, sorted into square tiles so the renderer can cull by distance and view.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

import cv2
import numpy as np
from matplotlib.path import Path as MplPath
from pydantic import Field
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from da4ad.io.config import StrictModel
from da4ad.io.errors import InputError

from .conditions import Condition
from .route import Route
from .textures import CAR_REGIONS, LAYER, TILE_M, TextureSet, build_textures
from .trajectory import Trajectory

# One vertex: position (3), normal (3), uv (2), texture layer, material, tint rgb (3), aux.
VERTEX_FORMAT = "3f 3f 2f 1f 1f 3f 1f"
VERTEX_FLOATS = 14
AUX_INTERSECTION = 99.0  # road aux value inside intersections (no lane-relative effects)


class Material(IntEnum):
    """Shading classes. The renderer and the LiDAR look up per-material properties."""

    ROAD = 0
    PAINT = 1
    SIDEWALK = 2
    CURB = 3
    GRASS = 4
    FACADE = 5
    WALL = 6
    ROOF = 7
    BARK = 8
    FOLIAGE = 9
    HEDGE = 10
    METAL = 11
    SIGN = 12
    LAMP = 13
    CAR = 14
    PERSON = 15
    SIGNAL = 16
    AWNING = 17
    SHOP_SIGN = 18
    BRANCH = 19  # tree branches: drawn only when crowns are sparse (hidden inside full crowns)
    FOLIAGE_FAR = 20  # low-polygon crowns drawn instead of FOLIAGE far from the camera


# Per material: (snow affinity 0..1 on upward faces, wet affinity 0..1, LiDAR reflectivity 0..1).
MATERIAL_PROPS: dict[Material, tuple[float, float, float]] = {
    Material.ROAD: (0.55, 1.0, 0.10),
    Material.PAINT: (0.55, 1.0, 0.80),
    Material.SIDEWALK: (0.9, 0.7, 0.30),
    Material.CURB: (0.9, 0.6, 0.35),
    Material.GRASS: (1.0, 0.2, 0.35),
    Material.FACADE: (0.0, 0.15, 0.30),
    Material.WALL: (0.0, 0.15, 0.30),
    Material.ROOF: (1.0, 0.4, 0.20),
    Material.BARK: (0.6, 0.3, 0.30),
    Material.FOLIAGE: (0.7, 0.2, 0.40),
    Material.HEDGE: (0.8, 0.2, 0.40),
    Material.METAL: (0.4, 0.5, 0.45),
    Material.SIGN: (0.2, 0.3, 1.00),
    Material.LAMP: (0.3, 0.3, 0.50),
    Material.CAR: (0.8, 0.8, 0.35),
    Material.PERSON: (0.0, 0.0, 0.25),
    Material.SIGNAL: (0.2, 0.3, 0.50),
    Material.AWNING: (0.9, 0.3, 0.30),
    Material.SHOP_SIGN: (0.1, 0.2, 0.55),
    Material.BRANCH: (0.6, 0.3, 0.30),
    Material.FOLIAGE_FAR: (0.7, 0.2, 0.40),
}

# Draw groups of the static mesh (per tile): main geometry, small details (drawn only near the
# camera), foliage crowns, bare branches (only when crowns are sparse).
GROUP_MAIN, GROUP_DETAIL, GROUP_FOLIAGE, GROUP_BRANCH, GROUP_FOLIAGE_FAR = 0, 1, 2, 3, 4
N_GROUPS = 5
# Shading classes (each drawn with its own lean shader): ground, buildings, everything else
# static, and the dynamic objects (instanced).
CLASS_GROUND, CLASS_BUILDING, CLASS_OTHER, CLASS_OBJECT = 0, 1, 2, 3
N_CLASSES = 4


def material_class(mat: np.ndarray) -> np.ndarray:
    """CLASS_* of material ids (any shape)."""
    mat = np.asarray(mat)
    out = np.full(mat.shape, CLASS_OTHER)
    out[np.isin(mat, [Material.ROAD, Material.PAINT, Material.SIDEWALK, Material.CURB,
                      Material.GRASS])] = CLASS_GROUND
    out[np.isin(mat, [Material.FACADE, Material.WALL, Material.ROOF, Material.AWNING,
                      Material.SHOP_SIGN])] = CLASS_BUILDING
    out[np.isin(mat, [Material.CAR, Material.PERSON])] = CLASS_OBJECT
    return out


# Templates that are street-level detail (small at a distance).
DETAIL_TEMPLATES = ("street_light", "bench", "bin", "bollards", "hydrant", "post_box",
                    "bus_stop", "traffic_light", "sign_")


class TownConfig(StrictModel):
    """How the town is furnished (metres unless noted)."""

    radius_m: float = Field(170.0, gt=20.0)  # grid cells whose centre is this close to the route are built
    tile_m: float = Field(16.0, gt=4.0)  # culling tile edge
    texture_size: int = Field(512, ge=64, le=2048)  # texels per layer edge (power of two)
    road_grid_m: float = Field(8.0, gt=0.5)  # road surface tessellation
    skirt_grid_m: float = Field(25.0, gt=1.0)  # tessellation of the ground outside the blocks
    skirt_margin_m: float = Field(250.0, ge=0.0)  # how far the open ground reaches past the town
    contour_rays: int = Field(720, ge=90)  # rays per block outline before simplification
    curb_stone_m: float = Field(0.25, gt=0.0)  # width of the curb stone ring
    storeys: tuple[int, int] = (2, 6)  # upper storeys range (above the ground floor)
    ground_floor_m: float = Field(4.0, gt=2.0)  # ground-floor height
    storey_m: float = Field(3.2, gt=2.0)  # upper-storey height
    building_width_m: tuple[float, float] = (9.0, 24.0)
    building_depth_m: tuple[float, float] = (10.0, 18.0)
    setback_m: tuple[float, float] = (0.0, 3.5)  # facade distance behind the sidewalk
    gap_probability: float = Field(0.25, ge=0.0, le=1.0)  # chance of a gap after a building
    gap_m: tuple[float, float] = (3.0, 14.0)
    shop_probability: float = Field(0.55, ge=0.0, le=1.0)  # ground floor is a shop
    street_light_spacing_m: float = Field(28.0, gt=5.0)
    tree_spacing_m: float = Field(11.0, gt=3.0)
    tree_lined_probability: float = Field(0.7, ge=0.0, le=1.0)  # per block side
    parking_spacing_m: float = Field(6.3, gt=4.5)  # parking spot pitch along curbs
    traffic_light_probability: float = Field(0.4, ge=0.0, le=1.0)  # per intersection
    furniture_per_100m: float = Field(4.0, ge=0.0)  # benches, bins, bollards, hydrants


# ----------------------------------------------------------------------------------------------
# Mesh chunks: (V, 14) float32 arrays of non-indexed triangles.


def tri_chunk(pos: np.ndarray, uv: np.ndarray, layer: int | np.ndarray, mat: Material | np.ndarray,
              tint: np.ndarray | tuple = (1.0, 1.0, 1.0), aux: np.ndarray | float = 0.0,
              nrm: np.ndarray | None = None) -> np.ndarray:
    """Triangles pos (M,3,3) CCW seen from their front, uv (M,3,2) -> (3M, 14) vertex rows.

    nrm: (M,3,3) per-vertex normals, or None for flat normals from the winding. layer, mat:
    scalars or (M,) per triangle; tint: (3,), (M,3) per triangle or (M,3,3) per vertex; aux:
    scalar, (M,) or (M,3).
    """
    pos = np.asarray(pos, np.float64).reshape(-1, 3, 3)
    m = len(pos)
    if nrm is None:
        n = np.cross(pos[:, 1] - pos[:, 0], pos[:, 2] - pos[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        nrm = np.repeat(n[:, None], 3, 1)
    out = np.empty((m, 3, VERTEX_FLOATS), np.float32)
    out[..., 0:3] = pos
    out[..., 3:6] = nrm
    out[..., 6:8] = np.asarray(uv).reshape(m, 3, 2)
    out[..., 8] = np.asarray(layer, np.float32).reshape(-1, 1) if np.ndim(layer) else layer
    out[..., 9] = np.asarray(mat, np.float32).reshape(-1, 1) if np.ndim(mat) else int(mat)
    t = np.asarray(tint, np.float32)
    out[..., 10:13] = t if t.ndim == 1 else (t[:, None] if t.ndim == 2 else t)
    a = np.asarray(aux, np.float32)
    out[..., 13] = a if a.ndim == 0 else (a[:, None] if a.ndim == 1 else a)
    return out.reshape(-1, VERTEX_FLOATS)


def quad_chunk(P: np.ndarray, UV: np.ndarray, layer: int | np.ndarray, mat: Material | np.ndarray,
               tint: np.ndarray | tuple = (1.0, 1.0, 1.0), aux: np.ndarray | float = 0.0
               ) -> np.ndarray:
    """Quads P (M,4,3) CCW seen from the front with UV (M,4,2) -> 2M triangles."""
    P = np.asarray(P, np.float64).reshape(-1, 4, 3)
    UV = np.asarray(UV, np.float64).reshape(-1, 4, 2)
    idx = np.array([0, 1, 2, 0, 2, 3])
    pos = P[:, idx].reshape(-1, 3, 3)
    uv = UV[:, idx].reshape(-1, 3, 2)
    t = np.asarray(tint, np.float32)
    if t.ndim == 2:
        t = np.repeat(t, 2, 0)
    a = np.asarray(aux, np.float32)
    if a.ndim == 1:
        a = np.repeat(a, 2, 0)
    if np.ndim(layer):
        layer = np.repeat(np.asarray(layer), 2, 0)
    if np.ndim(mat):
        mat = np.repeat(np.asarray(mat), 2, 0)
    return tri_chunk(pos, uv, layer, mat, t, a)


def transform_chunk(chunk: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform (rotation may carry scale) to positions and normals."""
    out = chunk.copy()
    R, t = T[:3, :3], T[:3, 3]
    out[:, 0:3] = chunk[:, 0:3] @ R.T + t
    n = chunk[:, 3:6] @ np.linalg.inv(R)  # inverse-transpose for normals
    out[:, 3:6] = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    return out


def instance_chunk(chunk: np.ndarray, Ts: np.ndarray, tint: np.ndarray | None = None,
                   aux: np.ndarray | None = None) -> np.ndarray:
    """K transformed copies of a template chunk; optional per-copy tint (K,3) multiplies the
    template tint and aux (K,) replaces it. Ts: (K,4,4)."""
    Ts = np.asarray(Ts, np.float64)
    k, v = len(Ts), len(chunk)
    if k == 0:
        return np.zeros((0, VERTEX_FLOATS), np.float32)
    R = Ts[:, :3, :3]
    out = np.broadcast_to(chunk, (k, v, VERTEX_FLOATS)).copy()
    out[..., 0:3] = np.einsum("kij,vj->kvi", R, chunk[:, 0:3]) + Ts[:, None, :3, 3]
    Rinv_t = np.transpose(np.linalg.inv(R), (0, 2, 1))
    n = np.einsum("kij,vj->kvi", Rinv_t, chunk[:, 3:6])
    out[..., 3:6] = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    if tint is not None:
        out[..., 10:13] *= np.asarray(tint, np.float32)[:, None]
    if aux is not None:
        out[..., 13] = np.asarray(aux, np.float32)[:, None]
    return out.reshape(-1, VERTEX_FLOATS)


def box_chunk(lo: np.ndarray, hi: np.ndarray, layer: int, mat: Material,
              tint: tuple = (1.0, 1.0, 1.0), tile: tuple[float, float] | None = None,
              faces: str = "xXyYzZ", aux: float = 0.0) -> np.ndarray:
    """Axis-aligned box [lo, hi] with outward faces; uv in metres / tile (u horizontal, v down).

    faces: which faces to emit: x/X = -x/+x, y/Y = -y/+y, z/Z = bottom/top.
    """
    P, UV = box_quads(np.asarray(lo, float), np.asarray(hi, float), layer, tile, faces)
    return quad_chunk(P, UV, layer, mat, tint, aux)


def prism_chunk(r0: float, r1: float, z0: float, z1: float, sides: int, layer: int,
                mat: Material, tint: tuple = (1.0, 1.0, 1.0), cap: bool = True,
                aux: float = 0.0) -> np.ndarray:
    """A tapered n-gon cylinder about +z from z0 (radius r0) to z1 (radius r1), smooth normals."""
    a = np.arange(sides + 1) * 2 * np.pi / sides
    c, s = np.cos(a), np.sin(a)
    tu, tv = TILE_M.get(_layer_name(layer), (1.0, 1.0))
    circ = 2 * np.pi * max(r0, r1)
    slope = (r0 - r1) / max(z1 - z0, 1e-9)
    pos, nrm, uv = [], [], []
    for k in range(sides):
        b0 = [r0 * c[k], r0 * s[k], z0]
        b1 = [r0 * c[k + 1], r0 * s[k + 1], z0]
        t1 = [r1 * c[k + 1], r1 * s[k + 1], z1]
        t0 = [r1 * c[k], r1 * s[k], z1]
        n0 = np.array([c[k], s[k], slope])
        n1 = np.array([c[k + 1], s[k + 1], slope])
        n0, n1 = n0 / np.linalg.norm(n0), n1 / np.linalg.norm(n1)
        u0, u1 = k / sides * circ / tu, (k + 1) / sides * circ / tu
        v0, v1 = (z1 - z0) / tv, 0.0
        pos += [[b0, b1, t1], [b0, t1, t0]]
        nrm += [[n0, n1, n1], [n0, n1, n0]]
        uv += [[[u0, v0], [u1, v0], [u1, v1]], [[u0, v0], [u1, v1], [u0, v1]]]
    out = [tri_chunk(np.array(pos), np.array(uv), layer, mat, tint, aux, np.array(nrm))]
    if cap:
        top = [[[0, 0, z1], [r1 * c[k], r1 * s[k], z1], [r1 * c[k + 1], r1 * s[k + 1], z1]]
               for k in range(sides)]
        out.append(tri_chunk(np.array(top), np.zeros((sides, 3, 2)), layer, mat, tint, aux))
    return np.concatenate(out)


def icosphere(level: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit icosphere: vertices (V,3), faces (F,3) CCW outward."""
    t = (1 + 5**0.5) / 2
    v = [[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t], [0, -1, -t],
         [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]]
    f = [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
         [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
         [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]]
    verts = [np.array(p, float) / np.linalg.norm(p) for p in v]
    faces = f
    for _ in range(level):
        cache: dict[tuple[int, int], int] = {}

        def mid(a: int, b: int) -> int:
            key = (min(a, b), max(a, b))
            if key not in cache:
                m = verts[a] + verts[b]
                verts.append(m / np.linalg.norm(m))
                cache[key] = len(verts) - 1
            return cache[key]

        nf = []
        for a, b, c in faces:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            nf += [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
        faces = nf
    return np.array(verts), np.array(faces)


def blob_chunk(rng: np.random.Generator, radius: np.ndarray, level: int, bumpiness: float,
               layer: int, mat: Material, tint: tuple = (1.0, 1.0, 1.0), aux: float = 0.0
               ) -> np.ndarray:
    """A lumpy ellipsoid (radius (3,) semi-axes) for tree crowns and bushes; smooth normals,
    spherical uv scaled to the layer's tile size."""
    v, f = icosphere(level)
    bump = 1.0 + bumpiness * rng.uniform(-1, 1, len(v))
    p = v * bump[:, None] * np.asarray(radius)[None]
    # Normals of the lumpy surface: area-weighted face normals accumulated per vertex.
    fn = np.cross(p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]])
    vn = np.zeros_like(p)
    for k in range(3):
        np.add.at(vn, f[:, k], fn)
    vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)
    tu, tv = TILE_M.get(_layer_name(layer), (1.0, 1.0))
    # uv from position (triplanar-ish: x/y around, z up) avoids a seam through the crown.
    uv = np.stack([(p[:, 0] + p[:, 1] * 0.7) / tu, -p[:, 2] / tv + p[:, 1] * 0.3 / tv], -1)
    return tri_chunk(p[f], uv[f], layer, mat, tint, aux, vn[f])


def _layer_name(layer: int) -> str:
    from .textures import LAYERS

    return LAYERS[layer]


def _pose(x: float, y: float, z: float, yaw: float, scale: float | np.ndarray = 1.0
          ) -> np.ndarray:
    """4x4 transform: rotation about z by yaw, then translation; optional scale."""
    T = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    T[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.diag(np.broadcast_to(scale, 3))
    T[:3, 3] = (x, y, z)
    return T


# ----------------------------------------------------------------------------------------------
# Street network and block outlines.


@dataclass(frozen=True)
class Street:
    """One street between two grid nodes. centre: (P,2) polyline from node a to node b (route
    edges follow the route; others are straight); on_route: True for route edges."""

    a: tuple[int, int]
    b: tuple[int, int]
    centre: np.ndarray
    on_route: bool


def _simplify(poly: np.ndarray, eps: float) -> np.ndarray:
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


def _obb_overlap(a: np.ndarray, b: np.ndarray, margin: float = 0.0) -> bool:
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


# ----------------------------------------------------------------------------------------------
# Public records.


@dataclass(frozen=True)
class ParkingSpot:
    """A kerbside spot: centre (x, y) world m, yaw rad (parked facing the near lane's flow),
    route_u: arc length of the nearest route point (nan off-route), route_side: +1 left of the
    route, -1 right, 0 off-route."""

    x: float
    y: float
    yaw: float
    route_u: float
    route_side: int


@dataclass(frozen=True)
class StaticMesh:
    """The town's static triangles sorted by tile, draw group and shading class. vertices:
    (V, 14) float32 (VERTEX_FORMAT). tiles: (T, 2) int tile coordinates; bounds: (T, 2, 3)
    AABB min/max (m); ranges: (T, N_GROUPS, N_CLASSES, 2) int (first vertex, vertex count)
    per tile, group (GROUP_*) and class (CLASS_*); a tile's classes are contiguous within a
    group, so (ranges[t, g, 0, 0], ranges[t, g, :, 1].sum()) is the whole group.
    """

    vertices: np.ndarray
    tiles: np.ndarray
    bounds: np.ndarray
    ranges: np.ndarray

    def group_ranges(self, tiles: np.ndarray, group: int) -> np.ndarray:
        """(len(tiles), 2) (first vertex, count) of whole groups of the given tiles."""
        r = self.ranges[tiles, group]
        return np.stack([r[:, 0, 0], r[:, :, 1].sum(1)], -1)

    @property
    def triangles(self) -> int:
        return len(self.vertices) // 3


@dataclass(frozen=True)
class Instance:
    """A dynamic or per-trial object at one time.

    kind: template name (see :func:`object_templates`); T_world_object: (4,4) object frame
    (x forward, y left, z up, origin on the ground) to world; color / color2: linear RGB
    (car paint; shirt and trousers); phase: walk cycle (rad); lights: lamps lit; uid: stable id.
    """

    kind: str
    T_world_object: np.ndarray
    color: tuple[float, float, float]
    color2: tuple[float, float, float] = (0.2, 0.2, 0.25)
    phase: float = 0.0
    lights: bool = False
    uid: int = 0


# ----------------------------------------------------------------------------------------------
# Dynamic object templates (object frame: x forward, y left, z up, origin on the ground).

CAR_KINDS = ("car_sedan", "car_hatch", "car_suv", "car_van")
PERSON_KIND = "pedestrian"
# Profiles (x, z) of the car body side, front at +x; length, width, wheel radius, belt line z.
_CAR_SHAPES: dict[str, tuple[list[tuple[float, float]], float, float, float]] = {
    "car_sedan": ([(-2.3, 0.3), (2.3, 0.3), (2.35, 0.75), (1.1, 0.9), (0.4, 1.42), (-1.0, 1.45),
                   (-1.8, 0.98), (-2.35, 0.92)], 1.8, 0.32, 0.95),
    "car_hatch": ([(-1.95, 0.3), (1.95, 0.3), (2.0, 0.75), (1.0, 0.9), (0.3, 1.45), (-1.6, 1.48),
                   (-1.95, 1.1)], 1.72, 0.31, 0.95),
    "car_suv": ([(-2.35, 0.38), (2.35, 0.38), (2.4, 0.95), (1.4, 1.1), (0.7, 1.72), (-2.2, 1.75),
                 (-2.4, 1.15)], 1.9, 0.38, 1.12),
    "car_van": ([(-2.6, 0.38), (2.6, 0.38), (2.65, 1.0), (2.0, 1.3), (1.6, 2.05), (-2.6, 2.1)],
                1.95, 0.36, 1.2),
}


def _uv_region(name: str, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Map local (u, v) in [0,1] into a car-atlas region (atlas v grows downwards)."""
    u0, v0, u1, v1 = CAR_REGIONS[name]
    return np.stack([u0 + np.clip(u, 0, 1) * (u1 - u0), v0 + np.clip(v, 0, 1) * (v1 - v0)], -1)


def car_template(kind: str) -> np.ndarray:
    """A low-poly car (about 100 triangles) with atlas-mapped paint, glass, lamps and wheels.
    aux: 0 everywhere (the instance colour tints paint, alpha 1 in the atlas)."""
    prof, width, wr, belt = _CAR_SHAPES[kind]
    prof = np.array(prof, float)
    lay, mat = LAYER["car"], Material.CAR
    hw = width / 2
    xmin, xmax = prof[:, 0].min(), prof[:, 0].max()
    zmax = prof[:, 1].max()
    chunks = []
    # Sides: the profile split at the belt line; the lower part maps to paint, the upper part
    # (cabin) to the side-window strip. Fans from each part's centroid (both star-shaped).
    for part, region in ((_clip_profile(prof, belt, below=True), "paint"),
                         (_clip_profile(prof, belt, below=False), "side_windows")):
        if len(part) < 3:
            continue
        c = part.mean(0)
        uu = (part[:, 0] - xmin) / (xmax - xmin)
        if region == "paint":
            vv = 0.1 + 0.8 * (belt - part[:, 1]) / max(belt - prof[:, 1].min(), 1e-6)
        else:
            vv = 0.05 + 0.9 * (zmax - part[:, 1]) / max(zmax - belt, 1e-6)
        uv = _uv_region(region, uu, vv)
        uc = _uv_region(region, np.array([(c[0] - xmin) / (xmax - xmin)]),
                        np.array([float(vv.mean())]))[0]
        for side in (1, -1):
            tris, uvs = [], []
            for k in range(len(part)):
                k2 = (k + 1) % len(part)
                a, b = part[k], part[k2]
                # The profile is CCW in (x, z); seen from +y that is clockwise, so the +y side
                # takes (c, b, a) to face +y and the -y side (c, a, b).
                order = [(c, uc), (b, uv[k2]), (a, uv[k])] if side > 0 else \
                    [(c, uc), (a, uv[k]), (b, uv[k2])]
                tris.append([[q[0], side * hw, q[1]] for q, _ in order])
                uvs.append([w for _, w in order])
            chunks.append(tri_chunk(np.array(tris), np.array(uvs), lay, mat))
    # Top/front/back strips: each profile edge extruded across the width.
    for k in range(len(prof)):
        a, b = prof[k], prof[(k + 1) % len(prof)]
        # Outward normal of a CCW profile edge a->b in (x, z) is (dz, -dx): this winding gives it.
        quad = np.array([[a[0], -hw, a[1]], [a[0], hw, a[1]], [b[0], hw, b[1]], [b[0], -hw, b[1]]])
        ex, ez = b - a
        slope_up = ez / max(np.hypot(ex, ez), 1e-9)
        mid_z = (a[1] + b[1]) / 2
        if abs(ex) < 1e-9 and abs(ez) < 1e-9:
            continue
        if ex > 0.1 and abs(ez) < 0.2 * abs(ex) and mid_z < 0.5:
            name = "underside"
        elif ez > 0 and a[0] > 0.8 * xmax and mid_z < belt:
            name = "front"
        elif ez < 0 and b[0] < 0.8 * xmin and mid_z < belt:
            name = "rear"
        elif mid_z > belt and ex < 0 and slope_up > 0.3:
            name = "windshield"
        elif mid_z > belt and ex < 0 and slope_up < -0.3:
            name = "rear_window"
        else:
            name = "paint"
        uv = _uv_region(name, np.array([0, 1, 1, 0.0]), np.array([1, 1, 0, 0.0]))
        chunks.append(quad_chunk(quad[None], uv[None], lay, mat))
    # Wheels: hexagonal discs flush with the body side, tread only on the lower half (the
    # upper half is inside the wheel arch).
    for wx in (xmax - 0.75, xmin + 0.75):
        for side in (1, -1):
            n = 6
            ang = np.arange(n + 1) * 2 * np.pi / n + np.pi / 6
            y_out = side * (hw + 0.005)
            y_in = side * (hw - 0.24)
            rim = np.stack([wx + wr * np.cos(ang), wr + wr * np.sin(ang)], -1)
            tris, uvs = [], []
            for k in range(n):
                p0 = [wx, y_out, wr]
                p1 = [rim[k, 0], y_out, rim[k, 1]]
                p2 = [rim[k + 1, 0], y_out, rim[k + 1, 1]]
                tris.append([p0, p1, p2] if side < 0 else [p0, p2, p1])
                uvs.append(_uv_region("tyre", np.array([0.5, 0.5 + 0.5 * np.cos(ang[k]),
                                                        0.5 + 0.5 * np.cos(ang[k + 1])]),
                                      np.array([0.5, 0.5 - 0.5 * np.sin(ang[k]),
                                                0.5 - 0.5 * np.sin(ang[k + 1])])))
            chunks.append(tri_chunk(np.array(tris), np.array(uvs), lay, mat))
            quads = []
            for k in range(n):
                if np.sin((ang[k] + ang[k + 1]) / 2) > 0:
                    continue
                a0, a1 = rim[k], rim[k + 1]
                q = [[a0[0], y_in, a0[1]], [a0[0], y_out, a0[1]], [a1[0], y_out, a1[1]],
                     [a1[0], y_in, a1[1]]]
                quads.append(q if side > 0 else q[::-1])
            uvq = np.broadcast_to(_uv_region("tyre", np.array([0.02, 0.05, 0.05, 0.02]),
                                             np.array([0.5, 0.5, 0.55, 0.55])), (len(quads), 4, 2))
            chunks.append(quad_chunk(np.array(quads), uvq, lay, mat))
    return np.concatenate(chunks)


def _clip_profile(prof: np.ndarray, z: float, below: bool) -> np.ndarray:
    """Sutherland-Hodgman clip of a closed (x, z) polygon by the line z = const."""
    out = []
    n = len(prof)
    inside = (prof[:, 1] <= z) if below else (prof[:, 1] >= z)
    for k in range(n):
        a, b = prof[k], prof[(k + 1) % n]
        ia, ib = inside[k], inside[(k + 1) % n]
        if ia:
            out.append(a)
        if ia != ib:
            t = (z - a[1]) / (b[1] - a[1])
            out.append(a + t * (b - a))
    return np.array(out)


def pedestrian_template() -> np.ndarray:
    """A walking person 1.75 m tall (scaled per instance). aux = bone: 0 torso/head, 1 left leg,
    2 right leg, 3 left arm, 4 right arm; tint = (1,1,1) marks shirt cloth, (2,2,2) trousers
    (the renderer substitutes the instance colours), (0,0,0) skin (atlas skin region)."""
    lay, mat = LAYER["car"], Material.PERSON
    chunks = []

    def part(lo, hi, bone: int, region: str, tint: tuple) -> None:
        ch = box_chunk(np.array(lo), np.array(hi), lay, mat, tint, tile=(1.0, 1.0), aux=bone)
        # Map every face into the atlas region (cloth or skin).
        u0, v0, u1, v1 = CAR_REGIONS[region]
        ch[:, 6] = u0 + (ch[:, 6] % 1.0) * (u1 - u0)
        ch[:, 7] = v0 + (ch[:, 7] % 1.0) * (v1 - v0)
        chunks.append(ch)

    part((-0.11, -0.19, 0.88), (0.11, 0.19, 1.45), 0, "cloth", (1, 1, 1))  # torso
    part((-0.1, -0.09, 1.47), (0.1, 0.09, 1.72), 0, "skin", (0, 0, 0))  # head
    part((-0.07, 0.02, 0.0), (0.07, 0.16, 0.9), 1, "cloth", (2, 2, 2))  # left leg
    part((-0.07, -0.16, 0.0), (0.07, -0.02, 0.9), 2, "cloth", (2, 2, 2))  # right leg
    part((-0.05, 0.19, 0.85), (0.05, 0.27, 1.43), 3, "cloth", (1, 1, 1))  # left arm
    part((-0.05, -0.27, 0.85), (0.05, -0.19, 1.43), 4, "cloth", (1, 1, 1))  # right arm
    return np.concatenate(chunks)


LOD_SUFFIX = "_lod"  # far-distance version of a template: kind + LOD_SUFFIX


def car_lod_template(kind: str) -> np.ndarray:
    """The far version of a car: lower body and cabin as two boxes (18 triangles), paint and
    window regions of the atlas, no wheels."""
    prof, width, _, belt = _CAR_SHAPES[kind]
    prof = np.array(prof, float)
    hw = width / 2
    x0, x1 = prof[:, 0].min(), prof[:, 0].max()
    z0, z1 = prof[:, 1].min(), prof[:, 1].max()
    cab = prof[prof[:, 1] > belt + 0.05]
    c0, c1 = (cab[:, 0].min(), cab[:, 0].max()) if len(cab) >= 2 else (x0 * 0.6, x1 * 0.3)
    lay = LAYER["car"]
    body = box_chunk(np.array([x0, -hw, z0 - 0.15]), np.array([x1, hw, belt]), lay, Material.CAR,
                     faces="xXyYZ")
    body[:, 6:8] = _uv_region("paint", np.full(len(body), 0.5), np.full(len(body), 0.5))
    cabin = box_chunk(np.array([c0, -hw * 0.92, belt]), np.array([c1, hw * 0.92, z1]), lay,
                      Material.CAR, faces="xXyYZ")
    cabin[:, 6:8] = _uv_region("side_windows", np.full(len(cabin), 0.5), np.full(len(cabin), 0.5))
    return np.concatenate([body, cabin])


def contact_shadow(x0: float, x1: float, y0: float, y1: float) -> np.ndarray:
    """A dark quad 3 cm above the ground under an object: the ambient occlusion under cars
    and feet that grounds them (there is no per-frame shadow map for dynamic objects). PERSON
    material with a zero tint: untinted, never snow-covered, black atlas region."""
    P = np.array([[[x0, y0, 0.03], [x1, y0, 0.03], [x1, y1, 0.03], [x0, y1, 0.03]]])
    uv = _uv_region("underside", np.array([0.2, 0.8, 0.8, 0.2]), np.array([0.2, 0.2, 0.8, 0.8]))
    return quad_chunk(P, uv[None], LAYER["car"], Material.PERSON, (0.0, 0.0, 0.0))


def object_templates() -> dict[str, np.ndarray]:
    """All dynamic-object templates by kind (vertex rows in the object frame), with their
    low-polygon far versions under kind + LOD_SUFFIX."""
    out = {}
    for k in CAR_KINDS:
        prof, width, _, _ = _CAR_SHAPES[k]
        xs = [q[0] for q in prof]
        shadow = contact_shadow(min(xs) - 0.15, max(xs) + 0.15, -width / 2 - 0.12, width / 2 + 0.12)
        out[k] = np.concatenate([car_template(k), shadow])
        out[k + LOD_SUFFIX] = np.concatenate([car_lod_template(k), shadow])
    out[PERSON_KIND] = np.concatenate([pedestrian_template(), contact_shadow(-0.3, 0.3, -0.25, 0.25)])
    lay = LAYER["car"]
    person_far = box_chunk(np.array([-0.12, -0.2, 0.0]), np.array([0.12, 0.2, 1.7]), lay,
                           Material.PERSON, (1, 1, 1), tile=(1.0, 1.0), faces="xXyYZ")
    u0, v0, u1, v1 = CAR_REGIONS["cloth"]
    person_far[:, 6] = (u0 + u1) / 2
    person_far[:, 7] = (v0 + v1) / 2
    out[PERSON_KIND + LOD_SUFFIX] = person_far
    return out


# Pivots of the pedestrian's animated limbs (object frame, m): hips and shoulders.
PERSON_PIVOTS = {1: (0.0, 0.09, 0.9), 2: (0.0, -0.09, 0.9), 3: (0.0, 0.23, 1.42),
                 4: (0.0, -0.23, 1.42)}


# ----------------------------------------------------------------------------------------------
# The town.


@dataclass
class Town:
    """The static world. Build with :func:`build_town`.

    mesh: static triangles; textures: the texture array; street_lights: (L, 3) lamp positions
    (m, world ENU, just below the lamp head); parking: kerbside spots; sidewalk paths for
    pedestrians are along the route at ``sidewalk_offsets``.
    """

    route: Route
    config: TownConfig
    seed: int
    mesh: StaticMesh
    textures: TextureSet
    street_lights: np.ndarray
    parking: list[ParkingSpot]
    streets: list[Street]
    templates: dict[str, np.ndarray] = field(default_factory=object_templates)
    stats: dict[str, float] = field(default_factory=dict)

    def ground_height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Terrain (road surface) height z (m) at world (x, y)."""
        return self.route.ground_height(x, y)

    @property
    def half_width_m(self) -> float:
        return self.route.road_half_width_m

    def trial_scene(self, trial_seed: int, condition: Condition,
                    ego: Trajectory | None = None) -> "Scene":
        """Parked cars, moving cars and pedestrians of one trial (deterministic in the seed).

        With ``ego`` (the trial's trajectory), parked cars also use the route's right-hand
        kerb where the ego's lane leaves room, and traffic includes cars leading the ego in its
        lane and cross traffic at straight-through intersections timed not to meet the ego.
        Without it, nothing is placed where the ego may drive (the route's right half).
        """
        return Scene(self, int(trial_seed), condition, ego)


def build_town(route: Route, config: TownConfig | None = None, seed: int = 0) -> Town:
    """Build the static town around ``route`` (deterministic in ``seed``)."""
    cfg = config or TownConfig()
    rng = np.random.default_rng([seed, 17])
    h = route.road_half_width_m
    rc = route.config
    streets, nodes_xy, node_kind = _street_network(route, cfg)
    seg_a, seg_b, _ = _street_segments(route, streets, nodes_xy, node_kind)
    templates = static_templates(seed)
    col = _Collector()
    lights: list[np.ndarray] = []
    parking: list[ParkingSpot] = []
    route_tree = cKDTree(route.xy)
    cells = _town_cells(route, cfg)
    for (i, j) in cells:
        x0, x1 = route.grid_x[i], route.grid_x[i + 1]
        y0, y1 = route.grid_y[j], route.grid_y[j + 1]
        centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2])
        near = _segments_near(seg_a, seg_b, x0 - h - 2, x1 + h + 2, y0 - h - 2, y1 + h + 2)
        outer = block_outline(centre, seg_a[near], seg_b[near], h, cfg.contour_rays)
        if polygon_area(outer) < 0:
            outer = outer[::-1]
        block = _Block(route, cfg, rng, outer, (i, j), centre, h, rc.sidewalk_width_m,
                       rc.curb_height_m, route_tree, col)
        block.build()
        lights += block.lights
        parking += block.parking
    col.add(_road_surface(route, cfg, seg_a, seg_b, streets, nodes_xy, h))
    col.add(_ground_skirt(route, cfg, cells))
    _markings(route, col, streets, node_kind, h, rng)
    _intersection_furniture(route, cfg, col, streets, nodes_xy, h, rng, templates)
    parts = [(c, d) for c, d in col.chunks(templates) if len(c)]
    verts = np.concatenate([c for c, _ in parts])
    detail = np.concatenate([np.full(len(c) // 3, d) for c, d in parts])
    mesh = _tile_sort(verts, detail, cfg.tile_m)
    tex = build_textures(seed, cfg.texture_size)
    street_lights = np.array(lights) if lights else np.zeros((0, 3))
    mats = verts[::3, 9].astype(int)
    stats: dict[str, float] = {"triangles": mesh.triangles, "blocks": len(cells),
                               "street_lights": len(lights), "parking_spots": len(parking),
                               "tiles": len(mesh.tiles)}
    for m in Material:
        stats[f"triangles_{m.name.lower()}"] = int((mats == m).sum())
    return Town(route, cfg, seed, mesh, tex, street_lights, parking, streets, stats=stats)


def town_from_mesh(route: Route, vertices: np.ndarray, seed: int = 0,
                   config: TownConfig | None = None,
                   street_lights: np.ndarray | None = None) -> Town:
    """A Town holding exactly the given triangles (V, 14) (VERTEX_FORMAT rows), e.g. a test
    scene with known geometry. ``route`` supplies the terrain and lane width only."""
    cfg = config or TownConfig()
    v = np.asarray(vertices, np.float32)
    if v.ndim != 2 or v.shape[1] != VERTEX_FLOATS or len(v) % 3:
        raise InputError(f"town_from_mesh: vertices must be (3k, {VERTEX_FLOATS}), got {v.shape}")
    mesh = _tile_sort(v, np.zeros(len(v) // 3, bool), cfg.tile_m)
    lights = np.zeros((0, 3)) if street_lights is None else np.asarray(street_lights, float)
    return Town(route, cfg, seed, mesh, build_textures(seed, cfg.texture_size), lights, [], [],
                stats={"triangles": mesh.triangles})


def _node_index(route: Route, xy: np.ndarray) -> tuple[int, int]:
    return int(np.argmin(np.abs(route.grid_x - xy[0]))), int(np.argmin(np.abs(route.grid_y - xy[1])))


def _town_cells(route: Route, cfg: TownConfig) -> list[tuple[int, int]]:
    """Grid cells (i, j) whose centre lies within cfg.radius_m of the route."""
    gx, gy = route.grid_x, route.grid_y
    cx = (gx[:-1] + gx[1:]) / 2
    cy = (gy[:-1] + gy[1:]) / 2
    X, Y = np.meshgrid(cx, cy, indexing="ij")
    d, _ = cKDTree(route.xy).query(np.stack([X.ravel(), Y.ravel()], -1))
    d = d.reshape(X.shape)
    return [(int(i), int(j)) for i, j in zip(*np.nonzero(d < cfg.radius_m))]


def _street_network(route: Route, cfg: TownConfig
                    ) -> tuple[list[Street], dict[tuple[int, int], np.ndarray], dict]:
    """Streets (all edges of the town's cells) and node positions/kinds.

    node_kind[(i, j)] = ("turn" | "straight" | "end" | "off", s on the route or nan)."""
    cells = _town_cells(route, cfg)
    gx, gy = route.grid_x, route.grid_y
    route_nodes = [_node_index(route, it.xy) for it in route.intersections]
    route_edges = {frozenset((route_nodes[k], route_nodes[k + 1])): k
                   for k in range(len(route_nodes) - 1)}
    node_kind: dict[tuple[int, int], tuple[str, float]] = {}
    for k, (nd, it) in enumerate(zip(route_nodes, route.intersections)):
        kind = "end" if k in (0, len(route_nodes) - 1) else ("turn" if it.turn != 0 else "straight")
        node_kind[nd] = (kind, it.s)
    edges: set[frozenset] = set()
    for i, j in cells:
        c = [(i, j), (i + 1, j), (i + 1, j + 1), (i, j + 1)]
        for k in range(4):
            edges.add(frozenset((c[k], c[(k + 1) % 4])))
    nodes_xy: dict[tuple[int, int], np.ndarray] = {}
    streets = []
    for e in sorted(edges, key=lambda e: tuple(sorted(e))):
        a, b = sorted(e)
        for nd in (a, b):
            nodes_xy[nd] = np.array([gx[nd[0]], gy[nd[1]]])
            node_kind.setdefault(nd, ("off", float("nan")))
        if e in route_edges:
            k = route_edges[e]
            s0, s1 = route.intersections[k].s, route.intersections[k + 1].s
            m = (route.s >= s0) & (route.s <= s1)
            poly = route.xy[m]
            if route_nodes[k] != a:
                poly = poly[::-1]
            streets.append(Street(a, b, poly, True))
        else:
            streets.append(Street(a, b, np.stack([nodes_xy[a], nodes_xy[b]]), False))
    return streets, nodes_xy, node_kind


def _street_segments(route: Route, streets: list[Street], nodes_xy: dict, node_kind: dict
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centreline segments (S,2)->(S,2) defining the road area: the whole route polyline
    (simplified), the straight off-route streets, and straight stubs at turns (so turning
    intersections keep a square road area)."""
    segs_a, segs_b, sid = [], [], []
    poly = _simplify(route.xy, 0.02)
    segs_a.append(poly[:-1])
    segs_b.append(poly[1:])
    sid.append(np.full(len(poly) - 1, -1))
    r = route.config.corner_radius_m
    for k, st in enumerate(streets):
        if st.on_route:
            for nd, other in ((st.a, st.b), (st.b, st.a)):
                if node_kind[nd][0] == "turn":
                    p, q = nodes_xy[nd], nodes_xy[other]
                    u = (q - p) / np.linalg.norm(q - p)
                    segs_a.append(p[None])
                    segs_b.append((p + u * r)[None])
                    sid.append(np.array([k]))
        else:
            segs_a.append(st.centre[:1])
            segs_b.append(st.centre[1:])
            sid.append(np.array([k]))
    return np.concatenate(segs_a), np.concatenate(segs_b), np.concatenate(sid)


def _segments_near(a: np.ndarray, b: np.ndarray, x0: float, x1: float, y0: float, y1: float
                   ) -> np.ndarray:
    lo = np.minimum(a, b)
    hi = np.maximum(a, b)
    return (hi[:, 0] >= x0) & (lo[:, 0] <= x1) & (hi[:, 1] >= y0) & (lo[:, 1] <= y1)


def _road_surface(route: Route, cfg: TownConfig, seg_a: np.ndarray, seg_b: np.ndarray,
                  streets: list[Street], nodes_xy: dict, h: float) -> np.ndarray:
    """Asphalt on the terrain grid wherever a street is near. aux = signed lateral offset (m)
    from the nearest centreline, AUX_INTERSECTION inside intersections."""
    g = cfg.road_grid_m
    pts = []
    for p, q in zip(seg_a, seg_b):  # sample every segment densely for the nearest-centre query
        L = np.linalg.norm(q - p)
        n = max(int(np.ceil(L / 0.5)), 1)
        pts.append(p + (q - p) * (np.arange(n + 1) / n)[:, None])
    dense = np.concatenate(pts)
    tree = cKDTree(dense)
    lo = dense.min(0) - h - g
    hi = dense.max(0) + h + g
    xs = np.arange(np.floor(lo[0] / g) * g, hi[0] + g, g)
    ys = np.arange(np.floor(lo[1] / g) * g, hi[1] + g, g)
    cx, cy = np.meshgrid(xs[:-1] + g / 2, ys[:-1] + g / 2, indexing="ij")
    d, _ = tree.query(np.stack([cx.ravel(), cy.ravel()], -1), distance_upper_bound=h + g)
    keep = (d < h + g * 0.75).reshape(cx.shape)
    ii, jj = np.nonzero(keep)
    X0, Y0 = xs[ii], ys[jj]
    corners = np.stack([np.stack([X0, Y0], -1), np.stack([X0 + g, Y0], -1),
                        np.stack([X0 + g, Y0 + g], -1), np.stack([X0, Y0 + g], -1)], 1)
    flat = corners.reshape(-1, 2)
    z = route.ground_height(flat[:, 0], flat[:, 1])
    P = np.concatenate([flat, z[:, None]], 1).reshape(-1, 4, 3)
    tu, tv = TILE_M["asphalt"]
    UV = np.stack([corners[..., 0] / tu, -corners[..., 1] / tv], -1)
    aux = _lateral_aux(route, flat, streets, nodes_xy, h).reshape(-1, 4)
    # A cell touching an intersection is all intersection: interpolating between a lateral
    # offset and the marker would draw spurious wheel tracks.
    aux[(aux == AUX_INTERSECTION).any(1)] = AUX_INTERSECTION
    idx = np.array([0, 1, 2, 0, 2, 3])
    pos = P[:, idx].reshape(-1, 3, 3)
    uv = UV[:, idx].reshape(-1, 3, 2)
    # Smooth terrain normals (the grid is fine enough that faceting is invisible anyway).
    gxv, gyv = route.ground_gradient(pos[..., 0], pos[..., 1])
    nrm = np.stack([-gxv, -gyv, np.ones_like(gxv)], -1)
    nrm /= np.linalg.norm(nrm, axis=-1, keepdims=True)
    return tri_chunk(pos, uv, LAYER["asphalt"], Material.ROAD, (1, 1, 1),
                     aux[:, idx].reshape(-1, 3), nrm)


def _lateral_aux(route: Route, xy: np.ndarray, streets: list[Street], nodes_xy: dict, h: float
                 ) -> np.ndarray:
    """Signed lateral offset (m, left of the centreline positive) of points from the nearest
    centreline (the route, or a straight off-route street), AUX_INTERSECTION within the
    intersection squares (where lane-relative effects make no sense)."""
    pts, nrm = [route.xy], [route.normal]
    for st in streets:
        if st.on_route:
            continue
        p, q = st.centre[0], st.centre[-1]
        L = np.linalg.norm(q - p)
        n = max(int(L / 0.5), 1)
        pts.append(p + (q - p) * (np.arange(n + 1) / n)[:, None])
        u = (q - p) / L
        nrm.append(np.repeat(np.array([[-u[1], u[0]]]), n + 1, 0))
    P = np.concatenate(pts)
    N = np.concatenate(nrm)
    _, k = cKDTree(P).query(xy)
    lat = ((xy - P[k]) * N[k]).sum(1)
    node_arr = np.array(list(nodes_xy.values()))
    _, kn = cKDTree(node_arr).query(xy)
    cheb = np.abs(xy - node_arr[kn]).max(1)
    return np.where(cheb < h + 0.5, AUX_INTERSECTION, lat)


def _ground_skirt(route: Route, cfg: TownConfig, cells: list) -> np.ndarray:
    """Open ground (grass) around and below the town, 8 cm under the road so the road and
    blocks cover it; reaches skirt_margin_m past the built cells."""
    g = cfg.skirt_grid_m
    gx, gy = route.grid_x, route.grid_y
    ci = np.array(cells)
    x0 = gx[ci[:, 0]].min() - cfg.skirt_margin_m
    x1 = gx[ci[:, 0] + 1].max() + cfg.skirt_margin_m
    y0 = gy[ci[:, 1]].min() - cfg.skirt_margin_m
    y1 = gy[ci[:, 1] + 1].max() + cfg.skirt_margin_m
    xs = np.arange(x0, x1 + g, g)
    ys = np.arange(y0, y1 + g, g)
    X, Y = np.meshgrid(xs[:-1], ys[:-1], indexing="ij")
    X, Y = X.ravel(), Y.ravel()
    corners = np.stack([np.stack([X, Y], -1), np.stack([X + g, Y], -1),
                        np.stack([X + g, Y + g], -1), np.stack([X, Y + g], -1)], 1)
    # Inside the built cells the road and the blocks cover the ground: skip those skirt cells
    # (saves fill: they would be overdrawn anyway).
    cellset = np.zeros((len(gx) + 1, len(gy) + 1), bool)
    cellset[ci[:, 0] + 1, ci[:, 1] + 1] = True
    probe = np.concatenate([corners, corners.mean(1, keepdims=True)], 1).reshape(-1, 2)
    pi = np.searchsorted(gx, probe[:, 0])
    pj = np.searchsorted(gy, probe[:, 1])
    inside = cellset[pi, pj].reshape(-1, 5).all(1)
    corners = corners[~inside]
    flat = corners.reshape(-1, 2)
    z = route.ground_height(flat[:, 0], flat[:, 1]) - 0.08
    P = np.concatenate([flat, z[:, None]], 1).reshape(-1, 4, 3)
    tu, tv = TILE_M["grass"]
    UV = np.stack([corners[..., 0] / tu, -corners[..., 1] / tv], -1)
    return quad_chunk(P, UV, LAYER["grass"], Material.GRASS, (0.95, 1.0, 0.9))


def _tile_sort(verts: np.ndarray, detail: np.ndarray, tile_m: float) -> StaticMesh:
    """Sort triangles by (tile, group, class) and record per-tile ranges and bounds.
    detail: (V/3,) bool per triangle."""
    tris = verts.reshape(-1, 3, VERTEX_FLOATS)
    mat = tris[:, 0, 9].astype(np.int64)
    # Trunks are thin: near-field detail like poles.
    group = np.where(detail | (mat == Material.BARK), GROUP_DETAIL, GROUP_MAIN)
    group = np.where(mat == Material.FOLIAGE, GROUP_FOLIAGE, group)
    group = np.where(mat == Material.BRANCH, GROUP_BRANCH, group)
    group = np.where(mat == Material.FOLIAGE_FAR, GROUP_FOLIAGE_FAR, group)
    cls = material_class(mat)
    cen = tris[:, :, 0:2].mean(1)
    tix = np.floor(cen / tile_m).astype(np.int64)
    keys = np.unique(tix, axis=0)
    tid = _lookup_rows(keys, tix)
    order = np.lexsort((cls, group, tid))
    tris, tid = tris[order], tid[order]
    key = (tid * N_GROUPS + group[order]) * N_CLASSES + cls[order]
    T = len(keys)
    want = np.arange(T * N_GROUPS * N_CLASSES)
    a = np.searchsorted(key, want, side="left")
    b = np.searchsorted(key, want, side="right")
    ranges = np.stack([3 * a, 3 * (b - a)], -1).reshape(T, N_GROUPS, N_CLASSES, 2)
    starts = np.searchsorted(tid, np.arange(T), side="left")
    pts = tris[:, :, 0:3]
    bounds = np.stack([np.minimum.reduceat(pts.min(1), starts, axis=0),
                       np.maximum.reduceat(pts.max(1), starts, axis=0)], 1)
    return StaticMesh(np.ascontiguousarray(tris.reshape(-1, VERTEX_FLOATS)), keys, bounds,
                      ranges.astype(np.int64))


def _lookup_rows(keys: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Index of each row of ``rows`` in the sorted unique ``keys`` (both (N,2) int)."""
    kk = keys[:, 0] * 1_000_003 + keys[:, 1]
    rr = rows[:, 0] * 1_000_003 + rows[:, 1]
    return np.searchsorted(kk, rr)


# ----------------------------------------------------------------------------------------------
# Batching: many small quads and many template copies become a few large arrays.


class _Collector:
    """Accumulates quads (with optional transform) and template placements, then emits a few
    big vertex chunks. Python-level per-object cost is a list append."""

    def __init__(self) -> None:
        self.P: list[np.ndarray] = []
        self.UV: list[np.ndarray] = []
        self.layer: list[np.ndarray] = []
        self.mat: list[np.ndarray] = []
        self.tint: list[np.ndarray] = []
        self.aux: list[np.ndarray] = []
        self.detail: list[np.ndarray] = []
        self.raw: list[tuple[np.ndarray, bool]] = []
        self.placed: dict[str, list[tuple[np.ndarray, np.ndarray, float]]] = {}

    def quad(self, P: np.ndarray, UV: np.ndarray, layer: int, mat: Material,
             tint: tuple | np.ndarray = (1.0, 1.0, 1.0), aux: float | np.ndarray = 0.0,
             T: np.ndarray | None = None, detail: bool = False) -> None:
        P = np.asarray(P, np.float64).reshape(-1, 4, 3)
        if T is not None:
            P = P @ T[:3, :3].T + T[:3, 3]
        m = len(P)
        self.P.append(P)
        self.UV.append(np.asarray(UV, np.float64).reshape(m, 4, 2))
        self.layer.append(np.full(m, layer))
        self.mat.append(np.full(m, int(mat)))
        t = np.asarray(tint, np.float64)
        self.tint.append(np.broadcast_to(t, (m, 3)) if t.ndim == 1 else t)
        self.aux.append(np.broadcast_to(np.asarray(aux, np.float64), (m,)))
        self.detail.append(np.full(m, detail))

    def box(self, lo: tuple, hi: tuple, layer: int, mat: Material, tint: tuple = (1.0, 1.0, 1.0),
            T: np.ndarray | None = None, faces: str = "xXyYzZ",
            tile: tuple[float, float] | None = None, aux: float = 0.0, detail: bool = False
            ) -> None:
        P, UV = box_quads(np.asarray(lo, float), np.asarray(hi, float), layer, tile, faces)
        self.quad(P, UV, layer, mat, tint, aux, T, detail)

    def place(self, key: str, T: np.ndarray, tint: tuple | np.ndarray = (1.0, 1.0, 1.0),
              aux: float = float("nan")) -> None:
        """A copy of template ``key``; aux nan keeps the template's aux."""
        self.placed.setdefault(key, []).append((T, np.asarray(tint, np.float64), aux))

    def add(self, chunk: np.ndarray, detail: bool = False) -> None:
        self.raw.append((chunk, detail))

    def chunks(self, templates: dict[str, np.ndarray]) -> list[tuple[np.ndarray, bool]]:
        """(vertex chunk, is-detail) pairs."""
        out = list(self.raw)
        if self.P:
            det = np.concatenate(self.detail)
            for flag in (False, True):
                m = det == flag
                if m.any():
                    out.append((quad_chunk(np.concatenate(self.P)[m], np.concatenate(self.UV)[m],
                                           np.concatenate(self.layer)[m], np.concatenate(self.mat)[m],
                                           np.concatenate(self.tint)[m], np.concatenate(self.aux)[m]),
                                flag))
        for key, items in sorted(self.placed.items()):
            Ts = np.stack([it[0] for it in items])
            tint = np.stack([it[1] for it in items])
            aux = np.array([it[2] for it in items])
            ch = instance_chunk(templates[key], Ts, tint, None)
            if np.isfinite(aux).any():
                v = len(templates[key])
                a = ch[:, 13].reshape(len(items), v)
                keep = ~np.isfinite(aux)
                a[:] = np.where(keep[:, None], a, aux[:, None])
                ch[:, 13] = a.ravel()
            out.append((ch, key.startswith(DETAIL_TEMPLATES)))
        return out


N_TREE_VARIANTS = 12
N_BUSH_VARIANTS = 6


def static_templates(seed: int) -> dict[str, np.ndarray]:
    """Street furniture and vegetation templates (object frame: x forward, y left, z up, origin
    at the foot), built once per town."""
    rng = np.random.default_rng([seed, 31])
    t: dict[str, np.ndarray] = {}
    grey = (0.55, 0.57, 0.6)
    t["street_light"] = np.concatenate([
        prism_chunk(0.1, 0.065, -0.05, 7.6, 6, LAYER["metal"], Material.METAL, grey, cap=False),
        box_chunk(np.array([0.0, -0.05, 7.45]), np.array([1.9, 0.05, 7.55]), LAYER["metal"],
                  Material.METAL, grey, faces="yYzZ"),
        box_chunk(np.array([1.5, -0.17, 7.3]), np.array([2.2, 0.17, 7.5]), LAYER["metal"],
                  Material.LAMP, (0.8, 0.8, 0.8))])
    for k in range(N_TREE_VARIANTS):
        # A 3 m trunk with three main branches and a lumpy crown of radius ~2.4 m; instances
        # scale it. aux of the crown = the tree's colour key (set per instance).
        height, r = 3.0, 2.4
        trunk = prism_chunk(0.16, 0.11, -0.3, height + r * 0.6, 6, LAYER["bark"], Material.BARK,
                            cap=False)
        parts = [trunk]
        yaw0 = rng.uniform(0, 2 * np.pi)
        for b in range(3):
            ang = yaw0 + b * 2.1 + rng.uniform(-0.3, 0.3)
            br = prism_chunk(0.07, 0.025, 0.0, r * 1.1, 4, LAYER["bark"], Material.BRANCH, cap=False)
            B = np.eye(4)
            B[:3, :3] = Rotation.from_euler("zy", [ang, rng.uniform(0.5, 0.9)]).as_matrix()
            B[:3, 3] = (0, 0, height * rng.uniform(0.75, 0.95))
            parts.append(transform_chunk(br, B))
        radius = np.array([r, r, r * rng.uniform(0.8, 1.1)])
        state = rng.bit_generator.state
        crown = blob_chunk(rng, radius, 1, 0.3, LAYER["leaves"], Material.FOLIAGE)
        # The far version: same lumps on the 12 icosahedron corners (level 0 shares the first
        # 12 vertices of level 1, so the silhouette matches), 20 triangles instead of 80.
        rng.bit_generator.state = state
        far = blob_chunk(rng, radius, 0, 0.3, LAYER["leaves"], Material.FOLIAGE_FAR)
        C = np.eye(4)
        C[:3, 3] = (0, 0, height + r * 0.75)
        parts.append(transform_chunk(crown, C))
        parts.append(transform_chunk(far, C))
        t[f"tree_{k}"] = np.concatenate(parts)
    for k in range(N_BUSH_VARIANTS):
        t[f"bush_{k}"] = blob_chunk(rng, np.array([1.2, 1.0, 0.8]), 1, 0.2, LAYER["hedge"],
                                    Material.HEDGE)
    wood = (0.8, 0.6, 0.4)
    t["bench"] = np.concatenate([
        box_chunk(np.array([-0.9, -0.25, 0.42]), np.array([0.9, 0.2, 0.48]), LAYER["bark"],
                  Material.WALL, wood),
        box_chunk(np.array([-0.9, 0.2, 0.5]), np.array([0.9, 0.26, 0.9]), LAYER["bark"],
                  Material.WALL, wood),
        box_chunk(np.array([-0.8, -0.2, 0.0]), np.array([-0.7, 0.2, 0.42]), LAYER["metal"],
                  Material.METAL, (0.3, 0.3, 0.3)),
        box_chunk(np.array([0.7, -0.2, 0.0]), np.array([0.8, 0.2, 0.42]), LAYER["metal"],
                  Material.METAL, (0.3, 0.3, 0.3))])
    t["bin"] = prism_chunk(0.25, 0.28, 0.0, 0.95, 6, LAYER["metal"], Material.METAL)
    t["bollards"] = np.concatenate([transform_chunk(
        prism_chunk(0.08, 0.08, 0.0, 0.9, 4, LAYER["metal"], Material.METAL, (0.25, 0.25, 0.27),
                    cap=False),
        _pose(dx, 0, 0, 0)) for dx in (-1.5, 0.0, 1.5)])
    red = (0.8, 0.1, 0.08)
    t["hydrant"] = np.concatenate([
        prism_chunk(0.13, 0.11, 0.0, 0.75, 6, LAYER["metal"], Material.METAL, red),
        box_chunk(np.array([-0.22, -0.05, 0.45]), np.array([0.22, 0.05, 0.55]), LAYER["metal"],
                  Material.METAL, red)])
    t["post_box"] = box_chunk(np.array([-0.3, -0.25, 0.0]), np.array([0.3, 0.25, 1.3]),
                              LAYER["metal"], Material.METAL)
    t["bus_stop"] = np.concatenate([
        box_chunk(np.array([-2.0, 0.5, 0.0]), np.array([2.0, 0.6, 2.4]), LAYER["office_windows"],
                  Material.FACADE, (0.9, 0.95, 1.0)),
        box_chunk(np.array([-2.1, -0.9, 2.4]), np.array([2.1, 0.7, 2.55]), LAYER["metal"],
                  Material.METAL, (0.4, 0.4, 0.42)),
        box_chunk(np.array([1.9, -0.8, 0.0]), np.array([2.0, 0.5, 2.4]), LAYER["shop_signs_b"],
                  Material.SHOP_SIGN),
        transform_chunk(_sign_post(9, 2.6), _pose(-2.4, -1.3, 0, np.pi / 2))])
    for cell in range(16):
        t[f"sign_{cell}"] = _sign_post(cell, 2.2 if cell < 10 else 2.8)
    return t


def box_quads(lo: np.ndarray, hi: np.ndarray, layer: int, tile: tuple[float, float] | None,
              faces: str) -> tuple[np.ndarray, np.ndarray]:
    """Quads (M,4,3) and uv (M,4,2) of an axis-aligned box (see :func:`box_chunk`)."""
    x0, y0, z0 = lo
    x1, y1, z1 = hi
    tu, tv = tile or TILE_M.get(_layer_name(layer), (1.0, 1.0))
    quads, uvs = [], []
    dx, dy, dz = x1 - x0, y1 - y0, z1 - z0
    table = {
        "x": ([[x0, y1, z0], [x0, y0, z0], [x0, y0, z1], [x0, y1, z1]], dy, dz),
        "X": ([[x1, y0, z0], [x1, y1, z0], [x1, y1, z1], [x1, y0, z1]], dy, dz),
        "y": ([[x0, y0, z0], [x1, y0, z0], [x1, y0, z1], [x0, y0, z1]], dx, dz),
        "Y": ([[x1, y1, z0], [x0, y1, z0], [x0, y1, z1], [x1, y1, z1]], dx, dz),
        "z": ([[x0, y1, z0], [x1, y1, z0], [x1, y0, z0], [x0, y0, z0]], dx, dy),
        "Z": ([[x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]], dx, dy),
    }
    for f in "xXyYzZ":
        if f in faces:
            q, w, h = table[f]
            quads.append(q)
            uvs.append([[0, h / tv], [w / tu, h / tv], [w / tu, 0], [0, 0]])
    return np.array(quads, float), np.array(uvs, float)


# ----------------------------------------------------------------------------------------------
# One block: curb, sidewalk, courtyard, buildings, kerbside furniture, parking spots.


class _Block:
    def __init__(self, route: Route, cfg: TownConfig, rng: np.random.Generator,
                 outer: np.ndarray, cell: tuple[int, int], centre: np.ndarray, h: float,
                 sidewalk: float, curb_h: float, route_tree: cKDTree, out: _Collector) -> None:
        self.route, self.cfg, self.rng = route, cfg, rng
        self.cell, self.centre, self.h = cell, centre, h
        self.sidewalk, self.curb_h = sidewalk, curb_h
        self.route_tree = route_tree
        self.c = out
        self.outer = subdivide_closed(outer, 8.0)
        self.stone = offset_closed(self.outer, cfg.curb_stone_m)
        self.inner = offset_closed(self.outer, sidewalk)
        self.inner_path = MplPath(self.inner)
        self.lights: list[np.ndarray] = []
        self.parking: list[ParkingSpot] = []
        self.footprints: list[np.ndarray] = []
        self.fp_centre: list[np.ndarray] = []
        self.fp_radius: list[float] = []
        gx, gy = route.grid_x, route.grid_y
        i, j = cell
        self.corners = np.array([[gx[i], gy[j]], [gx[i + 1], gy[j]], [gx[i + 1], gy[j + 1]],
                                 [gx[i], gy[j + 1]]])

    def z(self, xy: np.ndarray) -> np.ndarray:
        return self.route.ground_height(xy[..., 0], xy[..., 1])

    def build(self) -> None:
        self._slab()
        sides = self._sides()
        for side in sides:
            self._kerbside(side)
        for side in sides:
            self._buildings(side)
        self._courtyard()

    # -- slab -------------------------------------------------------------------------------
    def _slab(self) -> None:
        o, s, i = self.outer, self.stone, self.inner
        ch = self.curb_h
        zo, zs, zi = self.z(o), self.z(s), self.z(i)
        n = len(o)
        k1 = (np.arange(n) + 1) % n
        # Curb face (facing the road, i.e. right of the CCW outline), from below the road up.
        P = np.stack([np.c_[o, zo - 0.1], np.c_[o[k1], zo[k1] - 0.1], np.c_[o[k1], zo[k1] + ch],
                      np.c_[o, zo + ch]], 1)
        seg = np.linalg.norm(o[k1] - o, axis=1)
        cum = np.concatenate([[0], np.cumsum(seg)])[:-1]
        tu, tv = TILE_M["concrete"]
        vb = np.full(n, (ch + 0.1) / tv)
        UV = np.stack([np.stack([cum / tu, vb], -1), np.stack([(cum + seg) / tu, vb], -1),
                       np.stack([(cum + seg) / tu, 0 * vb], -1), np.stack([cum / tu, 0 * vb], -1)], 1)
        # Curb face and curb-stone ring are near-field detail (a pixel or less beyond ~75 m).
        self.c.quad(P, UV, LAYER["concrete"], Material.CURB, (0.95, 0.95, 0.95), detail=True)
        # Curb-stone ring and sidewalk ring: quads between consecutive rings, CCW from above.
        for ra, rb, za, zb, layer, mat, det in ((o, s, zo, zs, "concrete", Material.CURB, True),
                                                (s, i, zs, zi, "paving", Material.SIDEWALK, False)):
            P = np.stack([np.c_[ra, za + ch], np.c_[ra[k1], za[k1] + ch],
                          np.c_[rb[k1], zb[k1] + ch], np.c_[rb, zb + ch]], 1)
            tu, tv = TILE_M[layer]
            self.c.quad(P, np.stack([P[..., 0] / tu, -P[..., 1] / tv], -1), LAYER[layer], mat,
                        detail=det)
        # Courtyard: a fan from the centre (grass), 2 cm below the sidewalk level.
        c = self.centre
        zc = float(self.route.ground_height(c[0], c[1]))
        tris = np.stack([np.r_[c, zc + ch - 0.02][None].repeat(n, 0), np.c_[i, zi + ch - 0.02],
                         np.c_[i[k1], zi[k1] + ch - 0.02]], 1)
        tu, tv = TILE_M["grass"]
        uv = np.stack([tris[..., 0] / tu, -tris[..., 1] / tv], -1)
        self.c.add(tri_chunk(tris, uv, LAYER["grass"], Material.GRASS, (0.9, 0.95, 0.85)))

    # -- sides ------------------------------------------------------------------------------
    def _sides(self) -> list[dict]:
        """Split the outline at the four grid corners: per side the outer/inner vertex chains,
        their arc lengths, and whether the side faces the route."""
        o = self.outer
        n = len(o)
        near = [int(np.argmin(np.linalg.norm(o - c, axis=1))) for c in self.corners]
        sides = []
        for k in range(4):
            a, b = near[k], near[(k + 1) % 4]
            idx = np.arange(a, b + 1) if b >= a else np.r_[np.arange(a, n), np.arange(0, b + 1)]
            if len(idx) < 2:
                continue
            pts = o[idx]
            seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
            s = np.concatenate([[0], np.cumsum(seg)])
            d, _ = self.route_tree.query(pts[len(pts) // 2])
            sides.append({"outer": pts, "inner": self.inner[idx], "s": s,
                          "on_route": d < self.h + 2.0, "length": float(s[-1])})
        return sides

    @staticmethod
    def _at(side: dict, key: str, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points (N,2) and unit CCW tangents (N,2) of a side chain at arc lengths s (N,)."""
        pts, S = side[key], side["s"]
        s = np.clip(np.atleast_1d(np.asarray(s, float)), 0, S[-1])
        k = np.clip(np.searchsorted(S, s) - 1, 0, len(S) - 2)
        t = (s - S[k]) / np.maximum(S[k + 1] - S[k], 1e-9)
        d = pts[k + 1] - pts[k]
        p = pts[k] + t[:, None] * d
        return p, d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)

    # -- kerbside: lights, trees, parking, furniture -----------------------------------------
    def _kerbside(self, side: dict) -> None:
        rng, cfg = self.rng, self.cfg
        L = side["length"]
        margin = 7.0
        if L < 2 * margin + 4:
            return
        lo, hi = margin, L - margin
        # Street lights.
        sl = []
        s = lo + rng.uniform(0, cfg.street_light_spacing_m / 2)
        while s < hi:
            sl.append(s)
            s += cfg.street_light_spacing_m * rng.uniform(0.9, 1.1)
        occupied = list(sl)
        if sl:
            p, t = self._at(side, "outer", np.array(sl))
            nin = np.stack([-t[:, 1], t[:, 0]], -1)  # into the block
            for q, nn in zip(p + nin * 0.45, nin):
                T = _pose(q[0], q[1], float(self.z(q)) + self.curb_h, float(np.arctan2(-nn[1], -nn[0])))
                self.c.place("street_light", T)
                self.lights.append((T @ np.array([1.85, 0.0, 7.2, 1.0]))[:3])
        # Trees in pits.
        if rng.random() < cfg.tree_lined_probability:
            st = []
            s = lo + rng.uniform(2, cfg.tree_spacing_m)
            while s < hi:
                if all(abs(s - q) > 3.0 for q in occupied):
                    st.append(s)
                s += cfg.tree_spacing_m * rng.uniform(0.85, 1.15)
            occupied += st
            if st:
                p, t = self._at(side, "outer", np.array(st))
                nin = np.stack([-t[:, 1], t[:, 0]], -1)
                for q in p + nin * 1.1:
                    self._tree(q, pit=True)
        # Furniture.
        for _ in range(rng.poisson(cfg.furniture_per_100m * L / 100)):
            s = float(rng.uniform(lo, hi))
            if any(abs(s - q) < 2.0 for q in occupied):
                continue
            p, t = self._at(side, "outer", s)
            self._furniture(p[0], t[0], np.array([-t[0, 1], t[0, 0]]))
            occupied.append(s)
        # Parking spots along the kerb (in the road, 1.15 m from the curb).
        ss = []
        s = lo + 2.0
        while s < hi - 2.0:
            ss.append(s)
            s += cfg.parking_spacing_m * rng.uniform(0.95, 1.1)
        if ss:
            p, t = self._at(side, "outer", np.array(ss))
            nin = np.stack([-t[:, 1], t[:, 0]], -1)
            c = p - nin * 1.15
            d, k = self.route_tree.query(c)
            for n in range(len(c)):
                yaw = float(np.arctan2(-t[n, 1], -t[n, 0]))  # the near lane flows against the tangent
                if d[n] < self.h + 1.0:
                    lat = float(np.dot(c[n] - self.route.xy[k[n]], self.route.normal[k[n]]))
                    self.parking.append(ParkingSpot(float(c[n, 0]), float(c[n, 1]), yaw,
                                                    float(self.route.s[k[n]]), 1 if lat > 0 else -1))
                else:
                    self.parking.append(ParkingSpot(float(c[n, 0]), float(c[n, 1]), yaw,
                                                    float("nan"), 0))

    def _tree(self, p: np.ndarray, pit: bool) -> None:
        rng = self.rng
        z0 = float(self.z(p)) + self.curb_h
        yaw = float(rng.uniform(0, 2 * np.pi))
        sxy = rng.uniform(0.75, 1.25)
        T = _pose(p[0], p[1], z0, yaw) @ np.diag([sxy, sxy, sxy * rng.uniform(0.85, 1.2), 1.0])
        tint = rng.uniform(0.85, 1.1, 3)
        self.c.place(f"tree_{int(rng.integers(N_TREE_VARIANTS))}", T, tint, float(rng.random()))
        if pit:  # dark soil square around the trunk
            c, s_ = np.cos(yaw), np.sin(yaw)
            sq = np.array([[-0.6, -0.6], [0.6, -0.6], [0.6, 0.6], [-0.6, 0.6]])
            P = sq @ np.array([[c, s_], [-s_, c]]) + p
            zz = self.z(P) + self.curb_h + 0.01
            self.c.quad(np.c_[P, zz], P / TILE_M["soil"][0], LAYER["soil"], Material.GRASS,
                        (0.9, 0.85, 0.8), detail=True)

    def _furniture(self, p: np.ndarray, t: np.ndarray, nin: np.ndarray) -> None:
        rng = self.rng
        kind = str(rng.choice(["bench", "bin", "bollards", "hydrant", "bus_stop", "post_box"],
                              p=[0.25, 0.25, 0.2, 0.12, 0.08, 0.1]))
        yaw = float(np.arctan2(t[1], t[0]))
        inset = {"bench": 2.0, "bin": 0.5, "bollards": 0.4, "hydrant": 0.5, "bus_stop": 2.0,
                 "post_box": 0.6}[kind]
        q = p + nin * inset
        T = _pose(q[0], q[1], float(self.z(q)) + self.curb_h, yaw)
        tint = (1.0, 1.0, 1.0)
        if kind == "bin":
            tint = [(0.2, 0.4, 0.2), (0.3, 0.3, 0.32), (0.6, 0.5, 0.1)][int(rng.integers(3))]
        elif kind == "post_box":
            tint = (0.1, 0.2, 0.6) if rng.random() < 0.5 else (0.85, 0.7, 0.05)
        self.c.place(kind, T, tint)

    # -- buildings --------------------------------------------------------------------------
    def _buildings(self, side: dict) -> None:
        rng, cfg = self.rng, self.cfg
        L = side["length"]
        s = float(rng.uniform(0, 4))
        while s < L - 6:
            w = float(rng.uniform(*cfg.building_width_m))
            if s + w > L:
                w = L - s
                if w < 7:
                    break
            ab, _ = self._at(side, "inner", np.array([s, s + w]))
            a, b = ab
            chord = b - a
            cl = float(np.linalg.norm(chord))
            if cl < 6:
                s += 2
                continue
            u = chord / cl
            nin = np.array([-u[1], u[0]])
            S = side["s"]
            m = (S > s) & (S < s + w)
            pts = side["inner"][m]
            if len(pts) and np.abs((pts - a) @ nin).max() > 0.4:  # sidewalk not straight here
                s += 2
                continue
            sb = float(rng.uniform(*cfg.setback_m))
            A, B = a + nin * sb, b + nin * sb
            placed = False
            for depth in (float(rng.uniform(*cfg.building_depth_m)), 8.0):
                fp = np.array([A, B, B + nin * depth, A + nin * depth])
                if self._free(fp):
                    placed = True
                    break
            if not placed:
                s += 2
                continue
            self.footprints.append(fp)
            self.fp_centre.append(fp.mean(0))
            self.fp_radius.append(float(np.sqrt(((fp - fp.mean(0)) ** 2).sum(1).max())))
            self._building(fp, side["on_route"], sb)
            s += w
            if rng.random() < cfg.gap_probability:
                gap = float(rng.uniform(*cfg.gap_m))
                if gap > 4:
                    g, t = self._at(side, "inner", s + gap / 2)
                    self._tree(g[0] + np.array([-t[0, 1], t[0, 0]]) * rng.uniform(2, 5), pit=False)
                s += gap
            else:
                s += float(rng.uniform(0.0, 0.5))

    def _free(self, fp: np.ndarray) -> bool:
        """Footprint inside the sidewalk's inner edge and clear of the other buildings."""
        if not self.inner_path.contains_points(np.vstack([fp, fp.mean(0, keepdims=True)])).all():
            return False
        if not self.footprints:
            return True
        c = fp.mean(0)
        r = float(np.sqrt(((fp - c) ** 2).sum(1).max()))
        C = np.array(self.fp_centre)
        near = np.flatnonzero(np.sqrt(((C - c) ** 2).sum(1)) < r + np.array(self.fp_radius) + 0.3)
        return not any(_obb_overlap(fp, self.footprints[k], 0.3) for k in near)

    def _building(self, fp: np.ndarray, on_route: bool, setback: float) -> None:
        """A box building with a styled street facade, side/back walls, roof, cornice,
        and a ground-floor shop (sign board, awning, blade sign) or a residential entrance."""
        rng, cfg, col = self.rng, self.cfg, self.c
        A, B, C, D = fp
        zb = float(self.z(fp).min()) + self.curb_h - 0.25
        n_up = int(rng.integers(cfg.storeys[0], cfg.storeys[1] + 1))
        g_h = cfg.ground_floor_m + 0.25
        top = zb + g_h + n_up * cfg.storey_m
        style = str(rng.choice(["brick_windows_a", "brick_windows_b", "plaster_windows_a",
                                "plaster_windows_b", "office_windows"],
                               p=[0.22, 0.18, 0.25, 0.2, 0.15]))
        if style.startswith("plaster"):
            tint = np.clip(rng.uniform(0.6, 1.05, 3) * np.array([1.0, 0.95, 0.85]), 0, 1)
        elif style == "office_windows":
            tint = rng.uniform(0.8, 1.0, 3)
        else:
            tint = rng.uniform(0.85, 1.05, 3)
        shop = rng.random() < (cfg.shop_probability if on_route else cfg.shop_probability * 0.6)
        if shop:
            ground = "shopfront_a" if rng.random() < 0.5 else "shopfront_b"
        else:
            ground = "residential_ground" if style != "office_windows" else "shopfront_a"
        bhash = float(rng.random())  # per-building key: lit windows at night
        w = float(np.linalg.norm(B - A))
        nb = max(1, int(round(w / TILE_M[style][0])))
        ng = max(1, int(round(w / TILE_M[ground][0])))
        zg = zb + g_h
        # Street facade: ground floor and upper storeys (v = 0 at the top of each band).
        col.quad([[*A, zb], [*B, zb], [*B, zg], [*A, zg]],
                 [[0, g_h / cfg.ground_floor_m], [ng, g_h / cfg.ground_floor_m], [ng, 0], [0, 0]],
                 LAYER[ground], Material.FACADE, tint, bhash)
        col.quad([[*A, zg], [*B, zg], [*B, top], [*A, top]], [[0, n_up], [nb, n_up], [nb, 0], [0, 0]],
                 LAYER[style], Material.FACADE, tint, bhash + 1.0)
        # Side and back walls: windows on some, plain walls otherwise.
        windows_on_sides = rng.random() < 0.4
        for p0, p1 in ((B, C), (C, D), (D, A)):
            ww = float(np.linalg.norm(p1 - p0))
            P = [[*p0, zb], [*p1, zb], [*p1, top], [*p0, top]]
            if windows_on_sides and ww > 5:
                nbs = max(1, int(round(ww / 3.0)))
                v_b = n_up + g_h / cfg.storey_m
                col.quad(P, [[0, v_b], [nbs, v_b], [nbs, 0], [0, 0]], LAYER[style],
                         Material.FACADE, tint, bhash + 2.0)
            else:
                layer = "brick_plain" if style.startswith("brick") else "side_wall"
                tu, tv = TILE_M[layer]
                col.quad(P, [[0, (top - zb) / tv], [ww / tu, (top - zb) / tv], [ww / tu, 0], [0, 0]],
                         LAYER[layer], Material.WALL, tint if layer == "side_wall" else (1, 1, 1))
        # Roof (CCW seen from above).
        P = np.array([[*B, top], [*C, top], [*D, top], [*A, top]])
        tu, tv = TILE_M["roof"]
        col.quad(P, np.stack([P[:, 0] / tu, -P[:, 1] / tv], -1), LAYER["roof"], Material.ROOF)
        u = (B - A) / w
        nin = np.array([-u[1], u[0]])
        yaw = float(np.arctan2(u[1], u[0]))
        # Cornice: a slab protruding over the street face at the top.
        col.box((-0.25, -0.35, -0.45), (w + 0.25, 0.3, 0.0), LAYER["concrete"], Material.WALL,
                (0.85, 0.85, 0.82), _pose(A[0], A[1], top, yaw), faces="xXyzZ", detail=True)
        if rng.random() < 0.5:  # rooftop plant box
            q = A + u * rng.uniform(2, max(w - 4, 2.5)) + nin * rng.uniform(3, 7)
            col.box((0, 0, 0), (rng.uniform(1.5, 3), rng.uniform(1.5, 3), rng.uniform(1, 2.2)),
                    LAYER["metal"], Material.METAL, (0.7, 0.7, 0.7), _pose(q[0], q[1], top, yaw),
                    faces="xXyYZ", detail=True)
        T0 = _pose(A[0], A[1], zb, yaw)  # local frame: x along the facade, y into the building
        if shop:
            self._shop_front(T0, w, g_h, setback)
        elif setback > 1.5 and rng.random() < 0.6:  # front hedge
            hd = min(setback - 0.3, 1.0)
            col.box((0.5, -hd - 0.2, 0.2), (w - 0.5, -0.35, 1.2), LAYER["hedge"], Material.HEDGE,
                    (0.22, 0.38, 0.14), T0, faces="xXyZ")

    def _shop_front(self, T0: np.ndarray, w: float, g_h: float, setback: float) -> None:
        """Fascia sign (shop-sign atlas cell), optional awning and blade sign, in the facade's
        local frame T0 (x along the facade, -y towards the street)."""
        rng, col = self.rng, self.c
        sw = min(w * rng.uniform(0.5, 0.85), 9.0)
        x0 = float(rng.uniform(0.3, max(w - sw - 0.3, 0.31)))
        atlas = "shop_signs_a" if rng.random() < 0.5 else "shop_signs_b"
        cell = int(rng.integers(16))
        cu, cv = (cell % 4) / 4, (cell // 4) / 4
        z0, z1 = g_h - 0.9, g_h - 0.25
        col.quad([[x0, -0.12, z0], [x0 + sw, -0.12, z0], [x0 + sw, -0.12, z1], [x0, -0.12, z1]],
                 [[cu + 0.005, cv + 0.245], [cu + 0.245, cv + 0.245], [cu + 0.245, cv + 0.005],
                  [cu + 0.005, cv + 0.005]], LAYER[atlas], Material.SHOP_SIGN, T=T0, detail=True)
        col.box((x0 - 0.05, -0.12, z0 - 0.05), (x0 + sw + 0.05, -0.02, z1 + 0.05), LAYER["metal"],
                Material.METAL, (0.2, 0.2, 0.2), T0, faces="xXZz", detail=True)
        if rng.random() < 0.45 and setback + self.sidewalk > 1.6:
            tint = [(0.7, 0.1, 0.1), (0.1, 0.4, 0.15), (0.15, 0.2, 0.6), (0.8, 0.6, 0.1)][
                int(rng.integers(4))]
            za, zc = g_h - 1.0, g_h - 1.6
            dep = min(1.4, setback + self.sidewalk - 0.3)
            top_q = np.array([[x0 + sw, 0.0, za], [x0 + sw, -dep, zc], [x0, -dep, zc], [x0, 0.0, za]])
            uvt = np.array([[sw, 0], [sw, 1], [0, 1], [0, 0]], float)
            col.quad(top_q, uvt, LAYER["awning"], Material.AWNING, tint, T=T0, detail=True)
            col.quad(top_q[::-1], uvt[::-1], LAYER["awning"], Material.AWNING, tint, T=T0,
                     detail=True)
            col.quad([[x0, -dep, zc - 0.3], [x0 + sw, -dep, zc - 0.3], [x0 + sw, -dep, zc],
                      [x0, -dep, zc]], [[0, 1], [sw, 1], [sw, 0.88], [0, 0.88]], LAYER["awning"],
                     Material.AWNING, tint, T=T0, detail=True)
        if rng.random() < 0.3:  # a projecting blade sign, two-sided
            cell = int(rng.integers(16))
            cu, cv = (cell % 4) / 4, (cell // 4) / 4
            bx = float(rng.uniform(0.5, w - 0.5))
            P = np.array([[bx, -0.1, g_h + 0.4], [bx, -1.1, g_h + 0.4], [bx, -1.1, g_h + 1.4],
                          [bx, -0.1, g_h + 1.4]])
            UV = np.array([[cu + 0.01, cv + 0.24], [cu + 0.24, cv + 0.24], [cu + 0.24, cv + 0.01],
                           [cu + 0.01, cv + 0.01]])
            col.quad(P, UV, LAYER["shop_signs_b"], Material.SHOP_SIGN, T=T0, detail=True)
            col.quad(P[::-1], UV[::-1], LAYER["shop_signs_b"], Material.SHOP_SIGN, T=T0, detail=True)

    def _courtyard(self) -> None:
        """A few trees and bushes in the block interior (seen through gaps)."""
        rng = self.rng
        lo, hi = self.inner.min(0), self.inner.max(0)
        deep = offset_closed(self.inner, 3.0)
        for _ in range(int(rng.integers(2, 7))):
            p = rng.uniform(lo, hi)
            if not points_in_polygon(p[None], deep)[0]:
                continue
            if any(np.linalg.norm(p - fp.mean(0)) < 10 for fp in self.footprints):
                continue
            if rng.random() < 0.6:
                self._tree(p, pit=False)
            else:
                z0 = float(self.z(p)) + self.curb_h
                T = _pose(p[0], p[1], z0 + 0.4, float(rng.uniform(0, 6.3)), rng.uniform(0.7, 1.3))
                self.c.place(f"bush_{int(rng.integers(N_BUSH_VARIANTS))}", T, (0.25, 0.38, 0.15))


def _sign_post(cell: int, height: float) -> np.ndarray:
    """A pole with a sign plate (atlas cell 0..15 of the 'signs' layer) facing -x (towards a
    viewer at -x); the plate centre is at ``height``. Object frame at the pole's foot."""
    cu, cv = (cell % 4) / 4, (cell // 4) / 4
    pole = prism_chunk(0.04, 0.04, -0.05, height + 0.35, 6, LAYER["metal"], Material.METAL,
                       (0.6, 0.6, 0.62), cap=False)
    hs = 0.33 if cell < 10 else 0.45
    vs = 0.33 if cell < 10 else 0.16
    vmin, vmax = (0.005, 0.245) if cell < 10 else (0.085, 0.165)
    P = np.array([[[-0.06, hs, height - vs], [-0.06, -hs, height - vs], [-0.06, -hs, height + vs],
                   [-0.06, hs, height + vs]]])
    UV = np.array([[[cu + 0.005, cv + vmax], [cu + 0.245, cv + vmax], [cu + 0.245, cv + vmin],
                    [cu + 0.005, cv + vmin]]])
    face = quad_chunk(P, UV, LAYER["signs"], Material.SIGN)
    back = box_chunk(np.array([-0.055, -hs, height - vs]), np.array([-0.035, hs, height + vs]),
                     LAYER["metal"], Material.METAL, (0.5, 0.5, 0.5), faces="X")
    return np.concatenate([pole, face, back])


# ----------------------------------------------------------------------------------------------
# Lane markings and intersection furniture.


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


def _strip(route: Route, col: _Collector, p: np.ndarray, n: np.ndarray, lat: float,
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


def _local_poly(route: Route, col: _Collector, origin: np.ndarray, fwd: np.ndarray,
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


def _markings(route: Route, col: _Collector, streets: list[Street], node_kind: dict, h: float,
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
            simp = _simplify(pts, 0.01)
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


def _intersection_furniture(route: Route, cfg: TownConfig, col: _Collector,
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
            T = _pose(p[0], p[1], float(route.ground_height(p[0], p[1])) + ch, yaw)
            col.place("traffic_light" if signal else f"sign_{0 if rng.random() < 0.6 else 1}", T)
            if rng.random() < 0.5:  # street-name plate on the corner, facing across the arm
                q = xy + v * (h + 1.0) - right * (h + sw * 0.5)
                T = _pose(q[0], q[1], float(route.ground_height(q[0], q[1])) + ch, yaw + np.pi / 2)
                col.place(f"sign_{10 + int(rng.integers(6))}", T)
            if rng.random() < 0.25:  # a speed limit / warning / parking sign further along
                q = xy + v * (h + rng.uniform(20, 35)) + right * (h + 0.5)
                T = _pose(q[0], q[1], float(route.ground_height(q[0], q[1])) + ch, yaw)
                col.place(f"sign_{int(rng.choice([2, 3, 4, 5, 6, 7, 8]))}", T)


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


# ----------------------------------------------------------------------------------------------
# Per-trial dynamic scene.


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


class Scene:
    """The objects of one trial. Build with :meth:`Town.trial_scene`."""

    def __init__(self, town: Town, trial_seed: int, condition: Condition,
                 ego: Trajectory | None) -> None:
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

    # -- parked cars -------------------------------------------------------------------------
    def _parked(self, rng: np.random.Generator, cond: Condition, ego: Trajectory | None
                ) -> list[Instance]:
        route = self.town.route
        out = []
        for k, spot in enumerate(self.town.parking):
            r = rng.random()
            kind = CAR_KINDS[int(rng.choice(4, p=[0.4, 0.3, 0.2, 0.1]))]
            color = _car_colors(rng, 1)[0]
            jitter = rng.normal(0, [0.08, 0.05])
            if r >= cond.parked_car_density:
                continue
            if spot.route_side < 0:  # the ego's kerb: only where its lane leaves room
                if ego is None:
                    continue
                m = np.abs(route.s - spot.route_u) < 12.0
                if not (m.any() and ego.lateral_offset[m].min() > -route.road_half_width_m + 3.3):
                    continue
            yaw = spot.yaw + jitter[1]
            fx, fy = np.cos(spot.yaw), np.sin(spot.yaw)
            x = spot.x + jitter[0] * fx
            y = spot.y + jitter[0] * fy
            out.append(Instance(kind, _ground_pose(route, x, y, yaw), tuple(color), uid=k))
        return out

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
                     radius_m: float | None = None) -> list[Instance]:
        """All objects at time t_ns; with near_xy (2,) and radius_m only those within radius_m
        of near_xy (much faster: pass the camera position and the render radius)."""
        t = (int(t_ns) - self.start_ns) / 1e9
        c = None if near_xy is None or radius_m is None else np.asarray(near_xy, float)[:2]
        if c is None:
            out = list(self.parked)
        else:
            d = np.hypot(self._parked_xy[:, 0] - c[0], self._parked_xy[:, 1] - c[1]) \
                if len(self.parked) else np.zeros(0)
            out = [self.parked[k] for k in np.flatnonzero(d < radius_m)]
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
        if not active:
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


def ground_poses(route: Route, x: np.ndarray, y: np.ndarray, yaw: np.ndarray,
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
