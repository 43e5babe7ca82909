"""The classical feature baseline (our version of the paper's HFNet++SIFT row in Table 1).

Map side: OpenCV SIFT keypoints in each map image that have a LiDAR point within a pixel radius get
that point's 3-D world coordinates; descriptors and 3-D points are stored per map frame (its own
table in the map's SQLite file). Online: SIFT in the live image(s), ratio-test matching against the
nearest map frames, PnP + RANSAC per camera for inliers, then a robust 3-DoF refinement
(dx, dy, dyaw in the prior's body frame, z/roll/pitch kept from the prior) over the inliers of all
cameras; covariance from the reprojection Jacobian. N/A when too few inliers or an implausible jump.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from da4ad.core.so3 import wrap_angle
from da4ad.io.errors import MapError
from da4ad.io.records import CameraFrame, CameraInfo, VisualMeasurement

from .geometry import project_world_points
from .mapdb import SQL_ERRORS, check_integrity, connect

default_conf = {
    "n_features": 1000,  # SIFT keypoints detected per image
    "lidar_radius_px": 4.0,  # px, LiDAR pixels this near a SIFT keypoint give its depth
    "depth_tolerance_rel": 0.05,  # the nearest surface: depths within this fraction of the smallest
    "max_map_features": 400,  # per map image, strongest kept (map size)
    "ratio": 0.85,  # Lowe's ratio test (on RootSIFT distances)
    "guided_radius_px": 60.0,  # px, match only map features projecting this near at the prior (None: all)
    "map_frames": 2,  # nearest map frames matched against
    "max_map_distance_m": 15.0,  # N/A when no map frame is this close to the prior
    "ransac_reproj_px": 3.0,
    "min_inliers": 12,  # N/A below this
    "max_jump_m": 4.0,  # N/A when the solution moves farther than this from the prior
    "pixel_sigma": 1.0,  # px, reprojection noise assumed for the covariance
}


@dataclass
class SiftMapFrame:
    """One map frame's features: points_world (N, 3) float32 m, descriptors (N, 128) uint8."""

    frame_id: int
    position: np.ndarray  # (3,) body position of the map frame, world m
    points_world: np.ndarray
    descriptors: np.ndarray


def _root_sift(desc: np.ndarray) -> np.ndarray:
    """RootSIFT (Arandjelovic and Zisserman 2012): L1-normalize, square root; unit L2 rows, so
    Euclidean distance compares Hellinger kernels (better matching than raw SIFT)."""
    d = np.asarray(desc, dtype=np.float64)
    d = np.sqrt(d / np.maximum(d.sum(axis=1, keepdims=True), 1e-12))
    return d


def _gray(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)


class SiftBaseline:
    """SIFT + PnP localizer against a SIFT map. ``conf`` overrides :data:`default_conf`."""

    def __init__(self, conf: dict | None = None) -> None:
        unknown = set(conf or {}) - set(default_conf)
        if unknown:
            raise ValueError(f"unknown baseline option(s) {sorted(unknown)}; valid: {sorted(default_conf)}")
        self.conf = {**default_conf, **(conf or {})}
        self.sift = cv2.SIFT.create(nfeatures=self.conf["n_features"])
        self.matcher = cv2.BFMatcher(cv2.NORM_L2)
        self.frames: list[SiftMapFrame] = []
        self._tree: cKDTree | None = None

    # ---- map side -------------------------------------------------------------------------
    def map_frame(self, frame_id: int, image: np.ndarray, camera: CameraInfo,
                  T_world_body: np.ndarray, lidar_world: np.ndarray) -> SiftMapFrame:
        """Features of one map image with 3-D from LiDAR points (M, 3) in world coordinates
        (the points the camera sees: z-buffered, see mapping.visible_lidar_points).

        A sparse LiDAR rarely hits a SIFT keypoint's pixel, so each keypoint takes the depth of the
        LiDAR pixels within ``lidar_radius_px`` that belong to the nearest surface there (depth
        within ``depth_tolerance_rel`` of the smallest), averaged, and its 3-D point is its own
        pixel ray at that depth. Keypoints without LiDAR around them are dropped.
        """
        c = self.conf
        kps, desc = self.sift.detectAndCompute(_gray(image), None)
        empty = SiftMapFrame(frame_id, T_world_body[:3, 3].copy(), np.zeros((0, 3), np.float32),
                             np.zeros((0, 128), np.uint8))
        if desc is None or len(kps) == 0 or len(lidar_world) == 0:
            return empty
        uv, depth, valid = project_world_points(lidar_world, T_world_body, camera)
        if not valid.any():
            return empty
        uv, depth = uv[valid], depth[valid]
        kp_uv = np.array([k.pt for k in kps], dtype=np.float64)
        k = min(8, len(uv))
        dist, idx = cKDTree(uv).query(kp_uv, k=k, distance_upper_bound=c["lidar_radius_px"])
        dist, idx = dist.reshape(len(kp_uv), k), idx.reshape(len(kp_uv), k)
        d = np.where(np.isfinite(dist), depth[np.minimum(idx, len(depth) - 1)], np.inf)
        dmin = d.min(axis=1)
        fore = np.isfinite(d) & (d <= dmin[:, None] * (1.0 + c["depth_tolerance_rel"]))
        has = fore.any(axis=1)
        z = np.where(fore, d, 0.0).sum(axis=1)[has] / fore.sum(axis=1)[has]
        # back-project the keypoint pixels at their depth: camera optical -> body -> world
        ray = np.linalg.solve(np.asarray(camera.K, dtype=np.float64),
                              np.column_stack([kp_uv[has], np.ones(int(has.sum()))]).T).T
        T_wc = np.asarray(T_world_body, dtype=np.float64) @ np.asarray(camera.T_body_camera, dtype=np.float64)
        pts = (ray * z[:, None]) @ T_wc[:3, :3].T + T_wc[:3, 3]
        des = np.clip(desc[has], 0, 255).astype(np.uint8)
        if len(pts) > c["max_map_features"]:  # the strongest responses (map size)
            keep = np.argsort([-kps[int(i)].response for i in np.flatnonzero(has)], kind="stable")[:c["max_map_features"]]
            pts, des = pts[keep], des[keep]
        return SiftMapFrame(frame_id, T_world_body[:3, 3].copy(), pts.astype(np.float32), des)

    def map_frame_multi(self, frame_id: int, images: list[np.ndarray], cameras: list[CameraInfo],
                        T_world_body: np.ndarray, points_world: list[np.ndarray]) -> SiftMapFrame:
        """:meth:`map_frame` over a rig: every camera's features (with that camera's visible LiDAR
        points (M_c, 3) world m, e.g. z-buffered by mapping.visible_lidar_points) in one frame."""
        parts = [self.map_frame(frame_id, im, cam, T_world_body, pw)
                 for im, cam, pw in zip(images, cameras, points_world)]
        return SiftMapFrame(frame_id, np.asarray(T_world_body)[:3, 3].copy(),
                            np.concatenate([f.points_world for f in parts]).astype(np.float32),
                            np.concatenate([f.descriptors for f in parts]).astype(np.uint8))

    def add(self, frame: SiftMapFrame) -> None:
        """Add one map frame's features."""
        self.frames.append(frame)
        self._tree = None

    def _nearest(self, xy: np.ndarray) -> list[SiftMapFrame]:
        if not self.frames:
            return []
        if self._tree is None:
            self._tree = cKDTree(np.array([f.position[:2] for f in self.frames]))
        k = min(self.conf["map_frames"], len(self.frames))
        dist, idx = self._tree.query(xy, k=k)
        dist, idx = np.atleast_1d(dist), np.atleast_1d(idx)
        return [self.frames[i] for d, i in zip(dist, idx) if d <= self.conf["max_map_distance_m"]]

    # ---- storage (its own table in the map's SQLite file) ----------------------------------
    def save(self, path: str | Path) -> None:
        """Write the features into the ``sift_frames`` table of an SQLite file (the map's)."""
        db = connect(path, "rwc")
        try:
            with db:
                db.execute("CREATE TABLE IF NOT EXISTS sift_frames (frame_id INTEGER PRIMARY KEY, "
                           "x REAL, y REAL, z REAL, points BLOB, descriptors BLOB)")
                db.executemany("INSERT OR REPLACE INTO sift_frames VALUES (?, ?, ?, ?, ?, ?)",
                               [(int(f.frame_id), *map(float, f.position),
                                 np.ascontiguousarray(f.points_world, "<f4").tobytes(),
                                 np.ascontiguousarray(f.descriptors, np.uint8).tobytes()) for f in self.frames])
        finally:
            db.close()

    @classmethod
    def load(cls, path: str | Path, conf: dict | None = None) -> "SiftBaseline":
        if not Path(path).is_file():
            raise MapError(f"{path}: no such map file")
        base = cls(conf)
        db = connect(path, "ro")
        try:
            try:
                tables = {r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
            except SQL_ERRORS as err:
                raise MapError(f"{path}: not a map database ({err})") from None
            if "sift_frames" not in tables:
                raise MapError(f"{path}: no SIFT baseline table (build the map with sift: true)")
            check_integrity(db, path)
            try:
                rows = db.execute("SELECT frame_id, x, y, z, points, descriptors FROM sift_frames "
                                  "ORDER BY frame_id").fetchall()
            except SQL_ERRORS as err:
                raise MapError(f"{path}: map file damaged ({err}) reading sift_frames") from None
        finally:
            db.close()
        for fid, x, y, z, pts, desc in rows:
            if not (isinstance(pts, bytes) and isinstance(desc, bytes) and len(pts) % 4 == 0
                    and all(isinstance(v, float) for v in (x, y, z))):
                raise MapError(f"{path}: sift_frames row {fid}: malformed values (map damaged?)")
            p = np.frombuffer(pts, "<f4")
            d = np.frombuffer(desc, np.uint8)
            if p.size % 3 or d.size % 128 or p.size // 3 != d.size // 128:
                raise MapError(f"{path}: sift_frames row {fid}: {p.size} point and {d.size} descriptor values "
                               "do not pair up as (N, 3) and (N, 128)")
            base.add(SiftMapFrame(int(fid), np.array([x, y, z]), p.reshape(-1, 3).copy(), d.reshape(-1, 128).copy()))
        return base

    # ---- online ------------------------------------------------------------------------------
    def localize(self, frames: list[CameraFrame], T_world_prior: np.ndarray) -> VisualMeasurement:
        """3-DoF offset of the body from the prior pose, with covariance, or N/A with a reason."""
        t0 = time.perf_counter()
        c = self.conf
        yaw0 = float(Rotation.from_matrix(T_world_prior[:3, :3]).as_euler("ZYX")[0])
        prior3 = np.array([T_world_prior[0, 3], T_world_prior[1, 3], yaw0])
        stamp = frames[0].stamp_ns if frames else 0
        names = tuple(f.camera for f in frames)
        map_frames = self._nearest(T_world_prior[:2, 3])
        if not map_frames:
            return VisualMeasurement.unavailable(stamp, prior3, "no map frame near the prior", names)
        map_pts = np.concatenate([f.points_world for f in map_frames])
        map_desc = np.concatenate([f.descriptors for f in map_frames]).astype(np.float32)
        if len(map_pts) < c["min_inliers"]:
            return VisualMeasurement.unavailable(stamp, prior3, "too few map features", names)
        corr: list[tuple[np.ndarray, np.ndarray, CameraInfo]] = []
        for frame in frames:
            if frame.info is None:
                continue
            kps, desc = self.sift.detectAndCompute(_gray(frame.image), None)
            if desc is None or len(kps) < 2:
                continue
            q_idx, m_idx = self._match(kps, desc, map_pts, map_desc, frame.info, T_world_prior)
            if len(q_idx) < 6:
                continue
            img_uv = np.array([kps[i].pt for i in q_idx], np.float64)
            pts = map_pts[m_idx].astype(np.float64)
            inl = self._pnp_inliers(pts, img_uv, frame.info, T_world_prior)
            if inl is not None and len(inl) >= 4:
                corr.append((pts[inl], img_uv[inl], frame.info))
        n_inl = sum(len(p) for p, _, _ in corr)
        timings = {"total_ms": (time.perf_counter() - t0) * 1e3}
        if n_inl < c["min_inliers"]:
            return VisualMeasurement.unavailable(stamp, prior3, f"too few inliers ({n_inl})", names, timings)
        offset, cov, err = self._refine(corr, T_world_prior)
        # the 3-DoF model's own inliers (the per-camera 6-DoF RANSAC can keep a few outliers),
        # then a plain least-squares fit on them
        keep = err <= c["ransac_reproj_px"]
        if int(keep.sum()) < c["min_inliers"]:
            timings["total_ms"] = (time.perf_counter() - t0) * 1e3
            return VisualMeasurement.unavailable(stamp, prior3, f"too few inliers ({int(keep.sum())} after the "
                                                 "3-DoF fit)", names, timings)
        split = np.cumsum([len(p) for p, _, _ in corr])[:-1]
        corr = [(p[k], uv[k], cam) for (p, uv, cam), k in zip(corr, np.split(keep, split)) if k.any()]
        offset, cov, _ = self._refine(corr, T_world_prior, offset, robust=False)
        timings["total_ms"] = (time.perf_counter() - t0) * 1e3
        if np.hypot(offset[0], offset[1]) > c["max_jump_m"] or not np.isfinite(cov).all():
            return VisualMeasurement.unavailable(stamp, prior3, "implausible jump from the prior", names, timings)
        return VisualMeasurement(stamp, prior3, offset, cov, True, "", names, {}, timings)

    def _match(self, kps: Sequence[cv2.KeyPoint], desc: np.ndarray, map_pts: np.ndarray, map_desc: np.ndarray,
               cam: CameraInfo, T_world_prior: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ratio-test matches (online index, map index), RootSIFT descriptors. With
        ``guided_radius_px`` the candidates of an online keypoint are the map features whose
        projection at the prior lies within that radius (the prior is good to a few metres and
        degrees, as it is for DA4AD's search volume); None matches against all."""
        q = _root_sift(desc)
        m = _root_sift(map_desc)
        d2 = np.maximum(2.0 - 2.0 * q @ m.T, 0.0)  # squared L2 of unit vectors, (Nq, Nm)
        r = self.conf["guided_radius_px"]
        if r is not None:
            puv, _, ok = project_world_points(map_pts.astype(np.float64), T_world_prior, cam, min_depth_m=0.5)
            kp_uv = np.array([k.pt for k in kps], np.float64)
            near = np.linalg.norm(kp_uv[:, None] - puv[None], axis=2) <= r
            d2 = np.where(near & ok[None], d2, np.inf)
        if d2.shape[1] < 2:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        two = np.argpartition(d2, 1, axis=1)[:, :2]
        a = np.take_along_axis(d2, two, axis=1)
        order = np.argsort(a, axis=1)
        best = np.take_along_axis(two, order[:, :1], axis=1)[:, 0]
        a = np.sort(a, axis=1)
        good = np.isfinite(a[:, 0]) & (np.sqrt(a[:, 0]) < self.conf["ratio"] * np.sqrt(a[:, 1]))
        # one online keypoint per map feature: keep the closer of duplicates
        qi, mi = np.flatnonzero(good), best[good]
        keep = np.ones(len(qi), bool)
        order = np.lexsort((a[good, 0], mi))
        keep[order[1:][mi[order][1:] == mi[order][:-1]]] = False
        return qi[keep], mi[keep]

    def _pnp_inliers(self, pts: np.ndarray, uv: np.ndarray, cam: CameraInfo,
                     T_world_prior: np.ndarray) -> np.ndarray | None:
        T_cam_world = np.linalg.inv(T_world_prior @ cam.T_body_camera)
        rvec = cv2.Rodrigues(T_cam_world[:3, :3])[0]
        tvec = T_cam_world[:3, 3].reshape(3, 1).copy()
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(
            pts, uv, cam.K, None, rvec, tvec, useExtrinsicGuess=True, iterationsCount=200,
            reprojectionError=self.conf["ransac_reproj_px"], confidence=0.999, flags=cv2.SOLVEPNP_ITERATIVE)
        return inliers[:, 0] if ok and inliers is not None else None

    def _refine(self, corr: list[tuple[np.ndarray, np.ndarray, CameraInfo]], T_world_prior: np.ndarray,
                x0: np.ndarray | None = None, robust: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """3-DoF least squares (dx, dy, dyaw in the prior's body frame) over all cameras'
        correspondences. Returns (offset (3,), covariance sigma^2 (J^T J)^-1 with sigma the larger
        of pixel_sigma and the residuals' RMS, per-correspondence reprojection errors (N,) px)."""

        def residuals(x: np.ndarray) -> np.ndarray:
            T_off = np.eye(4)
            T_off[:3, :3] = Rotation.from_euler("z", x[2]).as_matrix()
            T_off[:2, 3] = x[:2]
            T = T_world_prior @ T_off
            out = [(project_world_points(p, T, cam, min_depth_m=0.1)[0] - uv).ravel() for p, uv, cam in corr]
            return np.concatenate(out)

        sol = least_squares(residuals, np.zeros(3) if x0 is None else x0, loss="soft_l1" if robust else "linear",
                            f_scale=2.0, method="trf")
        r = residuals(sol.x).reshape(-1, 2)
        err = np.linalg.norm(r, axis=1)
        J = sol.jac
        dof = max(r.size - 3, 1)
        sigma = max(self.conf["pixel_sigma"], float(np.sqrt((r ** 2).sum() / dof)))
        try:
            cov = sigma**2 * np.linalg.inv(J.T @ J)
        except np.linalg.LinAlgError:
            cov = np.full((3, 3), np.inf)
        x = sol.x.copy()
        x[2] = wrap_angle(x[2])
        return x, cov, err
