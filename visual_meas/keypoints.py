"""Attentive keypoint selection (AKS), the paper's section "Attentive Keypoint Selection".

Candidates are the image pixels that carry a projected LiDAR point (:func:`lidar_candidates`).
From them, K are drawn at random (seeded) and then M keypoints are picked by

- FPS (training):       q = argmax_{q in Q} min_{s in S} d(q, s)            (paper eq. 1)
- WFPS (map building):  q = argmax_{q in Q} w(q) * min_{s in S} d(q, s)     (paper eq. 2)
- top-K (ablation):     the M candidates of highest weight
- random (ablation):    the first M of the K random candidates

with d the Euclidean distance in pixel space (default; spreads keypoints over the image, which
conditions both translation and yaw) or in world space (``space="world"``). The first FPS pick is
the first random candidate (FPS is seeded by the random draw); the first WFPS pick is the
candidate of highest weight, which is what eq. 2 gives with an empty S read as d = +inf.
Each pick is one vectorized update over all K candidates, so a selection costs M passes of O(K).
Selection stops early when no remaining candidate has a positive score (only duplicates of picked
points or zero weights are left), so fewer than M indices can come back.
"""

from __future__ import annotations

import numpy as np

from da4ad.io.errors import InputError
from da4ad.io.records import CameraInfo

from .geometry import project_world_points

METHODS = ("fps", "wfps", "topk", "random")
SPACES = ("pixel", "world")


def farthest_point_sampling(points: np.ndarray, num: int, weights: np.ndarray | None = None,
                            start: int | None = None) -> np.ndarray:
    """(Weighted) farthest point sampling.

    points (K, D) float; num: how many to pick; weights (K,) >= 0 turns FPS into WFPS (eq. 2);
    start: index of the first pick (default: 0 for FPS, argmax weight for WFPS).
    Returns int64 indices (<= num,) into points, in pick order.
    """
    pts = np.asarray(points, dtype=np.float64)
    K = pts.shape[0]
    if pts.ndim != 2:
        raise InputError(f"farthest_point_sampling: points must be (K, D), got {pts.shape}")
    w = None if weights is None else np.asarray(weights, dtype=np.float64)
    if w is not None and (w.shape != (K,) or not np.all(np.isfinite(w)) or np.any(w < 0)):
        raise InputError(f"farthest_point_sampling: weights must be (K,) = ({K},) finite and >= 0")
    num = min(int(num), K)
    if num <= 0:
        return np.zeros(0, dtype=np.int64)
    if start is None:
        start = int(np.argmax(w)) if w is not None else 0
    picks = np.empty(num, dtype=np.int64)
    picks[0] = start
    min_dist = np.linalg.norm(pts - pts[start], axis=1)
    for i in range(1, num):
        score = min_dist if w is None else w * min_dist
        best = int(np.argmax(score))
        if score[best] <= 0.0:  # only picked points, duplicates or zero weights remain
            return picks[:i]
        picks[i] = best
        np.minimum(min_dist, np.linalg.norm(pts - pts[best], axis=1), out=min_dist)
    return picks


def select_keypoints(pixels: np.ndarray, points_world: np.ndarray, num_keypoints: int,
                     method: str = "fps", weights: np.ndarray | None = None,
                     num_candidates: int = 2048, rng: np.random.Generator | None = None,
                     space: str = "pixel") -> np.ndarray:
    """AKS: K random candidates, then FPS / WFPS / top-K / random among them.

    pixels (N, 2) full-resolution pixel coordinates of the LiDAR-backed candidates; points_world
    (N, 3) their 3-D world points (m); weights (N,) attention values in [0, 1] (required by
    "wfps" and "topk"); num_candidates: K; rng: a seeded numpy Generator (default seed 0).
    Returns int64 indices (M <= num_keypoints,) into the N candidates.
    """
    if method not in METHODS:
        raise ValueError(f"keypoint method {method!r} is not one of {METHODS}")
    if space not in SPACES:
        raise ValueError(f"keypoint space {space!r} is not one of {SPACES}")
    pixels = np.asarray(pixels, dtype=np.float64)
    points_world = np.asarray(points_world, dtype=np.float64)
    N = pixels.shape[0]
    if pixels.shape != (N, 2) or points_world.shape != (N, 3):
        raise InputError(f"select_keypoints: pixels (N, 2) and points_world (N, 3) expected, "
                         f"got {pixels.shape} and {points_world.shape}")
    if method in ("wfps", "topk"):
        if weights is None:
            raise InputError(f"select_keypoints: method {method!r} needs weights (N,)")
        weights = np.asarray(weights, dtype=np.float64)
        if weights.shape != (N,):
            raise InputError(f"select_keypoints: weights must be ({N},), got {weights.shape}")
    rng = rng if rng is not None else np.random.default_rng(0)
    cand = rng.permutation(N)[: min(int(num_candidates), N)]
    if method == "random":
        return cand[:num_keypoints].astype(np.int64)
    if method == "topk":
        assert weights is not None  # checked above for wfps and topk
        order = np.argsort(-weights[cand], kind="stable")
        return cand[order[:num_keypoints]].astype(np.int64)
    coords = pixels[cand] if space == "pixel" else points_world[cand]
    w = weights[cand] if method == "wfps" and weights is not None else None
    return cand[farthest_point_sampling(coords, num_keypoints, w)]


def lidar_candidates(points_world: np.ndarray, T_world_body: np.ndarray, camera: CameraInfo,
                     min_depth_m: float = 0.5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The AKS candidates of one map image: LiDAR points projected into the camera.

    points_world (N, 3) m; T_world_body (4, 4) the image's body pose; camera its CameraInfo.
    Points behind the camera or outside the image are dropped; when several points fall into the
    same pixel only the nearest is kept (a one-pixel z-buffer: the others are likely occluded).
    Returns pixels (M, 2) float64, their world points (M, 3) and depths (M,) m.
    """
    pw = np.asarray(points_world, dtype=np.float64)
    uv, depth, valid = project_world_points(pw, T_world_body, camera, min_depth_m)
    uv, depth, pw = uv[valid], depth[valid], pw[valid]
    pix = np.floor(uv + 0.5).astype(np.int64)
    flat = pix[:, 1] * camera.width + pix[:, 0]
    order = np.lexsort((depth, flat))  # by pixel, nearest first
    first = np.ones(order.size, dtype=bool)
    first[1:] = flat[order][1:] != flat[order][:-1]
    keep = order[first]
    return uv[keep], pw[keep], depth[keep]
