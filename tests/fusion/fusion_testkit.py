"""Shared helpers of the fusion tests: an analytic constant-twist trajectory, simulated drives
turned into fusion datasets (with DA4AD measurements, or GNSS + IMU with a driver's filled
drop-outs), a fusion config matched to the simulated IMU, and the horizontal errors and silent
failures of a run against truth."""

from __future__ import annotations

from functools import lru_cache
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from da4ad.fusion.config import FusionConfig, load_fusion_config
from da4ad.fusion.dataset import Dataset, Truth
from da4ad.core.so3 import right_jacobian, skew
from da4ad.fusion.synthetic import SyntheticVisualOptions, synthetic_visual
from da4ad.fusion.updaters.height import FunctionHeightMap
from da4ad.io.records import FilterStatus, FusedState, ImuSample
from da4ad.sim.faults import interpolate_gap
from da4ad.sim.gnss import GnssConfig, simulate_gnss
from da4ad.sim.imu import ImuNoise, simulate_imu_arrays
from da4ad.sim.trajectory import GRAVITY, Trajectory, demo_trajectory

G_WORLD = np.array([0.0, 0.0, -GRAVITY])


class ConstantTwist:
    """Constant body velocity v_b (m/s) and body rate w (rad/s) from (p0, R0): exact
    kinematics R(t) = R0 Exp(w t), p(t) = p0 + R0 t Jl(w t) v_b (Jl = Jr^T)."""

    def __init__(self, v_body: np.ndarray, w_body: np.ndarray, p0: np.ndarray,
                 R0: np.ndarray) -> None:
        self.v, self.w, self.p0, self.R0 = (np.asarray(x, dtype=float) for x in
                                            (v_body, w_body, p0, R0))

    def pose(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(p (3,), v world (3,), R (3, 3)) at t seconds."""
        from da4ad.core.so3 import exp_so3
        phi = self.w * t_s
        R = self.R0 @ exp_so3(phi)
        Jl = right_jacobian(phi).T
        p = self.p0 + self.R0 @ (t_s * Jl @ self.v)
        return p, R @ self.v, R

    def imu(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(gyro (N, 3), accel (N, 3)): w, and the specific force w x v_b + R^T (0, 0, g)."""
        from da4ad.core.so3 import exp_so3
        n = len(t_s)
        R = self.R0 @ exp_so3(self.w[None] * np.asarray(t_s)[:, None])
        f = np.cross(self.w, self.v)[None] - np.einsum("nji,j->ni", R, G_WORLD)
        return np.tile(self.w, (n, 1)), f


def matched_config(**overrides: Any) -> FusionConfig:
    """The default fusion config with the IMU model of the simulator's default ImuNoise and no
    DA4AD inflation, the 99.9 % DA4AD gate and no correlated-error states (the synthetic
    measurements are white with exactly their claimed covariance)."""
    noise = ImuNoise()
    base: dict[str, Any] = {
        "visual": {"inflation": 1.0, "gate": {"probability": 0.999}, "error_state": {"enabled": False}},
        "gnss": {"error_state": {"enabled": False}},
        "imu": {"accelerometer_noise_density": noise.accelerometer_noise_density,
                "gyroscope_noise_density": noise.gyroscope_noise_density,
                "accelerometer_random_walk": noise.accelerometer_random_walk,
                "gyroscope_random_walk": noise.gyroscope_random_walk},
        "init": {"sigmas": {"accel_bias": max(noise.accelerometer_bias_std, 1e-3) * 1.5,
                            "gyro_bias": max(noise.gyroscope_bias_std, 1e-5) * 1.5}},
    }
    from da4ad.io.config import deep_merge
    return load_fusion_config(overrides=deep_merge(base, overrides))


@lru_cache(maxsize=8)
def trajectory(duration_s: float, seed: int) -> Trajectory:
    return demo_trajectory(duration_s, seed)


def height_map(traj: Trajectory) -> FunctionHeightMap:
    route = traj.route
    return FunctionHeightMap(route.ground_height, route.ground_gradient)


def drive_dataset(duration_s: float, seed: int, noise: ImuNoise | None = None,
                  visual: SyntheticVisualOptions | None = None, rate_hz: float = 200.0,
                  camera_hz: float = 10.0, delay_s: float = 0.03,
                  traj_seed: int | None = None,
                  clip_s: float | None = None) -> tuple[Dataset, Trajectory]:
    """A simulated drive as a fusion Dataset: IMU from the simulator (seeded), synthetic DA4AD
    measurements at camera_hz (first 0.05 s after the start), arriving delay_s late; only the
    first clip_s seconds when given (the demo drive itself is longer than duration_s)."""
    traj = trajectory(duration_s, seed if traj_seed is None else traj_seed)
    t, gyro, accel, _ = simulate_imu_arrays(traj, rate_hz, noise or ImuNoise(), seed=seed)
    end_ns = traj.end_ns if clip_s is None else min(traj.end_ns,
                                                     traj.start_ns + int(round(clip_s * 1e9)))
    keep = t <= end_ns
    imu = [ImuSample(int(t[k]), gyro[k], accel[k]) for k in np.flatnonzero(keep)]
    cam_t = np.arange(traj.start_ns + int(0.05e9), end_ns, int(round(1e9 / camera_hz)))
    s = traj.sample(cam_t)
    vis = synthetic_visual(cam_t, s.position, s.rotation.as_matrix(),
                           visual or SyntheticVisualOptions(), seed=seed + 1000)
    tt = np.arange(traj.start_ns, end_ns + int(0.01e9), int(0.01e9))
    ts = traj.sample(tt)
    truth = Truth(tt, ts.position, ts.rotation.as_quat())
    ds = Dataset(imu, vis.measurements, truth, height_map=height_map(traj),
                 visual_delay_ns=int(round(delay_s * 1e9)), name=f"drive{seed}")
    ds.outlier_indices = vis.outlier_indices  # type: ignore[attr-defined]
    return ds, traj


def gnss_imu_drive(duration_s: float, seed: int, rate_hz: float = 1.0,
                   interpolated: tuple[tuple[float, float], ...] = (), until_s: float | None = None,
                   outage: tuple[float, float] | None = None) -> tuple[Dataset, Trajectory, np.ndarray]:
    """A GNSS + IMU dataset of the simulated drive (no images): IMU at 200 Hz with its noise
    (seeded), the ``interpolated`` (t0, t1) s stretches replaced by the straight line between the
    samples around them (gyro and accelerometer, as a driver fills a drop-out); GNSS at
    ``rate_hz`` (seed + 5) without the fixes of ``outage`` (t0, t1) s; truth at 100 Hz; only the
    first ``until_s`` seconds when given. Also returns the trajectory and the whole drive's IMU
    arrays (N, 6: gyro, accelerometer) for further faults."""
    traj = trajectory(duration_s, seed)
    t, gyro, accel, _ = simulate_imu_arrays(traj, 200.0, ImuNoise(), seed)
    x = np.concatenate([gyro, accel], axis=1)
    for t0, t1 in interpolated:
        i0, i1 = np.searchsorted(t, traj.start_ns + np.array([int(t0 * 1e9), int(t1 * 1e9)]))
        x = interpolate_gap(t, x, int(i0), int(i1))
    end = traj.end_ns if until_s is None else traj.start_ns + int(until_s * 1e9)
    imu = [ImuSample(int(t[k]), x[k, :3], x[k, 3:]) for k in np.flatnonzero(t <= end)]
    cut = (0, -1) if outage is None else (traj.start_ns + int(outage[0] * 1e9), traj.start_ns + int(outage[1] * 1e9))
    fixes = [f for f in simulate_gnss(traj, GnssConfig(enabled=True, rate_hz=rate_hz, outage_rate_per_min=0.0),
                                      seed + 5)
             if f.stamp_ns <= end and not cut[0] <= f.stamp_ns < cut[1]]
    tt = np.arange(traj.start_ns, min(end + int(0.01e9), traj.end_ns), int(0.01e9))  # within the drive
    s = traj.sample(tt)
    return Dataset(imu, [], Truth(tt, s.position, s.rotation.as_quat()), gnss=fixes), traj, x


def errors(outputs: list[FusedState], truth: Truth) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(stamps ns, horizontal error m, horizontal std m (the worst axis), status) per output."""
    t = np.array([o.stamp_ns for o in outputs])
    tp, _ = truth.at(t)
    err = np.linalg.norm(np.array([o.position[:2] for o in outputs]) - tp[:, :2], axis=1)
    std = np.sqrt(np.linalg.eigvalsh(np.array([o.covariance[:2, :2] for o in outputs]))[:, -1])
    return t, err, std, np.array([int(o.status) for o in outputs])


def silent(err: np.ndarray, std: np.ndarray, status: np.ndarray) -> float:
    """Share of the epochs published VALID or OK with a true horizontal error over 3 sigma and
    over 0.5 m (a silent failure)."""
    return float(((status >= int(FilterStatus.OK)) & (err > 3 * std) & (err > 0.5)).mean())


def silent_share(outputs: list[FusedState], truth: Truth) -> float:
    """:func:`silent` of a run's outputs against truth."""
    _, err, std, status = errors(outputs, truth)
    return silent(err, std, status)


def skew_np(v: np.ndarray) -> np.ndarray:
    return skew(np.asarray(v, dtype=float))


def angle_between(R1: np.ndarray, R2: np.ndarray) -> float:
    """Rotation angle (rad) of R1^T R2 (scipy's rotation-vector norm: acos of the trace would
    resolve nothing below about 2e-8 rad)."""
    return float(Rotation.from_matrix(R1.T @ R2).magnitude())
