"""What every estimator offers (the ESKF and the GTSAM smoother), the diagnostics record, the
per-epoch status rule, and the factory the replay calls to pick one by config."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, fields
from typing import Any, Callable, Protocol, runtime_checkable

import numpy as np

from da4ad.io.records import FilterStatus, FusedState, GnssFix, ImuSample, VisualMeasurement

from .config import FusionConfig, StatusConfig
from da4ad.core.so3 import yaw_jacobian
from .state import IDX_TH
from .updaters import Outcome, UpdateResult
from .updaters.height import HeightMap

log = logging.getLogger("da4ad.fusion")

EpochCallback = Callable[[FusedState], None]
EVENT_LOG_SIZE = 1000  # the newest events kept in Diagnostics.event_log
MEASUREMENT_KINDS = ("visual", "gnss", "height", "level", "nonholonomic")


@dataclass
class Diagnostics:
    """Counters of one estimator run (a snapshot; counts of measurements re-applied after a
    rewind reflect their final outcome)."""

    imu_received: int = 0
    imu_used: int = 0
    imu_nonfinite: int = 0  # NaN / inf in a sample: rejected
    imu_duplicates: int = 0  # same stamp again: dropped
    imu_out_of_order: int = 0  # older than the newest sample but inside the history: inserted
    imu_too_old: int = 0  # older than the history: dropped
    imu_gaps: int = 0  # intervals longer than time.max_imu_gap_s (bridged)
    max_imu_gap_s: float = 0.0
    time_jumps: int = 0  # jumps beyond time.max_time_jump_s: the filter was reset
    imu_out_of_range: int = 0  # beyond imu_checks.*_range: dropped
    imu_spikes: int = 0  # isolated jumps the next sample did not confirm: dropped
    imu_stuck: int = 0  # samples in a run of identical readings (degraded)
    imu_interpolated: int = 0  # samples in a run on one straight line (degraded)
    imu_degraded: int = 0  # samples propagated with the degraded noise scale (stuck, on a line)
    clock_steps: int = 0  # clock steps back within time.max_time_jump_s: the stream re-timed
    imu_step_overlap: int = 0  # samples dropped while a clock step back was being confirmed
    visual_received: int = 0
    visual_not_available: int = 0  # DA4AD said N/A: predict only
    gnss_received: int = 0
    gnss_not_available: int = 0
    measurements_too_old: int = 0  # older than time.max_measurement_delay_s: dropped
    measurements_before_init: int = 0  # used (or not) by the initializer only
    rewinds: int = 0  # late measurements / samples that rewound the history
    reprocessed_samples: int = 0  # IMU samples propagated again because of rewinds
    reinitializations: int = 0  # after too many consecutive rejections
    recoveries: int = 0  # re-anchored position, velocity and tilt after a rejection streak or
    # an inconsistent NIS window
    full_reinitializations: int = 0  # recoveries that failed: back to NOT_INIT and a new start
    inconsistent_windows: int = 0  # NIS windows above their chi-square bound
    visual_standdowns: int = 0  # DA4AD judged wrong (disagrees with GNSS + IMU): not fused
    visual_standdown_skipped: int = 0  # DA4AD results compared but not fused while stood down
    status_changes: int = 0  # changes of the emitted status
    divergence_resets: int = 0  # covariance beyond the divergence bounds: back to NOT_INIT
    initializations: int = 0
    epochs: int = 0  # fused outputs emitted (one per IMU epoch)
    accepted: dict[str, int] = field(default_factory=lambda: dict.fromkeys(MEASUREMENT_KINDS, 0))
    rejected: dict[str, int] = field(default_factory=lambda: dict.fromkeys(MEASUREMENT_KINDS, 0))
    invalid: dict[str, int] = field(default_factory=lambda: dict.fromkeys(MEASUREMENT_KINDS, 0))
    skipped: dict[str, int] = field(default_factory=lambda: dict.fromkeys(MEASUREMENT_KINDS, 0))
    events: dict[str, int] = field(default_factory=dict)  # logged events per kind
    event_log: list[dict[str, Any]] = field(default_factory=list)  # the newest events

    def count(self, result: UpdateResult, sign: int = 1) -> None:
        """Add (or with sign -1 remove) one update outcome."""
        table = {Outcome.ACCEPTED: self.accepted, Outcome.REJECTED: self.rejected,
                 Outcome.INVALID: self.invalid, Outcome.SKIPPED: self.skipped}.get(result.outcome)
        if table is not None:
            table[result.kind] = table.get(result.kind, 0) + sign

    def copy(self) -> "Diagnostics":
        """A deep copy."""
        out = Diagnostics()
        for f in fields(self):
            value = getattr(self, f.name)
            setattr(out, f.name, dict(value) if isinstance(value, dict) else
                    list(value) if isinstance(value, list) else value)
        return out

    def as_dict(self) -> dict[str, object]:
        """Plain dict (for metrics.json)."""
        out: dict[str, object] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            out[f.name] = dict(value) if isinstance(value, dict) else \
                [dict(v) for v in value] if isinstance(value, list) else value
        return out


def log_event(diag: Diagnostics, kind: str, message: str, level: int = logging.INFO,
              stamp_ns: int | None = None, every: int = 1) -> None:
    """Count an estimator event in ``diag.events``, keep it in ``diag.event_log`` (the newest
    EVENT_LOG_SIZE) and log it through ``logging`` (logger da4ad.fusion); with ``every`` > 1
    only the first and every n-th of a kind are logged and kept (noisy per-sample events)."""
    n = diag.events.get(kind, 0) + 1
    diag.events[kind] = n
    if every > 1 and (n - 1) % every:
        return
    suffix = f" ({n} so far)" if every > 1 and n > 1 else ""
    diag.event_log.append({"kind": kind, "stamp_ns": stamp_ns, "message": message + suffix})
    if len(diag.event_log) > EVENT_LOG_SIZE:
        del diag.event_log[:len(diag.event_log) - EVENT_LOG_SIZE]
    log.log(level, "%s%s", message, suffix)


@runtime_checkable
class Estimator(Protocol):
    """Push-style streaming estimator: no global state, one instance per vehicle."""

    def feed_imu(self, sample: ImuSample) -> None:
        """One IMU sample (body frame)."""

    def feed_imu_batch(self, stamps_ns: np.ndarray, angular_velocity: np.ndarray,
                       linear_acceleration: np.ndarray,
                       receive_ns: np.ndarray | None = None) -> None:
        """IMU samples as arrays (N,) ns, (N, 3) rad/s, (N, 3) m/s^2 and optionally their
        receive (log) times (N,) ns: the same as N feed_imu."""

    def feed_visual(self, meas: VisualMeasurement) -> None:
        """One DA4AD result (N/A results are counted and predict only)."""

    def feed_gnss(self, fix: GnssFix) -> None:
        """One GNSS fix (ENU position with covariance)."""

    def initialize(self, stamp_ns: int, position: np.ndarray, orientation: np.ndarray,
                   velocity: np.ndarray | None = None,
                   covariance: np.ndarray | None = None) -> None:
        """Start from a given pose: position (3,) m, orientation (4,) quaternion (x, y, z, w)
        of T_world_body, optional velocity (3,) m/s and 15x15 covariance."""

    def flush(self) -> None:
        """Process everything buffered (end of a log)."""

    def state_at(self, stamp_ns: int) -> FusedState:
        """The estimate at any time inside the history (or slightly past the newest sample)."""

    def latest(self) -> FusedState | None:
        """The newest estimate, None before initialization."""

    def add_callback(self, callback: EpochCallback) -> None:
        """Call ``callback(FusedState)`` once per fused IMU epoch, in time order."""

    def update_results(self) -> list[UpdateResult]:
        """The final outcome (with NIS) of every measurement used so far."""

    @property
    def diagnostics(self) -> Diagnostics:
        """A snapshot of the counters."""


def status_of(config: StatusConfig, covariances: np.ndarray, rotations: np.ndarray,
              stable: np.ndarray | bool) -> np.ndarray:
    """Apollo-like status per epoch (int array of FilterStatus values).

    covariances (N, n, n), rotations (N, 3, 3); ``stable`` (N,) or scalar: enough absolute
    updates since (re)initialization. Position std = sqrt of the larger eigenvalue of the
    horizontal 2x2 block; yaw std from the exact yaw Jacobian on the angular block.
    VALID: both below valid_*; OK: below ok_*; else NOT_STABLE.
    """
    a = covariances[:, 0, 0]
    b = covariances[:, 0, 1]
    c = covariances[:, 1, 1]
    lam = 0.5 * (a + c) + np.sqrt(0.25 * (a - c) ** 2 + b * b)
    J = yaw_jacobian(rotations)
    Pth = covariances[:, IDX_TH, IDX_TH]
    yaw_var = np.einsum("ni,nij,nj->n", J, Pth, J)
    pos_std = np.sqrt(np.maximum(lam, 0.0))
    yaw_std = np.sqrt(np.maximum(yaw_var, 0.0))
    out = np.full(covariances.shape[0], int(FilterStatus.NOT_STABLE))
    ok = (pos_std < config.ok_position_std) & (yaw_std < config.ok_yaw_std) & stable
    valid = ok & (pos_std < config.valid_position_std) & (yaw_std < config.valid_yaw_std)
    out[ok] = int(FilterStatus.OK)
    out[valid] = int(FilterStatus.VALID)
    return out


def make_estimator(config: FusionConfig, height_map: HeightMap | None = None) -> Estimator:
    """The estimator ``config.estimator`` names ('eskf' or 'smoother')."""
    if config.estimator == "eskf":
        from .eskf import Eskf
        return Eskf(config, height_map)
    if config.estimator == "smoother":
        from .smoother import FixedLagSmoother
        return FixedLagSmoother(config, height_map)
    raise ValueError(f"estimator must be 'eskf' or 'smoother', got {config.estimator!r}")
