"""The simulator's top-level config: route, town, drive, sensors, topics and the trial list.

Loaded from ``configs/sim/default.yaml`` (packaged) or a user file with the same keys; every key
is validated (unknown keys and wrong types are errors naming the key and the file).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from pydantic import Field
from scipy.spatial.transform import Rotation

from da4ad.io.config import StrictModel, deep_merge, packaged_config, read_yaml, validate
from da4ad.io.errors import ConfigError
from da4ad.io.records import CameraInfo, StaticTransform
from da4ad.io.topics import TopicConfig

from .faults import FaultsConfig, load_fault_preset, resolve_fault_refs
from .gnss import GnssConfig
from .imu import ImuConfig
from .lidar import LidarConfig
from .route import RouteConfig
from .town import TownConfig
from .trajectory import DriveConfig

# Camera optical (x right, y down, z forward) -> body FLU (x forward, y left, z up).
R_BODY_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


class CameraConfig(StrictModel):
    """A pinhole camera and its mounting on the car."""

    name: str
    width: int = Field(384, gt=0)  # pixels; multiples of 8 keep the network's scales exact
    height: int = Field(192, gt=0)
    fx: float = Field(192.0, gt=0.0)  # pixels
    fy: float = Field(192.0, gt=0.0)
    cx: float | None = None  # pixels; default (width - 1) / 2: pixel centres at integers
    cy: float | None = None
    position_m: tuple[float, float, float] = (1.5, 0.0, 1.6)  # in the body frame (FLU)
    yaw_deg: float = 0.0  # mounting yaw, positive to the left
    pitch_deg: float = 5.0  # mounting pitch, positive looks down
    roll_deg: float = 0.0

    def info(self) -> CameraInfo:
        cx = (self.width - 1) / 2 if self.cx is None else self.cx
        cy = (self.height - 1) / 2 if self.cy is None else self.cy
        K = np.array([[self.fx, 0.0, cx], [0.0, self.fy, cy], [0.0, 0.0, 1.0]])
        mount = Rotation.from_euler("ZYX", [self.yaw_deg, self.pitch_deg, self.roll_deg], degrees=True)
        T = np.eye(4)
        T[:3, :3] = mount.as_matrix() @ R_BODY_OPTICAL
        T[:3, 3] = self.position_m
        return CameraInfo(self.name, self.width, self.height, K, T)


class TrialConfig(StrictModel):
    """One drive of the route. Trial 0 is the mapping run."""

    name: str
    condition: str  # a preset in configs/sim/conditions/
    lidar: bool = True  # record the LiDAR (always on for the mapping trial)
    days_after_first: float = Field(0.0, ge=0.0)  # when it was driven (the paper: 14 weeks)
    faults: FaultsConfig | None = None  # this trial's sensor faults (None: the config's ``faults``)


class SimConfig(StrictModel):
    seed: int = 7
    route: RouteConfig = RouteConfig()
    town: TownConfig = TownConfig()
    drive: DriveConfig = DriveConfig()
    imu: ImuConfig = ImuConfig()
    gnss: GnssConfig = GnssConfig()
    # sensor faults of every trial: a preset of configs/sim/faults/ (see sim/faults.py)
    faults: FaultsConfig = Field(default_factory=lambda: load_fault_preset("realistic"))
    lidar: LidarConfig = LidarConfig()
    camera_rate_hz: float = Field(10.0, gt=0.0, le=60.0)  # Hz
    lidar_rate_hz: float = Field(10.0, gt=0.0, le=30.0)  # Hz, scans per second (one revolution each)
    ground_truth_rate_hz: float = Field(100.0, gt=0.0)
    jpeg_quality: int = Field(90, ge=10, le=100)
    cameras: list[CameraConfig] = Field(min_length=1)
    camera_sets: dict[str, list[str]] = {}  # named rigs, e.g. {"rig3": [front, front_left, front_right]}
    default_cameras: list[str] = ["front"]
    topics: TopicConfig = TopicConfig()
    datum_lla: tuple[float, float, float] = (39.9042, 116.4074, 50.0)  # ENU origin (deg, deg, m)
    start_utc_ns: int = 1_772_366_400_000_000_000  # the first trial's start (2026-03-01T12:00Z)
    trials: list[TrialConfig] = Field(min_length=1)

    def camera_infos(self, names: list[str] | None = None) -> list[CameraInfo]:
        """CameraInfos for camera names or a named set (default: ``default_cameras``)."""
        names = self.resolve_cameras(names)
        by_name = {c.name: c for c in self.cameras}
        return [by_name[n].info() for n in names]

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
    """The packaged default, or a user file; ``overrides`` is a nested dict merged on top.
    ``faults`` (top level and per trial) may name a preset: it is resolved before validation."""
    path = path or packaged_config("sim/default.yaml")
    data = read_yaml(path)
    if overrides:
        data = deep_merge(data, overrides)
    return validate(SimConfig, resolve_fault_refs(data, str(path)), str(path))
