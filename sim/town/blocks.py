"""One block: curb, sidewalk, courtyard, buildings, kerbside furniture, parking spots."""

from __future__ import annotations

import numpy as np
from matplotlib.path import Path as MplPath
from scipy.spatial import cKDTree

from ..route import Route
from ..textures import LAYER, TILE_M
from .batching import Collector, N_BUSH_VARIANTS, N_TREE_VARIANTS
from .config import FACADES, TownConfig
from .mesh import Material, tri_chunk, yaw_pose
from .records import ParkingSpot
from .streets import obb_overlap, offset_closed, points_in_polygon, subdivide_closed


class Block:
    def __init__(self, route: Route, cfg: TownConfig, rng: np.random.Generator,
                 outer: np.ndarray, cell: tuple[int, int], centre: np.ndarray, h: float,
                 sidewalk: float, curb_h: float, route_tree: cKDTree, out: Collector) -> None:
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
                        self.cfg.sidewalk_tint if mat == Material.SIDEWALK else (1.0, 1.0, 1.0), detail=det)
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
    def _at(side: dict, key: str, s: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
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
                T = yaw_pose(q[0], q[1], float(self.z(q)) + self.curb_h, float(np.arctan2(-nn[1], -nn[0])))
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
        T = yaw_pose(p[0], p[1], z0, yaw) @ np.diag([sxy, sxy, sxy * rng.uniform(0.85, 1.2), 1.0])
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
        T = yaw_pose(q[0], q[1], float(self.z(q)) + self.curb_h, yaw)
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
        return not any(obb_overlap(fp, self.footprints[k], 0.3) for k in near)

    def _building(self, fp: np.ndarray, on_route: bool, setback: float) -> None:
        """A box building with a styled street facade, side/back walls, roof, cornice,
        and a ground-floor shop (sign board, awning, blade sign) or a residential entrance."""
        rng, cfg, col = self.rng, self.cfg, self.c
        A, B, C, D = fp
        zb = float(self.z(fp).min()) + self.curb_h - 0.25
        n_up = int(rng.integers(cfg.storeys[0], cfg.storeys[1] + 1))
        g_h = cfg.ground_floor_m + 0.25
        top = zb + g_h + n_up * cfg.storey_m
        style = str(rng.choice(list(FACADES), p=cfg.facade_p))
        tint = facade_tint(rng, style) * np.asarray(cfg.facade_tint)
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
        obj = col.new_object("building")  # its facades: what a repaint changes
        # Street facade: ground floor and upper storeys (v = 0 at the top of each band).
        col.quad([[*A, zb], [*B, zb], [*B, zg], [*A, zg]],
                 [[0, g_h / cfg.ground_floor_m], [ng, g_h / cfg.ground_floor_m], [ng, 0.0], [0.0, 0.0]],
                 LAYER[ground], Material.FACADE, tint, bhash, obj=obj)
        col.quad([[*A, zg], [*B, zg], [*B, top], [*A, top]], [[0, n_up], [nb, n_up], [nb, 0], [0, 0]],
                 LAYER[style], Material.FACADE, tint, bhash + 1.0, obj=obj)
        # Side and back walls: windows on some, plain walls otherwise.
        windows_on_sides = rng.random() < 0.4
        for p0, p1 in ((B, C), (C, D), (D, A)):
            ww = float(np.linalg.norm(p1 - p0))
            P = [[*p0, zb], [*p1, zb], [*p1, top], [*p0, top]]
            if windows_on_sides and ww > 5:
                nbs = max(1, int(round(ww / 3.0)))
                v_b = n_up + g_h / cfg.storey_m
                col.quad(P, [[0, v_b], [nbs, v_b], [nbs, 0.0], [0.0, 0.0]], LAYER[style],
                         Material.FACADE, tint, bhash + 2.0, obj=obj)
            else:
                layer = "brick_plain" if style.startswith("brick") else "side_wall"
                tu, tv = TILE_M[layer]
                col.quad(P, [[0, (top - zb) / tv], [ww / tu, (top - zb) / tv], [ww / tu, 0.0], [0.0, 0.0]],
                         LAYER[layer], Material.WALL, tint if layer == "side_wall" else (1, 1, 1))
        # Roof (CCW seen from above).
        roof = np.array([[*B, top], [*C, top], [*D, top], [*A, top]])
        tu, tv = TILE_M["roof"]
        col.quad(roof, np.stack([roof[:, 0] / tu, -roof[:, 1] / tv], -1), LAYER["roof"], Material.ROOF)
        u = (B - A) / w
        nin = np.array([-u[1], u[0]])
        yaw = float(np.arctan2(u[1], u[0]))
        # Cornice: a slab protruding over the street face at the top.
        col.box((-0.25, -0.35, -0.45), (w + 0.25, 0.3, 0.0), LAYER["concrete"], Material.WALL,
                (0.85, 0.85, 0.82), yaw_pose(A[0], A[1], top, yaw), faces="xXyzZ", detail=True)
        if rng.random() < 0.5:  # rooftop plant box
            q = A + u * rng.uniform(2, max(w - 4, 2.5)) + nin * rng.uniform(3, 7)
            col.box((0, 0, 0), (rng.uniform(1.5, 3), rng.uniform(1.5, 3), rng.uniform(1, 2.2)),
                    LAYER["metal"], Material.METAL, (0.7, 0.7, 0.7), yaw_pose(q[0], q[1], top, yaw),
                    faces="xXyYZ", detail=True)
        T0 = yaw_pose(A[0], A[1], zb, yaw)  # local frame: x along the facade, y into the building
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
                      [x0, -dep, zc]], [[0.0, 1.0], [sw, 1.0], [sw, 0.88], [0.0, 0.88]], LAYER["awning"],
                     Material.AWNING, tint, T=T0, detail=True)
        if rng.random() < self.cfg.blade_sign_probability:  # a projecting blade sign, two-sided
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
        lo_n, hi_n = self.cfg.courtyard_plants
        for _ in range(int(rng.integers(lo_n, hi_n + 1))):
            p = rng.uniform(lo, hi)
            if not points_in_polygon(p[None], deep)[0]:
                continue
            if any(np.linalg.norm(p - fp.mean(0)) < 10 for fp in self.footprints):
                continue
            if rng.random() < 0.6:
                self._tree(p, pit=False)
            else:
                z0 = float(self.z(p)) + self.curb_h
                T = yaw_pose(p[0], p[1], z0 + 0.4, float(rng.uniform(0, 6.3)), rng.uniform(0.7, 1.3))
                self.c.place(f"bush_{int(rng.integers(N_BUSH_VARIANTS))}", T, (0.25, 0.38, 0.15))


def facade_tint(rng: np.random.Generator, style: str) -> np.ndarray:
    """(3,) wall colour multiplier of a facade of family ``style`` (one of FACADES)."""
    if style.startswith("plaster"):
        return np.clip(rng.uniform(0.6, 1.05, 3) * np.array([1.0, 0.95, 0.85]), 0, 1)
    if style == "office_windows":
        return rng.uniform(0.8, 1.0, 3)
    return rng.uniform(0.85, 1.05, 3)
