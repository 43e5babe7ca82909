"""Map change over time: how a later trial's town differs from the mapped one (trial 0's).

A trial with ``changes`` (:class:`MapChanges`, the ``changes`` group of a trial in sim/config.py)
sees the town of the mapping trial with, drawn from the trial's seed:

* repainted facades: a share of the buildings get a new wall colour on every facade (half of them
  a new facade family, i.e. other windows and walls, on their upper storeys and windowed walls);
* removed signs: a share of the sign posts (stop and yield signs, street-name plates, roadside
  signs) are gone;
* added signs: new roadside sign posts on the sidewalk beside parking spots of the route;
* construction fences: a fence closing a parking spot of the route's left kerb (its car gone);
* moved parked cars: the parked cars are the mapping trial's, except at a share of the spots,
  where this trial draws its own (another car, none, or a car where the map had none).

The static mesh keeps its layout: a repaint rewrites the triangles' tint and texture layer, a
removal collapses the triangles to a point; fences and new signs are instances drawn with the
dynamic objects. So a trial without a change renders the mapped town exactly.

Change-mask bits (per triangle of the mesh, per instance, and per pixel of the change mask):
:data:`~da4ad.sim.town.records.CHANGED_NOW` (1): the surface belongs to something the map did not see (a repainted facade,
a new sign, a fence, a parked car not in the map); :data:`~da4ad.sim.town.records.CHANGED_MAP` (2): the surface belongs to
something the map saw that has changed or gone since (a repainted facade, a removed sign, a map
parked car that is not there any more).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial import cKDTree

from da4ad.io.errors import InputError

from ..textures import LAYER, LAYERS
from .batching import static_templates
from .blocks import facade_tint
from .config import FACADES, MapChanges
from .markings import ROADSIDE_SIGNS
from .mesh import box_chunk, Material, yaw_pose
from .objects import contact_shadow
from .records import CHANGED_MAP, CHANGED_NOW, Instance, StaticMesh

if TYPE_CHECKING:
    from .build import Town

FENCE_KIND = "construction_fence"


@dataclass(frozen=True)
class ChangeSet:
    """What a changed town (:meth:`Town.changed <da4ad.sim.town.build.Town.changed>`) differs in.

    map_vertices: the mapped town's static vertices (same layout as the changed mesh); now_flags,
    map_flags: (V/3,) uint8 change-mask bits per triangle of the changed and of the mapped mesh;
    added: fences and new signs (instances, ``changed`` = CHANGED_NOW); closed_spots: parking spot
    indices a fence takes; counts: how many of each change were drawn."""

    changes: MapChanges
    map_vertices: np.ndarray
    now_flags: np.ndarray
    map_flags: np.ndarray
    added: tuple[Instance, ...]
    closed_spots: frozenset[int]
    counts: dict[str, int]


def apply_changes(town: Town, changes: MapChanges, seed: int) -> Town:
    """The town ``town`` (a mapped town, not itself changed) as a trial with ``changes`` sees it,
    deterministic in (town seed, ``seed``)."""
    if town.change is not None:
        raise InputError("town.changed: this town is a changed one already; change the mapped town")
    rng = np.random.default_rng([town.seed, int(seed), 47])
    mesh = town.mesh
    objects = mesh.objects if mesh.objects is not None else np.full(mesh.triangles, -1, np.int32)
    kinds = np.array(town.objects + ["none"])  # index -1 -> "none"
    tri_kind = kinds[objects]
    verts = mesh.vertices.copy()
    tris = verts.reshape(-1, 3, verts.shape[1])
    now_flags = np.zeros(len(tris), np.uint8)
    map_flags = np.zeros(len(tris), np.uint8)
    by_object = _triangles_by_object(objects)

    buildings = np.array(sorted({int(o) for o in np.unique(objects[tri_kind == "building"])}), int)
    n_paint = int(round(changes.repainted_facades * len(buildings)))
    for obj in rng.choice(buildings, n_paint, replace=False) if n_paint else []:
        idx = by_object[int(obj)]
        _repaint(tris, idx, rng, town)
        now_flags[idx] |= CHANGED_NOW | CHANGED_MAP
        map_flags[idx] |= CHANGED_NOW | CHANGED_MAP

    signs = np.array(sorted({int(o) for o in np.unique(objects[tri_kind == "sign"])}), int)
    n_gone = int(round(changes.removed_signs * len(signs)))
    for obj in rng.choice(signs, n_gone, replace=False) if n_gone else []:
        idx = by_object[int(obj)]
        tris[idx, :, 0:3] = tris[idx, :1, 0:3]  # a point: no fragments, same layout
        map_flags[idx] |= CHANGED_MAP

    route = town.route
    spots = town.parking
    left = [k for k, s in enumerate(spots) if s.route_side > 0]
    on_route = [k for k, s in enumerate(spots) if s.route_side != 0]
    n_fence = min(changes.construction_fences, len(left))
    fence_spots = [int(k) for k in rng.choice(left, n_fence, replace=False)] if n_fence else []
    added: list[Instance] = []
    for n, k in enumerate(fence_spots):
        s = spots[k]
        added.append(Instance(FENCE_KIND, _pose(town, s.x, s.y, s.yaw), (1.0, 1.0, 1.0), uid=500_000 + n,
                              changed=CHANGED_NOW))
    free = [k for k in on_route if k not in set(fence_spots)]
    n_new = min(int(round(changes.added_signs * len(signs))), len(free))
    ch = route.config.curb_height_m
    for n, k in enumerate(rng.choice(free, n_new, replace=False) if n_new else []):
        s = spots[int(k)]
        f = np.array([np.cos(s.yaw), np.sin(s.yaw)])
        nin = np.array([f[1], -f[0]])  # into the block (the spot's kerb is on its right)
        q = np.array([s.x, s.y]) + nin * (1.15 + 0.5) + f * rng.uniform(-2.0, 2.0)
        T = yaw_pose(q[0], q[1], float(route.ground_height(q[0], q[1])) + ch, s.yaw)
        added.append(Instance(f"sign_{int(rng.choice(list(ROADSIDE_SIGNS)))}", T, (1.0, 1.0, 1.0),
                              uid=510_000 + n, changed=CHANGED_NOW))
    counts = {"repainted_buildings": n_paint, "removed_signs": n_gone, "added_signs": n_new,
              "construction_fences": n_fence}
    new_mesh = StaticMesh(verts, mesh.tiles, mesh.bounds, mesh.ranges, mesh.objects)
    change = ChangeSet(changes, mesh.vertices, now_flags, map_flags, tuple(added), frozenset(fence_spots), counts)
    return replace(town, mesh=new_mesh, templates={**town.templates, **change_templates(town.seed)},
                   change=change, stats={**town.stats, **{f"changed_{k}": v for k, v in counts.items()}})


def _triangles_by_object(objects: np.ndarray) -> dict[int, np.ndarray]:
    order = np.argsort(objects, kind="stable")
    ids, start = np.unique(objects[order], return_index=True)
    bounds = np.r_[start, len(order)]
    return {int(i): order[bounds[n]:bounds[n + 1]] for n, i in enumerate(ids) if i >= 0}


def _repaint(tris: np.ndarray, idx: np.ndarray, rng: np.random.Generator, town: Town) -> None:
    """New wall colour on a building's facade triangles ``idx``; half the time a new facade family
    on the upper storeys and windowed walls (the layers of FACADES)."""
    cfg = town.config
    layers = tris[idx, 0, 8].astype(int)
    upper = np.isin(layers, [LAYER[f] for f in FACADES])
    family = LAYERS[int(np.bincount(layers[upper]).argmax())] if upper.any() else FACADES[2]
    if rng.random() < 0.5:
        family = str(rng.choice([f for f in FACADES if f != family]))
        tris[idx[upper], :, 8] = LAYER[family]
    old = tris[idx[0], 0, 10:13].astype(float)
    tint = facade_tint(rng, family) * np.asarray(cfg.facade_tint)
    for _ in range(20):  # a repaint shows: at least 0.15 from the old colour in one channel
        if np.abs(tint - old).max() >= 0.15:
            break
        tint = facade_tint(rng, family) * np.asarray(cfg.facade_tint)
    tris[idx, :, 10:13] = tint


def _pose(town: Town, x: float, y: float, yaw: float) -> np.ndarray:
    from .scene import ground_poses
    return ground_poses(town.route, x, y, yaw)[0]


def change_templates(seed: int) -> dict[str, np.ndarray]:
    """Templates of what changes add: the construction fence and the sign posts (as in the town)."""
    out = {k: v for k, v in static_templates(seed).items() if k.startswith("sign_")}
    out[FENCE_KIND] = fence_template()
    return out


def fence_template() -> np.ndarray:
    """A construction fence around a parking spot (object frame: x along the kerb, +y towards the
    road): mesh panels on concrete feet along the road side and across both ends, a red warning
    board at hip height, a contact shadow."""
    grey, red, foot = (0.78, 0.8, 0.8), (0.85, 0.12, 0.08), (0.7, 0.7, 0.68)
    parts = []
    for lo, hi in (((-2.9, 0.97, 0.12), (2.9, 1.03, 2.0)), ((-2.93, -0.9, 0.12), (-2.87, 1.0, 2.0)),
                   ((2.87, -0.9, 0.12), (2.93, 1.0, 2.0))):
        parts.append(box_chunk(np.array(lo), np.array(hi), LAYER["metal"], Material.METAL, grey))
        board_lo = (lo[0] - 0.01, lo[1] - 0.01, 0.85)
        board_hi = (hi[0] + 0.01, hi[1] + 0.01, 1.15)
        parts.append(box_chunk(np.array(board_lo), np.array(board_hi), LAYER["awning"], Material.METAL, red,
                               faces="xXyY"))
    for x, y in ((-2.9, 1.0), (0.0, 1.0), (2.9, 1.0), (-2.9, -0.9), (2.9, -0.9)):
        parts.append(box_chunk(np.array([x - 0.3, y - 0.12, 0.0]), np.array([x + 0.3, y + 0.12, 0.14]),
                               LAYER["concrete"], Material.METAL, foot, faces="xXyYZ"))
    parts.append(contact_shadow(-3.0, 3.0, -1.0, 1.1))
    return np.concatenate(parts)


def points_on_changed(points: np.ndarray, town: Town, map_parked: list[Instance], tol_m: float = 0.05) -> np.ndarray:
    """(N,) bool: which world points (N, 3) (map keypoints, e.g.) lie within ``tol_m`` of something
    the map saw that has changed or gone (CHANGED_MAP): a repainted facade, a removed sign (the
    mapped town's triangles of ``town.change``), or a parked car of ``map_parked`` flagged so (its
    template's box). ``town``: a changed town."""
    change = town.change
    if change is None:
        raise InputError("changed points: the town has no map changes (Town.changed)")
    P = np.asarray(points, float).reshape(-1, 3)
    out = np.zeros(len(P), bool)
    tris = change.map_vertices.reshape(-1, 3, change.map_vertices.shape[1])[
        (change.map_flags & CHANGED_MAP) > 0, :, 0:3].astype(float)
    if len(tris) and len(P):
        centre = tris.mean(1)
        reach = np.linalg.norm(tris - centre[:, None], axis=2).max(1)  # circumscribing radius about the centroid
        tree = cKDTree(centre)
        for i, cand in enumerate(tree.query_ball_point(P, float(reach.max()) + tol_m)):
            if cand:
                c = np.asarray(cand)
                c = c[np.linalg.norm(centre[c] - P[i], axis=1) <= reach[c] + tol_m]
                out[i] = bool(len(c)) and float(_point_triangle_distance(P[i], tris[c]).min()) <= tol_m
    for inst in map_parked:
        if not inst.changed & CHANGED_MAP:
            continue
        v = town.templates[inst.kind][:, 0:3]
        lo, hi = v.min(0) - tol_m, v.max(0) + tol_m
        local = (P - inst.T_world_object[:3, 3]) @ np.linalg.inv(inst.T_world_object[:3, :3]).T
        out |= ((local >= lo) & (local <= hi)).all(1)
    return out


def _point_triangle_distance(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """(M,) distance from point p (3,) to triangles (M, 3, 3): the closest point by region tests
    (Ericson, Real-Time Collision Detection, 5.1.5), vectorized."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = (ab * ap).sum(1), (ac * ap).sum(1)
    bp = p - b
    d3, d4 = (ab * bp).sum(1), (ac * bp).sum(1)
    cp = p - c
    d5, d6 = (ab * cp).sum(1), (ac * cp).sum(1)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        v, w = vb / denom, vc / denom
        q = a + ab * v[:, None] + ac * w[:, None]  # inside the face
        t_ab = d1 / (d1 - d3)
        t_ac = d2 / (d2 - d6)
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
    q = np.where(((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0))[:, None], b + (c - b) * t_bc[:, None], q)
    q = np.where(((vb <= 0) & (d2 >= 0) & (d6 <= 0))[:, None], a + ac * t_ac[:, None], q)
    q = np.where(((vc <= 0) & (d1 >= 0) & (d3 <= 0))[:, None], a + ab * t_ab[:, None], q)
    q = np.where(((d6 >= 0) & (d5 <= d6))[:, None], c, q)
    q = np.where(((d3 >= 0) & (d4 <= d3))[:, None], b, q)
    q = np.where(((d1 <= 0) & (d2 <= 0))[:, None], a, q)
    q = np.where(np.isfinite(q), q, a)  # degenerate triangles: their first vertex
    return np.linalg.norm(q - p, axis=1)
