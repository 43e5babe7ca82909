"""The log source of a replay or a tune: one log opened once for a :class:`~da4ad.pipeline.Pipeline`.

:meth:`LogSource.open` resolves the sensor profile (the simulator's, renamed by the replay
config's ``topics``, unless one is given), opens the reader once, chooses the datum GNSS is
placed through (:func:`replay_datum`: the log's, the profile's, the map's, or without a map the
first valid fix) and places the reader's fixes through it, resolves the sensors
(:class:`~da4ad.visual_meas.frames.LogSensors`) and the topics to read (IMU, the cameras' images
with a map, GNSS when the log has it, the ground truth when asked and present) and checks that
they are there, and turns a window in seconds into log times. :meth:`LogSource.feed` then
drives a pipeline with the log in time order; the ground truth goes only to its ``on_truth``,
never to the pipeline.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

from da4ad.io.datum import DatumChoice, first_valid_fix, resolve_datum
from da4ad.io.errors import InputError, LogError, listing
from da4ad.io.profile import PoseSource, SensorProfile
from da4ad.io.loginfo import LogInfo
from da4ad.io.reader import LogReader
from da4ad.io.records import CameraFrame, DecodeFailure, GnssFix, ImuSample, PoseStamped
from da4ad.visual_meas.frames import LogSensors, open_reader, resolve_profile
from da4ad.visual_meas.mapdb import MapDB

from .pipeline import Pipeline
from .replay_config import ReplayConfig

log = logging.getLogger(__name__)


@dataclass
class LogSource:
    """One log resolved for a replay (module docstring). Build with :meth:`open`."""

    path: Path
    profile: SensorProfile
    reader: LogReader
    sensors: LogSensors
    datum: DatumChoice
    cameras: list[str]  # the cameras whose images are read (none without a map)
    imu_topic: str
    gnss_topic: str | None  # None: the log has no GNSS topic
    truth: PoseSource | None  # the ground truth read (None: the log has none, or it is not read)
    truth_topic: str | None
    info: LogInfo
    start_ns: int | None  # the window [start_ns, end_ns) of log time read; None: from the start / to the end
    end_ns: int | None

    @classmethod
    def open(cls, log_path: str | Path, config: ReplayConfig, map_path: str | Path | None,
             profile: SensorProfile | None = None, recover: bool = False, start_s: float | None = None,
             end_s: float | None = None, truth: bool = True) -> "LogSource":
        """The log for ``config`` against ``map_path`` (None: GNSS + IMU only, no images read),
        in the window [start_s, end_s) s after its first message. ``profile``: where the sensors
        are in the log (None: the simulator's, its topics renamed by ``config.topics``);
        ``truth`` False: any ground truth is neither needed nor read. LogError naming the log
        and the topic for a camera, IMU or (without a map) GNSS topic it lacks; InputError for a
        datum GNSS needs and nothing gives (:func:`replay_datum`) or a bad window."""
        prof = resolve_profile(profile, config.topics)
        reader = open_reader(log_path, prof, recover=recover, bad_messages="report")
        choice = replay_datum(log_path, reader, prof, map_path, config.gnss)
        if choice.source not in ("log", "none"):  # not the log's own: its fixes placed through it
            reader.datum = choice.datum
        sensors = LogSensors.open(log_path, prof, reader)
        channels = sensors.channels
        cameras = list(config.cameras) if map_path is not None else []
        image_topics = [sensors.image_topic(c) for c in cameras]
        missing = [t for t in image_topics if t not in channels]
        if missing:
            raise LogError(f"{log_path}: camera topic(s) {listing(missing)} not in the log "
                           f"(cameras {listing(config.cameras)}); it has: {listing(sorted(channels))}")
        imu_topic = prof.imu.topic
        if imu_topic is None or imu_topic not in channels:
            raise LogError(f"{log_path}: IMU topic {imu_topic} not in the log")
        gnss_topic = prof.gnss.topic if prof.gnss.topic is not None and prof.gnss.topic in channels else None
        if map_path is not None:
            sensors.check_cameras(config.cameras)
        elif gnss_topic is None:
            raise LogError(f"{log_path}: no map and no GNSS topic {prof.gnss.topic}: nothing absolute to "
                           f"fuse (it has: {', '.join(sorted(channels))})")
        truth_src = sensors.pose_source("truth") if truth and sensors.has_poses("truth") else None
        info = reader.summary()
        start_ns, end_ns = log_window(log_path, info.start_ns, info.end_ns, start_s, end_s)
        return cls(Path(log_path), prof, reader, sensors, choice, cameras, imu_topic, gnss_topic, truth_src,
                   sensors.pose_topic(truth_src) if truth_src is not None else None, info, start_ns, end_ns)

    @property
    def image_topics(self) -> list[str]:
        return [self.sensors.image_topic(c) for c in self.cameras]

    @property
    def topics(self) -> list[str]:
        """The topics read: IMU, images, GNSS, and the ground truth unless it is a tf chain."""
        wanted = [self.imu_topic, *self.image_topics]
        if self.gnss_topic is not None:
            wanted.append(self.gnss_topic)
        if self.truth is not None and self.truth.kind != "tf" and self.truth_topic is not None:
            wanted.append(self.truth_topic)
        return wanted

    def data_start_ns(self) -> int:
        """The first log time of the topics read (or the window's start when later; never 0
        for a log with messages: a timeline would start in 1970)."""
        info = self.info
        firsts = [first for t in self.topics if t in info.topics and (first := info.topics[t].first_ns) is not None]
        t0 = min(firsts) if firsts else (info.start_ns or 0)
        return t0 if self.start_ns is None else max(t0, self.start_ns)

    def imu_count(self) -> int:
        """The IMU messages of the whole log (the summary's count)."""
        return self.info.topics[self.imu_topic].message_count

    def messages(self) -> Iterator[tuple[str, object]]:
        """The window's (topic, record) stream in time order; the poses of a tf-chain ground
        truth put in by stamp on its topic."""
        stream: Iterator[tuple[str, object]] = self.reader.messages(self.topics, self.start_ns, self.end_ns)
        if self.truth is not None and self.truth.kind == "tf":
            stream = merged_poses(stream, self.truth_topic or "", self.sensors.poses("truth", self.start_ns, self.end_ns))
        return stream

    def feed(self, pipe: Pipeline, on_truth: Callable[[PoseStamped], None] | None = None) -> None:
        """Drive ``pipe`` with :meth:`messages` in time order. Camera frames of one stamp form a
        rig epoch, fed once every camera has delivered or the IMU has passed the stamp (then the
        missing cameras are counted); each frame as the sensors give it (the profile's camera
        name, the stamp less the camera's latency, the raw calibration and mounting). Ground
        truth, as poses of the body frame, goes only to ``on_truth``, never to the pipeline."""
        sensors, cameras = self.sensors, self.cameras
        image_topics = {sensors.image_topic(c): c for c in cameras}
        pending: dict[int, dict[str, CameraFrame]] = {}

        def feed(group: dict[str, CameraFrame]) -> None:
            frames = [group[c] for c in cameras if c in group]
            pipe.feed_frames(frames, missing=len(cameras) - len(frames))

        for topic, msg in self.messages():
            if isinstance(msg, DecodeFailure):
                if topic in image_topics:
                    pipe.feed_unusable_frame(msg.stamp_ns, f"undecodable image on {topic}")
                else:
                    key = f"undecodable message on {topic}"
                    pipe.counters.na_reasons[key] = pipe.counters.na_reasons.get(key, 0) + 1
            elif isinstance(msg, ImuSample):
                for _, group in _frame_groups(pending, msg.stamp_ns):
                    feed(group)
                pipe.feed_imu(msg)
            elif isinstance(msg, CameraFrame):
                if topic not in image_topics:
                    continue
                msg = sensors.camera_frame(image_topics[topic], msg)
                pending.setdefault(msg.stamp_ns, {})[image_topics[topic]] = msg
                if len(pending[msg.stamp_ns]) == len(cameras):
                    feed(pending.pop(msg.stamp_ns))
            elif isinstance(msg, GnssFix):
                pipe.feed_gnss(msg)
            elif isinstance(msg, PoseStamped) and self.truth is not None and topic == self.truth_topic:
                if on_truth is not None:
                    on_truth(sensors.body_pose(self.truth, msg))
        for _, group in _frame_groups(pending, None):
            feed(group)

    def no_truth_reason(self) -> str:
        return no_truth_reason(self.profile)


def log_window(log_path: str | Path, start_ns: int | None, end_ns: int | None,
               start_s: float | None, end_s: float | None) -> tuple[int | None, int | None]:
    """[start, end) log times (ns) of a window given in seconds after the first message of a log
    spanning [start_ns, end_ns]; None where not given. InputError for a non-finite, negative or
    empty window (in seconds); LogError naming the log's span when the window starts past its end."""
    for name, value in (("start", start_s), ("end", end_s)):
        if value is not None and not (math.isfinite(value) and value >= 0):
            raise InputError(f"{log_path}: window {name} must be a finite number of seconds >= 0, got {value}")
    if start_s is not None and end_s is not None and end_s <= start_s:
        raise InputError(f"{log_path}: window end {end_s:g} s is not after its start {start_s:g} s")
    if start_s is None and end_s is None:
        return None, None
    if start_ns is None or end_ns is None:
        raise LogError(f"{log_path}: the log holds no messages; no window of it can be replayed")
    span_s = (end_ns - start_ns) / 1e9
    if start_s is not None and start_s >= span_s:
        raise LogError(f"{log_path}: the window starts at {start_s:g} s, past the log's end (the log spans "
                       f"0 to {span_s:.3f} s)")
    return (None if start_s is None else start_ns + int(round(start_s * 1e9)),
            None if end_s is None else start_ns + int(round(end_s * 1e9)))


def replay_datum(log_path: str | Path, reader: LogReader, profile: SensorProfile,
                 map_path: str | Path | None, use_gnss: bool = True) -> DatumChoice:
    """The datum GNSS is placed through (io.datum.resolve_datum): the log's, the profile's
    gnss.datum, the map's, or without a map the first valid fix (a local frame). Logged. A log
    with GNSS, a map and no datum anywhere is an InputError when ``use_gnss`` (the replay could
    not start: its prior comes from GNSS)."""
    topic = profile.gnss.topic
    has_gnss = topic is not None and topic in reader.channels()
    map_datum = None
    if map_path is not None:
        with MapDB.open(map_path) as db:
            map_datum = db.datum
    pdatum = profile.gnss.datum.to_datum() if profile.gnss.datum is not None else None

    def first() -> GnssFix | None:
        return first_valid_fix(r for _, r in reader.messages([topic]))  # type: ignore[list-item]

    choice = resolve_datum(str(log_path), log_datum=reader.datum, profile_datum=pdatum, map_datum=map_datum,
                           map_name=str(map_path or ""),
                           first_fix=first if map_path is None and has_gnss else None)
    if not has_gnss:
        return choice
    if choice.datum is None and map_path is not None and use_gnss:
        raise InputError(f"{log_path}: GNSS on {topic} needs a datum: the log has none (metadata "
                         f"da4ad.datum), the profile no gnss.datum and map {map_path} holds none (build-map "
                         "stores one: rebuild it, or set gnss.datum in the profile)")
    level = logging.WARNING if choice.local or choice.datum is None else logging.INFO
    log.log(level, "%s: GNSS datum: %s", log_path, choice.note)
    return choice


def no_truth_reason(profile: SensorProfile) -> str:
    """Why a replay has no ground truth, in a few words."""
    src = profile.truth_pose
    if src is None:
        return "no truth_pose in the sensor profile"
    return f"no {src.topic or profile.tf_topic} topic in the log"


def _frame_groups(pending: dict[int, dict[str, CameraFrame]], before_ns: int | None
                  ) -> list[tuple[int, dict[str, CameraFrame]]]:
    """Pop rig epochs older than ``before_ns`` (all when None), oldest first."""
    done = sorted(t for t in pending if before_ns is None or t < before_ns)
    return [(t, pending.pop(t)) for t in done]


def merged_poses(messages: Iterable[tuple[str, object]], topic: str, poses: list[PoseStamped]
                 ) -> Iterator[tuple[str, object]]:
    """The log's (topic, record) stream with ``poses`` (stamp order) put in by stamp, each
    before the first record at or after it, on ``topic``."""
    k = 0
    for item in messages:
        stamp = getattr(item[1], "stamp_ns", None)
        while k < len(poses) and stamp is not None and poses[k].stamp_ns <= stamp:
            yield topic, poses[k]
            k += 1
        yield item
    for p in poses[k:]:
        yield topic, p
