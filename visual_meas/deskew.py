"""LiDAR de-skew: a sweep's points moved into the LiDAR frame at the scan's stamp.

A spinning LiDAR measures each point at its own time while the car moves, so a sweep taken in
motion is smeared along the path. When the scan carries per-point time
(``LidarScan.point_time``, seconds relative to ``stamp_ns``), each point ``p_i`` measured at
``t_i`` is moved by ``T_lidar(stamp)^-1 T_lidar(t_i)``, where ``T_lidar(t) = T_world_body(t)
T_body_lidar`` comes from the pose stream (``pose_at``: T_world_body at an int ns stamp, e.g.
:meth:`da4ad.io.poses.PoseTrack.matrix` of the mapping poses, or a lookup in a
:class:`~da4ad.io.tf_tree.TfTree`).

Vectorised by binning: point times are rounded to a grid of ``resolution_ns`` and ``pose_at`` is
called once per occupied bin; a point off the grid is moved with its bin's pose (at most half a
bin away in time). Points whose times lie on the grid are moved exactly.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

import numpy as np

from da4ad.io.errors import InputError
from da4ad.io.records import LidarScan

DEFAULT_RESOLUTION_NS = 100_000  # ns: width of the time bins that share one pose


def _transform(T: np.ndarray, what: str) -> np.ndarray:
    arr = np.asarray(T, dtype=np.float64)
    if arr.shape != (4, 4) or not np.all(np.isfinite(arr)):
        raise InputError(f"{what}: expected a finite (4, 4) transform, got shape {arr.shape}")
    return arr


def deskew(scan: LidarScan, pose_at: Callable[[int], np.ndarray], T_body_lidar: np.ndarray,
           resolution_ns: int = DEFAULT_RESOLUTION_NS) -> LidarScan:
    """The scan with every point in the LiDAR frame at ``scan.stamp_ns`` (float32, as given),
    ``point_time`` None (its points now share the stamp, so a second call changes nothing); the
    scan itself when it has no per-point time.

    pose_at: int ns -> T_world_body (4, 4); T_body_lidar: (4, 4) the LiDAR's mounting.
    """
    t = scan.point_time
    if t is None:
        return scan
    where = f"lidar scan {scan.frame_id} at {scan.stamp_ns} ns"
    points = np.asarray(scan.points)
    t = np.asarray(t, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"{where}: points must be (N, 3), got shape {points.shape}")
    if t.shape != (len(points),):
        raise InputError(f"{where}: point_time must be ({len(points)},) like the points, got "
                         f"shape {t.shape}")
    if not np.all(np.isfinite(t)):
        raise InputError(f"{where}: point_time holds NaN or inf")
    if resolution_ns <= 0:
        raise InputError(f"{where}: resolution_ns must be > 0, got {resolution_ns}")
    T_bl = _transform(T_body_lidar, f"{where}: T_body_lidar")

    def lidar_pose(stamp_ns: int) -> np.ndarray:
        return _transform(pose_at(stamp_ns), f"{where}: pose_at({stamp_ns})") @ T_bl

    bins, which = np.unique(np.rint(t * (1e9 / resolution_ns)).astype(np.int64),
                            return_inverse=True)
    ref_inv = np.linalg.inv(lidar_pose(int(scan.stamp_ns)))
    moves = np.stack([np.eye(4) if b == 0 else
                      ref_inv @ lidar_pose(int(scan.stamp_ns) + int(b) * resolution_ns)
                      for b in bins])
    R, d = moves[which, :3, :3], moves[which, :3, 3]
    moved = np.einsum("nij,nj->ni", R, points.astype(np.float64)) + d
    return replace(scan, points=moved.astype(points.dtype, copy=False), point_time=None)
