"""Replaying an estimator over prepared inputs and scoring it against ground truth.

A :class:`Dataset` is what a log or a simulation boils down to for the estimator: IMU samples,
DA4AD measurements (with the latency at which they arrive), GNSS fixes, ground-truth poses and
the road surface. ``run_dataset`` feeds an estimator in arrival order and collects every fused
epoch; ``evaluate`` scores the outputs (horizontal / yaw errors, NEES of (x, y, yaw)). The
tuner and the benchmarks use these; the app's replay does the same from MCAP logs.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass, field
from typing import Callable, Iterator

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from da4ad.io.errors import InputError
from da4ad.io.records import FusedState, GnssFix, ImuSample, PoseStamped, VisualMeasurement

from da4ad.core.consistency import nees, pose2_errors
from .estimator import Diagnostics, Estimator
from da4ad.core.so3 import rotation_from_quaternion, yaw_jacobian, yaw_of
from .state import IDX_TH
from .updaters.height import HeightMap


@dataclass(frozen=True)
class Truth:
    """Ground-truth poses: stamps (M,) int ns increasing, positions (M, 3) m world,
    quaternions (M, 4) (x, y, z, w) of T_world_body."""

    stamps_ns: np.ndarray
    positions: np.ndarray
    quaternions: np.ndarray

    @staticmethod
    def from_poses(poses: list[PoseStamped]) -> "Truth":
        """From PoseStamped records (sorted by stamp here)."""
        if len(poses) < 2:
            raise InputError(f"ground truth: need at least 2 poses, got {len(poses)}")
        poses = sorted(poses, key=lambda p: p.stamp_ns)
        return Truth(np.array([p.stamp_ns for p in poses], dtype=np.int64),
                     np.array([p.position for p in poses], dtype=float),
                     np.array([p.orientation for p in poses], dtype=float))

    def at(self, stamps_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(positions (N, 3), rotations (N, 3, 3)) interpolated (linear / slerp) at stamps
        inside the truth's span; raises InputError outside it."""
        t = np.asarray(stamps_ns, dtype=np.int64)
        if t.size and (t.min() < self.stamps_ns[0] or t.max() > self.stamps_ns[-1]):
            raise InputError("ground truth: evaluation stamps outside the truth's time span")
        ts = (self.stamps_ns - self.stamps_ns[0]) * 1e-9
        q = (t - self.stamps_ns[0]) * 1e-9
        pos = np.column_stack([np.interp(q, ts, self.positions[:, k]) for k in range(3)])
        rot = Slerp(ts, Rotation.from_quat(self.quaternions))(q).as_matrix()
        return pos, rot


@dataclass
class Dataset:
    """Inputs of one replay. visual_delay_ns: how long after its stamp a DA4AD result arrives
    (the localizer's latency); gnss_delay_ns likewise."""

    imu: list[ImuSample]
    visual: list[VisualMeasurement]
    truth: Truth | None  # None: a log without ground truth (tuned from NIS alone)
    gnss: list[GnssFix] = field(default_factory=list)
    height_map: HeightMap | None = None
    visual_delay_ns: int = 0
    gnss_delay_ns: int = 0
    name: str = "dataset"


@dataclass
class RunResult:
    """Outputs (one per fused IMU epoch), the diagnostics, and the update outcomes."""

    outputs: list[FusedState]
    diagnostics: Diagnostics
    update_results: list


def _feed_one(estimator: Estimator, item: ImuSample | VisualMeasurement | GnssFix) -> None:
    """One input to the estimator's entry for its kind."""
    if isinstance(item, ImuSample):
        estimator.feed_imu(item)
    elif isinstance(item, VisualMeasurement):
        estimator.feed_visual(item)
    else:
        estimator.feed_gnss(item)


def run_dataset(estimator: Estimator, dataset: Dataset,
                on_input: Callable[[object], None] | None = None) -> RunResult:
    """:func:`feed_dataset` with every fused epoch collected."""
    outputs: list[FusedState] = []
    estimator.add_callback(outputs.append)
    feed_dataset(estimator, dataset, on_input)
    return RunResult(outputs, estimator.diagnostics, estimator.update_results())


def feed_dataset(estimator: Estimator, dataset: Dataset,
                 on_input: Callable[[object], None] | None = None) -> None:
    """Feed ``dataset`` to ``estimator`` in arrival order (IMU at its stamp, measurements at
    stamp + delay; ties: IMU first), then flush. The IMU samples between two measurement
    arrivals go in as one batch (``feed_imu_batch``, the same result) unless ``on_input`` wants
    to see every input."""
    streams: list[Iterator[tuple[int, int, int, ImuSample | VisualMeasurement | GnssFix]]] = [
        ((s.stamp_ns, 0, i, s) for i, s in enumerate(dataset.imu)),
        ((m.stamp_ns + dataset.visual_delay_ns, 1, i, m) for i, m in enumerate(dataset.visual)),
        ((g.stamp_ns + dataset.gnss_delay_ns, 2, i, g) for i, g in enumerate(dataset.gnss)),
    ]
    t = np.array([s.stamp_ns for s in dataset.imu], dtype=np.int64)
    gyro = np.array([s.angular_velocity for s in dataset.imu], dtype=float).reshape(-1, 3)
    accel = np.array([s.linear_acceleration for s in dataset.imu], dtype=float).reshape(-1, 3)
    rx = None  # the receive (log) times, when every sample has one
    if dataset.imu and all(s.receive_ns is not None for s in dataset.imu):
        rx = np.array([s.receive_ns for s in dataset.imu], dtype=np.int64)
    key = lambda e: (e[0], e[1], e[2])  # noqa: E731
    if on_input is not None:
        for _, _, _, item in heapq.merge(*streams, key=key):
            on_input(item)
            _feed_one(estimator, item)
        estimator.flush()
        return

    def push(start: int, end: int) -> None:
        estimator.feed_imu_batch(t[start:end], gyro[start:end], accel[start:end],
                                 None if rx is None else rx[start:end])

    # The full merge's order without walking the IMU sample by sample: before a measurement
    # arriving at a it emits the IMU samples while their stamp is <= a (ties: IMU first), i.e.
    # up to the first whose running maximum stamp exceeds a; the measurements' own order is
    # their two streams merged alone.
    reach = np.maximum.accumulate(t) if t.shape[0] else t
    done = 0  # IMU samples fed
    for arrival, _, _, item in heapq.merge(*streams[1:], key=key):
        end = max(done, int(np.searchsorted(reach, arrival, side="right")))
        if end > done:
            push(done, end)
            done = end
        _feed_one(estimator, item)
    if done < t.shape[0]:
        push(done, t.shape[0])
    estimator.flush()


@dataclass(frozen=True)
class MeasurementErrors:
    """Errors (N, 3) truth - estimate (x m, y m, yaw rad, yaw wrapped) at stamps (N,) int ns."""

    stamps_ns: np.ndarray
    errors: np.ndarray

    @property
    def horizontal_rms(self) -> float:
        return float(np.sqrt(np.mean(np.sum(self.errors[:, :2] ** 2, axis=1))))

    @property
    def yaw_rms(self) -> float:
        return float(np.sqrt(np.mean(self.errors[:, 2] ** 2)))


@dataclass(frozen=True)
class Evaluation(MeasurementErrors):
    """Errors of fused outputs against truth at the output stamps, plus pose2_cov (N, 3, 3)
    the outputs' own (x, y, yaw) covariance, pose2_nees (N,) of the errors against it,
    z_error (N,) m and status (N,)."""

    pose2_cov: np.ndarray
    pose2_nees: np.ndarray
    z_error: np.ndarray
    status: np.ndarray

    @property
    def mean_nees(self) -> float:
        return float(np.mean(self.pose2_nees))

    @property
    def sigma_ratio(self) -> np.ndarray:
        """|error| / own std per axis (N, 3): above 3 means outside the 3-sigma bound."""
        return np.abs(self.errors) / np.sqrt(np.diagonal(self.pose2_cov, axis1=1, axis2=2))


def pose2_covariance(covariance: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """(x, y, yaw) covariance (N, 3, 3) from error-state covariances (N, n, n) and rotations
    (N, 3, 3): the yaw row is the exact yaw Jacobian on the local angular error."""
    N = covariance.shape[0]
    T = np.zeros((N, 3, covariance.shape[1]))
    T[:, 0, 0] = 1.0
    T[:, 1, 1] = 1.0
    T[:, 2, IDX_TH] = yaw_jacobian(rotation)
    return T @ covariance @ T.transpose(0, 2, 1)


def evaluate(outputs: list[FusedState], truth: Truth, start_ns: int | None = None) -> Evaluation:
    """Score outputs (from ``start_ns`` on, inside the truth span) against truth."""
    outs = [o for o in outputs if (start_ns is None or o.stamp_ns >= start_ns)
            and truth.stamps_ns[0] <= o.stamp_ns <= truth.stamps_ns[-1]]
    if not outs:
        raise InputError("evaluate: no outputs inside the ground truth's time span")
    t = np.array([o.stamp_ns for o in outs], dtype=np.int64)
    pos = np.array([o.position for o in outs])
    R = rotation_from_quaternion(np.array([o.orientation for o in outs]))
    P = np.array([o.covariance for o in outs])
    tp, tR = truth.at(t)
    e = pose2_errors(pos[:, :2], yaw_of(R), tp[:, :2], yaw_of(tR))
    C = pose2_covariance(P, R)
    return Evaluation(t, e, C, nees(e, C), tp[:, 2] - pos[:, 2],
                      np.array([int(o.status) for o in outs]))


def visual_poses(visual: list[VisualMeasurement], truth: Truth,
                 skip: set[int] | frozenset[int] = frozenset()
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The measurements' own world poses: (stamps (N,) int ns, z (N, 3) = (x m, y m, yaw rad),
    their covariances (N, 3, 3) before inflation and floor), leaving out N/A results, indices
    in ``skip`` and stamps outside the truth span; InputError when none is left."""
    from .updaters.visual import absolute_pose
    rows, covs, stamps = [], [], []
    for i, m in enumerate(visual):
        if not m.available or i in skip or not (
                truth.stamps_ns[0] <= m.stamp_ns <= truth.stamps_ns[-1]):
            continue
        z, C = absolute_pose(m)
        rows.append(z)
        covs.append(C)
        stamps.append(m.stamp_ns)
    if not rows:
        raise InputError("visual_errors: no available measurement inside the truth span")
    return np.array(stamps, dtype=np.int64), np.array(rows), np.array(covs)


def visual_errors(visual: list[VisualMeasurement], truth: Truth,
                  skip: set[int] | frozenset[int] = frozenset()) -> MeasurementErrors:
    """The measurements' own errors (prior composed with offset vs truth) over
    :func:`visual_poses`."""
    t, z, _ = visual_poses(visual, truth, skip)
    tp, tR = truth.at(t)
    return MeasurementErrors(t, pose2_errors(z[:, :2], z[:, 2], tp[:, :2], yaw_of(tR)))
