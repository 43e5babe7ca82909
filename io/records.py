"""Plain typed records shared by every layer (io, sim, visual_meas, fusion, app).

Conventions (../DESIGN.md): time is int64 nanoseconds; frames follow REP-103 (world ENU, body
FLU, camera optical x right / y down / z forward); quaternions are (x, y, z, w) as in ROS and
scipy; ``T_a_b`` is a 4x4 homogeneous transform mapping b-coordinates into a.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

NS_PER_S = 1_000_000_000


def seconds(stamp_ns: int) -> float:
    """Nanoseconds -> seconds (only at the edges: TUM files, plots, reports)."""
    return stamp_ns / NS_PER_S


def nanoseconds(t_s: float) -> int:
    """Seconds -> int nanoseconds, rounded to the nearest nanosecond."""
    return int(round(t_s * NS_PER_S))


@dataclass(frozen=True, slots=True)
class ImuSample:
    """One IMU reading in the IMU frame (= body frame here unless a transform says otherwise).

    angular_velocity: (3,) rad/s; linear_acceleration: (3,) m/s^2 specific force (gravity
    included: a level car at rest reads about +9.81 on z).
    """

    stamp_ns: int
    angular_velocity: np.ndarray
    linear_acceleration: np.ndarray
    frame_id: str = "imu"
    receive_ns: int | None = None  # when it was recorded (the MCAP log time), None if unknown


@dataclass(frozen=True, slots=True)
class CameraInfo:
    """Intrinsics, lens distortion and mounting of one camera.

    K: (3, 3) pixels; T_body_camera: (4, 4) maps camera-optical coordinates into the body frame;
    distortion: (n,) coefficients in sensor_msgs/CameraInfo D order for ``distortion_model``:
    "plumb_bob" (k1 k2 p1 p2 k3, n = 5), "rational_polynomial" (k1 k2 p1 p2 k3 k4 k5 k6, n = 8)
    or "equidistant" (k1 k2 k3 k4, n = 4, OpenCV fisheye); all zeros: no distortion.
    """

    name: str
    width: int
    height: int
    K: np.ndarray
    T_body_camera: np.ndarray
    distortion: np.ndarray = field(default_factory=lambda: np.zeros(5))
    frame_id: str = ""
    distortion_model: str = "plumb_bob"

    def __post_init__(self) -> None:
        if not self.frame_id:
            object.__setattr__(self, "frame_id", f"camera_{self.name}")


@dataclass(frozen=True, slots=True)
class CameraFrame:
    """One image. image: (H, W, 3) uint8 RGB; camera: the CameraInfo.name it came from;
    encoding: how the log stored it (a CompressedImage's format, an Image's or RawImage's
    encoding such as "bgr8" or "bayer_rggb8"; "" when not from a log)."""

    stamp_ns: int
    camera: str
    image: np.ndarray
    info: CameraInfo | None = None
    encoding: str = ""


@dataclass(frozen=True, slots=True)
class LidarScan:
    """One LiDAR sweep in the LiDAR frame. points: (N, 3) float32 m; intensity: (N,) float32
    (zeros when the cloud has none); ring: (N,) uint16 beam index (zeros when the cloud has
    none); point_time: (N,) float64 s of each point relative to stamp_ns, or None when the cloud
    carries no per-point time."""

    stamp_ns: int
    points: np.ndarray
    intensity: np.ndarray
    ring: np.ndarray
    frame_id: str = "lidar"
    point_time: np.ndarray | None = None


@dataclass(frozen=True, slots=True)
class GnssFix:
    """A GNSS fix. position: (3,) world ENU m (converted from lat/lon/alt with the log's datum);
    covariance: (3, 3) m^2 in ENU (NaN when covariance_type is 0); latitude/longitude degrees,
    altitude m (WGS84); covariance_type as sensor_msgs/NavSatFix: 0 unknown, 1 approximated,
    2 diagonal known, 3 known."""

    stamp_ns: int
    position: np.ndarray
    covariance: np.ndarray
    latitude: float = float("nan")
    longitude: float = float("nan")
    altitude: float = float("nan")
    status: int = 0  # sensor_msgs/NavSatStatus: -1 no fix, 0 fix, 1 SBAS, 2 GBAS
    frame_id: str = "gnss"
    covariance_type: int = 2


@dataclass(frozen=True, slots=True)
class PoseStamped:
    """A pose of child_frame_id in frame_id (T_frame_child), optionally with twist and covariance.

    position: (3,) m; orientation: (4,) quaternion (x, y, z, w); linear_velocity: (3,) m/s in
    frame_id; angular_velocity: (3,) rad/s in child_frame_id (ROS Odometry convention);
    covariance: (6, 6) over (x, y, z, roll, pitch, yaw) as in ROS, or None.
    """

    stamp_ns: int
    position: np.ndarray
    orientation: np.ndarray
    frame_id: str = "map"
    child_frame_id: str = "base_link"
    linear_velocity: np.ndarray | None = None
    angular_velocity: np.ndarray | None = None
    covariance: np.ndarray | None = None


@dataclass(frozen=True, slots=True)
class StaticTransform:
    """A fixed extrinsic: T_parent_child (4, 4)."""

    parent: str
    child: str
    T_parent_child: np.ndarray
    stamp_ns: int = 0


@dataclass(frozen=True, slots=True)
class VisualMeasurement:
    """The seam between visual_meas and fusion: one DA4AD result.

    prior: (3,) the prior pose (x, y, yaw) in world ENU (m, m, rad) that the offset refers to.
    offset: (3,) (dx longitudinal, dy lateral, dyaw) in the body frame of the prior (m, m, rad):
        the estimated pose is prior composed with offset.
    covariance: (3, 3) of the offset, in the prior's body frame (m^2, m rad, rad^2).
    available: False when the N/A check fired; reason says why ("" when available).
    marginals: optional per-axis distributions {"x": (n,), "y": (n,), "yaw": (n,)} and their
        support {"x_grid": ...}; timings: milliseconds per stage.
    """

    stamp_ns: int
    prior: np.ndarray
    offset: np.ndarray
    covariance: np.ndarray
    available: bool = True
    reason: str = ""
    cameras: tuple[str, ...] = ()
    marginals: dict[str, np.ndarray] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)

    @staticmethod
    def unavailable(stamp_ns: int, prior: np.ndarray, reason: str,
                    cameras: tuple[str, ...] = (), timings: dict[str, float] | None = None
                    ) -> "VisualMeasurement":
        """An N/A measurement: no offset, infinite covariance, and the reason."""
        return VisualMeasurement(stamp_ns, np.asarray(prior, float), np.zeros(3),
                                 np.full((3, 3), np.inf), False, reason, cameras, {},
                                 dict(timings or {}))


@dataclass(frozen=True, slots=True)
class DecodeFailure:
    """A message that did not decode (garbage bytes, an undecodable image, NaN where none may
    be), handed on instead of raising when the reader is asked to report bad messages."""

    stamp_ns: int
    topic: str
    schema: str
    reason: str


class FilterStatus(IntEnum):
    """Per-epoch status, after Apollo MSF."""

    NOT_INIT = 0
    NOT_STABLE = 1
    OK = 2
    VALID = 3


@dataclass(frozen=True, slots=True)
class FusedState:
    """The estimator's output at one epoch.

    position (3,) m and velocity (3,) m/s in world ENU; orientation (4,) quaternion (x, y, z, w)
    of T_world_body; accel_bias (3,) m/s^2 and gyro_bias (3,) rad/s in the body frame;
    covariance (15, 15) over the error state [dp, dv, dtheta, dba, dbg] (local angular error).
    """

    stamp_ns: int
    position: np.ndarray
    velocity: np.ndarray
    orientation: np.ndarray
    accel_bias: np.ndarray
    gyro_bias: np.ndarray
    covariance: np.ndarray
    status: FilterStatus = FilterStatus.NOT_INIT
