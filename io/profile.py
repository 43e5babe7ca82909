"""Sensor profiles: where everything is in a log (topics, frame ids, cameras, pose sources, time
source) and the per-sensor overrides (intrinsics, extrinsics, noise) a log cannot tell.

A profile is a strict YAML config (:class:`SensorProfile`, loaded with :func:`load_profile`):
unknown keys and wrong types are errors naming the key. The packaged ``configs/profiles/sim.yaml``
describes the simulator's own logs, so they need no profile; ``da4ad profile LOG.mcap`` writes a
best guess for any other log.

Cameras are a list of entries, one per camera (``name``, ``image_topic``, ...). One entry may be
a pattern instead: ``name: "{camera}"`` with ``{camera}`` in its topics stands for every camera
whose image topic the log has (the simulator's logs hold the cameras a run asked for).

Extrinsics overrides give a sensor frame in the body frame (REP-103 FLU): ``xyz_m`` is the
sensor's origin, ``rpy_deg`` its rotation as roll, pitch, yaw applied as ZYX Euler angles (yaw
about z first, as tf's static_transform_publisher takes them); a camera's frame is the frame of
its image (the optical frame for ROS cameras: x right, y down, z forward).

:meth:`SensorProfile.check_against` checks a profile against a log's topics before any work: a
topic the profile names that the log lacks, or one that carries a type the key cannot take, is
one InputError naming the profile key and the topic and listing what the log has.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import Field, field_validator, model_validator
from scipy.spatial.transform import Rotation

from .config import StrictModel, load_config, packaged_config
from .errors import InputError
from .geodesy import Datum
from .topics import TopicConfig

PACKAGED_PROFILE = "profiles/sim.yaml"
CAMERA_PLACEHOLDER = "{camera}"

Vector3 = tuple[float, float, float]
PositiveVector3 = tuple[Annotated[float, Field(gt=0.0)], Annotated[float, Field(gt=0.0)],
                        Annotated[float, Field(gt=0.0)]]

# The message types each kind of topic may carry (ROS 2 names; Foxglove protobuf where the
# package reads one). ROS 1 style names (pkg/Type) are compared as pkg/msg/Type.
IMU_SCHEMAS = frozenset({"sensor_msgs/msg/Imu"})
GNSS_SCHEMAS = frozenset({"sensor_msgs/msg/NavSatFix", "foxglove.LocationFix"})
LIDAR_SCHEMAS = frozenset({"sensor_msgs/msg/PointCloud2", "foxglove.PointCloud"})
IMAGE_SCHEMAS = frozenset({"sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage",
                           "foxglove.RawImage", "foxglove.CompressedImage"})
CAMERA_INFO_SCHEMAS = frozenset({"sensor_msgs/msg/CameraInfo", "foxglove.CameraCalibration"})
TF_SCHEMAS = frozenset({"tf2_msgs/msg/TFMessage", "foxglove.FrameTransform",
                        "foxglove.FrameTransforms"})
POSE_SCHEMAS: dict[str, frozenset[str]] = {
    "odometry": frozenset({"nav_msgs/msg/Odometry"}),
    "pose": frozenset({"geometry_msgs/msg/PoseStamped", "foxglove.PoseInFrame"}),
    "pose_with_covariance": frozenset({"geometry_msgs/msg/PoseWithCovarianceStamped"}),
    "tf": TF_SCHEMAS,
}


def normalize_schema(name: str) -> str:
    """``pkg/Type`` (ROS 1 style) as ``pkg/msg/Type``; other names unchanged."""
    parts = name.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 and parts[0] and parts[1] else name


class Extrinsics(StrictModel):
    """A sensor frame in the body frame (T_body_sensor), overriding what tf says."""

    xyz_m: Vector3 = (0.0, 0.0, 0.0)  # m, the sensor's origin in the body frame (FLU)
    rpy_deg: Vector3 = (0.0, 0.0, 0.0)  # deg, roll, pitch, yaw (ZYX: yaw about z first)

    def matrix(self) -> np.ndarray:
        """T_body_sensor (4, 4)."""
        T = np.eye(4)
        roll, pitch, yaw = self.rpy_deg
        T[:3, :3] = Rotation.from_euler("ZYX", [yaw, pitch, roll], degrees=True).as_matrix()
        T[:3, 3] = self.xyz_m
        return T


class Intrinsics(StrictModel):
    """A camera's calibration, overriding (or standing in for) its CameraInfo."""

    width: int = Field(gt=0)  # pixels
    height: int = Field(gt=0)  # pixels
    fx: float = Field(gt=0.0)  # pixels
    fy: float = Field(gt=0.0)  # pixels
    cx: float  # pixels, principal point
    cy: float  # pixels
    distortion_model: Literal["plumb_bob", "rational_polynomial", "equidistant"] = "plumb_bob"
    # plumb_bob: k1 k2 p1 p2 k3 (5); rational_polynomial: k1 k2 p1 p2 k3 k4 k5 k6 (8);
    # equidistant: k1 k2 k3 k4 (4); empty: no distortion
    distortion: list[float] = []

    @model_validator(mode="after")
    def _distortion_length(self) -> "Intrinsics":
        expected = {"plumb_bob": (5,), "rational_polynomial": (8,), "equidistant": (4,)}[self.distortion_model]
        if self.distortion and len(self.distortion) not in expected:
            raise ValueError(f"distortion: {self.distortion_model} takes {expected[0]} coefficients, "
                             f"got {len(self.distortion)}")
        return self

    def K(self) -> np.ndarray:
        """The 3x3 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def D(self) -> np.ndarray:
        """The distortion coefficients (zeros of the model's length when none are given)."""
        n = {"plumb_bob": 5, "rational_polynomial": 8, "equidistant": 4}[self.distortion_model]
        return np.asarray(self.distortion or [0.0] * n, dtype=np.float64)


class ImuNoise(StrictModel):
    """IMU noise densities overriding the fusion config's (None: the fusion config's)."""

    accelerometer_noise_density: float | None = Field(None, gt=0.0)  # m/s^2/sqrt(Hz)
    gyroscope_noise_density: float | None = Field(None, gt=0.0)  # rad/s/sqrt(Hz)
    accelerometer_random_walk: float | None = Field(None, gt=0.0)  # m/s^3/sqrt(Hz)
    gyroscope_random_walk: float | None = Field(None, gt=0.0)  # rad/s^2/sqrt(Hz)


class ImuProfile(StrictModel):
    topic: str | None = "/imu/data"  # sensor_msgs/msg/Imu; None: the log has no IMU
    required: bool = True  # False: a log without the topic passes the profile's check
    frame_id: str | None = "imu"  # the IMU's tf frame; None: the messages' header frame_id
    extrinsics: Extrinsics | None = None  # T_body_imu; None: from tf (body_frame -> frame_id)
    noise: ImuNoise | None = None


class GnssNoise(StrictModel):
    """GNSS noise model overriding the fusion config's (None: the fusion config's)."""

    inflation: float | None = Field(None, gt=0.0)  # factor on the receiver's covariance
    variance_floor: Vector3 | None = None  # m^2, per axis (east, north, up)


class GeodeticDatum(StrictModel):
    """The geodetic position of the map frame's origin (WGS84): where ENU (0, 0, 0) is."""

    latitude: float = Field(ge=-90.0, le=90.0)  # deg, WGS84
    longitude: float = Field(ge=-180.0, le=180.0)  # deg, WGS84
    altitude: float  # m, height above the WGS84 ellipsoid (as NavSatFix.altitude)

    def to_datum(self) -> Datum:
        return Datum(self.latitude, self.longitude, self.altitude)


class GnssProfile(StrictModel):
    topic: str | None = "/gnss/fix"  # sensor_msgs/msg/NavSatFix; None: the log has no GNSS
    required: bool = False  # False: a log without the topic passes the profile's check
    antenna_frame: str | None = None  # the antenna's tf frame (lever arm from tf); None: not from tf
    lever_arm_m: Vector3 | None = None  # m, antenna in the body frame (FLU); None: from tf
    # m, 1-sigma (east, north, up; one number: the same on every axis) of fixes whose covariance
    # type is 0 (unknown): the fusion config's gnss.unknown_covariance_sigma; None: the fusion config's
    unknown_covariance_sigma_m: PositiveVector3 | None = None
    noise: GnssNoise | None = None
    # the map frame's origin; None: the log's datum metadata, else the map's (build-map stores or
    # estimates one), else, without a map, the first fix as a local origin (io/datum.py)
    datum: GeodeticDatum | None = None

    @field_validator("unknown_covariance_sigma_m", mode="before")
    @classmethod
    def _sigma_triple(cls, value: Any) -> Any:
        """One number stands for the same sigma on every axis."""
        if isinstance(value, (str, bool)):
            raise ValueError(f"expected a sigma in m (a number) or three (east, north, up), got {value!r}")
        if isinstance(value, (int, float)):
            return (value, value, value)
        return tuple(value) if isinstance(value, list) else value


class LidarProfile(StrictModel):
    topic: str | None = "/lidar/points"  # sensor_msgs/msg/PointCloud2; None: the log has no LiDAR
    required: bool = False  # False: a log without the topic passes (only build-map reads it)
    frame_id: str | None = "lidar"  # None: the messages' header frame_id
    extrinsics: Extrinsics | None = None  # T_body_lidar; None: from tf


class CameraProfile(StrictModel):
    """One camera, or with ``name: "{camera}"`` every camera whose topics match the pattern."""

    name: str = Field(min_length=1)
    image_topic: str = Field(min_length=1)  # sensor_msgs/msg/Image or CompressedImage
    camera_info_topic: str | None = None  # sensor_msgs/msg/CameraInfo; None: intrinsics required
    frame_id: str | None = None  # None: the messages' header frame_id
    intrinsics: Intrinsics | None = None  # None: from the CameraInfo
    extrinsics: Extrinsics | None = None  # T_body_camera; None: from tf (body_frame -> frame_id)
    # s, from exposure to the header stamp, taken off every frame's stamp; None: none known (the
    # stamps are exposure times, as 0)
    latency_s: float | None = None

    @model_validator(mode="after")
    def _pattern(self) -> "CameraProfile":
        topics = [self.image_topic] + ([self.camera_info_topic] if self.camera_info_topic else [])
        if self.is_pattern:
            if CAMERA_PLACEHOLDER not in self.image_topic:
                raise ValueError(f"name {CAMERA_PLACEHOLDER!r} is a pattern: image_topic must hold "
                                 f"{CAMERA_PLACEHOLDER!r}, got {self.image_topic!r}")
            if self.frame_id is not None and CAMERA_PLACEHOLDER not in self.frame_id:
                raise ValueError(f"a pattern's frame_id must hold {CAMERA_PLACEHOLDER!r} or be null")
        else:
            if "{" in self.name or "}" in self.name:
                raise ValueError(f"name {self.name!r}: braces only as the pattern {CAMERA_PLACEHOLDER!r}")
            for t in topics:
                if CAMERA_PLACEHOLDER in t:
                    raise ValueError(f"topic {t!r} holds {CAMERA_PLACEHOLDER!r} but the camera is named "
                                     f"{self.name!r} (a pattern's name is {CAMERA_PLACEHOLDER!r})")
        if self.camera_info_topic is None and self.intrinsics is None:
            raise ValueError("give camera_info_topic or intrinsics (the camera needs a calibration)")
        return self

    @property
    def is_pattern(self) -> bool:
        return self.name == CAMERA_PLACEHOLDER

    def for_name(self, name: str) -> "CameraProfile":
        """This entry for camera ``name`` (a pattern's placeholders filled in)."""
        if not self.is_pattern:
            return self
        fill = lambda s: None if s is None else s.replace(CAMERA_PLACEHOLDER, name)  # noqa: E731
        return self.model_copy(update={"name": name, "image_topic": fill(self.image_topic),
                                       "camera_info_topic": fill(self.camera_info_topic),
                                       "frame_id": fill(self.frame_id)})

    def match(self, topic: str) -> str | None:
        """The camera name a pattern's image topic gives ``topic``, else None."""
        if not self.is_pattern:
            return self.name if topic == self.image_topic else None
        head, _, tail = self.image_topic.partition(CAMERA_PLACEHOLDER)
        m = re.fullmatch(re.escape(head) + r"([^/]+)" + re.escape(tail), topic)
        return m.group(1) if m else None


# The simulator's cameras (every camera a run asked for): the default camera entry.
SIM_CAMERAS = CameraProfile(name=CAMERA_PLACEHOLDER, image_topic="/camera/{camera}/image/compressed",
                            camera_info_topic="/camera/{camera}/camera_info", frame_id="camera_{camera}")


class PoseSource(StrictModel):
    """Where poses of the body come from (a reference INS, an offline SLAM result, the
    simulator's ground truth)."""

    kind: Literal["odometry", "pose", "pose_with_covariance", "tf"] = "odometry"
    topic: str | None = "/ground_truth/odometry"  # None with kind tf: the profile's tf_topic
    parent_frame: str = "map"  # the world frame the poses are given in (ENU)
    child_frame: str | None = "base_link"  # the frame posed; None: the profile's body_frame
    required: bool = False  # True: a log without the topic fails the profile's check

    @model_validator(mode="after")
    def _topic(self) -> "PoseSource":
        if self.topic is None and self.kind != "tf":
            raise ValueError(f"kind {self.kind} needs a topic")
        return self


class SensorProfile(StrictModel):
    """Where everything is in a log; configs/profiles/sim.yaml documents every key. The defaults
    describe the simulator's logs (the packaged profile holds the same values)."""

    body_frame: str = "base_link"  # the vehicle frame (FLU) that poses and extrinsics refer to
    time_source: Literal["header", "log"] = "header"  # message time: header stamp or MCAP log time
    tf_static_topic: str | None = "/tf_static"  # None: the log has no static transforms
    tf_topic: str | None = "/tf"  # dynamic transforms; may be absent from the log
    imu: ImuProfile = ImuProfile()
    gnss: GnssProfile = GnssProfile()
    lidar: LidarProfile = LidarProfile()
    cameras: list[CameraProfile] | None = [SIM_CAMERAS]  # None: the log has no cameras
    mapping_pose: PoseSource | None = PoseSource()  # poses a map is built from; None: no such source
    truth_pose: PoseSource | None = PoseSource()  # poses results are scored against; None: no truth

    @model_validator(mode="after")
    def _one_pattern(self) -> "SensorProfile":
        if sum(c.is_pattern for c in self.cameras or []) > 1:
            raise ValueError(f"cameras: at most one pattern entry (name {CAMERA_PLACEHOLDER!r})")
        for key, src in (("mapping_pose", self.mapping_pose), ("truth_pose", self.truth_pose)):
            if src is not None and src.kind == "tf" and src.topic is None and self.tf_topic is None:
                raise ValueError(f"{key}: kind tf without a topic needs tf_topic")
        return self

    # -- cameras

    @property
    def _cams(self) -> list[CameraProfile]:
        return self.cameras or []

    def camera_names(self, topics: Iterable[str]) -> list[str]:
        """Every camera the profile names, in profile order; a pattern entry adds the cameras
        whose image topics ``topics`` (a log's) hold, sorted by name."""
        topics = list(topics)
        out: list[str] = []
        for c in self._cams:
            if c.is_pattern:
                found = sorted({n for t in topics if (n := c.match(t)) is not None})
                out += [n for n in found if n not in out and not self._explicit(n)]
            else:
                out.append(c.name)
        return out

    def _explicit(self, name: str) -> CameraProfile | None:
        return next((c for c in self._cams if not c.is_pattern and c.name == name), None)

    def camera(self, name: str) -> CameraProfile:
        """The entry of camera ``name`` (a pattern filled in); InputError when the profile
        has none for it."""
        explicit = self._explicit(name)
        if explicit is not None:
            return explicit
        pattern = next((c for c in self._cams if c.is_pattern), None)
        if pattern is None:
            raise InputError(f"cameras: no camera {name!r} in the profile (it names: "
                             f"{', '.join(c.name for c in self._cams) or 'none'})")
        return pattern.for_name(name)

    def topic_config(self) -> TopicConfig:
        """The topic names as the stage readers take them (io/topics.py)."""
        base = TopicConfig()
        pattern = next((c for c in self._cams if c.is_pattern), None)
        truth = self.truth_pose or self.mapping_pose
        return TopicConfig(
            imu=self.imu.topic or base.imu,
            image=pattern.image_topic if pattern else base.image,
            camera_info=(pattern.camera_info_topic or base.camera_info) if pattern else base.camera_info,
            lidar=self.lidar.topic or base.lidar,
            gnss=self.gnss.topic or base.gnss,
            ground_truth=(truth.topic or self.tf_topic or base.ground_truth) if truth else base.ground_truth,
            tf_static=self.tf_static_topic or base.tf_static,
            camera_topics={c.name: (c.image_topic, c.camera_info_topic)
                           for c in self._cams if not c.is_pattern})

    # -- fusion

    def fusion_overrides(self) -> dict[str, Any]:
        """The noise and mounting overrides as a nested dict for the fusion config
        (``deep_merge`` into its YAML): only what the profile sets."""
        imu: dict[str, Any] = {}
        if self.imu.noise is not None:
            imu.update({k: v for k, v in self.imu.noise.model_dump().items() if v is not None})
        if self.imu.extrinsics is not None:
            imu["rotation_rpy_deg"] = list(self.imu.extrinsics.rpy_deg)
            imu["lever_arm"] = list(self.imu.extrinsics.xyz_m)
        gnss: dict[str, Any] = {}
        if self.gnss.noise is not None:
            gnss.update({k: (list(v) if isinstance(v, tuple) else v)
                         for k, v in self.gnss.noise.model_dump().items() if v is not None})
        if self.gnss.lever_arm_m is not None:
            gnss["lever_arm"] = list(self.gnss.lever_arm_m)
        if self.gnss.unknown_covariance_sigma_m is not None:
            gnss["unknown_covariance_sigma"] = list(self.gnss.unknown_covariance_sigma_m)
        return {k: v for k, v in (("imu", imu), ("gnss", gnss)) if v}

    # -- checks

    def named_topics(self, topics: Iterable[str] = (), cameras: Sequence[str] | None = None
                     ) -> list[tuple[str, str, frozenset[str], bool]]:
        """(profile key, topic, accepted schemas, required) of every topic the profile names;
        ``topics`` (the log's) resolves a camera pattern, ``cameras`` restricts the cameras to
        those (each must be in the profile)."""
        need: list[tuple[str, str, frozenset[str], bool]] = []
        if self.tf_static_topic is not None:
            need.append(("tf_static_topic", self.tf_static_topic, TF_SCHEMAS, True))
        for key, section, schemas in (("imu", self.imu, IMU_SCHEMAS), ("gnss", self.gnss, GNSS_SCHEMAS),
                                      ("lidar", self.lidar, LIDAR_SCHEMAS)):
            if section.topic is not None:
                need.append((f"{key}.topic", section.topic, schemas, section.required))
        names = list(cameras) if cameras is not None else self.camera_names(topics)
        for name in names:
            cam = self.camera(name)
            i = next((k for k, c in enumerate(self._cams) if c.name == name), None)
            if i is None:
                i = next(k for k, c in enumerate(self._cams) if c.is_pattern)
            key = f"cameras.{i}" + (f" ({name})" if self._cams[i].is_pattern else "")
            need.append((f"{key}.image_topic", cam.image_topic, IMAGE_SCHEMAS, True))
            if cam.camera_info_topic is not None:
                need.append((f"{key}.camera_info_topic", cam.camera_info_topic, CAMERA_INFO_SCHEMAS, True))
        for key, src in (("mapping_pose", self.mapping_pose), ("truth_pose", self.truth_pose)):
            if src is not None:
                topic = src.topic or self.tf_topic
                assert topic is not None  # the validator
                need.append((f"{key}.topic" if src.topic else f"{key} (tf_topic)", topic,
                             POSE_SCHEMAS[src.kind], src.required))
        return need

    def check_against(self, log_path: str | Path, topics: Mapping[str, str],
                      cameras: Sequence[str] | None = None) -> None:
        """Check the profile against a log's ``topics`` (topic -> schema name, e.g. from
        :func:`log_topics`): every topic it names is there (unless its section says ``required:
        false``) with a type its key takes. InputError (one line: the log, the profile key, the
        topic, and the log's topics) otherwise. ``cameras``: only these cameras (each must be in
        the profile); default every camera the profile names (a pattern: those the log holds)."""
        have = {t: normalize_schema(s) for t, s in topics.items()}
        listing = ", ".join(f"{t} ({s})" for t, s in sorted(have.items())) or "none"
        for key, topic, accepted, required in self.named_topics(have, cameras):
            if topic not in have:
                if not required:
                    continue
                raise InputError(f"{log_path}: profile {key}: topic {topic} is not in the log (it has: {listing})")
            if have[topic] not in accepted:
                raise InputError(f"{log_path}: profile {key}: topic {topic} carries {have[topic]}, expected "
                                 f"{' or '.join(sorted(accepted))} (the log has: {listing})")

    def check_log(self, log_path: str | Path, cameras: Sequence[str] | None = None,
                  recover: bool = False) -> None:
        """:meth:`check_against` the topics of the log at ``log_path``."""
        self.check_against(log_path, log_topics(log_path, recover=recover), cameras)


def log_topics(log_path: str | Path, recover: bool = False) -> dict[str, str]:
    """topic -> schema name of a log (from its summary; a scan when it has none)."""
    from .reader import LogReader  # lazy: the reader pulls in mcap and the codecs

    with LogReader(log_path, recover=recover) as reader:
        return {t: schema for t, (schema, _enc) in reader.channels().items()}


def load_profile(path: str | Path | None = None) -> SensorProfile:
    """A sensor profile YAML (strict: unknown keys and wrong types are ConfigErrors naming the
    key); None: the packaged configs/profiles/sim.yaml (the simulator's logs)."""
    return load_config(SensorProfile, path or packaged_config(PACKAGED_PROFILE))
