"""Pipeline stage: replay an MCAP log against a map and write the fused trajectory.

``main(log, map_path, out_dir, config, ...) -> Path`` streams the log in time order: IMU to the
estimator, each camera epoch through DA4AD (prior = the estimator's prediction at the frame
time, the measurement applied at the frame time after its latency), GNSS when configured. Ground
truth is never an input: it is copied to the output and used to score. Outputs in OUT/:
fused.mcap (ROS 2), fused_foxglove.mcap + foxglove_layout.json, fused.tum, truth.tum (when the log
has ground truth), measurements.csv, metrics.json, report.md and plots. A log without ground truth
is replayed the same way; its report holds what needs no truth (NIS, innovations, covariance,
status, DA4AD / GNSS agreement) and says that it has none. Faults (missing or undecodable frames, IMU gaps, NaNs, a prior
off the map) are counted, never fatal; Ctrl-C closes every output validly and still writes the
metrics of what was processed.
"""

from __future__ import annotations

import csv
import logging
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from da4ad.core.so3 import yaw_jacobian, yaw_of
from da4ad.fusion.state import IDX_P, IDX_TH
from da4ad.io.datum import DatumChoice, first_valid_fix, resolve_datum
from da4ad.io.errors import InputError, LogError, listing
from da4ad.io.outputs import SIGINT_GUARD, AtomicFile, OutputSet, interrupt_name, sigint_noted
from da4ad.io.poses import PoseTrack
from da4ad.io.reader import LogInfo, LogReader
from da4ad.io.records import (CameraFrame, DecodeFailure, FusedState, GnssFix, ImuSample,
                              PoseStamped, VisualMeasurement)
from da4ad.io.profile import SensorProfile
from da4ad.io.topics import TopicConfig
from da4ad.io.writer import FoxgloveWriter, LogWriter, TumWriter
from da4ad.visual_meas.frames import LogSensors, open_reader, resolve_profile
from da4ad.visual_meas.mapdb import MapDB

from .foxglove import FoxgloveOutput
from .pipeline import Pipeline, ReplayConfig, log_window, measured_pose, world_covariance
from .report import PLOT_FILES, ReplayRecord, interruption_reason, write_report

log = logging.getLogger(__name__)

FUSED_TOPIC = "/da4ad/odometry"
VISUAL_TOPIC = "/da4ad/visual_pose"
DIAG_TOPIC = "/diagnostics"
TRUTH_TOPIC = TopicConfig().ground_truth  # the ground truth copied into fused.mcap (body poses)
UNMEASURED_VAR = 1.0e6  # variance written for pose axes DA4AD does not measure (z, roll, pitch)
# every file a replay writes into OUT: replaced as one set (da4ad.io.outputs.OutputSet)
REPLAY_OUTPUTS = ("fused.mcap", "fused_foxglove.mcap", "foxglove_layout.json", "fused.tum",
                  "truth.tum", "measurements.csv", "metrics.json", "report.md", *PLOT_FILES)


def pose_covariance_6x6(P: np.ndarray, R: np.ndarray) -> np.ndarray:
    """ROS pose covariance over (x, y, z, rot_x, rot_y, rot_z) from the 15x15 error covariance:
    the local (body) angular error rotated into the world frame, dtheta_world = R dtheta."""
    J = np.zeros((6, 15))
    J[:3, IDX_P] = np.eye(3)
    J[3:, IDX_TH] = R
    return J @ P[:15, :15] @ J.T


@dataclass
class Recorder:
    """Arrays of a run, for metrics and plots (compact: a few floats per epoch)."""

    t: list[int] = field(default_factory=list)
    xyz: list[np.ndarray] = field(default_factory=list)
    yaw: list[float] = field(default_factory=list)
    cov3: list[np.ndarray] = field(default_factory=list)  # (x, y, yaw) covariance, world
    status: list[int] = field(default_factory=list)
    meas: list[VisualMeasurement] = field(default_factory=list)

    def add_state(self, s: FusedState) -> None:
        R = Rotation.from_quat(s.orientation).as_matrix()
        J = np.zeros((3, s.covariance.shape[0]))
        J[0, 0] = J[1, 1] = 1.0
        J[2, IDX_TH] = yaw_jacobian(R)
        self.t.append(s.stamp_ns)
        self.xyz.append(np.asarray(s.position, float))
        self.yaw.append(float(yaw_of(R)))
        self.cov3.append(J @ s.covariance @ J.T)
        self.status.append(int(s.status))


def _frame_groups(pending: dict[int, dict[str, CameraFrame]], before_ns: int | None
                  ) -> list[tuple[int, dict[str, CameraFrame]]]:
    """Pop rig epochs older than ``before_ns`` (all when None), oldest first."""
    done = sorted(t for t in pending if before_ns is None or t < before_ns)
    return [(t, pending.pop(t)) for t in done]


def main(log_path: str | Path, map_path: str | Path | None, out_dir: str | Path,
         config: ReplayConfig, weights: str | Path | None = None,
         start_s: float | None = None, end_s: float | None = None, recover: bool = False,
         progress: bool = True, profile: SensorProfile | None = None) -> Path:
    """Replay ``log_path`` against ``map_path`` into ``out_dir``; returns the metrics.json path.
    start_s / end_s: seconds after the log's first message (a window of the log). ``map_path``
    None: GNSS + IMU only (no images read; the fusion preset gnss_imu unless the config names
    another). ``profile``: where the sensors are in the log (None: the simulator's profile, its
    topics renamed by ``config.topics``)."""
    out = Path(out_dir)
    prof = resolve_profile(profile, config.topics)
    reader, datum = open_placed(log_path, prof, map_path, config.gnss, recover=recover)
    sensors = LogSensors.open(log_path, prof, reader)
    channels = sensors.channels
    image_topics = [sensors.image_topic(c) for c in config.cameras] if map_path else []
    missing = [t for t in image_topics if t not in channels]
    if missing:
        raise LogError(f"{log_path}: camera topic(s) {listing(missing)} not in the log "
                       f"(cameras {listing(config.cameras)}); it has: {listing(sorted(channels))}")
    imu_topic = prof.imu.topic
    if imu_topic is None or imu_topic not in channels:
        raise LogError(f"{log_path}: IMU topic {imu_topic} not in the log")
    gnss_topic = prof.gnss.topic
    has_gnss = gnss_topic is not None and gnss_topic in channels
    if map_path is not None:
        sensors.check_cameras(config.cameras)
    elif not has_gnss:
        raise LogError(f"{log_path}: no map and no GNSS topic {gnss_topic}: nothing absolute to "
                       f"fuse (it has: {', '.join(sorted(channels))})")
    wanted = [imu_topic, *image_topics]
    if has_gnss and gnss_topic is not None:
        wanted.append(gnss_topic)
    has_truth = sensors.has_poses("truth")
    truth_src = sensors.pose_source("truth") if has_truth else None
    truth_topic = sensors.pose_topic(truth_src) if truth_src is not None else None
    if truth_src is not None and truth_src.kind != "tf":
        wanted.append(sensors.pose_topic(truth_src))
    info = reader.summary()
    start_ns, end_ns = log_window(log_path, info.start_ns, info.end_ns, start_s, end_s)

    statics = sensors.static_transforms
    pipe = Pipeline.from_config(config, map_path, weights, T_body_imu=sensors.imu_mount(),
                                gnss_lever_arm=sensors.gnss_lever_arm(), profile=prof)
    rec = Recorder()
    truth: list[PoseStamped] = []
    gnss: list[GnssFix] = []
    every = config.outputs.odometry_every
    last_gyro = np.zeros(3)
    t_wall0 = time.perf_counter()
    first_ns: int | None = None
    last_ns: int | None = None
    written = 0  # fused epochs written to fused.mcap / fused.tum
    seen_imu = 0  # IMU samples processed
    stage: str | None = None  # where a Ctrl-C stopped the run
    # /tf_static at the start of what is replayed (never 0: a timeline would start in 1970)
    tf_ns = _data_start_ns(info, wanted, start_ns)
    transforms = [replace(t, stamp_ns=tf_ns) for t in statics]
    with OutputSet(out, owned=REPLAY_OUTPUTS) as outputs, sigint_noted() as late:
        with LogWriter(outputs.open("fused.mcap"), datum=reader.datum) as fused, \
                TumWriter(outputs.open("fused.tum", "w", encoding="ascii", newline="\n")) as tum, \
                FoxgloveWriter(outputs.open("fused_foxglove.mcap")) as fox_file:
            fox = FoxgloveOutput(fox_file, enabled=config.outputs.foxglove,
                                 images=config.outputs.foxglove_images)
            if transforms:
                fused.write_tf_static(transforms, stamp_ns=tf_ns)

            def on_state(s: FusedState) -> None:
                nonlocal written
                rec.add_state(s)
                if len(rec.t) % every:
                    return
                R = Rotation.from_quat(s.orientation).as_matrix()
                pose = PoseStamped(s.stamp_ns, s.position, s.orientation, "map", "base_link",
                                   s.velocity, last_gyro - s.gyro_bias, pose_covariance_6x6(s.covariance, R))
                fused.write_odometry(FUSED_TOPIC, pose)
                tum.write(s.stamp_ns, s.position, s.orientation)
                fox.odometry(pose)
                written += 1

            def on_measurement(m: VisualMeasurement) -> None:
                rec.meas.append(m)
                values = {"available": str(m.available).lower(), "reason": m.reason,
                          "cameras": ",".join(m.cameras)}
                values.update({k: f"{v:.2f}" for k, v in m.timings.items()})
                fused.write_diagnostics(DIAG_TOPIC, m.stamp_ns, "da4ad/visual", 0 if m.available else 1,
                                        "ok" if m.available else m.reason, values)
                if m.available:
                    x, y, yaw = measured_pose(m)
                    C = world_covariance(m)
                    cov = np.diag([0, 0, UNMEASURED_VAR, UNMEASURED_VAR, UNMEASURED_VAR, 0]).astype(float)
                    idx = [0, 1, 5]
                    cov[np.ix_(idx, idx)] = C
                    latest = pipe.estimator.latest()
                    z = float(latest.position[2]) if latest else 0.0
                    q = Rotation.from_euler("z", yaw).as_quat()
                    p = PoseStamped(m.stamp_ns, np.array([x, y, z]), q, "map", "base_link", covariance=cov)
                    fused.write_pose_with_covariance(VISUAL_TOPIC, p)
                    fox.measurement(p)

            pipe.on_state(on_state)
            pipe.on_measurement(on_measurement)
            n_imu = info.topics[imu_topic].message_count
            bar = tqdm(total=n_imu, desc="replay", unit="imu", leave=False, mininterval=0.5,
                       disable=not progress)

            def on_imu(msg: ImuSample) -> None:
                nonlocal last_gyro, first_ns, last_ns, seen_imu
                seen_imu += 1
                last_gyro = np.asarray(msg.angular_velocity, float)
                first_ns = msg.stamp_ns if first_ns is None else first_ns
                last_ns = msg.stamp_ns
                bar.update(1)

            def on_truth(msg: PoseStamped) -> None:
                truth.append(msg)
                fused.write_odometry(TRUTH_TOPIC, msg)
                fox.truth(msg)

            def on_frames(frames: list[CameraFrame]) -> None:
                for f in frames:
                    fox.image(f)

            try:
                with SIGINT_GUARD.interruptible():  # the one stage Ctrl-C cuts short at once
                    messages = reader.messages(wanted, start_ns, end_ns)
                    if truth_src is not None and truth_src.kind == "tf":  # poses of a tf chain
                        messages = merged_poses(messages, truth_topic or "",
                                           sensors.poses("truth", start_ns, end_ns))
                    feed_log(pipe, messages, config, on_imu=on_imu,
                             on_truth=on_truth, on_frames=on_frames,
                             on_gnss=gnss.append, sensors=sensors)
                    pipe.close()
            except KeyboardInterrupt:
                stage = "processing"
                log.warning("interrupted: writing the outputs of what was processed so far")
                if pipe.localizer is not None:
                    pipe.localizer.close()
            finally:
                bar.close()
            # From here on a Ctrl-C is noted (``late``), never cuts a file short: it skips the
            # plots not yet drawn; metrics.json and report.md are always written.
            fox.finish(outputs.open("foxglove_layout.json"), config.cameras)
            done = {"epochs": str(written), "imu_samples": str(seen_imu),
                    "last_imu_ns": str(last_ns if last_ns is not None else "")}
            reason = "" if stage is None else (f"interrupted ({interrupt_name()}) during processing after "
                                               f"{seen_imu} of {n_imu} IMU samples")
            for w in (fused, fox_file):
                w.close(complete=stage is None, reason=reason, info=done)
        wall = time.perf_counter() - t_wall0
        _write_measurements_csv(outputs.open("measurements.csv", "w", newline=""), rec.meas)
        if len(truth) >= 2:
            with TumWriter(outputs.open("truth.tum", "w", encoding="ascii", newline="\n")) as gt:
                for p in sorted(truth, key=lambda p: p.stamp_ns):
                    gt.write(p.stamp_ns, p.position, p.orientation)
        record = build_record(rec, truth, gnss, pipe, wall_s=wall,
                              log_span_s=((last_ns or 0) - (first_ns or 0)) / 1e9,
                              log_path=str(log_path),
                              map_path="" if map_path is None else str(map_path),
                              interrupted=stage is not None, config=config,
                              truth_source=str(truth_topic or "tf") if has_truth else no_truth_reason(prof))
        record.info["interrupted_stage"] = stage
        record.info["datum"] = datum.as_dict()
        # damaged log regions met (recover mode: skipped; io.salvage.Damage.as_dict())
        record.counters["log_damage"] = [d.as_dict() for d in reader.faults]
        try:
            write_report(outputs, record, plots_enabled=config.outputs.plots,
                         map_xy=_map_positions(pipe))
        except KeyboardInterrupt:  # metrics.json and report.md are written: say where it came
            stage = record.info.get("interrupted_stage")  # "plots" if it cut them short, else
            # None (a Ctrl-C while the files were written: they are complete)
        outputs.commit(complete=stage is None,
                       reason=interruption_reason(stage, len(rec.t), record.log_span_s))
        interrupted = stage is not None or late.received  # a Ctrl-C in the commit included
    if interrupted:
        raise KeyboardInterrupt
    return out / "metrics.json"


def build_record(rec: Recorder, truth: list[PoseStamped], gnss: list[GnssFix], pipe: Pipeline,
                 wall_s: float, log_span_s: float, log_path: str, map_path: str,
                 interrupted: bool, config: ReplayConfig, truth_source: str = "") -> ReplayRecord:
    """The plain-data record of a run for :func:`da4ad.report.write_report`: the fused epochs,
    DA4AD's camera epochs, every gated update (NIS, dof, normalized innovation), the GNSS fixes,
    the ground truth (None with fewer than two poses), counters and the estimator's
    diagnostics as values."""
    meas = rec.meas
    avail = np.array([m.available for m in meas], bool)
    nan3 = np.full((3, 3), np.nan)
    est = np.array([measured_pose(m) if m.available else [np.nan] * 3 for m in meas]).reshape(-1, 3)
    meas_cov = np.array([world_covariance(m) if m.available else nan3 for m in meas]).reshape(-1, 3, 3)
    updates = [u for u in pipe.estimator.update_results() if u.dof > 0]
    results = {u.stamp_ns: u for u in updates if u.kind == "visual"}
    accepted = np.array([m.stamp_ns in results and results[m.stamp_ns].outcome.name == "ACCEPTED"
                         for m in meas], bool)
    nis = np.array([results[m.stamp_ns].nis if m.stamp_ns in results else np.nan for m in meas])
    innovation = np.full((len(updates), 3), np.nan)
    for i, u in enumerate(updates):
        innovation[i, :len(u.innovation[:3])] = u.innovation[:3]
    stages = sorted({k for m in meas for k in m.timings})
    base = pipe.baseline_measurements
    base_est = np.array([measured_pose(b) if b.available else [np.nan] * 3 for b in base]).reshape(-1, 3)
    lever = getattr(getattr(getattr(pipe.estimator, "config", None), "gnss", None), "lever_arm", (0.0, 0.0, 0.0))
    return ReplayRecord(
        t=np.array(rec.t, np.int64),
        est=np.column_stack([np.array(rec.xyz).reshape(-1, 3)[:, :2], np.array(rec.yaw)])
        if rec.t else np.zeros((0, 3)),
        cov3=np.array(rec.cov3).reshape(-1, 3, 3), status=np.array(rec.status, int),
        est_z=np.array(rec.xyz).reshape(-1, 3)[:, 2] if rec.t else np.zeros(0),
        meas_t=np.array([m.stamp_ns for m in meas], np.int64), meas_est=est, meas_available=avail,
        meas_accepted=accepted, meas_nis=nis, meas_cov=meas_cov,
        meas_reason=tuple("" if m.available else m.reason for m in meas),
        timings={k: np.array([m.timings.get(k, np.nan) for m in meas]) for k in stages},
        truth=PoseTrack.from_poses(truth) if len(truth) >= 2 else None,
        upd_kind=tuple(u.kind for u in updates), upd_t=np.array([u.stamp_ns for u in updates], np.int64),
        upd_outcome=np.array([int(u.outcome) for u in updates], int),
        upd_nis=np.array([u.nis for u in updates], float), upd_dof=np.array([u.dof for u in updates], int),
        upd_innovation=innovation,
        gnss_t=np.array([g.stamp_ns for g in gnss], np.int64),
        gnss_xyz=np.array([g.position for g in gnss], float).reshape(-1, 3),
        gnss_cov=np.array([g.covariance for g in gnss], float).reshape(-1, 3, 3),
        gnss_status=np.array([g.status for g in gnss], int),
        gnss_lever_arm=np.asarray(lever, float),
        counters=dict(vars(pipe.counters)), diagnostics=pipe.estimator.diagnostics.as_dict(),
        wall_s=wall_s, log_span_s=log_span_s,
        info={"log": log_path, "map": map_path, "interrupted": interrupted,
              "cameras": config.cameras, "estimator": pipe.estimator.__class__.__name__,
              "latency_mode": config.latency.mode, "latency_fixed_ms": pipe.latency_ms,
              "latency_source": pipe.latency_source, "truth_source": truth_source,
              "lfe_precision": pipe.localizer.lfe_precision if pipe.localizer else None},
        baseline_t=np.array([b.stamp_ns for b in base], np.int64), baseline_est=base_est,
        baseline_available=np.array([b.available for b in base], bool))


def _data_start_ns(info: LogInfo, topics: list[str], start_ns: int | None) -> int:
    """The first log time of the replayed topics (or the window's start when later)."""
    firsts = [first for t in topics if t in info.topics and (first := info.topics[t].first_ns) is not None]
    t0 = min(firsts) if firsts else (info.start_ns or 0)
    return t0 if start_ns is None else max(t0, start_ns)


def feed_log(pipe: Pipeline, messages: Iterable[tuple[str, object]], config: ReplayConfig,
             on_imu: Callable[[ImuSample], None] | None = None,
             on_truth: Callable[[PoseStamped], None] | None = None,
             on_frames: Callable[[list[CameraFrame]], None] | None = None,
             on_gnss: Callable[[GnssFix], None] | None = None,
             sensors: LogSensors | None = None) -> None:
    """Drive ``pipe`` with a log's (topic, record) stream in time order. Camera frames of one stamp form a rig epoch, fed once every camera has
    delivered or the IMU has passed the stamp (then the missing cameras are counted). Ground
    truth goes only to ``on_truth``, never to the pipeline. ``sensors``: the log's profile
    (camera names by topic, raw calibrations and mountings, camera latency, truth poses of the
    body frame); None: the simulator's names of ``config.topics``."""
    topics = config.topics
    truth_src = sensors.pose_source("truth") if sensors is not None and sensors.has_poses("truth") else None
    if sensors is not None:
        image_topics = {sensors.image_topic(c): c for c in config.cameras}
        truth_topic = None if truth_src is None else sensors.pose_topic(truth_src)
    else:
        image_topics = {topics.image_topic(c): c for c in config.cameras}
        truth_topic = topics.ground_truth
    pending: dict[int, dict[str, CameraFrame]] = {}

    def feed(group: dict[str, CameraFrame]) -> None:
        frames = [group[c] for c in config.cameras if c in group]
        pipe.feed_frames(frames, missing=len(config.cameras) - len(frames))
        if on_frames is not None:
            on_frames(frames)

    for topic, msg in messages:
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
            if on_imu is not None:
                on_imu(msg)
        elif isinstance(msg, CameraFrame):
            if topic not in image_topics:
                continue
            if sensors is not None:
                msg = sensors.camera_frame(image_topics[topic], msg)
            pending.setdefault(msg.stamp_ns, {})[image_topics[topic]] = msg
            if len(pending[msg.stamp_ns]) == len(config.cameras):
                feed(pending.pop(msg.stamp_ns))
        elif isinstance(msg, GnssFix):
            pipe.feed_gnss(msg)
            if on_gnss is not None:
                on_gnss(msg)
        elif isinstance(msg, PoseStamped) and topic == truth_topic and on_truth is not None:
            if sensors is not None and truth_src is not None:
                msg = sensors.body_pose(truth_src, msg)
            on_truth(msg)
    for _, group in _frame_groups(pending, None):
        feed(group)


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


def open_placed(log_path: str | Path, profile: SensorProfile, map_path: str | Path | None,
                use_gnss: bool = True, recover: bool = False) -> tuple[LogReader, DatumChoice]:
    """A reader of the log (undecodable messages reported) whose GNSS fixes are placed through
    the datum :func:`replay_datum` chooses, and that choice."""
    reader = open_reader(log_path, profile, recover=recover, bad_messages="report")
    choice = replay_datum(log_path, reader, profile, map_path, use_gnss)
    if choice.source not in ("log", "none"):  # not the log's own: a reader placing fixes through it
        reader = open_reader(log_path, profile, recover=recover, bad_messages="report", datum=choice.datum)
    return reader, choice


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


def _map_positions(pipe: Pipeline) -> np.ndarray:
    if pipe.localizer is None:
        return np.zeros((0, 2))
    try:
        ids = pipe.localizer.map.frame_ids()
        return np.array([pipe.localizer.map.frame(i).T_world_body[:2, 3] for i in ids]) if ids else np.zeros((0, 2))
    except Exception:  # the map is only decoration on the plot
        return np.zeros((0, 2))


def _write_measurements_csv(target: AtomicFile, meas: list[VisualMeasurement]) -> None:
    """One row per camera epoch into ``target`` (a text AtomicFile, committed here)."""
    with target:
        w = csv.writer(target)
        w.writerow(["stamp_ns", "available", "reason", "prior_x", "prior_y", "prior_yaw",
                    "dx", "dy", "dyaw", "var_dx", "var_dy", "var_dyaw", "total_ms"])
        for m in meas:
            var = np.diag(m.covariance) if m.available else [np.nan] * 3
            w.writerow([m.stamp_ns, int(m.available), m.reason, *np.round(m.prior, 6),
                        *np.round(m.offset, 6), *var, round(m.timings.get("total_ms", float("nan")), 3)])
