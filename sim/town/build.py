"""The town: :class:`Town` and :func:`build_town` (the street network, the road surface, blocks,
markings and intersection furniture, the ground skirt, sorted into tiles) and
:func:`town_from_mesh` (a town of given triangles, for tests)."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial import cKDTree

from da4ad.io.errors import InputError

from ..conditions import Condition
from ..route import Route, RouteConfig
from ..textures import LAYER, TILE_M, TextureSet, build_textures
from ..trajectory import Trajectory
from .batching import Collector, static_templates
from .blocks import Block
from .config import TownConfig
from .markings import intersection_furniture, lane_markings
from .mesh import (AUX_INTERSECTION, GROUP_BRANCH, GROUP_DETAIL, GROUP_FOLIAGE, GROUP_FOLIAGE_FAR, GROUP_MAIN,
                   Material, material_class, N_CLASSES, N_GROUPS, quad_chunk, tri_chunk, VERTEX_FLOATS)
from .objects import object_templates
from .records import ParkingSpot, StaticMesh
from .scene import MapTrial, Scene

if TYPE_CHECKING:
    from .changes import ChangeSet, MapChanges
from .streets import block_outline, polygon_area, simplify_polygon, Street


@dataclass
class Town:
    """The static world. Build with :func:`build_town`.

    mesh: static triangles; textures: the texture array; street_lights: (L, 3) lamp positions
    (m, world ENU, just below the lamp head); parking: kerbside spots; sidewalk paths for
    pedestrians are along the route at ``sidewalk_offsets``. route: the route the town was built
    around, with the street widths of the town's style (drive on this one). objects: the kind of
    each object id of ``mesh.objects`` ("building", "sign"). change: for a town of a later trial
    (:meth:`changed`), what differs from the mapped town.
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
    objects: list[str] = field(default_factory=list)
    change: "ChangeSet | None" = None

    def changed(self, changes: "MapChanges", seed: int) -> "Town":
        """This town as a later trial sees it: ``changes`` applied (deterministic in ``seed``); the
        static mesh keeps its layout (same triangles, order and tiles), see sim/town/changes.py."""
        from .changes import apply_changes
        return apply_changes(self, changes, seed)

    def ground_height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Terrain (road surface) height z (m) at world (x, y)."""
        return self.route.ground_height(x, y)

    @property
    def half_width_m(self) -> float:
        return self.route.road_half_width_m

    def trial_scene(self, trial_seed: int, condition: Condition,
                    ego: Trajectory | None = None, map_trial: "MapTrial | None" = None) -> "Scene":
        """Parked cars, moving cars and pedestrians of one trial (deterministic in the seed).

        With ``ego`` (the trial's trajectory), parked cars also use the route's right-hand
        kerb where the ego's lane leaves room, and traffic includes cars leading the ego in its
        lane and cross traffic at straight-through intersections timed not to meet the ego.
        Without it, nothing is placed where the ego may drive (the route's right half).
        A town of a later trial (:meth:`changed`) takes ``map_trial`` (the mapping trial's seed,
        condition and ego): its parked cars are the map's but for the share its changes re-draw,
        and it places the changes' fences and new signs.
        """
        return Scene(self, int(trial_seed), condition, ego, map_trial)


def styled_route(route: Route, cfg: TownConfig, seed: int) -> Route:
    """``route`` with the street widths of the town's style (lane width and sidewalk width drawn
    from their ranges, deterministic in ``seed``); the route itself when the style sets none."""
    if cfg.lane_width_m is None and cfg.lanes_per_direction is None and cfg.sidewalk_width_m is None:
        return route
    rng = np.random.default_rng([seed, 41])
    keys: dict[str, float | int] = {}
    if cfg.lane_width_m is not None:
        keys["lane_width_m"] = float(rng.uniform(*cfg.lane_width_m))
    if cfg.lanes_per_direction is not None:
        keys["lanes_per_direction"] = cfg.lanes_per_direction
    if cfg.sidewalk_width_m is not None:
        keys["sidewalk_width_m"] = float(rng.uniform(*cfg.sidewalk_width_m))
    rc = RouteConfig.model_validate({**route.config.model_dump(), **keys})
    if rc.lanes_per_direction * rc.lane_width_m + rc.sidewalk_width_m + 8.0 > route.config.block_min_m / 2:
        raise InputError(f"town style: streets {2 * rc.lanes_per_direction * rc.lane_width_m:.1f} m wide with "
                         f"{rc.sidewalk_width_m:.1f} m sidewalks leave no room in {route.config.block_min_m:.0f} m "
                         f"blocks (route.block_min_m)")
    return replace(route, config=rc)


def build_town(route: Route, config: TownConfig | None = None, seed: int = 0) -> Town:
    """Build the static town around ``route`` (deterministic in ``seed``); the town's
    ``route`` carries the street widths of its style (:func:`styled_route`)."""
    cfg = config or TownConfig()
    route = styled_route(route, cfg, seed)
    rng = np.random.default_rng([seed, 17])
    h = route.road_half_width_m
    rc = route.config
    streets, nodes_xy, node_kind = _street_network(route, cfg)
    seg_a, seg_b, _ = _street_segments(route, streets, nodes_xy, node_kind)
    templates = static_templates(seed)
    col = Collector()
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
        block = Block(route, cfg, rng, outer, (i, j), centre, h, rc.sidewalk_width_m,
                      rc.curb_height_m, route_tree, col)
        block.build()
        lights += block.lights
        parking += block.parking
    col.add(_road_surface(route, cfg, seg_a, seg_b, streets, nodes_xy, h))
    col.add(_ground_skirt(route, cfg, cells))
    lane_markings(route, col, streets, node_kind, h, rng)
    intersection_furniture(route, cfg, col, streets, nodes_xy, h, rng, templates)
    chunks = col.chunks(templates)
    objs = col.chunk_objects(templates)
    parts = [(c, d, o) for (c, d), o in zip(chunks, objs) if len(c)]
    verts = np.concatenate([c for c, _, _ in parts])
    detail = np.concatenate([np.full(len(c) // 3, d) for c, d, _ in parts])
    mesh = _tile_sort(verts, detail, cfg.tile_m, np.concatenate([o for _, _, o in parts]))
    tex = build_textures(seed, cfg.texture_size, asphalt_cracks=cfg.asphalt_cracks,
                         asphalt_patches=cfg.asphalt_patches, paving_slabs=cfg.paving_slabs,
                         brick_colors=cfg.brick_colors)
    street_lights = np.array(lights) if lights else np.zeros((0, 3))
    mats = verts[::3, 9].astype(int)
    stats: dict[str, float] = {"triangles": mesh.triangles, "blocks": len(cells),
                               "street_lights": len(lights), "parking_spots": len(parking),
                               "tiles": len(mesh.tiles)}
    for m in Material:
        stats[f"triangles_{m.name.lower()}"] = int((mats == m).sum())
    for kind in sorted(set(col.objects)):
        stats[f"{kind}s"] = col.objects.count(kind)
    return Town(route, cfg, seed, mesh, tex, street_lights, parking, streets, stats=stats,
                objects=list(col.objects))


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
    poly = simplify_polygon(route.xy, 0.02)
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
    return tri_chunk(pos, uv, LAYER["asphalt"], Material.ROAD, cfg.road_tint,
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
    xg, yg = np.meshgrid(xs[:-1], ys[:-1], indexing="ij")
    X, Y = xg.ravel(), yg.ravel()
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


def _tile_sort(verts: np.ndarray, detail: np.ndarray, tile_m: float,
               objects: np.ndarray | None = None) -> StaticMesh:
    """Sort triangles by (tile, group, class) and record per-tile ranges and bounds.
    detail: (V/3,) bool per triangle; objects: (V/3,) int object ids (None: all -1)."""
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
    obj = np.full(len(tris), -1, np.int32) if objects is None else np.asarray(objects, np.int32)[order]
    return StaticMesh(np.ascontiguousarray(tris.reshape(-1, VERTEX_FLOATS)), keys, bounds,
                      ranges.astype(np.int64), obj)


def _lookup_rows(keys: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Index of each row of ``rows`` in the sorted unique ``keys`` (both (N,2) int)."""
    kk = keys[:, 0] * 1_000_003 + keys[:, 1]
    rr = rows[:, 0] * 1_000_003 + rows[:, 1]
    return np.searchsorted(kk, rr)
