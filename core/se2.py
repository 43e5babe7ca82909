"""Planar poses (x, y, yaw) and the DA4AD offset algebra, in one place.

A DA4AD offset (dx, dy, dyaw) lives in the body frame of its prior pose (REP-103: x forward, y left),
so the pose it stands for is ``T_world_prior @ T(dx, dy, dyaw)``. Yaw is wrapped into [-pi, pi).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from .so3 import wrap_angle


def planar_pose(T: np.ndarray) -> np.ndarray:
    """(x, y, yaw) (m, m, rad) of a pose T_world_body (4, 4), or (N, 3) of poses (N, 4, 4)."""
    T = np.asarray(T, dtype=np.float64)
    return np.stack([T[..., 0, 3], T[..., 1, 3], np.arctan2(T[..., 1, 0], T[..., 0, 0])], axis=-1)


def offset_matrix(offset: np.ndarray) -> np.ndarray:
    """T(dx, dy, dyaw) (4, 4): the planar transform an offset stands for."""
    T = np.eye(4)
    c, s = np.cos(float(offset[2])), np.sin(float(offset[2]))
    T[:2, :2] = [[c, -s], [s, c]]
    T[:2, 3] = offset[:2]
    return T


def compose_offset_matrix(T_world_prior: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """T_world_prior @ T(dx, dy, dyaw): the 4x4 pose an offset in the prior's body frame stands for."""
    return np.asarray(T_world_prior, dtype=np.float64) @ offset_matrix(offset)


def compose_offset(prior: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """(x, y, yaw) world of a prior (x, y, yaw) composed with an offset (dx, dy, dyaw) in the prior's
    body frame; (3,) or (N, 3) each."""
    prior, offset = np.asarray(prior, dtype=np.float64), np.asarray(offset, dtype=np.float64)
    c, s = np.cos(prior[..., 2]), np.sin(prior[..., 2])
    dx, dy = offset[..., 0], offset[..., 1]
    return np.stack([prior[..., 0] + c * dx - s * dy, prior[..., 1] + s * dx + c * dy,
                     wrap_angle(prior[..., 2] + offset[..., 2])], axis=-1)


def body_to_world_covariance(covariance: np.ndarray, yaw: float) -> np.ndarray:
    """A (3, 3) covariance over (x, y, yaw) in a body frame of heading ``yaw``, rotated into the world."""
    c, s = np.cos(yaw), np.sin(yaw)
    J = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return J @ np.asarray(covariance, dtype=np.float64) @ J.T


def pose_matrix(position: np.ndarray, quaternion_xyzw: np.ndarray) -> np.ndarray:
    """T_world_body (4, 4) from a position (3,) and a quaternion (x, y, z, w)."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(quaternion_xyzw).as_matrix()
    T[:3, 3] = position
    return T
