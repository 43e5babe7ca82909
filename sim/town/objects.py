"""Dynamic object templates (object frame: x forward, y left, z up, origin on the ground): cars,
pedestrians, their low-polygon versions and contact shadows.
"""

from __future__ import annotations

import numpy as np

from ..textures import CAR_REGIONS, LAYER
from .mesh import box_chunk, Material, quad_chunk, tri_chunk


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
    outline, width, wr, belt = _CAR_SHAPES[kind]
    prof = np.array(outline, float)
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
            disc: list[list[list[float]]] = []
            disc_uv: list[np.ndarray] = []
            for k in range(n):
                p0 = [wx, y_out, wr]
                p1 = [rim[k, 0], y_out, rim[k, 1]]
                p2 = [rim[k + 1, 0], y_out, rim[k + 1, 1]]
                disc.append([p0, p1, p2] if side < 0 else [p0, p2, p1])
                disc_uv.append(_uv_region("tyre", np.array([0.5, 0.5 + 0.5 * np.cos(ang[k]),
                                                        0.5 + 0.5 * np.cos(ang[k + 1])]),
                                      np.array([0.5, 0.5 - 0.5 * np.sin(ang[k]),
                                                0.5 - 0.5 * np.sin(ang[k + 1])])))
            chunks.append(tri_chunk(np.array(disc), np.array(disc_uv), lay, mat))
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
    outline, width, _, belt = _CAR_SHAPES[kind]
    prof = np.array(outline, float)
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
