"""Posed camera frames out of a log: the input of map building, training and evaluation.

A log is read twice, both times streaming: first the ground-truth track (small: poses only), then
images (and LiDAR scans when asked) in time order. Each emitted PosedFrame holds the images of all
requested cameras taken at one stamp, the ground-truth body pose there, and optionally the LiDAR
points of the scan nearest in time, transformed into world coordinates with that scan's own pose
and the log's /tf_static extrinsics. Ground truth is only for mapping and scoring, never a
replay input.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from da4ad.io.errors import LogError
from da4ad.io.poses import PoseTrack
from da4ad.io.reader import LogReader
from da4ad.io.records import CameraFrame, CameraInfo, LidarScan, PoseStamped
from da4ad.io.topics import TopicConfig


@dataclass
class PosedFrame:
    """stamp_ns; T_world_body (4, 4) ground truth; images camera -> (H, W, 3) uint8 RGB;
    cameras camera -> CameraInfo; lidar_world (N, 3) float64 world m, or None."""

    stamp_ns: int
    T_world_body: np.ndarray
    images: dict[str, np.ndarray] = field(default_factory=dict)
    cameras: dict[str, CameraInfo] = field(default_factory=dict)
    lidar_world: np.ndarray | None = None

    def camera_frames(self) -> list[CameraFrame]:
        return [CameraFrame(self.stamp_ns, n, img, self.cameras[n]) for n, img in self.images.items()]


def ground_truth_track(log: str | Path, topics: TopicConfig = TopicConfig(), recover: bool = False) -> PoseTrack:
    """The log's ground-truth body poses as an interpolating track."""
    poses = [rec for _, rec in LogReader(log, recover=recover).messages([topics.ground_truth])
             if isinstance(rec, PoseStamped)]
    if len(poses) < 2:
        raise LogError(f"{log}: topic {topics.ground_truth} holds {len(poses)} poses; ground truth needed")
    return PoseTrack.from_poses(poses)


def check_log_cameras(log: str | Path, channels: Mapping[str, object], camera_infos: Mapping[str, CameraInfo],
                      cameras: list[str], topics: TopicConfig = TopicConfig()) -> None:
    """Every camera in ``cameras`` has a camera_info in the log (``camera_infos``: what the
    reader found) and a mounting (a /tf_static transform base_link -> its frame); LogError
    naming the log and the topic otherwise."""
    for cam in cameras:
        info = camera_infos.get(cam)
        if info is None:
            topic = topics.camera_info.format(camera=cam)
            state = "has no readable message" if topic in channels else "is not in the log"
            raise LogError(f"{log}: topic {topic} (camera_info of camera {cam!r}) {state}")
        if not np.all(np.isfinite(np.asarray(info.T_body_camera, dtype=float))):
            state = "has no transform" if topics.tf_static in channels else "is not in the log, so there is no transform"
            raise LogError(f"{log}: topic {topics.tf_static} {state} base_link -> {info.frame_id} "
                           f"(the mounting of camera {cam!r})")


def posed_frames(log: str | Path, cameras: list[str], topics: TopicConfig = TopicConfig(),
                 spacing_m: float = 0.0, with_lidar: bool = False, max_lidar_dt_ns: int = 300_000_000,
                 start_ns: int | None = None, end_ns: int | None = None, recover: bool = False
                 ) -> Iterator[PosedFrame]:
    """Frames holding one image per camera in ``cameras``, at least ``spacing_m`` of travel apart."""
    truth = ground_truth_track(log, topics, recover)
    reader = LogReader(log, recover=recover)
    T_body_lidar = np.eye(4)
    for tf in reader.static_transforms():
        if tf.child == "lidar":
            T_body_lidar = tf.T_parent_child
    image_topics = {topics.image.format(camera=c): c for c in cameras}
    wanted = list(image_topics) + ([topics.lidar] if with_lidar else [])
    pending: dict[int, dict[str, CameraFrame]] = {}
    last_scan: LidarScan | None = None
    last_xy: np.ndarray | None = None
    held: list[int] = []  # stamps complete in every camera, waiting for a LiDAR scan at/after them

    def emit(stamp: int) -> PosedFrame | None:
        nonlocal last_xy
        group = pending.pop(stamp)
        if not truth.covers(stamp):
            return None
        T = truth.matrix(stamp)
        if last_xy is not None and np.linalg.norm(T[:2, 3] - last_xy) < spacing_m:
            return None
        lidar = None
        if with_lidar:
            if last_scan is None or abs(last_scan.stamp_ns - stamp) > max_lidar_dt_ns \
                    or not truth.covers(last_scan.stamp_ns):
                return None
            T_w_l = truth.matrix(last_scan.stamp_ns) @ T_body_lidar
            lidar = last_scan.points.astype(np.float64) @ T_w_l[:3, :3].T + T_w_l[:3, 3]
        last_xy = T[:2, 3].copy()
        return PosedFrame(stamp, T, {c: f.image for c, f in group.items()},
                          {c: f.info for c, f in group.items() if f.info is not None}, lidar)

    for topic, rec in reader.messages(wanted, start_ns=start_ns, end_ns=end_ns):
        if isinstance(rec, LidarScan):
            last_scan = rec
            # Frames waiting for a scan: emit those whose nearest scan is now known.
            while held and rec.stamp_ns >= held[0]:
                out = emit(held.pop(0))
                if out is not None:
                    yield out
            continue
        if not isinstance(rec, CameraFrame):
            continue
        group = pending.setdefault(rec.stamp_ns, {})
        group[image_topics[topic]] = rec
        if len(group) == len(cameras):
            if with_lidar and (last_scan is None or last_scan.stamp_ns < rec.stamp_ns):
                held.append(rec.stamp_ns)
                continue
            out = emit(rec.stamp_ns)
            if out is not None:
                yield out
    for stamp in held:
        out = emit(stamp)
        if out is not None:
            yield out
