"""Synthetic scenes for the visual_meas tests: a front camera, 3-D keypoints with random unit
descriptors, and online descriptor maps made by splatting those descriptors with a Gaussian at
their projections under a known true pose (so the true offset is the cost minimum)."""

from __future__ import annotations

import math

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from da4ad.io.records import CameraInfo
from da4ad.visual_meas.geometry import offset_matrix, points_in_body, project

W, H, F_PX = 384, 192, 192.0
# optical axes in body FLU: camera x (right) = -body y, y (down) = -body z, z (forward) = body x
R_BODY_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def camera(name: str = "front", yaw_deg: float = 0.0, width: int = W, height: int = H,
           t_body: tuple[float, float, float] = (1.5, 0.0, 1.4)) -> CameraInfo:
    """A pinhole camera looking along body x rotated by yaw_deg about body z."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix() @ R_BODY_OPTICAL
    T[:3, 3] = t_body
    K = np.array([[F_PX, 0.0, (width - 1) / 2], [0.0, F_PX, (height - 1) / 2], [0.0, 0.0, 1.0]])
    return CameraInfo(name, width, height, K, T)


def pose(x: float, y: float, z: float, yaw: float, roll: float = 0.0, pitch: float = 0.0) -> np.ndarray:
    """T_world_body (4, 4) from position (m) and ZYX Euler angles (rad)."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()
    T[:3, 3] = (x, y, z)
    return T


def scene_points(T_world_body: np.ndarray, n: int, rng: np.random.Generator,
                 yaw_span_deg: float = 40.0, yaw_centre_deg: float = 0.0) -> np.ndarray:
    """n world points in front of the body: depth 4-25 m, bearing within +-yaw_span_deg of
    yaw_centre_deg, height -1.3..4 m, mapped through T_world_body. (n, 3) float64."""
    r = rng.uniform(4.0, 25.0, n)
    a = np.radians(yaw_centre_deg + rng.uniform(-yaw_span_deg, yaw_span_deg, n))
    pb = np.stack([r * np.cos(a), r * np.sin(a), rng.uniform(-1.3, 4.0, n)], axis=1)
    return pb @ T_world_body[:3, :3].T + T_world_body[:3, 3]


def unit_descriptors(n: int, rng: np.random.Generator, dim: int = 8) -> np.ndarray:
    """n random unit vectors (n, dim) float32."""
    d = rng.normal(size=(n, dim))
    return (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)


def splat_map(points_world: np.ndarray, desc: np.ndarray, T_world_true: np.ndarray, cam: CameraInfo,
              scale: int, sigma_cells: float = 1.0, rng: np.random.Generator | None = None) -> torch.Tensor:
    """Online descriptor map (1, D, H/s, W/s): each keypoint's descriptor splatted with a Gaussian
    (sigma in cells) at its projection under the true pose, over a weak random background, then
    L2-normalized per pixel like the LFE output."""
    rng = rng or np.random.default_rng(1)
    h, w = cam.height // scale, cam.width // scale
    pb = points_in_body(torch.as_tensor(points_world)[None], torch.as_tensor(T_world_true)[None])[0]
    uv, _, ok = project(pb, cam)
    uv, d = uv[ok].numpy(), desc[ok.numpy()]
    cell = (uv + 0.5) / scale - 0.5  # feature-map coordinates of the projections
    ys, xs = np.mgrid[0:h, 0:w]
    g = np.exp(-((xs[None] - cell[:, 0, None, None]) ** 2 + (ys[None] - cell[:, 1, None, None]) ** 2)
               / (2 * sigma_cells ** 2))  # (K, h, w)
    fmap = np.einsum("khw,kd->dhw", g, d) + 0.05 * rng.normal(size=(d.shape[1], h, w))
    fmap /= np.linalg.norm(fmap, axis=0, keepdims=True)
    return torch.as_tensor(fmap, dtype=torch.float32)[None]


def true_pose(T_world_prior: np.ndarray, offset: tuple[float, float, float]) -> np.ndarray:
    """T_world_prior @ T(dx, dy, dyaw)."""
    return T_world_prior @ offset_matrix(torch.tensor(offset, dtype=torch.float64)).numpy()


DEG = math.pi / 180.0


def make_scene(seed: int, truth: tuple[float, float, float], n: int = 128,
               cams: tuple[CameraInfo, ...] | None = None, scales: tuple[int, ...] = (8, 4, 2),
               yaw_centres_deg: tuple[float, ...] = (0.0,), yaw_span_deg: float = 40.0):
    """A full synthetic matching problem: keypoints {s: KeypointSet} (n per scale, spread over
    the bearings yaw_centre +- yaw_span of each entry), online cameras with splatted maps at the
    true pose, T_world_prior (1, 4, 4) float64 tensor. Returns (keypoints, online, T_prior)."""
    from da4ad.visual_meas.matching import KeypointSet, OnlineCamera

    rng = np.random.default_rng(seed)
    cams = cams or (camera(),)
    T_prior = pose(120.0 + seed, -40.0, 0.4, rng.uniform(-3.0, 3.0), 0.01, -0.015)
    T_true = true_pose(T_prior, truth)
    keypoints, maps = {}, {c.name: {} for c in cams}
    for s in scales:
        per = [scene_points(T_true, n // len(yaw_centres_deg), rng, yaw_span_deg, yc) for yc in yaw_centres_deg]
        P = np.concatenate(per)
        D = unit_descriptors(len(P), rng)
        keypoints[s] = KeypointSet.stack([P], [D])
        for c in cams:
            maps[c.name][s] = splat_map(P, D, T_true, c, s, 1.0, rng)
    online = [OnlineCamera(c, maps[c.name]) for c in cams]
    return keypoints, online, torch.as_tensor(T_prior)[None]
