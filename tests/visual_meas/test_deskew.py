"""deskew: a hand-built sweep of fixed world points seen from a moving, turning car, each point
at its own time; de-skewed, every point is where the LiDAR at the scan's stamp sees it."""

from __future__ import annotations

import numpy as np
import pytest

from da4ad.io.errors import InputError
from da4ad.io.records import LidarScan
from da4ad.visual_meas.deskew import deskew

STAMP = 1_700_000_000_000_000_000  # ns


def T_world_body(t_ns: int) -> np.ndarray:
    """The car at 12 m/s along a heading that turns at 0.4 rad/s, climbing 0.5 m/s (a pose
    stream, written out)."""
    s = (t_ns - STAMP) / 1e9
    yaw = 0.3 + 0.4 * s
    c, n = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, -n, 0.0], [n, c, 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = [100.0 + 12.0 * s, -40.0 + 3.0 * s, 5.0 + 0.5 * s]
    return T


# the LiDAR 1.9 m up, 0.4 m ahead, turned 90 deg about z and rolled 2 deg
_r = np.radians(2.0)
T_BODY_LIDAR = np.array([[0.0, -1.0, 0.0, 0.4], [np.cos(_r), 0.0, -np.sin(_r), 0.0],
                         [np.sin(_r), 0.0, np.cos(_r), 1.9], [0.0, 0.0, 0.0, 1.0]])


def sweep(times_s: np.ndarray, seed: int = 0) -> tuple[LidarScan, np.ndarray]:
    """The scan (each point measured at STAMP + its time) and where the LiDAR at STAMP sees the
    same world points."""
    rng = np.random.default_rng(seed)
    world = np.column_stack([rng.uniform(70, 130, len(times_s)), rng.uniform(-70, -10, len(times_s)),
                             rng.uniform(4, 12, len(times_s)), np.ones(len(times_s))])
    seen = np.array([np.linalg.inv(T_world_body(STAMP + int(round(t * 1e9))) @ T_BODY_LIDAR) @ P
                     for t, P in zip(times_s, world)])[:, :3]
    at_stamp = (np.linalg.inv(T_world_body(STAMP) @ T_BODY_LIDAR) @ world.T).T[:, :3]
    n = len(times_s)
    scan = LidarScan(STAMP, seen.astype(np.float32), np.arange(n, dtype=np.float32),
                     np.zeros(n, np.uint16), "lidar_top", point_time=times_s)
    return scan, at_stamp


def test_a_moving_cars_sweep_is_moved_to_the_stamp_exactly() -> None:
    # 0.1 s sweep from 50 ms before the stamp, firing times on the 0.1 ms grid
    times = np.repeat(np.arange(-500, 500) * 1e-4, 3)
    scan, at_stamp = sweep(times)
    calls: list[int] = []

    def pose_at(t_ns: int) -> np.ndarray:
        calls.append(t_ns)
        return T_world_body(t_ns)

    out = deskew(scan, pose_at, T_BODY_LIDAR)
    skew = np.linalg.norm(scan.points - at_stamp, axis=1)
    assert skew.max() > 0.5  # the smear is real: up to 0.6 m of travel, plus the turn
    np.testing.assert_allclose(out.points, at_stamp, atol=2e-5)  # float32 points, ~100 m
    assert out.points.dtype == np.float32 and out.point_time is None
    assert out.frame_id == "lidar_top" and out.stamp_ns == STAMP
    np.testing.assert_array_equal(out.intensity, scan.intensity)
    assert len(set(calls)) == len(calls) == 1000  # one pose per occupied bin (the stamp's is one)
    assert deskew(out, pose_at, T_BODY_LIDAR) is out  # already de-skewed: no point_time


def test_times_off_the_grid_move_with_their_bins_pose() -> None:
    times = np.random.default_rng(3).uniform(-0.05, 0.05, 400)
    scan, at_stamp = sweep(times, seed=4)
    out = deskew(scan, T_world_body, T_BODY_LIDAR, resolution_ns=1_000_000)
    err = np.linalg.norm(out.points - at_stamp, axis=1)
    # half a 1 ms bin at 12.4 m/s plus 0.4 rad/s over 60 m of lever arm, no more
    assert 1e-4 < err.max() < 0.5e-3 * (12.4 + 0.4 * 60.0)


def test_no_point_time_is_a_no_op_and_bad_input_is_named() -> None:
    scan, _ = sweep(np.zeros(5))
    plain = LidarScan(STAMP, scan.points, scan.intensity, scan.ring, "lidar_top")
    assert deskew(plain, T_world_body, T_BODY_LIDAR) is plain
    with pytest.raises(InputError, match=r"lidar scan lidar_top at \d+ ns: point_time must be "
                                         r"\(5,\) like the points"):
        deskew(LidarScan(STAMP, scan.points, scan.intensity, scan.ring, "lidar_top",
                         point_time=np.zeros(4)), T_world_body, T_BODY_LIDAR)
    with pytest.raises(InputError, match="point_time holds NaN"):
        deskew(LidarScan(STAMP, scan.points, scan.intensity, scan.ring, "lidar_top",
                         point_time=np.full(5, np.nan)), T_world_body, T_BODY_LIDAR)
    with pytest.raises(InputError, match=r"pose_at\(\d+\): expected a finite \(4, 4\)"):
        deskew(scan, lambda t: np.eye(3), T_BODY_LIDAR)
    with pytest.raises(InputError, match="T_body_lidar: expected a finite"):
        deskew(scan, T_world_body, np.full((4, 4), np.nan))
