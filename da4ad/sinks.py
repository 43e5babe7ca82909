"""The outputs of a replay, as subscribers of a :class:`~da4ad.pipeline.Pipeline`.

Each sink defines the events it takes (the pipeline's ``on_imu``, ``on_gnss``, ``on_state``,
``on_measurement``, ``on_epoch``: :meth:`Pipeline.subscribe`; ``on_truth`` from the log source,
the ground truth never reaching the pipeline) and owns its file, staged through the run's
:class:`~da4ad.io.outputs.OutputSet` (``outputs.open``: temp name, fsync, renamed when the run
commits):

- :class:`PoseMessages` turns fused states (every ``outputs.odometry_every``-th) and DA4AD
  results into pose messages once, for the trajectory writers: :class:`McapSink` (fused.mcap,
  ROS 2: odometry, DA4AD poses and diagnostics, ground truth, /tf_static), :class:`FoxgloveSink`
  (fused_foxglove.mcap + foxglove_layout.json), :class:`TumSink` (fused.tum);
- :class:`MeasurementsCsv` (measurements.csv, one row per camera epoch), :class:`TruthTum`
  (truth.tum, with two ground-truth poses or more);
- :class:`Recorder` keeps the compact arrays of the run and builds the report's plain-data
  :class:`~da4ad.report.ReplayRecord`;
- :class:`BaselineSink` runs the SIFT + PnP baseline on every camera epoch DA4AD localized (same
  frames, same prior; scored in the report, never fused).
"""

from __future__ import annotations

import csv
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import TracebackType
from typing import Generic, Protocol, Self, TypeVar

import numpy as np
from scipy.spatial.transform import Rotation

from da4ad.core.so3 import yaw_jacobian, yaw_of
from da4ad.fusion.state import IDX_P, IDX_TH
from da4ad.io.geodesy import Datum
from da4ad.io.outputs import AtomicFile, Outputs
from da4ad.io.poses import PoseTrack
from da4ad.io.records import FusedState, GnssFix, ImuSample, PoseStamped, StaticTransform, VisualMeasurement
from da4ad.io.topics import TopicConfig
from da4ad.io.writer import FoxgloveWriter, LogWriter, TumWriter
from da4ad.visual_meas.baseline import SiftBaseline

from .foxglove import FoxgloveOutput
from .pipeline import CameraEpoch, Pipeline, measured_pose, world_covariance
from .replay_config import OutputConfig, ReplayConfig
from .report import ReplayRecord

FUSED_TOPIC = "/da4ad/odometry"
VISUAL_TOPIC = "/da4ad/visual_pose"
DIAG_TOPIC = "/diagnostics"
TRUTH_TOPIC = TopicConfig().ground_truth  # the ground truth copied into fused.mcap (body poses)
UNMEASURED_VAR = 1.0e6  # variance written for pose axes DA4AD does not measure (z, roll, pitch)


def pose_covariance_6x6(P: np.ndarray, R: np.ndarray) -> np.ndarray:
    """ROS pose covariance over (x, y, z, rot_x, rot_y, rot_z) from the 15x15 error covariance:
    the local (body) angular error rotated into the world frame, dtheta_world = R dtheta."""
    J = np.zeros((6, 15))
    J[:3, IDX_P] = np.eye(3)
    J[3:, IDX_TH] = R
    return J @ P[:15, :15] @ J.T


class PoseWriter(Protocol):
    """A trajectory output fed by :class:`PoseMessages`."""

    def on_odometry(self, pose: PoseStamped) -> None: ...

    def on_visual(self, meas: VisualMeasurement, pose: PoseStamped | None) -> None: ...


class PoseMessages:
    """Fused states and DA4AD results as pose messages, computed once for every writer: each
    ``every``-th fused state as odometry (map -> base_link, the velocity, the angular rate of
    the latest IMU sample less the gyro bias, the 6x6 pose covariance), each DA4AD result with
    its world pose (None when N/A; the height of the estimator's ``latest`` state, the axes
    DA4AD does not measure at UNMEASURED_VAR)."""

    def __init__(self, writers: Sequence[PoseWriter], every: int,
                 latest: Callable[[], FusedState | None]) -> None:
        self.writers = list(writers)
        self.every = every
        self.latest = latest
        self.states = 0  # fused states seen
        self.written = 0  # odometry messages handed to the writers
        self._gyro = np.zeros(3)

    def on_imu(self, sample: ImuSample) -> None:
        self._gyro = np.asarray(sample.angular_velocity, float)

    def on_state(self, s: FusedState) -> None:
        self.states += 1
        if self.states % self.every:
            return
        R = Rotation.from_quat(s.orientation).as_matrix()
        pose = PoseStamped(s.stamp_ns, s.position, s.orientation, "map", "base_link",
                           s.velocity, self._gyro - s.gyro_bias, pose_covariance_6x6(s.covariance, R))
        for w in self.writers:
            w.on_odometry(pose)
        self.written += 1

    def on_measurement(self, m: VisualMeasurement) -> None:
        pose = self.visual_pose(m) if m.available else None
        for w in self.writers:
            w.on_visual(m, pose)

    def visual_pose(self, m: VisualMeasurement) -> PoseStamped:
        x, y, yaw = measured_pose(m)
        C = world_covariance(m)
        cov = np.diag([0, 0, UNMEASURED_VAR, UNMEASURED_VAR, UNMEASURED_VAR, 0]).astype(float)
        idx = [0, 1, 5]
        cov[np.ix_(idx, idx)] = C
        latest = self.latest()
        z = float(latest.position[2]) if latest else 0.0
        q = Rotation.from_euler("z", yaw).as_quat()
        return PoseStamped(m.stamp_ns, np.array([x, y, z]), q, "map", "base_link", covariance=cov)


W = TypeVar("W", LogWriter, FoxgloveWriter, TumWriter)


class _WriterSink(Generic[W]):
    """A sink around one writer (``self.writer``): a ``with`` block left by an exception closes
    the file as the writer's own ``with`` does (an MCAP marked incomplete)."""

    writer: W

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.writer.__exit__(exc_type, exc, tb)


class McapSink(_WriterSink[LogWriter]):
    """fused.mcap (ROS 2): the odometry on FUSED_TOPIC, DA4AD's poses on VISUAL_TOPIC and its
    diagnostics on DIAG_TOPIC, the ground truth on TRUTH_TOPIC, the log's static transforms at
    ``tf_ns`` (the start of what is replayed). A ``with`` block left by an exception closes it
    marked incomplete."""

    FILE = "fused.mcap"

    def __init__(self, outputs: Outputs, datum: Datum | None, transforms: Sequence[StaticTransform],
                 tf_ns: int) -> None:
        self.writer = LogWriter(outputs.open(self.FILE), datum=datum)
        if transforms:
            self.writer.write_tf_static([replace(t, stamp_ns=tf_ns) for t in transforms], stamp_ns=tf_ns)

    def on_odometry(self, pose: PoseStamped) -> None:
        self.writer.write_odometry(FUSED_TOPIC, pose)

    def on_visual(self, m: VisualMeasurement, pose: PoseStamped | None) -> None:
        values = {"available": str(m.available).lower(), "reason": m.reason, "cameras": ",".join(m.cameras)}
        values.update({k: f"{v:.2f}" for k, v in m.timings.items()})
        self.writer.write_diagnostics(DIAG_TOPIC, m.stamp_ns, "da4ad/visual", 0 if m.available else 1,
                                      "ok" if m.available else m.reason, values)
        if pose is not None:
            self.writer.write_pose_with_covariance(VISUAL_TOPIC, pose)

    def on_truth(self, pose: PoseStamped) -> None:
        self.writer.write_odometry(TRUTH_TOPIC, pose)

    def close(self, complete: bool, reason: str, info: dict[str, str]) -> None:
        self.writer.close(complete=complete, reason=reason, info=info)


class FoxgloveSink(_WriterSink[FoxgloveWriter]):
    """fused_foxglove.mcap (Foxglove protobuf: odometry, DA4AD's poses, ground truth, camera
    images when ``outputs.foxglove_images``; nothing but the file without ``outputs.foxglove``)
    and, at :meth:`finish`, foxglove_layout.json."""

    FILE = "fused_foxglove.mcap"
    LAYOUT = "foxglove_layout.json"

    def __init__(self, outputs: Outputs, config: OutputConfig) -> None:
        self.writer = FoxgloveWriter(outputs.open(self.FILE))
        self.fox = FoxgloveOutput(self.writer, enabled=config.foxglove, images=config.foxglove_images)

    def on_odometry(self, pose: PoseStamped) -> None:
        self.fox.odometry(pose)

    def on_visual(self, m: VisualMeasurement, pose: PoseStamped | None) -> None:
        if pose is not None:
            self.fox.measurement(pose)

    def on_truth(self, pose: PoseStamped) -> None:
        self.fox.truth(pose)

    def on_epoch(self, epoch: CameraEpoch) -> None:
        for f in epoch.frames:
            self.fox.image(f)

    def finish(self, outputs: Outputs, cameras: list[str]) -> None:
        """The errors against truth and the layout JSON (:meth:`FoxgloveOutput.finish`)."""
        self.fox.finish(outputs.open(self.LAYOUT), cameras)

    def close(self, complete: bool, reason: str, info: dict[str, str]) -> None:
        self.writer.close(complete=complete, reason=reason, info=info)


class TumSink(_WriterSink[TumWriter]):
    """fused.tum: the odometry's positions and orientations (evo's TUM format)."""

    FILE = "fused.tum"

    def __init__(self, outputs: Outputs) -> None:
        self.writer = TumWriter(outputs.open(self.FILE, "w", encoding="ascii", newline="\n"))

    def on_odometry(self, pose: PoseStamped) -> None:
        self.writer.write(pose.stamp_ns, pose.position, pose.orientation)

    def on_visual(self, m: VisualMeasurement, pose: PoseStamped | None) -> None:
        return None


class MeasurementsCsv:
    """measurements.csv: one row per camera epoch (prior, offset, variances, DA4AD's time)."""

    FILE = "measurements.csv"

    def __init__(self) -> None:
        self.meas: list[VisualMeasurement] = []

    def on_measurement(self, m: VisualMeasurement) -> None:
        self.meas.append(m)

    def write(self, outputs: Outputs) -> None:
        write_measurements_csv(outputs.open(self.FILE, "w", newline=""), self.meas)


def write_measurements_csv(target: AtomicFile, meas: list[VisualMeasurement]) -> None:
    """One row per camera epoch into ``target`` (a text AtomicFile, committed here)."""
    with target:
        w = csv.writer(target)
        w.writerow(["stamp_ns", "available", "reason", "prior_x", "prior_y", "prior_yaw",
                    "dx", "dy", "dyaw", "var_dx", "var_dy", "var_dyaw", "total_ms"])
        for m in meas:
            var = np.diag(m.covariance) if m.available else [np.nan] * 3
            w.writerow([m.stamp_ns, int(m.available), m.reason, *np.round(m.prior, 6),
                        *np.round(m.offset, 6), *var, round(m.timings.get("total_ms", float("nan")), 3)])


class TruthTum:
    """truth.tum: the ground truth's body poses in stamp order, written with two poses or more."""

    FILE = "truth.tum"

    def __init__(self) -> None:
        self.poses: list[PoseStamped] = []

    def on_truth(self, pose: PoseStamped) -> None:
        self.poses.append(pose)

    def write(self, outputs: Outputs) -> None:
        if len(self.poses) < 2:
            return
        with TumWriter(outputs.open(self.FILE, "w", encoding="ascii", newline="\n")) as gt:
            for p in sorted(self.poses, key=lambda p: p.stamp_ns):
                gt.write(p.stamp_ns, p.position, p.orientation)


class BaselineSink:
    """The SIFT + PnP baseline on each camera epoch DA4AD localized: the same rectified frames
    and the same prior; its results are scored in the report, never fused."""

    def __init__(self, baseline: SiftBaseline) -> None:
        self.baseline = baseline
        self.measurements: list[VisualMeasurement] = []

    @classmethod
    def load(cls, map_path: str | Path) -> "BaselineSink":
        return cls(SiftBaseline.load(map_path))

    def on_epoch(self, epoch: CameraEpoch) -> None:
        if epoch.localized and epoch.prior is not None:
            self.measurements.append(self.baseline.localize(epoch.localized, epoch.prior))


@dataclass
class Recorder:
    """Arrays of a run, for metrics and plots (compact: a few floats per epoch), and the
    inputs the report scores against: the GNSS fixes read, the ground truth, the IMU span."""

    t: list[int] = field(default_factory=list)
    xyz: list[np.ndarray] = field(default_factory=list)
    yaw: list[float] = field(default_factory=list)
    cov3: list[np.ndarray] = field(default_factory=list)  # (x, y, yaw) covariance, world
    status: list[int] = field(default_factory=list)
    meas: list[VisualMeasurement] = field(default_factory=list)
    gnss: list[GnssFix] = field(default_factory=list)
    truth: list[PoseStamped] = field(default_factory=list)
    imu_samples: int = 0  # IMU samples processed
    first_imu_ns: int | None = None
    last_imu_ns: int | None = None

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

    on_state = add_state

    def on_measurement(self, m: VisualMeasurement) -> None:
        self.meas.append(m)

    def on_imu(self, sample: ImuSample) -> None:
        self.imu_samples += 1
        self.first_imu_ns = sample.stamp_ns if self.first_imu_ns is None else self.first_imu_ns
        self.last_imu_ns = sample.stamp_ns

    def on_gnss(self, fix: GnssFix) -> None:
        self.gnss.append(fix)

    def on_truth(self, pose: PoseStamped) -> None:
        self.truth.append(pose)

    @property
    def log_span_s(self) -> float:
        """s between the first and the last IMU sample processed."""
        return ((self.last_imu_ns or 0) - (self.first_imu_ns or 0)) / 1e9

    def record(self, pipe: Pipeline, config: ReplayConfig, wall_s: float, log_path: str, map_path: str,
               interrupted: bool, truth_source: str = "",
               baseline: Sequence[VisualMeasurement] = ()) -> ReplayRecord:
        """The plain-data record of the run for :func:`da4ad.report.write_report`: the fused
        epochs, DA4AD's camera epochs, every gated update of ``pipe``'s estimator (NIS, dof,
        normalized innovation), the GNSS fixes, the ground truth (None with fewer than two
        poses), counters and the estimator's diagnostics as values, the ``baseline``'s results."""
        meas = self.meas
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
        base = list(baseline)
        base_est = np.array([measured_pose(b) if b.available else [np.nan] * 3 for b in base]).reshape(-1, 3)
        lever = getattr(getattr(getattr(pipe.estimator, "config", None), "gnss", None), "lever_arm", (0.0, 0.0, 0.0))
        truth, gnss = self.truth, self.gnss
        return ReplayRecord(
            t=np.array(self.t, np.int64),
            est=np.column_stack([np.array(self.xyz).reshape(-1, 3)[:, :2], np.array(self.yaw)])
            if self.t else np.zeros((0, 3)),
            cov3=np.array(self.cov3).reshape(-1, 3, 3), status=np.array(self.status, int),
            est_z=np.array(self.xyz).reshape(-1, 3)[:, 2] if self.t else np.zeros(0),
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
            wall_s=wall_s, log_span_s=self.log_span_s,
            info={"log": log_path, "map": map_path, "interrupted": interrupted,
                  "cameras": config.cameras, "estimator": pipe.estimator.__class__.__name__,
                  "latency_mode": config.latency.mode, "latency_fixed_ms": pipe.latency_ms,
                  "latency_source": pipe.latency_source, "truth_source": truth_source,
                  "lfe_precision": pipe.localizer.lfe_precision if pipe.localizer else None},
            baseline_t=np.array([b.stamp_ns for b in base], np.int64), baseline_est=base_est,
            baseline_available=np.array([b.available for b in base], bool))
