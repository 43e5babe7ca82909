"""A log's sensors through a sensor profile, and posed camera frames out of it.

:class:`LogSensors` is what a :class:`~da4ad.io.profile.SensorProfile` resolves to in one log:
which topic is which camera, each camera's calibration (its CameraInfo, or the profile's
intrinsics) and mounting (the profile's extrinsics, else the chain body_frame -> camera frame in
``/tf_static`` and ``/tf``, :class:`~da4ad.io.tf_tree.TfTree`), its constant latency, the IMU's
and the LiDAR's mountings, the GNSS antenna's lever arm, and the pose sources (Odometry,
PoseStamped, PoseWithCovarianceStamped or a tf chain) as poses of the body frame. Every reader of
a log (build-map, replay, localize, evaluate) goes through it; ``profile=None`` is the packaged
profile of the simulator's logs.

:func:`posed_frames` reads a log twice, both times streaming: first the pose track (small: poses
only), then images (and LiDAR scans when asked) in time order. Each emitted PosedFrame holds the
images of all requested cameras taken at one stamp, rectified into the network's view
(:func:`network_rectifier`), the body pose there, and optionally the LiDAR points of the scan
nearest in time (de-skewed with the pose track when the scan carries per-point time), moved into
world coordinates with that scan's own pose and the LiDAR's mounting. Poses are only for mapping
and scoring, never a replay input.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

import numpy as np
from scipy.spatial.transform import Rotation

from da4ad.io.errors import LogError
from da4ad.io.geodesy import Datum
from da4ad.io.poses import PoseTrack
from da4ad.io.profile import CameraProfile, Extrinsics, PoseSource, SensorProfile, load_profile
from da4ad.io.reader import LogReader
from da4ad.io.records import (CameraFrame, CameraInfo, GnssFix, ImuSample, LidarScan, PoseStamped,
                              StaticTransform)
from da4ad.io.rectify import TRAINED_VIEW, NetworkView, Rectifier
from da4ad.io.tf_tree import TfError, TfTree
from da4ad.io.topics import TopicConfig

log = logging.getLogger(__name__)

PoseKind = Literal["mapping", "truth"]


# ---- the profile ------------------------------------------------------------------------------

def resolve_profile(profile: SensorProfile | None = None, topics: TopicConfig | None = None
                    ) -> SensorProfile:
    """``profile``, or the packaged profile of the simulator's logs; a ``topics`` that is not the
    default (a replay config's ``topics`` key) renames that profile's topics."""
    if profile is not None:
        return profile
    base = load_profile(None)
    if topics is None or topics == TopicConfig():
        return base
    cams: list[CameraProfile] = []
    for c in base.cameras or []:
        if c.is_pattern:
            c = c.model_copy(update={"image_topic": topics.image, "camera_info_topic": topics.camera_info})
        cams.append(c)
    cams += [CameraProfile(name=n, image_topic=img, camera_info_topic=info, frame_id=f"camera_{n}")
             for n, (img, info) in topics.camera_topics.items()]
    poses = {k: (None if src is None else src.model_copy(update={"topic": topics.ground_truth}))
             for k, src in (("mapping_pose", base.mapping_pose), ("truth_pose", base.truth_pose))}
    return base.model_copy(update={
        "imu": base.imu.model_copy(update={"topic": topics.imu}),
        "gnss": base.gnss.model_copy(update={"topic": topics.gnss}),
        "lidar": base.lidar.model_copy(update={"topic": topics.lidar}),
        "tf_static_topic": topics.tf_static, "cameras": cams, **poses})


def open_reader(log_path: str | Path, profile: SensorProfile, recover: bool = False,
                bad_messages: str = "raise", datum: Datum | None = None) -> LogReader:
    """A reader of the log whose records carry the profile's time (``time_source``: header
    stamps, or the MCAP log time of every message); ``datum``: GNSS placed through it instead of
    the log's metadata (io.datum.resolve_datum chooses it)."""
    return LogReader(log_path, recover=recover, bad_messages=bad_messages, time_source=profile.time_source,
                     datum=datum)


def network_rectifier(info: CameraInfo, view: NetworkView = TRAINED_VIEW) -> Rectifier:
    """The rectifier of a camera into the network's view (Rectifier.for_network: a pinhole that
    already is that view, the simulator's cameras among them, keeps its intrinsics bit for bit)."""
    return Rectifier.for_network(info, view)


def same_calibration(a: CameraInfo, b: CameraInfo) -> bool:
    """The two CameraInfos share size, K, lens model and distortion (one rectifier serves both)."""
    return a is b or ((a.width, a.height, a.distortion_model) == (b.width, b.height, b.distortion_model)
                      and np.array_equal(a.K, b.K) and np.array_equal(a.distortion, b.distortion))


class ImageCheck:
    """Whether a camera's frames may be used with their raw CameraInfo (before rectification):
    the one check of replay (Pipeline) and ``da4ad localize``. Holds, per camera, the encoding
    and colour of its first usable frame; call it on each frame in stream order."""

    def __init__(self) -> None:
        self._streams: dict[str, tuple[str, bool]] = {}  # camera -> (encoding, grey) of its first usable image

    def __call__(self, frame: CameraFrame) -> str:
        """"" when the frame may be used, else why not: no CameraInfo, not 8-bit RGB, its size
        is not the CameraInfo's (intrinsics for another resolution), or its encoding or colour
        differs from the first usable image of its camera (a grey or re-encoded frame in a colour
        stream). Every encoding the readers decode (CompressedImage jpeg / png, Image rgb8 /
        bgr8 / rgba8 / bgra8 / mono8 / mono16 / Bayer) arrives as 8-bit RGB; a mono stream is
        grey from its first frame on."""
        info = frame.info
        if info is None:
            return "no camera_info for this camera"
        img = np.asarray(frame.image)
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            return f"image is not 8-bit RGB ({img.shape} {img.dtype})"
        if img.shape[:2] != (int(info.height), int(info.width)):
            return f"image {img.shape[1]}x{img.shape[0]}, camera_info {info.width}x{info.height}"
        grey = bool(np.array_equal(img[..., 0], img[..., 1]) and np.array_equal(img[..., 1], img[..., 2]))
        first = self._streams.setdefault(frame.camera, (frame.encoding, grey))
        if frame.encoding and first[0] and frame.encoding != first[0]:
            return f"encoding {frame.encoding!r}, the camera's stream is {first[0]!r}"
        if grey and not first[1]:
            return "grey image, the camera's stream is colour"
        return ""


def mismatch_reason(problems: Mapping[str, str]) -> str:
    """The N/A reason of a camera epoch whose frames all failed :class:`ImageCheck`
    (camera -> why)."""
    return "image does not match its camera (" + "; ".join(f"{c}: {why}" for c, why in problems.items()) + ")"


# ---- one log's sensors ------------------------------------------------------------------------

@dataclass
class CameraSource:
    """One camera of a log: its topics, its frame, its raw calibration with the mounting
    (``info``: the log's CameraInfo or the profile's intrinsics; T_body_camera from the profile
    or tf, the static part only when the chain moves), the latency subtracted from its stamps
    (the profile's ``latency_s``; None there: 0, the stamps are exposure times)."""

    name: str
    image_topic: str
    info_topic: str | None
    info: CameraInfo
    latency_ns: int = 0
    static_mount: bool = True  # False: T_body_camera is looked up in /tf at each frame's stamp


@dataclass
class LogSensors:
    """A profile resolved against one log (module docstring). Build with :meth:`open`."""

    path: Path
    profile: SensorProfile
    reader: LogReader
    channels: Mapping[str, object]
    tf: TfTree
    static_transforms: list[StaticTransform]
    _dynamic_read: bool = False
    _tf_stamps: list[int] = field(default_factory=list)
    _cameras: dict[str, CameraSource] = field(default_factory=dict)
    _rectifiers: dict[str, Rectifier] = field(default_factory=dict)
    _tracks: dict[str, PoseTrack] = field(default_factory=dict)

    @classmethod
    def open(cls, log_path: str | Path, profile: SensorProfile | None = None,
             reader: LogReader | None = None, topics: TopicConfig | None = None,
             recover: bool = False) -> "LogSensors":
        """The profile (None: the packaged one, renamed by ``topics``) on the log; reads its
        static transforms (the dynamic ones when a lookup or a pose source needs them)."""
        prof = resolve_profile(profile, topics)
        reader = reader or open_reader(log_path, prof, recover=recover)
        if reader.time_source != prof.time_source:
            raise ValueError(f"{log_path}: the reader's time_source {reader.time_source!r} is not the "
                             f"profile's {prof.time_source!r} (open it with open_reader)")
        channels = reader.channels()
        statics: list[StaticTransform] = []
        if prof.tf_static_topic is not None and prof.tf_static_topic in channels:
            statics = [rec for _, rec in reader.messages([prof.tf_static_topic])
                       if isinstance(rec, StaticTransform)]
        tree = TfTree()
        tree.add_static(statics)
        latest = {(t.parent, t.child): t for t in statics}
        return cls(Path(log_path), prof, reader, channels, tree, list(latest.values()))

    @property
    def body(self) -> str:
        return self.profile.body_frame

    def _read_dynamic(self) -> None:
        """Add ``/tf`` (the profile's tf_topic) to the tree, once."""
        if self._dynamic_read:
            return
        self._dynamic_read = True
        topic = self.profile.tf_topic
        if topic is None or topic not in self.channels:
            return
        dyn = [rec for _, rec in self.reader.messages([topic]) if isinstance(rec, StaticTransform)]
        self.tf.add_dynamic(dyn)
        self._tf_stamps = sorted({int(t.stamp_ns) for t in dyn})

    def _lookup(self, target: str, source: str, stamp_ns: int | None, what: str) -> np.ndarray:
        """T_target_source from tf (``/tf`` read when the static tree lacks the chain); a
        one-line LogError naming the log, the frames and what needed them."""
        try:
            return self.tf.lookup(target, source, stamp_ns)
        except TfError as first:
            if self._dynamic_read:
                raise self._tf_error(target, source, what, first) from None
        self._read_dynamic()
        try:
            return self.tf.lookup(target, source, stamp_ns)
        except TfError as err:
            raise self._tf_error(target, source, what, err) from None

    def _tf_error(self, target: str, source: str, what: str, err: TfError) -> LogError:
        static = self.profile.tf_static_topic
        if static is not None and static not in self.channels and not self._tf_stamps:
            return LogError(f"{self.path}: topic {static} is not in the log, so there is no transform "
                            f"{target} -> {source} ({what})")
        return LogError(f"{self.path}: topic {static or self.profile.tf_topic} has no transform "
                        f"{target} -> {source} ({what}): {err}")

    def mounting(self, frame: str, what: str, override: Extrinsics | None = None,
                 stamp_ns: int | None = None) -> np.ndarray:
        """T_body_frame (4, 4): the profile's override, else tf (identity for the body frame)."""
        if override is not None:
            return override.matrix()
        if frame.lstrip("/") == self.body.lstrip("/"):
            return np.eye(4)
        return self._lookup(self.body, frame, stamp_ns, what)

    # -- cameras

    def image_topic(self, camera: str) -> str:
        return self.profile.camera(camera).image_topic

    def camera(self, name: str) -> CameraSource:
        """Camera ``name`` with its calibration and mounting (read once). LogError naming the log
        and the topic when its camera_info is missing, or the frames when its mounting is."""
        if name in self._cameras:
            return self._cameras[name]
        prof = self.profile.camera(name)
        info = self._calibration(name, prof)
        frame = prof.frame_id or info.frame_id
        what = f"the mounting of camera {name!r}"
        static = True
        try:
            T = self.mounting(frame, what, prof.extrinsics)
        except LogError:
            if not self._moving(frame):
                raise
            static = False  # a moving camera: looked up at each frame's stamp
            T = np.full((4, 4), np.nan)
        src = CameraSource(name, prof.image_topic, prof.camera_info_topic,
                           replace(info, name=name, frame_id=frame, T_body_camera=T),
                           int(round((prof.latency_s or 0.0) * 1e9)), static)
        self._cameras[name] = src
        return src

    def _moving(self, frame: str) -> bool:
        """The chain body -> frame exists and holds a /tf (time-varying) edge."""
        self._read_dynamic()
        try:
            return not self.tf.is_static(self.body, frame)
        except TfError:
            return False

    def _calibration(self, name: str, prof: CameraProfile) -> CameraInfo:
        if prof.intrinsics is not None:
            i = prof.intrinsics
            return CameraInfo(name, i.width, i.height, i.K(), np.eye(4), i.D(),
                              prof.frame_id or f"camera_{name}", i.distortion_model)
        topic = prof.camera_info_topic
        assert topic is not None  # the profile's validator: intrinsics or a camera_info topic
        if topic not in self.channels:
            raise LogError(f"{self.path}: topic {topic} (camera_info of camera {name!r}) is not in the log")
        info = next((rec for _, rec in self.reader.messages([topic]) if isinstance(rec, CameraInfo)), None)
        if info is None:
            raise LogError(f"{self.path}: topic {topic} (camera_info of camera {name!r}) has no readable message")
        return info

    def check_cameras(self, cameras: Iterable[str]) -> None:
        """Every camera has its image topic, a calibration and a mounting; LogError otherwise."""
        for name in cameras:
            topic = self.image_topic(name)
            if topic not in self.channels:
                raise LogError(f"{self.path}: topic {topic} (images of camera {name!r}) is not in the log "
                               f"(it has: {', '.join(sorted(self.channels))})")
            self.camera(name)

    def camera_frame(self, name: str, frame: CameraFrame) -> CameraFrame:
        """A decoded frame of camera ``name`` as the stages take it: the profile's camera name,
        the stamp less the camera's latency, the raw CameraInfo with the mounting at that stamp."""
        cam = self.camera(name)
        stamp = int(frame.stamp_ns) - cam.latency_ns
        info = cam.info
        if not cam.static_mount:
            info = replace(info, T_body_camera=self._lookup(self.body, info.frame_id, stamp,
                                                            f"the mounting of camera {name!r}"))
        if stamp == frame.stamp_ns and frame.camera == name and frame.info is info:
            return frame
        return replace(frame, stamp_ns=stamp, camera=name, info=info)

    def rectified(self, frame: CameraFrame) -> CameraFrame:
        """The frame (with its raw CameraInfo) rectified into the network's view."""
        assert frame.info is not None
        rect = self._rectifiers.get(frame.camera)
        if rect is None or not same_calibration(rect.source, frame.info):
            rect = network_rectifier(frame.info)
            self._rectifiers[frame.camera] = rect
        out = rect.frame(frame)
        if out.info is not None and out.info.T_body_camera is not frame.info.T_body_camera:
            out = replace(out, info=replace(out.info, T_body_camera=frame.info.T_body_camera))
        return out

    # -- IMU, GNSS, LiDAR

    def _frame_of(self, frame: str | None, topic: str | None, kind: type[ImuSample] | type[GnssFix]
                  ) -> str | None:
        """``frame``, else the header frame of the first record of ``kind`` on ``topic`` (None
        when the log has none)."""
        if frame is None and topic is not None and topic in self.channels:
            first = next((rec for _, rec in self.reader.messages([topic]) if isinstance(rec, kind)), None)
            frame = None if first is None else first.frame_id
        return frame

    def imu_mount(self) -> np.ndarray | None:
        """T_body_imu (4, 4) from tf, None when the profile overrides it (the fusion overrides
        carry it) or the IMU is in the body frame."""
        p = self.profile.imu
        frame = None if p.extrinsics is not None else self._frame_of(p.frame_id, p.topic, ImuSample)
        if not frame or frame == self.body:
            return None
        return self.mounting(frame, "the IMU's mounting")

    def gnss_lever_arm(self) -> np.ndarray | None:
        """The antenna's position (3,) m in the body frame from tf: the profile's antenna_frame
        (required in tf), else the fixes' frame when tf knows it; None otherwise or when the
        profile gives the lever arm itself (the fusion overrides carry it)."""
        g = self.profile.gnss
        if g.lever_arm_m is not None:
            return None
        frame = self._frame_of(g.antenna_frame, g.topic, GnssFix)
        if not frame or frame == self.body or (g.antenna_frame is None and frame not in self.tf.frames()):
            return None
        return self.mounting(frame, "the GNSS antenna's lever arm")[:3, 3].copy()

    def lidar_mount(self, scan: LidarScan) -> np.ndarray:
        """T_body_lidar (4, 4) of a scan: the profile's override, else tf."""
        p = self.profile.lidar
        return self.mounting(p.frame_id or scan.frame_id, "the LiDAR's mounting", p.extrinsics)

    # -- pose sources

    def pose_source(self, kind: PoseKind) -> PoseSource:
        src = self.profile.mapping_pose if kind == "mapping" else self.profile.truth_pose
        if src is None:
            raise LogError(f"{self.path}: the sensor profile names no {kind}_pose (a pose source for "
                           f"{'mapping' if kind == 'mapping' else 'scoring'})")
        return src

    def pose_topic(self, src: PoseSource) -> str:
        topic = src.topic or self.profile.tf_topic
        assert topic is not None  # the profile's validator
        return topic

    def has_poses(self, kind: PoseKind) -> bool:
        """The profile names a pose source of ``kind`` and the log has its topic."""
        src = self.profile.mapping_pose if kind == "mapping" else self.profile.truth_pose
        return src is not None and self.pose_topic(src) in self.channels

    def body_pose(self, src: PoseSource, pose: PoseStamped) -> PoseStamped:
        """A pose of the source's child frame as a pose of the body frame (T_parent_body =
        T_parent_child T_child_body); the record itself when the child is the body frame."""
        child = src.child_frame or self.body
        if child == self.body:
            return pose
        T_cb = self.mounting(child, f"the pose source's frame {child!r}")
        T = np.eye(4)
        T[:3, :3] = Rotation.from_quat(pose.orientation).as_matrix()
        T[:3, 3] = pose.position
        T = T @ np.linalg.inv(T_cb)
        return replace(pose, position=T[:3, 3], orientation=Rotation.from_matrix(T[:3, :3]).as_quat(),
                       child_frame_id=self.body, linear_velocity=None, angular_velocity=None)

    def poses(self, kind: PoseKind, start_ns: int | None = None, end_ns: int | None = None
              ) -> list[PoseStamped]:
        """The body's poses of the profile's ``kind`` source, in stamp order."""
        src = self.pose_source(kind)
        topic = self.pose_topic(src)
        if topic not in self.channels:
            raise LogError(f"{self.path}: topic {topic} ({kind}_pose of the sensor profile) is not in the "
                           f"log (it has: {', '.join(sorted(self.channels))})")
        if src.kind == "tf":
            return self._tf_poses(src, start_ns, end_ns)
        out = [self.body_pose(src, rec) for _, rec in self.reader.messages([topic], start_ns, end_ns)
               if isinstance(rec, PoseStamped)]
        return sorted(out, key=lambda p: p.stamp_ns)

    def _tf_poses(self, src: PoseSource, start_ns: int | None, end_ns: int | None) -> list[PoseStamped]:
        """Poses of the chain parent_frame -> body at the stamps of the ``/tf`` samples."""
        self._read_dynamic()
        parent = src.parent_frame
        what = f"the tf pose source {parent} -> {self.body}"
        try:
            span = self.tf.span(parent, self.body)
        except TfError as err:
            raise self._tf_error(parent, self.body, what, err) from None
        if span is None:
            raise LogError(f"{self.path}: {what} is static (no /tf edge on the chain): not a pose track")
        t = np.array([s for s in self._tf_stamps if span[0] <= s <= span[1]
                      and (start_ns is None or s >= start_ns) and (end_ns is None or s < end_ns)], np.int64)
        if t.size == 0:
            return []
        T = self.tf.lookup_many(parent, self.body, t)
        q = Rotation.from_matrix(T[:, :3, :3]).as_quat()
        return [PoseStamped(int(s), T[k, :3, 3].copy(), q[k], parent, self.body) for k, s in enumerate(t)]

    def pose_track(self, kind: PoseKind) -> PoseTrack:
        """The body's poses of the ``kind`` source as an interpolating track (read once)."""
        if kind in self._tracks:
            return self._tracks[kind]
        poses = self.poses(kind)
        if len(poses) < 2:
            raise LogError(f"{self.path}: topic {self.pose_topic(self.pose_source(kind))} holds "
                           f"{len(poses)} poses; {'mapping poses' if kind == 'mapping' else 'ground truth'} needed")
        self._tracks[kind] = PoseTrack.from_poses(poses)
        return self._tracks[kind]


# ---- posed frames -----------------------------------------------------------------------------

@dataclass
class PosedFrame:
    """stamp_ns; T_world_body (4, 4) ground truth; images camera -> (H, W, 3) uint8 RGB;
    cameras camera -> CameraInfo; lidar_world (N, 3) float64 world m, or None; rejected camera
    -> why its frame failed the :class:`ImageCheck` (those cameras have no image here)."""

    stamp_ns: int
    T_world_body: np.ndarray
    images: dict[str, np.ndarray] = field(default_factory=dict)
    cameras: dict[str, CameraInfo] = field(default_factory=dict)
    lidar_world: np.ndarray | None = None
    rejected: dict[str, str] = field(default_factory=dict)

    def camera_frames(self) -> list[CameraFrame]:
        return [CameraFrame(self.stamp_ns, n, img, self.cameras[n]) for n, img in self.images.items()]

    def lidar_points(self) -> np.ndarray:
        """lidar_world of a frame read ``with_lidar`` (ValueError for one read without)."""
        if self.lidar_world is None:
            raise ValueError(f"posed frame at {self.stamp_ns} ns has no LiDAR points (read it with_lidar)")
        return self.lidar_world


def ground_truth_track(log: str | Path, topics: TopicConfig = TopicConfig(), recover: bool = False,
                       profile: SensorProfile | None = None, kind: PoseKind = "truth") -> PoseTrack:
    """The log's body poses of the profile's ``kind`` pose source as an interpolating track."""
    return LogSensors.open(log, profile, topics=topics, recover=recover).pose_track(kind)


def check_log_cameras(log: str | Path, channels: Mapping[str, object], camera_infos: Mapping[str, CameraInfo],
                      cameras: list[str], topics: TopicConfig = TopicConfig(),
                      profile: SensorProfile | None = None) -> None:
    """Every camera in ``cameras`` has a calibration in the log (or the profile) and a mounting
    (tf body_frame -> its frame, or the profile's); LogError naming the log and the topic
    otherwise. ``channels`` and ``camera_infos`` (what a reader found) are read again here
    through the profile."""
    LogSensors.open(log, profile, topics=topics).check_cameras(cameras)


def posed_frames(log: str | Path, cameras: list[str], topics: TopicConfig = TopicConfig(),
                 spacing_m: float = 0.0, with_lidar: bool = False, max_lidar_dt_ns: int = 300_000_000,
                 start_ns: int | None = None, end_ns: int | None = None, recover: bool = False,
                 profile: SensorProfile | None = None, poses: PoseKind = "mapping",
                 sensors: LogSensors | None = None, check: ImageCheck | None = None) -> Iterator[PosedFrame]:
    """Frames holding one image per camera in ``cameras`` (rectified into the network's view),
    at least ``spacing_m`` of travel apart, posed by the profile's ``poses`` source. ``check``:
    each frame goes through it first (in stream order); a frame it rejects is left out of
    ``images`` and named in ``rejected`` (a frame may then hold no image)."""
    sensors = sensors or LogSensors.open(log, profile, topics=topics, recover=recover)
    truth = sensors.pose_track(poses)
    sensors.check_cameras(cameras)
    image_topics = {sensors.image_topic(c): c for c in cameras}
    lidar_topic = sensors.profile.lidar.topic
    if with_lidar and (lidar_topic is None or lidar_topic not in sensors.channels):
        raise LogError(f"{log}: LiDAR topic {lidar_topic} is not in the log (a map needs the mapping "
                       f"drive's LiDAR; it has: {', '.join(sorted(sensors.channels))})")
    wanted = list(image_topics) + ([lidar_topic] if with_lidar and lidar_topic else [])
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
            lidar = _scan_world(last_scan, truth, sensors)
            if lidar is None:
                return None
        last_xy = T[:2, 3].copy()
        rejected: dict[str, str] = {}
        if check is not None:
            rejected = {c: why for c, f in group.items() if (why := check(f))}
        group = {c: sensors.rectified(f) for c, f in group.items() if c not in rejected}
        return PosedFrame(stamp, T, {c: f.image for c, f in group.items()},
                          {c: f.info for c, f in group.items() if f.info is not None}, lidar, rejected)

    for topic, rec in sensors.reader.messages(wanted, start_ns=start_ns, end_ns=end_ns):
        if isinstance(rec, LidarScan):
            last_scan = rec
            # Frames waiting for a scan: emit those whose nearest scan is now known.
            while held and rec.stamp_ns >= held[0]:
                out = emit(held.pop(0))
                if out is not None:
                    yield out
            continue
        if not isinstance(rec, CameraFrame) or topic not in image_topics:
            continue
        rec = sensors.camera_frame(image_topics[topic], rec)
        group = pending.setdefault(rec.stamp_ns, {})
        group[rec.camera] = rec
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


def _scan_world(scan: LidarScan, truth: PoseTrack, sensors: LogSensors) -> np.ndarray | None:
    """A scan's points (N, 3) float64 in the world: de-skewed with the pose track when they
    carry per-point time (None when the sweep reaches outside the track), then moved with the
    pose at the scan's stamp and the LiDAR's mounting."""
    T_body_lidar = sensors.lidar_mount(scan)
    if scan.point_time is not None and len(scan.point_time):
        from .deskew import deskew
        t = np.asarray(scan.point_time, dtype=np.float64)
        ends = scan.stamp_ns + np.round(np.array([t.min(), t.max()]) * 1e9).astype(np.int64)
        if not truth.covers(ends).all():
            return None
        scan = deskew(scan, truth.matrix, T_body_lidar)
    T_w_l = truth.matrix(scan.stamp_ns) @ T_body_lidar
    return scan.points.astype(np.float64) @ T_w_l[:3, :3].T + T_w_l[:3, 3]
