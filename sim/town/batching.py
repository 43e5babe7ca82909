"""Batching: many small quads and many template copies become a few large arrays; the static
templates (trees, bushes, signs, street furniture) they copy.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike
from scipy.spatial.transform import Rotation

from ..textures import LAYER
from .mesh import (blob_chunk, box_chunk, box_quads, DETAIL_TEMPLATES, instance_chunk, Material, prism_chunk,
                   quad_chunk, transform_chunk, yaw_pose)


class Collector:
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
        self.obj: list[np.ndarray] = []
        self.raw: list[tuple[np.ndarray, bool]] = []
        self.placed: dict[str, list[tuple[np.ndarray, np.ndarray, float]]] = {}
        self.placed_obj: dict[str, list[int]] = {}
        self.objects: list[str] = []  # kind of each object id (index)

    def new_object(self, kind: str) -> int:
        """A new object id (buildings, sign posts: what a map change may alter)."""
        self.objects.append(kind)
        return len(self.objects) - 1

    def quad(self, corners: ArrayLike, uv: ArrayLike, layer: int, mat: Material,
             tint: tuple | np.ndarray = (1.0, 1.0, 1.0), aux: float | np.ndarray = 0.0,
             T: np.ndarray | None = None, detail: bool = False, obj: int = -1) -> None:
        """Quads ``corners`` (..., 4, 3) with texture coordinates ``uv`` (..., 4, 2), moved by T;
        ``obj``: the object id they belong to (-1: none)."""
        P = np.asarray(corners, np.float64).reshape(-1, 4, 3)
        if T is not None:
            P = P @ T[:3, :3].T + T[:3, 3]
        m = len(P)
        self.P.append(P)
        self.UV.append(np.asarray(uv, np.float64).reshape(m, 4, 2))
        self.layer.append(np.full(m, layer))
        self.mat.append(np.full(m, int(mat)))
        t = np.asarray(tint, np.float64)
        self.tint.append(np.broadcast_to(t, (m, 3)) if t.ndim == 1 else t)
        self.aux.append(np.broadcast_to(np.asarray(aux, np.float64), (m,)))
        self.detail.append(np.full(m, detail))
        self.obj.append(np.full(m, obj, np.int32))

    def box(self, lo: tuple, hi: tuple, layer: int, mat: Material, tint: tuple = (1.0, 1.0, 1.0),
            T: np.ndarray | None = None, faces: str = "xXyYzZ",
            tile: tuple[float, float] | None = None, aux: float = 0.0, detail: bool = False
            ) -> None:
        P, UV = box_quads(np.asarray(lo, float), np.asarray(hi, float), layer, tile, faces)
        self.quad(P, UV, layer, mat, tint, aux, T, detail)

    def place(self, key: str, T: np.ndarray, tint: tuple | np.ndarray = (1.0, 1.0, 1.0),
              aux: float = float("nan"), obj: int = -1) -> None:
        """A copy of template ``key``; aux nan keeps the template's aux; ``obj`` as for quad."""
        self.placed.setdefault(key, []).append((T, np.asarray(tint, np.float64), aux))
        self.placed_obj.setdefault(key, []).append(obj)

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

    def chunk_objects(self, templates: dict[str, np.ndarray]) -> list[np.ndarray]:
        """Per chunk of :meth:`chunks` (same order), the object id of each triangle."""
        out = [np.full(len(c) // 3, -1, np.int32) for c, _ in self.raw]
        if self.P:
            det = np.concatenate(self.detail)
            obj = np.repeat(np.concatenate(self.obj), 2)  # two triangles per quad
            for flag in (False, True):
                m = det == flag
                if m.any():
                    out.append(obj[np.repeat(m, 2)])
        for key in sorted(self.placed):
            out.append(np.repeat(np.array(self.placed_obj[key], np.int32), len(templates[key]) // 3))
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
        yaw_pose(dx, 0, 0, 0)) for dx in (-1.5, 0.0, 1.5)])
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
        transform_chunk(_sign_post(9, 2.6), yaw_pose(-2.4, -1.3, 0, np.pi / 2))])
    for cell in range(16):
        t[f"sign_{cell}"] = _sign_post(cell, 2.2 if cell < 10 else 2.8)
    return t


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
