"""A spinning multi-beam LiDAR ray-cast against the rendered town (dynamic objects included).

The sensor (frame "lidar": x forward, y left, z up, mounted on the body by ``T_body_lidar``)
has ``beams`` lasers at fixed elevations and fires at ``azimuth_steps`` equally spaced
azimuths per revolution. One scan is produced at one instant (no motion distortion: the 10 Hz
sweep is treated as instantaneous at the scan stamp).

Ray casting uses depth renders: ``views`` pinhole cameras share the LiDAR's origin and split the
circle into equal azimuth sectors. For every beam direction d the pixel it passes through is
known in advance (continuous (u, v) with the renderer's pixel-centre convention). The range
along d is taken from the rendered optical depth: inverse depth is bilinearly interpolated over
the four neighbouring pixel centres (exact for any plane, since 1/z is affine in (u, v)), or the
nearest pixel is used where the four disagree (a depth edge); range = z / d_z (d_z: the optical
z component of the unit beam direction). Then: no return beyond ``max_range_m`` or from the sky,
Gaussian range noise, random dropouts; intensity from the hit material's reflectivity (lane paint
and signs bright, asphalt dark) times an incidence-angle factor.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from pydantic import Field

from da4ad.io.config import StrictModel
from da4ad.io.errors import InputError
from da4ad.io.records import LidarScan

from .conditions import Condition
from .town.records import Instance

if TYPE_CHECKING:  # LidarConfig loads without the renderer (sim.config)
    from .render import Renderer


class LidarConfig(StrictModel):
    """Spinning LiDAR model (defaults: a 32-beam automotive sensor)."""

    beams: int = Field(32, ge=1, le=256)  # lasers (rings)
    vertical_fov_deg: tuple[float, float] = (-25.0, 15.0)  # lowest / highest beam elevation
    azimuth_steps: int = Field(1024, ge=36, le=8192)  # firings per revolution
    max_range_m: float = Field(100.0, gt=1.0)
    min_range_m: float = Field(0.5, ge=0.0)
    range_noise_std_m: float = Field(0.02, ge=0.0)  # m, Gaussian range noise
    dropout_probability: float = Field(0.05, ge=0.0, le=1.0)  # random missing returns
    intensity_noise_std: float = Field(0.02, ge=0.0)  # relative intensity noise
    position_m: tuple[float, float, float] = (0.0, 0.0, 1.9)  # in the body frame (FLU)
    rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)  # roll, pitch, yaw of the sensor
    views: int = Field(4, ge=3, le=12)  # depth views splitting the revolution
    rows_per_beam: float = Field(2.0, gt=0.5)  # view pixel rows per beam spacing
    columns_per_step: float = Field(0.8, gt=0.2)  # view pixel columns per azimuth step (at centre)
    detail_radius_m: float = Field(40.0, ge=0.0)  # small static details (poles, paint) only this near
    frame_id: str = "lidar"

    @property
    def T_body_lidar(self) -> np.ndarray:
        """(4,4) maps LiDAR coordinates into the body frame."""
        T = np.eye(4)
        from scipy.spatial.transform import Rotation  # here: the config loads without scipy

        T[:3, :3] = Rotation.from_euler("xyz", np.radians(self.rpy_deg)).as_matrix()
        T[:3, 3] = self.position_m
        return T


class Lidar:
    """Simulates :class:`~da4ad.io.records.LidarScan` s with a :class:`Renderer`'s geometry."""

    def __init__(self, config: LidarConfig, renderer: Renderer) -> None:
        from .render import Renderer

        if not isinstance(renderer, Renderer):
            raise InputError("lidar: needs a Renderer (it owns the GL context and the geometry)")
        lo, hi = config.vertical_fov_deg
        if not -89.0 < lo < hi < 89.0:
            raise InputError(f"lidar: vertical_fov_deg must satisfy -89 < low < high < 89, got {lo, hi}")
        self.cfg = config
        self.renderer = renderer
        B, A, V = config.beams, config.azimuth_steps, config.views
        self.elevation = np.radians(np.linspace(lo, hi, B)) if B > 1 else np.radians([lo])
        self.azimuth = np.arange(A) * 2 * np.pi / A
        el, az = np.meshgrid(self.elevation, self.azimuth, indexing="xy")  # (A, B)
        d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1)
        self.directions = d.reshape(-1, 3)  # (A*B, 3) unit, ordered by azimuth then ring
        self.ring = np.tile(np.arange(B, dtype=np.uint16), A)
        # Views: optical frames in the LiDAR frame, view k looking along azimuth k * 2 pi / V.
        sector = 2 * np.pi / V
        self.view_R = []
        for k in range(V):
            a = k * sector
            z = np.array([np.cos(a), np.sin(a), 0.0])
            x = np.array([np.sin(a), -np.cos(a), 0.0])
            y = np.array([0.0, 0.0, -1.0])
            self.view_R.append(np.stack([x, y, z], -1))  # columns: optical axes in LiDAR frame
        self.view_of = np.round(np.repeat(self.azimuth, B) / sector).astype(int) % V
        q = np.einsum("nji,nj->ni", np.stack(self.view_R)[self.view_of], self.directions)
        self.qz = q[:, 2]
        tx, ty = q[:, 0] / q[:, 2], q[:, 1] / q[:, 2]
        # Intrinsics shared by all views: square-ish pixels sized by the beam pitches.
        d_az = 2 * np.pi / A
        d_el = (self.elevation[1] - self.elevation[0]) if B > 1 else np.radians(1.0)
        fx = config.columns_per_step / d_az
        fy = config.rows_per_beam / d_el * np.cos(np.radians(max(abs(lo), abs(hi)))) ** 2
        tan_h = np.tan(sector / 2) * 1.01
        W = int(np.ceil(2 * tan_h * fx)) + 3
        cx = (W - 1) / 2
        ymin, ymax = float(ty.min()), float(ty.max())
        H = int(np.ceil((ymax - ymin) * fy)) + 5
        cy = -ymin * fy + 2.0
        self.K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        self.size = (W, H)
        self.u = fx * tx + cx
        self.v = fy * ty + cy
        u0 = np.clip(np.floor(self.u).astype(int), 0, W - 2)
        v0 = np.clip(np.floor(self.v).astype(int), 0, H - 2)
        self.fu, self.fv = self.u - u0, self.v - v0
        # Flat indices of the four neighbours into the (V, H, W) stack.
        base = (self.view_of * H + v0) * W + u0
        self.idx = np.stack([base, base + 1, base + W, base + W + 1], -1)
        self.nearest = (self.view_of * H + np.clip(np.round(self.v).astype(int), 0, H - 1)) * W + \
            np.clip(np.round(self.u).astype(int), 0, W - 1)
        # float32 copies for the per-scan arithmetic.
        self.idx_cols = [np.ascontiguousarray(self.idx[:, k]) for k in range(4)]
        self.fu32, self.fv32 = self.fu.astype(np.float32), self.fv.astype(np.float32)
        self.inv_qz = (1.0 / self.qz).astype(np.float32)
        self.directions32 = self.directions.astype(np.float32)
        self.last_stats: dict[str, int] = {}

    def scan(self, T_world_body: np.ndarray, t_ns: int, instances: list[Instance], seed: int,
             condition: Condition | None = None) -> LidarScan:
        """One revolution at body pose T_world_body (4,4): points (N,3) float32 in the LiDAR
        frame, intensity (N,) float32 in [0, 1], ring (N,) uint16. Deterministic in seed.
        ``condition`` only matters through the foliage density (leafless trees let beams
        through); default: full foliage."""
        T = np.asarray(T_world_body, float)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise InputError("lidar: T_world_body must be a finite (4, 4) matrix")
        cond = condition or Condition()
        T_wl = T @ self.cfg.T_body_lidar
        views = []
        for R in self.view_R:
            Tv = np.eye(4)
            Tv[:3, :3] = T_wl[:3, :3] @ R
            Tv[:3, 3] = T_wl[:3, 3]
            views.append(Tv)
        img = self.renderer.depth_views(views, self.K, self.size, cond, instances,
                                        self.cfg.max_range_m, self.cfg.detail_radius_m)
        self.last_stats = dict(self.renderer.last_stats)
        flat = img.reshape(-1, 2)
        # Inverse depth of the four neighbours (sky: 1/inf = 0), as separate contiguous columns
        # (reductions over a length-4 axis are slow in numpy).
        q0, q1, q2, q3 = (np.reciprocal(flat[i, 0]) for i in self.idx_cols)
        fu, fv = self.fu32, self.fv32
        inv_b = (q0 + (q1 - q0) * fu) * (1 - fv) + (q2 + (q3 - q2) * fu) * fv
        # One plane across the four samples: small spread of 1/z (grazing ground changes by
        # ~8 % per row) and no bilinear twist (for a plane 1/z is affine in (u, v)).
        lo = np.minimum(np.minimum(q0, q1), np.minimum(q2, q3))
        hi = np.maximum(np.maximum(q0, q1), np.maximum(q2, q3))
        mean = (q0 + q1 + q2 + q3) * np.float32(0.25)
        twist = np.abs(q0 + q3 - q1 - q2)
        smooth = (lo > 0) & (hi - lo < np.float32(0.25) * mean) & (twist < np.float32(0.05) * mean)
        near = flat[self.nearest]
        with np.errstate(divide="ignore"):
            z = np.where(smooth, np.reciprocal(inv_b), near[:, 0])
        r = z * self.inv_qz
        rng = np.random.default_rng(seed)
        n = len(r)
        noise = rng.standard_normal(n, dtype=np.float32) * np.float32(self.cfg.range_noise_std_m)
        drop = rng.random(n, dtype=np.float32) < self.cfg.dropout_probability
        inten_noise = rng.standard_normal(n, dtype=np.float32) * np.float32(self.cfg.intensity_noise_std)
        ok = (r <= self.cfg.max_range_m) & (r >= self.cfg.min_range_m) & ~drop  # inf fails
        idx = np.flatnonzero(ok)
        r = r[idx] + noise[idx]
        pts = self.directions32[idx] * r[:, None]
        inten = np.clip(near[idx, 1] * (1 + inten_noise[idx]), 0.0, 1.0)
        return LidarScan(int(t_ns), pts, inten.astype(np.float32), self.ring[idx], self.cfg.frame_id)
