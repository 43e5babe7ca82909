"""The simulator's top-level config: route, town, drive, sensors, topics and the trial list.

The models' defaults are the default synthetic world (one source of defaults, units beside each
key); ``configs/sim/default.yaml`` (packaged) and a user file hold only what differs from them.
Every key is validated (unknown keys and wrong types are errors naming the key and the file).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import Field, model_validator

from da4ad.io.config import StrictModel, deep_merge, read_preset, read_yaml, validate
from da4ad.io.errors import ConfigError
from da4ad.io.records import CameraInfo, StaticTransform
from da4ad.io.topics import TopicConfig

from .conditions import preset_path
from .faults import FaultsConfig, load_fault_preset, resolve_fault_refs
from .gnss import GnssConfig
from .imu import ImuConfig
from .lens import DISTORTION_SIZES, LensModel, check_distortion, fx_for_hfov
from .lidar import LidarConfig
from .route import RouteConfig
from .town.config import MapChanges, TownConfig, resolve_town_style
from .trajectory import DriveConfig

# Camera optical (x right, y down, z forward) -> body FLU (x forward, y left, z up).
R_BODY_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


ImageEncoding = Literal["jpeg", "png", "rgb8", "bgr8", "mono8", "bayer_rggb8", "bayer_bggr8", "bayer_gbrg8",
                        "bayer_grbg8"]
COMPRESSED_ENCODINGS = ("jpeg", "png")  # sensor_msgs/CompressedImage; the others are sensor_msgs/Image
CAMERA_PRESET_DIR = "sim/cameras"  # configs/sim/cameras/<name>.yaml: camera models (keys of CameraConfig)
# Keys a camera entry had no form for before lenses existed; left out of the trial fingerprint while
# at their defaults (the default config's logs keep their bytes).
LENS_KEYS = ("hfov_deg", "distortion_model", "distortion", "encoding")


class CameraConfig(StrictModel):
    """A camera: its image (size, intrinsics, lens, encoding) and its mounting on the car."""

    name: str
    width: int = Field(384, gt=0)  # pixels; multiples of 8 keep the network's scales exact
    height: int = Field(192, gt=0)
    fx: float = Field(192.0, gt=0.0)  # pixels
    fy: float = Field(192.0, gt=0.0)
    # deg, horizontal field of view between the left and right image edges through the lens (middle
    # row); sets fx = fy from it (give it or fx / fy, not both)
    hfov_deg: float | None = Field(None, gt=0.0, lt=180.0)
    cx: float | None = None  # pixels; default (width - 1) / 2: pixel centres at integers
    cy: float | None = None
    # lens model, as sensor_msgs/CameraInfo names it: plumb_bob | rational_polynomial | equidistant
    distortion_model: LensModel = "plumb_bob"
    # unitless, ROS D order: plumb_bob k1 k2 p1 p2 k3; rational_polynomial k1 k2 p1 p2 k3 k4 k5 k6;
    # equidistant k1 k2 k3 k4 (OpenCV fisheye); empty: no distortion
    distortion: tuple[float, ...] = ()
    # jpeg | png: sensor_msgs/CompressedImage on topics.image (quality: jpeg_quality); rgb8 | bgr8 |
    # mono8 | bayer_rggb8 | bayer_bggr8 | bayer_gbrg8 | bayer_grbg8: sensor_msgs/Image on raw_image_topic
    encoding: ImageEncoding = "jpeg"
    position_m: tuple[float, float, float] = (1.5, 0.0, 1.6)  # in the body frame (FLU)
    yaw_deg: float = 0.0  # mounting yaw, positive to the left
    pitch_deg: float = 5.0  # mounting pitch, positive looks down
    roll_deg: float = 0.0

    @model_validator(mode="after")
    def _check_lens(self) -> "CameraConfig":
        if self.hfov_deg is not None and {"fx", "fy"} & self.model_fields_set:
            raise ValueError(f"camera {self.name}: give hfov_deg or fx / fy, not both")
        if self.distortion:
            try:
                check_distortion(self.distortion_model, np.array(self.distortion), f"camera {self.name}")
            except ConfigError as err:
                raise ValueError(str(err)) from None
        return self

    @property
    def raw(self) -> bool:
        """True when the camera writes sensor_msgs/Image (not CompressedImage)."""
        return self.encoding not in COMPRESSED_ENCODINGS

    def info(self) -> CameraInfo:
        size = DISTORTION_SIZES[self.distortion_model]
        D = np.array(self.distortion, dtype=np.float64) if self.distortion else np.zeros(size)
        fx, fy = self.fx, self.fy
        if self.hfov_deg is not None:
            fx = fy = fx_for_hfov(self.width, self.hfov_deg, self.distortion_model, D)
        cx = (self.width - 1) / 2 if self.cx is None else self.cx
        cy = (self.height - 1) / 2 if self.cy is None else self.cy
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        from scipy.spatial.transform import Rotation  # here, not at import: the config loads without scipy

        mount = Rotation.from_euler("ZYX", [self.yaw_deg, self.pitch_deg, self.roll_deg], degrees=True)
        T = np.eye(4)
        T[:3, :3] = mount.as_matrix() @ R_BODY_OPTICAL
        T[:3, 3] = self.position_m
        return CameraInfo(self.name, self.width, self.height, K, T, D, distortion_model=self.distortion_model)


class TrialConfig(StrictModel):
    """One drive of the route. Trial 0 is the mapping run."""

    name: str
    condition: str  # a preset in configs/sim/conditions/
    lidar: bool = True  # record the LiDAR (always on for the mapping trial)
    days_after_first: float = Field(0.0, ge=0.0)  # when it was driven (the paper: 14 weeks)
    faults: FaultsConfig | None = None  # this trial's sensor faults (None: the config's ``faults``)
    # the town's change since the mapping trial (sim/town/changes.py: repainted facades, removed and
    # added signs, construction fences, moved parked cars, the change mask); None: the mapped town,
    # parked cars drawn afresh for the trial
    changes: MapChanges | None = None


def _default_cameras() -> list[CameraConfig]:
    """The default rig: a front camera and two looking 60 deg to either side (CameraConfig's
    image: 384 x 192 pixels, fx = fy = 192 pixels)."""
    return [CameraConfig(name="front"),
            CameraConfig(name="front_left", position_m=(1.4, 0.3, 1.6), yaw_deg=60.0),
            CameraConfig(name="front_right", position_m=(1.4, -0.3, 1.6), yaw_deg=-60.0)]


# The default drives: trial 0 maps the route at noon; the others are driven weeks later in other
# light, weather and seasons (conditions of configs/sim/conditions/), without the LiDAR.
DEFAULT_TRIALS: tuple[tuple[str, str, float], ...] = (  # (name, condition, days after the first)
    ("map_noon", "noon", 0.0), ("afternoon", "afternoon", 9.0), ("sunset", "sunset", 19.0),
    ("overcast", "overcast", 30.0), ("autumn", "autumn", 41.0), ("wet", "wet", 52.0), ("fog", "fog", 63.0),
    ("foggy_lens", "foggy_lens", 74.0), ("snow", "snow", 86.0), ("night", "night", 98.0))


def _default_trials() -> list[TrialConfig]:
    return [TrialConfig(name=name, condition=condition, days_after_first=days, lidar=i == 0)
            for i, (name, condition, days) in enumerate(DEFAULT_TRIALS)]


class SimConfig(StrictModel):
    """The synthetic world and its drives; the defaults: the route driven 10 times (trial 0 maps
    it), one front camera at 10 Hz, a 32-beam LiDAR, a 200 Hz IMU, 5 Hz GNSS."""

    seed: int = 7  # everything derives from it: same seed, same logs
    route: RouteConfig = RouteConfig()
    town: TownConfig = TownConfig()
    drive: DriveConfig = DriveConfig()
    imu: ImuConfig = ImuConfig()
    gnss: GnssConfig = GnssConfig()
    # sensor faults of every trial: a preset of configs/sim/faults/ (ideal: none; realistic: a real
    # car's IMU errors; imu_*, gnss_*, camera_*: one fault class each), or {preset: NAME, severity:
    # low | medium | high, ...overrides} (see sim/faults.py); a trial may set its own faults
    faults: FaultsConfig = Field(default_factory=lambda: load_fault_preset("realistic"))
    lidar: LidarConfig = LidarConfig()
    camera_rate_hz: float = Field(10.0, gt=0.0, le=60.0)  # Hz
    # Hz, scans logged per second (one revolution each): a 10 Hz sensor decimated, to keep logs small
    lidar_rate_hz: float = Field(2.0, gt=0.0, le=30.0)
    ground_truth_rate_hz: float = Field(100.0, gt=0.0)  # Hz
    jpeg_quality: int = Field(90, ge=10, le=100)  # the encoder's quality of jpeg images
    cameras: list[CameraConfig] = Field(default_factory=_default_cameras, min_length=1)
    # named rigs: a set's name may stand for its cameras (--cameras rig3)
    camera_sets: dict[str, list[str]] = {"rig3": ["front", "front_left", "front_right"]}
    default_cameras: list[str] = ["front"]  # the cameras a trial records when none are named
    topics: TopicConfig = TopicConfig()
    raw_image_topic: str = "/camera/{camera}/image_raw"  # sensor_msgs/Image topic of a camera with a raw encoding
    datum_lla: tuple[float, float, float] = (39.9042, 116.4074, 50.0)  # ENU origin (deg, deg, m)
    start_utc_ns: int = 1_772_366_400_000_000_000  # the first trial's start (2026-03-01T12:00Z)
    trials: list[TrialConfig] = Field(default_factory=_default_trials, min_length=1)  # trial 0 maps

    def camera_infos(self, names: list[str] | None = None) -> list[CameraInfo]:
        """CameraInfos for camera names or a named set (default: ``default_cameras``)."""
        names = self.resolve_cameras(names)
        by_name = {c.name: c for c in self.cameras}
        return [by_name[n].info() for n in names]

    def camera(self, name: str) -> CameraConfig:
        """The camera called ``name`` (a ConfigError listing the known ones otherwise)."""
        for c in self.cameras:
            if c.name == name:
                return c
        raise ConfigError(f"cameras: unknown camera {name!r}; known: {sorted(c.name for c in self.cameras)}")

    def image_topic(self, camera: str) -> str:
        """The image topic of camera ``camera``: its ``topics.camera_topics`` entry if it has one, else
        ``topics.image`` for jpeg / png and ``raw_image_topic`` for raw encodings."""
        if camera in self.topics.camera_topics:
            return self.topics.image_topic(camera)
        template = self.raw_image_topic if self.camera(camera).raw else self.topics.image
        return template.format(camera=camera)

    def resolve_cameras(self, names: list[str] | None) -> list[str]:
        names = list(names or self.default_cameras)
        if len(names) == 1 and names[0] in self.camera_sets:
            names = list(self.camera_sets[names[0]])
        known = {c.name for c in self.cameras}
        for n in names:
            if n not in known:
                raise ConfigError(f"cameras: unknown camera {n!r}; known: {sorted(known)}"
                                  f" or sets {sorted(self.camera_sets)}")
        return names

    def static_transforms(self, cameras: list[CameraInfo]) -> list[StaticTransform]:
        """base_link -> imu (identity), lidar and each camera's optical frame."""
        tfs = [StaticTransform("base_link", "imu", np.eye(4)),
               StaticTransform("base_link", "lidar", self.lidar.T_body_lidar)]
        tfs += [StaticTransform("base_link", c.frame_id, c.T_body_camera) for c in cameras]
        return tfs

    def trial_faults(self, index: int) -> FaultsConfig:
        """Trial ``index``'s faults: its own, else the config's."""
        own = self.trials[index].faults
        return self.faults if own is None else own

    def trial_seed(self, index: int) -> int:
        """Per-trial seed derived from the global seed (independent streams per trial)."""
        return int(np.random.SeedSequence([self.seed, index]).generate_state(1)[0])


def load_sim_config(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> SimConfig:
    """The packaged default (the models' defaults and its deviations), or a user file (an empty
    one: every default); ``overrides`` is a nested dict merged on top. ``faults`` (top level and
    per trial) may name a preset: it is resolved before validation."""
    path, data = read_preset(path, "sim/default.yaml")
    if overrides:
        data = deep_merge(data, overrides)
    data = resolve_camera_refs(resolve_fault_refs(data, str(path)), str(path))
    data = resolve_town_style(data, str(path), town_seed(data.get("seed", SimConfig.model_fields["seed"].default)))
    return validate(SimConfig, data, str(path))


def town_seed(seed: Any) -> int:
    """The town's seed of a config's ``seed`` (the route takes the seed itself)."""
    return seed + 1 if isinstance(seed, int) and not isinstance(seed, bool) else 0


def load_camera_preset(name: str, where: str = "camera preset") -> dict[str, Any]:
    """The keys of a camera model preset (``configs/sim/cameras/<name>.yaml``, or a YAML file by
    path): CameraConfig keys other than ``name``, unvalidated (the camera entry is validated whole)."""
    path = preset_path(CAMERA_PRESET_DIR, name, f"{where} {name!r}")
    data = read_yaml(path)
    for key in ("name", "preset"):
        if key in data:
            raise ConfigError(f"{path}: {key}: a camera preset holds the camera's model, not its {key}")
    return data


def resolve_camera_refs(data: dict[str, Any], source: str) -> dict[str, Any]:
    """The sim config mapping ``data`` with every ``cameras[i].preset`` replaced by the preset's keys
    (the entry's own keys win over the preset's)."""
    cameras = data.get("cameras")
    if not isinstance(cameras, list) or not any(isinstance(c, dict) and "preset" in c for c in cameras):
        return data
    resolved = []
    for i, cam in enumerate(cameras):
        if isinstance(cam, dict) and "preset" in cam:
            own = dict(cam)
            name = own.pop("preset")
            if not isinstance(name, str):
                raise ConfigError(f"{source}: cameras.{i}.preset: expected a preset name of "
                                  f"configs/sim/cameras/ or a YAML path, got {name!r}")
            cam = deep_merge(load_camera_preset(name, f"{source}: cameras.{i}.preset"), own)
        resolved.append(cam)
    return dict(data, cameras=resolved)
