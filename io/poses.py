"""A time-indexed pose track (ground truth or an estimate) with interpolation.

Positions interpolate linearly, orientations by slerp (scipy); queries outside the track's span
are an error rather than a silent extrapolation.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from .errors import InputError
from .records import PoseStamped


class PoseTrack:
    """stamps (N,) int64 ns, strictly increasing; positions (N, 3) m; quats (N, 4) (x, y, z, w)."""

    def __init__(self, stamps: np.ndarray, positions: np.ndarray, quats: np.ndarray) -> None:
        stamps = np.asarray(stamps, np.int64)
        order = np.argsort(stamps, kind="stable")
        stamps = stamps[order]
        keep = np.concatenate([[True], np.diff(stamps) > 0])  # drop duplicate stamps
        self.stamps = stamps[keep]
        self.positions = np.asarray(positions, float)[order][keep]
        self.rotations = Rotation.from_quat(np.asarray(quats, float)[order][keep])
        if len(self.stamps) < 2:
            raise InputError("pose track: need at least two poses with distinct stamps")
        self._t_s = (self.stamps - self.stamps[0]) / 1e9  # float seconds since the first pose
        self._slerp = Slerp(self._t_s, self.rotations)

    @classmethod
    def from_poses(cls, poses: Iterable[PoseStamped]) -> "PoseTrack":
        poses = list(poses)
        if len(poses) < 2:
            raise InputError(f"pose track: need at least two poses, got {len(poses)}")
        return cls(np.array([p.stamp_ns for p in poses]), np.array([p.position for p in poses]),
                   np.array([p.orientation for p in poses]))

    @property
    def start_ns(self) -> int:
        return int(self.stamps[0])

    @property
    def end_ns(self) -> int:
        return int(self.stamps[-1])

    def covers(self, t_ns: int | np.ndarray) -> np.ndarray:
        t = np.asarray(t_ns, np.int64)
        return (t >= self.stamps[0]) & (t <= self.stamps[-1])

    def interpolate(self, t_ns: np.ndarray) -> tuple[np.ndarray, Rotation]:
        """(positions (N, 3), rotations) at stamps inside the track's span."""
        t_ns = np.atleast_1d(np.asarray(t_ns, np.int64))
        if not self.covers(t_ns).all():
            raise InputError(f"pose track: stamps outside [{self.start_ns}, {self.end_ns}] ns")
        t = (t_ns - self.stamps[0]) / 1e9
        pos = np.column_stack([np.interp(t, self._t_s, self.positions[:, k]) for k in range(3)])
        return pos, self._slerp(t)

    def matrix(self, t_ns: int) -> np.ndarray:
        """T_world_body (4, 4) at one stamp."""
        p, r = self.interpolate(np.array([t_ns]))
        T = np.eye(4)
        T[:3, :3] = r.as_matrix()[0]
        T[:3, 3] = p[0]
        return T
