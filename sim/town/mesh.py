"""The static mesh's vocabulary and building blocks: the vertex format, materials and their
properties, draw groups and shading classes, and mesh chunks ((V, 14) float32 arrays of
non-indexed triangles: triangles, quads, boxes, prisms, blobs, transformed and instanced copies).
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np

from ..textures import LAYERS, TILE_M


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
    tu, tv = TILE_M.get(layer_name(layer), (1.0, 1.0))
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
    tu, tv = TILE_M.get(layer_name(layer), (1.0, 1.0))
    # uv from position (triplanar-ish: x/y around, z up) avoids a seam through the crown.
    uv = np.stack([(p[:, 0] + p[:, 1] * 0.7) / tu, -p[:, 2] / tv + p[:, 1] * 0.3 / tv], -1)
    return tri_chunk(p[f], uv[f], layer, mat, tint, aux, vn[f])


def layer_name(layer: int) -> str:
    return LAYERS[layer]


def yaw_pose(x: float, y: float, z: float, yaw: float, scale: float | np.ndarray = 1.0
             ) -> np.ndarray:
    """4x4 transform: rotation about z by yaw, then translation; optional scale."""
    T = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    T[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.diag(np.broadcast_to(scale, 3))
    T[:3, 3] = (x, y, z)
    return T


def box_quads(lo: np.ndarray, hi: np.ndarray, layer: int, tile: tuple[float, float] | None,
              faces: str) -> tuple[np.ndarray, np.ndarray]:
    """Quads (M,4,3) and uv (M,4,2) of an axis-aligned box (see :func:`box_chunk`)."""
    x0, y0, z0 = lo
    x1, y1, z1 = hi
    tu, tv = tile or TILE_M.get(layer_name(layer), (1.0, 1.0))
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
