"""The IMU's mounting on the car: readings in the IMU's own frame turned into the body frame.

With R_body_imu the IMU's orientation in the body frame and r its position (the lever arm), the
body rate is w_b = R w_imu and the specific force at the body origin is
f_b = R f_imu - dw/dt x r - w_b x (w_b x r) (the IMU, off the origin, also feels the tangential
and centripetal acceleration of its lever arm). dw/dt is the finite difference of consecutive
body rates (zero for the first sample).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from da4ad.io.records import ImuSample

from .config import ImuNoiseConfig
from da4ad.core.so3 import rotation_from_rpy


class ImuMount:
    """IMU frame -> body frame for single samples and batches (keeps the previous rate)."""

    def __init__(self, R_body_imu: np.ndarray, lever_arm: np.ndarray) -> None:
        self.R = np.asarray(R_body_imu, dtype=float)
        self.r = np.asarray(lever_arm, dtype=float)
        self.identity = bool(np.array_equal(self.R, np.eye(3)) and not self.r.any())
        self._prev: tuple[int, np.ndarray] | None = None

    @staticmethod
    def from_config(imu: ImuNoiseConfig) -> "ImuMount":
        roll, pitch, yaw = (math.radians(a) for a in imu.rotation_rpy_deg)
        R = np.eye(3) if not any(imu.rotation_rpy_deg) else rotation_from_rpy(roll, pitch, yaw)
        return ImuMount(R, np.asarray(imu.lever_arm, dtype=float))

    @property
    def state(self) -> tuple[int, np.ndarray] | None:
        """The previous sample's (stamp, body rate) the lever-arm term differentiates against."""
        return self._prev

    @state.setter
    def state(self, value: tuple[int, np.ndarray] | None) -> None:
        self._prev = value

    def batch_to_body(self, stamps_ns: np.ndarray, readings: np.ndarray) -> np.ndarray:
        """Readings (N, 6) (gyro rad/s, accel m/s^2, IMU frame) at stamps (N,) ns -> body."""
        w = readings[:, :3] @ self.R.T
        f = readings[:, 3:] @ self.R.T
        if self.r.any():
            t = np.asarray(stamps_ns, dtype=np.int64)
            prev_t = t[0] if self._prev is None else self._prev[0]
            prev_w = w[0] if self._prev is None else self._prev[1]
            dt = np.diff(t, prepend=prev_t) * 1e-9
            dw = np.diff(w, axis=0, prepend=prev_w[None])
            wdot = np.where(dt[:, None] > 0.0, dw / np.where(dt > 0.0, dt, 1.0)[:, None], 0.0)
            f = f - np.cross(wdot, self.r) - np.cross(w, np.cross(w, self.r))
        self._prev = (int(stamps_ns[-1]), w[-1].copy())
        return np.concatenate([w, f], axis=1)

    def to_body(self, sample: ImuSample) -> ImuSample:
        """One sample in the body frame."""
        reading = np.concatenate([np.asarray(sample.angular_velocity, dtype=float),
                                  np.asarray(sample.linear_acceleration, dtype=float)])
        if reading.shape != (6,):
            return sample  # the intake names the wrong shape
        body = self.batch_to_body(np.array([sample.stamp_ns]), reading[None])[0]
        return replace(sample, angular_velocity=body[:3], linear_acceleration=body[3:])
