"""IMU simulation from a trajectory's exact kinematics.

Ideal readings: gyro = body angular rate; accelerometer = specific force R^T (a - g) with
g = (0, 0, -9.80665) m/s^2 in world ENU. Errors (a datasheet-style noise model): white noise with
density sigma per sqrt(Hz) becomes a per-sample std of sigma * sqrt(rate); bias random walk with
density sigma_w advances by sigma_w * sqrt(dt) per sample; optional scale factor and
misalignment (a fixed 3x3 (I + S + M) applied before bias and noise). A real sensor's faults
(scale factor and misalignment drawn per trial, bias instability, drop-outs, stuck and garbage
samples, stamp jitter and clock steps) are applied on top of these arrays by sim/faults.py.
"""

from __future__ import annotations

import numpy as np
from pydantic import Field

from da4ad.io.config import StrictModel
from da4ad.io.records import ImuSample

from .trajectory import GRAVITY, Trajectory


class ImuNoise(StrictModel):
    """IMU error model (units as in Kalibr/OpenVINS configs)."""

    accelerometer_noise_density: float = Field(2.0e-3, ge=0.0)  # m/s^2/sqrt(Hz)
    gyroscope_noise_density: float = Field(1.7e-4, ge=0.0)  # rad/s/sqrt(Hz)
    accelerometer_random_walk: float = Field(3.0e-5, ge=0.0)  # m/s^3/sqrt(Hz)
    gyroscope_random_walk: float = Field(2.0e-6, ge=0.0)  # rad/s^2/sqrt(Hz)
    accelerometer_bias_std: float = Field(0.02, ge=0.0)  # m/s^2, std of the initial bias draw
    gyroscope_bias_std: float = Field(5.0e-4, ge=0.0)  # rad/s, std of the initial bias draw
    scale_error_std: float = Field(0.0, ge=0.0)  # unitless, per-axis scale factor error std
    misalignment_std: float = Field(0.0, ge=0.0)  # rad, off-diagonal misalignment std

    @staticmethod
    def noise_free() -> "ImuNoise":
        return ImuNoise(accelerometer_noise_density=0.0, gyroscope_noise_density=0.0,
                        accelerometer_random_walk=0.0, gyroscope_random_walk=0.0,
                        accelerometer_bias_std=0.0, gyroscope_bias_std=0.0)


class ImuConfig(StrictModel):
    rate_hz: float = Field(200.0, gt=0.0, le=2000.0)  # sample rate
    noise: ImuNoise = ImuNoise()


def ideal_imu(traj: Trajectory, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free (gyro (N,3) rad/s, accel (N,3) m/s^2 specific force) in the body frame."""
    s = traj.sample(t_ns)
    f_world = s.acceleration + np.array([0.0, 0.0, GRAVITY])
    return s.angular_velocity, s.rotation.inv().apply(f_world)


def imu_times(traj: Trajectory, rate_hz: float) -> np.ndarray:
    """Sample stamps (int64 ns) from start to end at ``rate_hz``."""
    period_ns = int(round(1e9 / rate_hz))
    return np.arange(traj.start_ns, traj.end_ns + 1, period_ns, dtype=np.int64)


def simulate_imu_arrays(traj: Trajectory, rate_hz: float, noise: ImuNoise, seed: int
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """(t_ns (N,), gyro (N,3), accel (N,3), truth) where truth holds the true biases
    'gyro_bias' and 'accel_bias' (N,3) that were added."""
    rng = np.random.default_rng(seed)
    t_ns = imu_times(traj, rate_hz)
    gyro, accel = ideal_imu(traj, t_ns)
    n = len(t_ns)
    dt = 1.0 / rate_hz
    bg0 = rng.normal(0.0, noise.gyroscope_bias_std, 3)
    ba0 = rng.normal(0.0, noise.accelerometer_bias_std, 3)
    bg = bg0 + np.cumsum(rng.normal(0.0, noise.gyroscope_random_walk * np.sqrt(dt), (n, 3)), axis=0)
    ba = ba0 + np.cumsum(rng.normal(0.0, noise.accelerometer_random_walk * np.sqrt(dt), (n, 3)), axis=0)
    M = np.eye(3) + np.diag(rng.normal(0.0, noise.scale_error_std, 3))
    M += (1 - np.eye(3)) * rng.normal(0.0, noise.misalignment_std, (3, 3))
    gyro_m = gyro @ M.T + bg + rng.normal(0.0, noise.gyroscope_noise_density * np.sqrt(rate_hz), (n, 3))
    accel_m = accel @ M.T + ba + rng.normal(0.0, noise.accelerometer_noise_density * np.sqrt(rate_hz), (n, 3))
    return t_ns, gyro_m, accel_m, {"gyro_bias": bg, "accel_bias": ba}


def simulate_imu(traj: Trajectory, rate_hz: float, noise: ImuNoise, seed: int) -> list[ImuSample]:
    """IMU samples (body frame) over the whole trajectory."""
    t_ns, gyro, accel, _ = simulate_imu_arrays(traj, rate_hz, noise, seed)
    return [ImuSample(int(t), g, a) for t, g, a in zip(t_ns, gyro, accel)]
