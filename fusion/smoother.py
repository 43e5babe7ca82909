"""A GTSAM fixed-lag smoother behind the same streaming interface as the ESKF.

Keyframes sit at every DA4AD / GNSS stamp (an N/A result still makes an IMU-only keyframe) and
at least every ``smoother.max_keyframe_interval_s``. Between keyframes a CombinedImuFactor
(preintegrated IMU with bias random walk); on a keyframe the DA4AD 3-DoF factor (x, y, yaw),
GNSS and the road-plane / non-holonomic factors, each a ``gtsam.CustomFactor`` whose error and
Jacobians come from the very updaters the ESKF uses (so both estimators share one measurement
model), gated with the same chi-square gates.
``gtsam.IncrementalFixedLagSmoother`` (ISAM2, QR by default) keeps ``smoother.lag_s`` seconds.

Outputs: the causal estimate at every IMU epoch (keyframe estimates right after their update,
IMU epochs in between predicted from the previous keyframe with the ESKF's propagator), and
``smoothed_trajectory()``: each keyframe's estimate as it leaves the window (or the current
one while it is inside). Covariances come from ISAM2's joint marginal of the keyframe's pose,
velocity and bias.

Latency. A measurement newer than the newest keyframe waits in a queue and becomes a keyframe
in time order (``time.processing_delay_s`` holds keyframe building back by that much). A late
one, at a stamp t the keyframes already passed, is inserted into the window:

- t equals a keyframe's stamp: its factor joins that keyframe, gated against the keyframe's
  current (smoothed) estimate and joint marginal;
- k_a < t < k_b: the CombinedImuFactor k_a -> k_b is removed from the graph (its index, from
  ISAM2's ``newFactorsIndices``, is kept per keyframe) and replaced by k_a -> t -> k_b, both
  preintegrated again from the IMU log; the new keyframe t (X, V, B with timestamp t) gets the
  measurement and the pseudo factors an in-order keyframe would get (a rejected or N/A one
  still makes the IMU-only keyframe, as in order). The gate is against k_a's current smoothed
  estimate and joint marginal propagated to t with the ESKF's propagator.

So the window ends up with the factors in-order processing would have built (plus the IMU-only
keyframes built while the measurement was in flight). Keyframe keys are an insertion counter,
not time-ordered; the keyframe list stays sorted by stamp. A measurement before the oldest
keyframe, before the oldest keyframe still in ISAM2's window (k_a marginalized), or older than
``time.max_measurement_delay_s`` behind the newest IMU sample is dropped and counted
(``measurements_too_old``); each insertion counts in ``rewinds`` (and the IMU samples
preintegrated again in ``reprocessed_samples``). Causal outputs already emitted stay as they
were; the smoothed trajectory and every later output reflect the late measurement (the newest
keyframe's estimate is refreshed after the insertion).

Degraded IMU data. The IMU intake is the ESKF's (:class:`ImuIntake`): a sample it calls degraded
(stuck, on a driver's interpolation line, the first after a gap) carries a white-noise scale s,
and the preintegration takes that step with s^2 times the accelerometer and gyro white-noise
covariance (the ESKF's propagation does the same), so an IMU factor over a filled drop-out is as
weak as the data in it.

Health (as in the ESKF; per keyframe). Each keyframe carries the consistency bookkeeping after
its outcomes: absolute measurements rejected in a row and the NIS windows (:class:`Health`); a
late measurement's outcome joins the newest keyframe's. A streak of ``health.suspect_after_rejections`` or a NIS window above its
chi-square bound caps the status at NOT_STABLE (the epochs a keyframe covers take its
bookkeeping); DA4AD that keeps disagreeing with a GNSS-held estimate stands down. A streak of
``reinit.max_consecutive_rejections`` is a recovery: re-anchoring inside ISAM2 would mean
editing priors of marginalized variables, so the window restarts instead from a re-anchored
state at the stamp of the measurement that completed the streak (for a late one the new window
is rebuilt from there over the buffered IMU; measurements the old window held after that stamp
are not carried over): the position (DA4AD: and yaw) from the rejected measurement,
the velocity zero when the IMU is at rest, else fitted through the recent fixes, else kept with
``health.recovery_velocity_sigma``; with GNSS (no yaw in the fix) and a fitted speed above
``init.min_speed_for_heading`` the yaw of the direction of motion (forward), its variance the
fit's across-track velocity variance over the speed squared (a wide prior the window narrows),
else the yaw kept; roll and pitch from the accelerometer at low dynamics, else kept with
``health.recovery_tilt_sigma``; the biases kept with their marginal covariance (each std at
least ``health.recovery_bias_scale`` times its initial sigma); no correlations (a new prior).
A GNSS streak that begins with a jump (multipath, :class:`Health`) re-anchors only once it
outlasts ``health.gnss_jump_hold_s``; a recovery, a new start after a reset and a fix accepted
after such a long streak begin a probation: NOT_STABLE for ``health.recovery_probation_s``
unless the other absolute sensor confirms the estimate first.
A streak after ``health.max_recoveries`` recoveries without a good stretch, a keyframe beyond
the divergence bounds (horizontal std over ``reinit.divergence_position_std``, yaw std over
``reinit.divergence_yaw_std``, anything non-finite) or an ISAM2 failure resets to NOT_INIT:
nothing of that keyframe's span is published, and the initializer starts again from the recent
fixes (after a divergence only from those after it). Every status change, streak, window, recovery and reset is logged (``log_event``) and
counted in the diagnostics.
"""

from __future__ import annotations

import bisect
import heapq
import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import SupportsFloat, SupportsIndex, SupportsInt

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

from da4ad.io.errors import InputError
from da4ad.io.records import FilterStatus, FusedState, GnssFix, ImuSample, VisualMeasurement

from .config import FusionConfig, InitConfig, load_fusion_config
from .estimator import Diagnostics, EpochCallback, log_event, status_of
from .health import Health, jump_check
from .history import ImuIntake, ImuLog, Verdict, imu_batch, samples_of
from .initializer import (Alignment, Fix, Initializer, admit_gnss, admit_visual, align,
                          fit_velocity, given_state, gnss_fix, visual_fix)
from .mounting import ImuMount
from .propagator import PropagationBlock, Propagator, PropagatorOptions
from da4ad.core.so3 import (quaternion_from_rotation, rotation_from_rpy, rpy_of, yaw_jacobian,
                            yaw_of)
from .state import BASE_DIM, IDX_BA, IDX_BG, IDX_P, IDX_TH, IDX_V, State
from .updaters import BaseUpdater, Linearization, Outcome, UpdateResult, normalized_innovation
from .updaters.gnss import GnssUpdater, with_known_covariance
from .updaters.height import HeightMap, HeightUpdater, LevelUpdater, road_model
from .updaters.nonholonomic import BodyRate, NonholonomicUpdater
from .updaters.visual import PreparedPose2, VisualUpdater, check_shapes

_ABSOLUTE = ("visual", "gnss")

# A KeyTimestampMap (key -> seconds) as the gtsam stubs type it: Mapping is invariant in its
# key, so a dict[int, float] would not match the stubs' key union.
KeyTimes = Mapping[SupportsInt | SupportsIndex, SupportsFloat | SupportsIndex]


def _ns(seconds: float) -> int:
    return int(round(seconds * 1e9))


@dataclass(frozen=True, slots=True)
class _Checks:
    """The consistency bookkeeping after a keyframe's outcomes: absolute measurements rejected
    in a row and the NIS windows, recoveries and DA4AD stand-down (:class:`Health`)."""

    rejections_in_row: int = 0
    health: Health = Health()


@dataclass(slots=True)
class _Keyframe:
    """A keyframe: key index k (X(k), V(k), B(k); an insertion counter, not time-ordered),
    stamp (int ns), the IMU reading there (6,) (gyro rad/s, accel m/s^2), its current state
    estimate, the accepted absolute updates up to it (since the window's start), the index in
    the smoother's graph of the CombinedImuFactor that ends here (None for the first keyframe)
    and the health bookkeeping after it."""

    k: int
    stamp_ns: int
    reading: np.ndarray
    state: State
    absolute_updates: int
    imu_factor: int | None = None
    checks: _Checks = _Checks()


@dataclass(slots=True)
class _Segment:
    """IMU from a keyframe state to t1: stamps (N,) of the samples in (t0, t1] plus t1, the
    readings (N+1, 6) from t0 on, mask (N,) of true IMU epochs, the ESKF propagation block
    (states at the stamps) and the gtsam preintegration over the same midpoints."""

    stamps: np.ndarray
    readings: np.ndarray
    mask: np.ndarray
    block: PropagationBlock
    pim: gtsam.PreintegratedCombinedMeasurements

    @property
    def end(self) -> State:
        """The predicted state at t1 (with its propagated covariance)."""
        return self.block.state(-1)


def _to_gtsam_tangent(H: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split a Jacobian w.r.t. [dp_world, dv, dtheta, dba, dbg] into the keyframe variables'
    tangents: Pose3 [omega, v_body] (dp_world = R v_body), velocity, bias [acc, gyro]. The
    rotation enters the caller (needs R)."""
    return H[:, IDX_TH], H[:, IDX_V], np.concatenate([H[:, IDX_BA], H[:, IDX_BG]], axis=1)


class FixedLagSmoother:
    """GTSAM IncrementalFixedLagSmoother with DA4AD, GNSS and road factors (see module doc)."""

    def __init__(self, config: FusionConfig | None = None, height_map: HeightMap | None = None,
                 callbacks: list[EpochCallback] | None = None) -> None:
        self.config = config if config is not None else load_fusion_config()
        c = self.config
        if c.propagation.estimate_gravity:
            raise InputError("smoother: propagation.estimate_gravity is not supported (use eskf)")
        for name in ("visual", "gnss"):
            if getattr(c, name).error_state.enabled:
                raise InputError(f"smoother: {name}.error_state is not supported (use eskf, or the "
                                 f"smoother preset, which models the measurement errors as white)")
        self.height_map = height_map
        self.propagator = Propagator(PropagatorOptions.from_config(c))
        self.visual = VisualUpdater(c.visual)
        self.gnss = GnssUpdater(c.gnss)
        road = road_model(c.height, height_map)
        self.height = HeightUpdater(c.height, road=road)
        self.level = LevelUpdater(c.height, road=road)
        self.nonholonomic = NonholonomicUpdater(c.nonholonomic)
        self._callbacks = list(callbacks or [])
        self._diag = Diagnostics()
        self._imu = ImuLog()
        self._intake = ImuIntake(_ns(c.time.max_imu_gap_s), _ns(c.time.max_time_jump_s), c.imu_checks)
        self._init = Initializer(c, height_map)
        self._hold_ns = _ns(c.time.processing_delay_s)
        self._history_ns = _ns(c.time.history_s)
        self._max_delay_ns = _ns(c.time.max_measurement_delay_s)
        self._max_kf_ns = _ns(c.smoother.max_keyframe_interval_s)
        self._pending: list[tuple[int, int, str, object]] = []  # (stamp, seq, kind, payload)
        self._seq = 0
        self._results: list[UpdateResult] = []
        self._keyframes: list[_Keyframe] = []  # sorted by stamp
        self._kf_stamps: list[int] = []  # their stamps (for bisect)
        self._next_k = 0  # never reset: keys (and _smoothed entries) stay unique across resets
        self._smoothed: dict[int, FusedState] = {}  # final estimates of keyframes that left
        self._emitted_ns = -(1 << 62)
        self._params = self._imu_params()
        self._smoother: gtsam.IncrementalFixedLagSmoother | None = None
        # the window's joint marginals at the current estimate, built once per ISAM2 update
        # (None: not built since the last update, or the window changed)
        self._marginals: gtsam.Marginals | None = None
        self._mount = ImuMount.from_config(c.imu)
        self._recent: list[Fix] = []  # absolute fixes of the newest health.recovery_fix_window_s
        self._failed = False  # reset after a failure: the next start begins on probation
        self._last_status: int | None = None  # of the newest emitted output (NOT_INIT: reset)
        self._waiting_since: int | None = None  # first IMU stamp without a start
        self._warned_at: int | None = None

    # ------------------------------------------------------------------ streaming API
    def add_callback(self, callback: EpochCallback) -> None:
        """Call ``callback(FusedState)`` once per fused IMU epoch (in time order)."""
        self._callbacks.append(callback)

    @property
    def diagnostics(self) -> Diagnostics:
        """A snapshot of the counters."""
        return self._diag.copy()

    def update_results(self) -> list[UpdateResult]:
        """The outcome (with NIS) of every measurement used so far, in processing order."""
        return list(self._results)

    def feed_imu(self, sample: ImuSample) -> None:
        """One IMU sample in the IMU's frame (turned into the body frame by the mounting
        imu.rotation_rpy_deg / lever_arm). Checks as in the ESKF; late samples before the
        newest keyframe are dropped (the IMU factors up to it are built); a time jump resets."""
        if not self._mount.identity:
            sample = self._mount.to_body(sample)
        self._take(sample)

    def feed_imu_batch(self, stamps_ns: np.ndarray, angular_velocity: np.ndarray,
                       linear_acceleration: np.ndarray,
                       receive_ns: np.ndarray | None = None) -> None:
        """IMU samples as arrays (see Eskf.feed_imu_batch), taken one by one (the smoother
        builds its factors per sample)."""
        t, readings = imu_batch(stamps_ns, angular_velocity, linear_acceleration)
        if t.shape[0] and not self._mount.identity:
            readings = self._mount.batch_to_body(t, readings)
        for sample in samples_of(t, readings, receive_ns):
            self._take(sample)

    def _take(self, sample: ImuSample) -> None:
        """A body-frame IMU sample through the intake checks."""
        oldest = self._kf_stamps[-1] if self._kf_stamps else None
        for action in self._intake.check(self._imu, sample, oldest, self._diag):
            verdict, t, reading = action.verdict, action.stamp_ns, action.reading
            if verdict == Verdict.DROP:
                continue
            if verdict == Verdict.JUMP:  # a new timeline: nothing of the old one carries over
                self._reset()
                self._imu = ImuLog()
                self._recent.clear()
            if verdict == Verdict.INSERT:
                self._imu.insert(t, reading, action.scale)
            else:
                self._imu.append(t, reading, action.scale)
            if self._keyframes:
                self._advance(t - self._hold_ns)
            else:
                self._not_started(t)

    def feed_visual(self, meas: VisualMeasurement) -> None:
        """One DA4AD result at its own stamp (late ones inside the window are inserted)."""
        check_shapes(meas)
        if admit_visual(meas, self.visual, self._diag, self._init, bool(self._keyframes), self._try_start):
            if meas.available:
                self._remember(visual_fix(self.visual, meas))
            self._queue(int(meas.stamp_ns), "visual", meas)

    def feed_gnss(self, fix: GnssFix) -> None:
        """One GNSS fix at its own stamp (late ones inside the window are inserted)."""
        fix = with_known_covariance(fix, self.config.gnss)
        if admit_gnss(fix, self._diag, self._init, bool(self._keyframes), self._try_start):
            self._remember(gnss_fix(fix))
            self._queue(int(fix.stamp_ns), "gnss", fix)

    def initialize(self, stamp_ns: int, position: np.ndarray, orientation: np.ndarray,
                   velocity: np.ndarray | None = None,
                   covariance: np.ndarray | None = None) -> None:
        """Start from a given pose (see Eskf.initialize)."""
        state = given_state(self.config, stamp_ns, position, orientation, velocity, covariance)
        self._reset()
        self._failed = False  # a given pose is verified by whoever gives it
        self._start(state)

    def flush(self) -> None:
        """Build every keyframe the IMU covers, then emit the epochs after the last one as
        predicted from it (the causal estimate)."""
        if not self._keyframes:
            return
        self._advance(None)
        if not self._keyframes:  # the processing ended in a reset
            return
        kf = self._keyframes[-1]
        newest = self._imu.newest
        if newest is None or newest <= max(kf.stamp_ns, self._emitted_ns):
            return
        stamps, readings, mask, scales = self._readings(kf.stamp_ns, kf.reading, newest)
        block = self.propagator.propagate(kf.state, stamps, readings[:, :3], readings[:, 3:],
                                          scales)
        stable = self._capped(kf) is None
        idx = np.flatnonzero(mask & (stamps > self._emitted_ns)).tolist()
        fused = self._fused_many([block.state(i) for i in idx], [stable] * len(idx))
        self._emit([(o, kf) for o in fused])

    def refine(self, iterations: int = 1) -> None:
        """Run ``iterations`` more ISAM2 steps over the window without new factors: each
        relinearizes the variables whose step exceeds ``smoother.relinearize_threshold`` and
        solves again (Gauss-Newton towards the window's optimum). The newest keyframe's
        estimate is refreshed; emitted outputs stay."""
        if self._smoother is None or iterations < 1:
            return
        for _ in range(iterations):
            self._update()
        self._refresh([self._keyframes[-1]])

    def latest(self) -> FusedState | None:
        """The newest estimate (flushes), None before initialization and when the processing
        the flush triggers ends in a reset (divergence or failed recovery)."""
        if not self._keyframes:
            return None
        self.flush()
        if not self._keyframes:
            return None
        newest = self._imu.newest
        t = self._keyframes[-1].stamp_ns if newest is None else max(newest,
                                                                    self._keyframes[-1].stamp_ns)
        return self.state_at(t)

    def state_at(self, stamp_ns: int) -> FusedState:
        """The estimate at ``stamp_ns``: the stored estimate of the keyframe at or before it
        (refreshed when it leaves the window or, for the newest, after a late measurement),
        propagated through the IMU log."""
        if not self._keyframes:
            raise InputError(f"state_at({stamp_ns}): the smoother is not initialized yet (or "
                             f"was reset: see diagnostics.event_log)")
        t = int(stamp_ns)
        i = bisect.bisect_right(self._kf_stamps, t) - 1
        if i < 0:
            raise InputError(f"state_at({t}): older than the history (oldest keyframe "
                             f"{self._kf_stamps[0]} ns)")
        kf = self._keyframes[i]
        newest = self._imu.newest or kf.stamp_ns
        if t > newest + _ns(self.config.time.max_extrapolation_s):
            raise InputError(f"state_at({t}): {(t - newest) * 1e-9:.3f} s past the newest IMU "
                             f"sample (limit time.max_extrapolation_s)")
        state = kf.state if t == kf.stamp_ns else self._predict(kf, t)[-1]
        return self._fused(state, self._capped(kf) is None)

    def smoothed_trajectory(self) -> list[FusedState]:
        """Every keyframe's smoothed estimate in time order: final for those that left the
        window, the current one (not frozen: a later call may differ) for those inside it."""
        out = dict(self._smoothed)
        out.update(self._window_estimates())
        return sorted(out.values(), key=lambda s: s.stamp_ns)

    # ------------------------------------------------------------------ internals
    def _imu_params(self, scale: float = 1.0) -> gtsam.PreintegrationCombinedParams:
        """gtsam's preintegration parameters; ``scale`` multiplies the white-noise densities."""
        c = self.config
        p = gtsam.PreintegrationCombinedParams.MakeSharedU(c.propagation.gravity)
        self._white_noise(p, scale)
        p.setIntegrationCovariance(np.eye(3) * c.smoother.integration_covariance)
        p.setBiasAccCovariance(np.eye(3) * c.imu.accelerometer_random_walk ** 2)
        p.setBiasOmegaCovariance(np.eye(3) * c.imu.gyroscope_random_walk ** 2)
        return p

    def _white_noise(self, params: gtsam.PreintegrationCombinedParams, scale: float) -> None:
        """Set the accelerometer and gyro white-noise covariances, densities times ``scale``."""
        imu = self.config.imu
        params.setAccelerometerCovariance(np.eye(3) * (imu.accelerometer_noise_density * scale) ** 2)
        params.setGyroscopeCovariance(np.eye(3) * (imu.gyroscope_noise_density * scale) ** 2)

    def _reset(self) -> None:
        # Keep what the old window knew before it goes (a reset is a new timeline).
        self._drop_window()
        self._pending.clear()
        self._init.clear()

    def _drop_window(self, before_ns: int | None = None) -> None:
        """Forget ISAM2 and the keyframes; their estimates (those before ``before_ns`` when
        given: a new window takes over from there) stay in the smoothed trajectory."""
        self._smoothed.update({k: e for k, e in self._window_estimates().items()
                               if before_ns is None or e.stamp_ns < before_ns})
        self._smoother = None
        self._marginals = None
        self._keyframes.clear()
        self._kf_stamps.clear()

    def _give_up(self, stamp_ns: int, diverged: bool) -> None:
        """Back to NOT_INIT (a divergence or a failed recovery at ``stamp_ns``): the window and
        the queued measurements go, and the recent fixes (the queued ones among them) start the
        initializer again, which keeps trying with every later fix. After a divergence only the
        fixes after ``stamp_ns`` count (a start from the older ones would dead-reckon into the
        same divergence); after a failed recovery all do (the fixes it kept rejecting)."""
        self._reset()
        self._failed = True
        self._status_change(stamp_ns, int(FilterStatus.NOT_INIT), "reset")
        for fix in self._recent:
            if not diverged or fix.stamp_ns > stamp_ns:
                self._init.add(fix)

    def _remember(self, fix: Fix | None) -> None:
        """Keep an absolute fix for a recovery or a new start (the newest
        health.recovery_fix_window_s of them)."""
        if fix is None:
            return
        bisect.insort(self._recent, fix, key=lambda f: f.stamp_ns)
        horizon = self._recent[-1].stamp_ns - _ns(self.config.health.recovery_fix_window_s)
        del self._recent[:bisect.bisect_left(self._recent, horizon, key=lambda f: f.stamp_ns)]

    def _queue(self, t: int, kind: str, payload: object) -> None:
        """A measurement after init: queued when newer than the newest keyframe, else
        inserted into the window (or dropped when too old, see the module doc)."""
        newest = self._imu.newest
        if newest is not None and newest - t > self._max_delay_ns:
            self._diag.measurements_too_old += 1
            return
        if t > self._kf_stamps[-1]:
            heapq.heappush(self._pending, (t, self._seq, kind, payload))
            self._seq += 1
            return
        if not self._late(t, kind, payload):
            self._diag.measurements_too_old += 1

    def _not_started(self, t: int) -> None:
        """No window at IMU stamp ``t``: keep only the IMU a start can use, try to start, and
        warn (with the initializer's reason) every health.not_started_warning_s without one."""
        ic = self.config.init
        self._imu.prune_before(t - _ns(ic.alignment_window_s + ic.max_fix_interval_s *
                                       max(ic.fixes, 2) + 1.0))
        self._try_start()
        if self._keyframes:
            return
        if self._waiting_since is None or self._warned_at is None:
            self._waiting_since = self._warned_at = t
        elif t - self._warned_at >= _ns(self.config.health.not_started_warning_s):
            self._warned_at = t
            log_event(self._diag, "not_started",
                      f"smoother not initialized after {(t - self._waiting_since) * 1e-9:.1f} s "
                      f"of IMU data: {self._init.reason}", logging.WARNING, t)

    def _try_start(self) -> None:
        state = self._init.try_start(self._imu)
        if state is None:
            return
        newest = self._imu.newest
        waited = "" if self._waiting_since is None or newest is None else \
            f" after {(newest - self._waiting_since) * 1e-9:.1f} s of IMU data without a start"
        log_event(self._diag, "initialized", f"smoother initialized at {state.stamp_ns} ns"
                  f"{waited}", logging.INFO, state.stamp_ns)
        self._waiting_since = self._warned_at = None
        self._start(state)

    def _start(self, state: State) -> None:
        """A new window from ``state``, then every keyframe the buffered IMU covers."""
        checks = _Checks()
        if self._failed:  # a new start after a failure: on probation
            kind = self._recent[-1].source if self._recent else "gnss"
            checks = _Checks(0, Health().on_trial(kind, state.stamp_ns, self.config.health))
            self._failed = False
        self._begin(state, checks)
        self._diag.initializations += 1
        self._advance(None if self._imu.newest is None else self._imu.newest - self._hold_ns)

    def _begin(self, state: State, checks: _Checks) -> None:
        """A new ISAM2 window whose first keyframe is ``state`` (priors from its covariance),
        with the health bookkeeping ``checks``; the state is an output when it is an IMU epoch."""
        sc = self.config.smoother
        params = gtsam.ISAM2Params()
        params.setFactorization(sc.factorization)
        params.relinearizeSkip = sc.relinearize_skip
        params.setRelinearizeThreshold(sc.relinearize_threshold)
        self._smoother = gtsam.IncrementalFixedLagSmoother(sc.lag_s, params)
        self._marginals = None
        k = self._new_key()
        graph = gtsam.NonlinearFactorGraph()
        pose, vel, bias = _to_gtsam(state)
        T = _pose_tangent_map(state.R)
        graph.add(gtsam.PriorFactorPose3(X(k), pose, gtsam.noiseModel.Gaussian.Covariance(
            T @ state.P[:9, :9][np.ix_(_POSE_IDX, _POSE_IDX)] @ T.T)))
        graph.add(gtsam.PriorFactorVector(V(k), vel, gtsam.noiseModel.Gaussian.Covariance(
            state.P[IDX_V, IDX_V])))
        graph.add(gtsam.PriorFactorConstantBias(B(k), bias, gtsam.noiseModel.Gaussian.Covariance(
            state.P[9:15, 9:15])))
        self._update(graph, _values(k, state), _stamps(k, state.stamp_ns))
        reading = self._imu.reading_at(state.stamp_ns)
        if reading is None:
            reading = np.concatenate([np.zeros(3), -state.R.T @ state.g])
        kf = _Keyframe(k, state.stamp_ns, reading, state, 0, checks=checks)
        self._keyframes.append(kf)
        self._kf_stamps.append(state.stamp_ns)
        if state.stamp_ns > self._emitted_ns and self._imu.contains(state.stamp_ns):
            self._emit([(self._fused(state, self._capped(kf) is None), kf)])
        self._emitted_ns = max(self._emitted_ns, state.stamp_ns)

    def _new_key(self) -> int:
        k = self._next_k
        self._next_k += 1
        return k

    def _advance(self, limit_ns: int | None) -> None:
        """Build keyframes in time order while the IMU covers them (up to ``limit_ns``)."""
        newest = self._imu.newest
        if newest is None:
            return
        limit = newest if limit_ns is None else min(limit_ns, newest)
        while self._keyframes:
            last = self._keyframes[-1]
            t_next = last.stamp_ns + self._max_kf_ns
            if self._pending and self._pending[0][0] < t_next:
                t_next = self._pending[0][0]
            if t_next > limit:
                break
            batch = []
            while self._pending and self._pending[0][0] == t_next:
                batch.append(heapq.heappop(self._pending))
            self._keyframe(t_next, [(kind, payload) for _, _, kind, payload in batch])

    def _readings(self, t0: int, r0: np.ndarray, t1: int
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Stamps (N,) of the IMU samples in (t0, t1] plus t1 itself, readings (N+1, 6) from t0
        on (interpolated at t1 when it falls between samples), the mask (N,) of IMU epochs and
        the white-noise scale (N,) of each step (that of the sample whose step holds it)."""
        times = self._imu.times
        i0 = int(np.searchsorted(times, t0, side="right"))
        i1 = int(np.searchsorted(times, t1, side="right"))
        stamps = times[i0:i1].copy()
        scales = self._imu.scales[i0:i1].copy()
        readings = [r0[None], self._imu.readings[i0:i1]]
        mask = np.ones(i1 - i0, dtype=bool)
        if i1 == i0 or int(times[i1 - 1]) != t1:
            r1 = self._imu.reading_at(t1)
            assert r1 is not None
            stamps = np.append(stamps, t1)
            scales = np.append(scales, self._imu.scales[i1] if i1 < times.shape[0] else 1.0)
            readings.append(r1[None])
            mask = np.append(mask, False)
        return stamps, np.concatenate(readings), mask, scales

    def _predict(self, kf: _Keyframe, t1: int) -> list[State]:
        """States at the IMU epochs in (kf, t1] (and t1), predicted from the keyframe."""
        stamps, readings, _, scales = self._readings(kf.stamp_ns, kf.reading, t1)
        block = self.propagator.propagate(kf.state, stamps, readings[:, :3], readings[:, 3:],
                                          scales)
        return [block.state(i) for i in range(len(stamps))]

    def _segment(self, start: State, t0: int, r0: np.ndarray, t1: int) -> _Segment:
        """Propagate ``start`` (at t0, reading r0) to t1 and preintegrate the same IMU span
        (midpoint readings) with the start's bias as the linearization point; a degraded step
        (white-noise scale s != 1) with s^2 times the accelerometer and gyro white-noise
        covariance in both."""
        stamps, readings, mask, scales = self._readings(t0, r0, t1)
        block = self.propagator.propagate(start, stamps, readings[:, :3], readings[:, 3:],
                                          scales)
        degraded = bool((scales != 1.0).any())
        # gtsam reads the params at each integration step: a degraded span gets its own copy,
        # whose white noise follows the steps' scales.
        params = self._imu_params() if degraded else self._params
        pim = gtsam.PreintegratedCombinedMeasurements(params, _to_gtsam(start)[2])
        dt = np.diff(np.concatenate([[t0], stamps])) * 1e-9
        mid = 0.5 * (readings[:-1] + readings[1:])
        current = 1.0
        for j in range(len(dt)):
            if dt[j] <= 0:
                continue
            if degraded and scales[j] != current:
                current = float(scales[j])
                self._white_noise(params, current)
            pim.integrateMeasurement(mid[j, 3:], mid[j, :3], float(dt[j]))
        return _Segment(stamps, readings, mask, block, pim)

    def _absolute_factors(self, graph: gtsam.NonlinearFactorGraph, k: int, predicted: State,
                          measurements: list[tuple[str, object]], results: list[UpdateResult],
                          checks: _Checks) -> tuple[int, list[object]]:
        """Gate DA4AD / GNSS measurements against ``predicted`` and add the accepted ones on
        keyframe k (DA4AD standing down per ``checks``: compared, not fused); returns how many
        were accepted and the rejected ones (prepared)."""
        accepted = 0
        rejected: list[object] = []
        for kind, payload in measurements:
            if kind == "visual" and not payload.available:  # type: ignore[attr-defined]
                continue  # an IMU-only keyframe
            updater: BaseUpdater = self.visual if kind == "visual" else self.gnss
            if kind == "visual":  # check and compose once, not in every relinearization
                payload = self.visual.prepare(payload)  # type: ignore[arg-type]
                if isinstance(payload, UpdateResult):
                    results.append(payload)
                    continue
                if checks.health.visual_down(predicted.stamp_ns):
                    self._compare_only(predicted, payload, results)
                    continue
            if kind == "gnss":
                payload = self._decorrelated(payload)  # type: ignore[arg-type]
            if self._add_factor(graph, k, updater, predicted, payload, results):
                accepted += 1
            elif results and results[-1].outcome == Outcome.REJECTED:
                rejected.append(payload)
        return accepted, rejected

    def _decorrelated(self, fix: GnssFix) -> GnssFix:
        """The fix with its covariance times smoother.gnss_independent_interval_s over the
        interval to the previous GNSS fix when that is shorter (the white model would otherwise
        average a persistent receiver error away at a high fix rate)."""
        interval = _ns(self.config.smoother.gnss_independent_interval_s)
        t = int(fix.stamp_ns)
        stamps = [f.stamp_ns for f in self._recent if f.source == "gnss" and f.stamp_ns < t]
        if not interval or not stamps or t - stamps[-1] >= interval:
            return fix
        scale = interval / max(t - stamps[-1], 1)
        return replace(fix, covariance=np.asarray(fix.covariance, dtype=float) * scale)

    def _compare_only(self, predicted: State, payload: object,
                      results: list[UpdateResult]) -> None:
        """A DA4AD result while DA4AD stands down: its NIS against ``predicted``, not fused."""
        lin = self.visual.linearize(predicted, payload)  # type: ignore[arg-type]
        if isinstance(lin, UpdateResult):
            results.append(lin)
            return
        _, nis, _ = self.visual.gate.check(lin, predicted.P)
        results.append(UpdateResult("visual", lin.stamp_ns, Outcome.SKIPPED, nis,
                                    lin.residual.shape[0]))
        self._diag.visual_standdown_skipped += 1

    def _pseudo_factors(self, graph: gtsam.NonlinearFactorGraph, k: int, t: int,
                        predicted: State, reading: np.ndarray,
                        results: list[UpdateResult]) -> None:
        """The road-height, level and non-holonomic factors every keyframe gets (reading (6,)
        is the IMU reading at t, for the body rate)."""
        c = self.config
        if c.height.enabled:
            self._add_factor(graph, k, self.height, predicted, t, results)
            if c.height.level_enabled:
                self._add_factor(graph, k, self.level, predicted, t, results)
        if c.nonholonomic.enabled:
            self._add_factor(graph, k, self.nonholonomic, predicted, BodyRate(t, reading[:3]),
                             results)

    def _keyframe(self, t1: int, measurements: list[tuple[str, object]]) -> None:
        """Preintegrate to t1, gate and add the factors, judge the outcomes (recover, or give
        up), update the smoother, check for divergence, emit."""
        assert self._smoother is not None
        last = self._keyframes[-1]
        k = self._new_key()
        seg = self._segment(last.state, last.stamp_ns, last.reading, t1)
        predicted = seg.end
        graph = gtsam.NonlinearFactorGraph()
        graph.add(_imu_factor(last.k, k, seg.pim))  # graph index 0: its index is tracked
        results: list[UpdateResult] = []
        accepted, rejected = self._absolute_factors(graph, k, predicted, measurements, results,
                                                    last.checks)
        self._pseudo_factors(graph, k, t1, predicted, seg.readings[-1], results)
        checks, action = self._judge(last.checks, results, t1, predicted, rejected)
        if action is not None:
            self._commit(results)
            if action == "recover":  # the span up to t1 as predicted, t1 from the new window
                self._emit_span(seg, last, None, None)
            self._act(action, checks, predicted, rejected[-1])
            return
        values = _values(k, predicted)
        self._record_leaving(t1 * 1e-9 - self.config.smoother.lag_s)
        try:
            self._update(graph, values, _stamps(k, t1))
            imu_factor = int(self._smoother.getISAM2Result().getNewFactorsIndices()[0])
            estimate = self._smoother.calculateEstimate()
            state = self._state_from(estimate, k, t1, self._joint_covariances(estimate, [k])[0])
            reason = self._divergence(state)
        except RuntimeError as err:  # gtsam's IndeterminateSystemException and kin
            reason = f"ISAM2 failed: {err}".splitlines()[0]
        self._commit(results)
        if reason is not None:
            self._diverged(t1, reason)
            return
        kf = _Keyframe(k, t1, seg.readings[-1], state, last.absolute_updates + accepted,
                       imu_factor, checks)
        self._keyframes.append(kf)
        self._kf_stamps.append(t1)
        self._prune()
        self._emit_span(seg, last, state, kf)  # the epochs before t1 as predicted, t1 updated

    def _emit_span(self, seg: _Segment, last: _Keyframe, state: State | None,
                   kf: _Keyframe | None) -> None:
        """Emit the segment's new IMU epochs: those before its end as predicted from ``last``
        (with its bookkeeping), its end (when an epoch) as ``state`` of ``kf`` (None: not)."""
        stable_last = self._capped(last) is None
        states: list[State] = []
        stable: list[bool] = []
        keyframes: list[_Keyframe] = []
        end = len(seg.stamps) - 1
        for i in np.flatnonzero(seg.mask & (seg.stamps > self._emitted_ns)).tolist():
            if i == end and kf is not None and state is not None:
                states.append(state)
                stable.append(self._capped(kf) is None)
                keyframes.append(kf)
            elif i < end:
                states.append(seg.block.state(i))
                stable.append(stable_last)
                keyframes.append(last)
        self._emit(list(zip(self._fused_many(states, stable), keyframes)))

    def _judge(self, before: _Checks, results: list[UpdateResult], t: int,
               predicted: State | None = None, rejected_payloads: list[object] | None = None
               ) -> tuple[_Checks, str | None]:
        """The bookkeeping after the outcomes ``results`` at ``t`` (each check logged and counted
        when it starts to fail) and what it asks for: None, "recover" (a streak of
        reinit.max_consecutive_rejections rejections) or "reinit" (such a streak after
        health.max_recoveries recoveries without a good stretch between them)."""
        hc, rc = self.config.health, self.config.reinit
        absolute = [r for r in results if r.kind in _ABSOLUTE]
        if not absolute:
            return before, None
        health = before.health.observe(results, hc, rc.max_consecutive_rejections)
        accepted = sum(r.outcome == Outcome.ACCEPTED for r in absolute)
        rejected = [r for r in absolute if r.outcome == Outcome.REJECTED]
        n = 0 if accepted else before.rejections_in_row + len(rejected)
        if accepted and before.rejections_in_row >= rc.max_consecutive_rejections:
            kind = next(r.kind for r in absolute if r.outcome == Outcome.ACCEPTED)
            health = health.on_trial(kind, t, hc)  # re-acquired after a long streak: unverified
            log_event(self._diag, "reacquired",
                      f"smoother: {kind} accepted at {t} ns after {before.rejections_in_row} "
                      f"rejections in a row: status NOT_STABLE for {hc.recovery_probation_s:g} "
                      f"s unless cross-checked", logging.WARNING, t)
        elif accepted:
            health = health.streak_over()
        elif rejected and predicted is not None and rejected_payloads:
            health = jump_check(health, self.gnss, predicted, rejected_payloads, rejected,
                                before.rejections_in_row == 0, t, hc)
        if n >= hc.suspect_after_rejections > before.rejections_in_row:
            log_event(self._diag, "rejection_streak",
                      f"smoother: {n} absolute measurements rejected in a row at {t} ns (newest "
                      f"NIS {rejected[-1].nis:.1f}, {rejected[-1].kind}): status capped",
                      logging.WARNING, t)
        for kind in _ABSOLUTE:
            if health.inconsistent(kind, hc) and not before.health.inconsistent(kind, hc):
                self._diag.inconsistent_windows += 1
                log_event(self._diag, "nis_window",
                          f"smoother: {kind}: the newest {hc.nis_window} NIS sum above its "
                          f"{hc.nis_probability:g} chi-square bound at {t} ns: status capped",
                          logging.INFO, t, every=20)
        if health.visual_wrong(hc) and not health.visual_down(t):
            self._diag.visual_standdowns += 1
            log_event(self._diag, "visual_standdown",
                      f"smoother: DA4AD disagrees with GNSS + IMU beyond its covariance at {t} "
                      f"ns (a wrong or changed map?): not fused for {hc.visual_standdown_s:g} s",
                      logging.WARNING, t)
            health = health.stand_down_visual(t + _ns(hc.visual_standdown_s))
        checks = _Checks(n, health)
        if not rejected or n < rc.max_consecutive_rejections:
            return checks, None
        if health.jump_held(t, hc):
            if n == rc.max_consecutive_rejections:
                log_event(self._diag, "gnss_jump_hold",
                          f"smoother: {n} GNSS fixes rejected in a row at {t} ns, a constant "
                          f"offset of {math.hypot(*health.jump_offset):.1f} m since "
                          f"{health.jump_since_ns} ns (multipath?): not re-anchored before it "
                          f"outlasts health.gnss_jump_hold_s = {hc.gnss_jump_hold_s:g} s",
                          logging.WARNING, t)
            return checks, None
        return checks, "recover" if health.recoveries_in_row < hc.max_recoveries else "reinit"

    def _act(self, action: str, checks: _Checks, state: State, payload: object) -> None:
        """What a rejection streak at ``state``'s stamp t asks for (``payload``: the newest
        rejected measurement): "recover", a new window from t (module doc; the measurements
        the old window held after t are not carried over), one more recovery in the row; or
        "reinit", back to NOT_INIT."""
        t = state.stamp_ns
        if action == "reinit":
            self._diag.full_reinitializations += 1
            log_event(self._diag, "full_reinit",
                      f"smoother: {checks.rejections_in_row} absolute measurements rejected in a "
                      f"row at {t} ns after {checks.health.recoveries_in_row} recoveries "
                      f"(health.max_recoveries): full re-initialization from the newest fixes",
                      logging.ERROR, t)
            self._give_up(t, diverged=False)
            return
        state, what = self._reanchored(state, payload)
        self._diag.recoveries += 1
        self._diag.reinitializations += 1
        log_event(self._diag, "recovery",
                  f"smoother: {checks.rejections_in_row} absolute measurements rejected in a row "
                  f"at {t} ns: window restarted from a re-anchored {what}, covariance inflated",
                  logging.WARNING, t)
        self._drop_window(before_ns=t)
        kind = "visual" if isinstance(payload, PreparedPose2) else "gnss"
        self._begin(state, _Checks(0, checks.health.recovered(kind, t, self.config.health)))

    def _reanchored(self, state: State, payload: object) -> tuple[State, str]:
        """The restart state of a recovery (module doc) from the predicted ``state`` and the
        rejected measurement ``payload`` (a GnssFix or a PreparedPose2); returns it and what
        was re-anchored (for the log). The covariance is a new prior without correlations."""
        c = self.config
        ic, sig, hc = c.init, c.init.sigmas, c.health
        s = state.copy()
        t = s.stamp_ns
        old = state.P
        J = yaw_jacobian(state.R)
        pose = np.zeros((3, 3))  # (x, y, yaw)
        pose[2, 2] = max(float(J @ old[IDX_TH, IDX_TH] @ J), 1e-8)
        z_var = old[2, 2]
        what = ["position"]
        if isinstance(payload, PreparedPose2):
            z = payload.z
            dyaw = math.remainder(float(z[2]) - float(yaw_of(s.R)), 2.0 * math.pi)
            Rz = rotation_from_rpy(0.0, 0.0, dyaw)
            s.R, s.v = Rz @ s.R, Rz @ s.v
            s.p = np.array([z[0], z[1], s.p[2]])
            pose = payload.whole_R.copy()
            what.append("yaw")
        else:
            assert isinstance(payload, GnssFix)  # a rejected absolute measurement: fix or pose
            lin = self.gnss.linearize(state, payload)
            assert isinstance(lin, Linearization)  # it was gated, so it linearizes
            pose[:2, :2] = lin.R[:2, :2]
            if self.gnss.rows == 3:
                z_var = lin.R[2, 2]
        alignment = recovery_alignment(self._imu, t, ic)
        P = np.zeros((BASE_DIM, BASE_DIM))
        v, v_cov, how = recovery_velocity(alignment, [f for f in self._recent if f.stamp_ns <= t],
                                          c)
        P[IDX_V, IDX_V] = v_cov
        if v is not None:
            s.v = v
            what.append(f"velocity ({how})")
        speed = float(np.hypot(s.v[0], s.v[1]))
        if how == "fitted to the fixes" and not isinstance(payload, PreparedPose2) and \
                speed > ic.min_speed_for_heading:
            # GNSS gives no yaw: that of the fitted motion (forward), as wide as the fit makes it
            across = np.array([-s.v[1], s.v[0]]) / speed
            dyaw = math.remainder(math.atan2(s.v[1], s.v[0]) - float(yaw_of(s.R)), 2.0 * math.pi)
            s.R = rotation_from_rpy(0.0, 0.0, dyaw) @ s.R
            pose[2, 2] = max(pose[2, 2], float(across @ v_cov[:2, :2] @ across) / speed ** 2)
            what.append("yaw (direction of motion)")
        tilt = hc.recovery_tilt_sigma
        if alignment is not None and alignment.static:  # moving, the mean tilts by a / g
            _, _, yaw = rpy_of(s.R)
            s.R = rotation_from_rpy(alignment.roll, alignment.pitch, float(yaw))
            tilt = sig.roll_pitch_static if alignment.static else sig.roll_pitch_moving
            what.append("tilt (accelerometer)")
        if not isinstance(payload, PreparedPose2):  # the antenna onto the fix (final attitude)
            m = self.gnss.rows
            s.p = s.p.copy()
            s.p[:m] = np.asarray(payload.position, dtype=float)[:m] - (s.R @ self.gnss.lever_arm)[:m]
        T = np.zeros((BASE_DIM, 3))  # (x, y, yaw) -> the error state
        T[0, 0] = T[1, 1] = 1.0
        T[IDX_TH, 2] = s.R.T @ np.array([0.0, 0.0, 1.0])
        P += T @ pose @ T.T
        P[2, 2] = z_var
        P[IDX_TH, IDX_TH] += s.R.T @ np.diag([tilt ** 2, tilt ** 2, 0.0]) @ s.R
        bias = old[9:15, 9:15].copy()
        floor = (hc.recovery_bias_scale * np.repeat([sig.accel_bias, sig.gyro_bias], 3)) ** 2
        bias += np.diag(np.maximum(floor - np.diag(bias), 0.0))
        P[9:15, 9:15] = bias
        s.P = 0.5 * (P + P.T)
        return s, ", ".join(what)

    def _divergence(self, state: State) -> str | None:
        """Why ``state`` counts as diverged (non-finite, or its horizontal or yaw std beyond
        reinit.divergence_*), None when it does not (the ESKF's bounds)."""
        P = state.P
        if not all(np.isfinite(x).all() for x in (state.p, state.v, state.R, P)):
            return "non-finite state"
        rc = self.config.reinit
        J = yaw_jacobian(state.R)
        pos_std = math.sqrt(max(float(np.linalg.eigvalsh(P[:2, :2])[-1]), 0.0))
        yaw_std = math.sqrt(max(float(J @ P[IDX_TH, IDX_TH] @ J), 0.0))
        if pos_std < rc.divergence_position_std and yaw_std < rc.divergence_yaw_std:
            return None
        return (f"horizontal std {pos_std:.1f} m, yaw std {yaw_std:.2f} rad; limits "
                f"reinit.divergence_position_std {rc.divergence_position_std:g} m, "
                f"divergence_yaw_std {rc.divergence_yaw_std:g} rad")

    def _late(self, t: int, kind: str, payload: object) -> bool:
        """Insert a measurement at t <= the newest keyframe into the window (module doc);
        False when it is too old for that (nothing changed)."""
        assert self._smoother is not None
        i = bisect.bisect_left(self._kf_stamps, t)
        if i == len(self._kf_stamps) or (self._kf_stamps[i] != t and i == 0):
            return False
        window = self._smoother.timestamps()
        estimate = self._smoother.calculateEstimate()
        results: list[UpdateResult] = []
        if self._kf_stamps[i] == t:  # onto an existing keyframe
            kf = self._keyframes[i]
            if X(kf.k) not in window:
                return False
            current = self._state_from(estimate, kf.k, t,
                                       self._joint_covariances(estimate, [kf.k])[0])
            graph = gtsam.NonlinearFactorGraph()
            accepted, rejected = self._absolute_factors(graph, kf.k, current, [(kind, payload)],
                                                        results, kf.checks)
            self._commit(results)
            if self._late_verdict(results, current, rejected):
                return True
            if not graph.size():
                return True  # N/A, invalid or rejected: nothing joins the graph
            if not self._update_or_give_up(t, graph, gtsam.Values(), {}):
                return True
            first, touched = i, [kf]
        else:  # split the IMU factor k_a -> k_b at t
            a, b = self._keyframes[i - 1], self._keyframes[i]
            if X(a.k) not in window or b.imu_factor is None:
                return False
            self._check_imu_factor(b.imu_factor, a.k, b.k)
            start = self._state_from(estimate, a.k, a.stamp_ns,
                                     self._joint_covariances(estimate, [a.k])[0])
            k = self._new_key()
            seg_a = self._segment(start, a.stamp_ns, a.reading, t)
            predicted = seg_a.end
            reading_t = seg_a.readings[-1]
            seg_b = self._segment(predicted, t, reading_t, b.stamp_ns)
            graph = gtsam.NonlinearFactorGraph()
            graph.add(_imu_factor(a.k, k, seg_a.pim))  # graph index 0
            graph.add(_imu_factor(k, b.k, seg_b.pim))  # graph index 1
            accepted, rejected = self._absolute_factors(graph, k, predicted, [(kind, payload)],
                                                        results, a.checks)
            self._pseudo_factors(graph, k, t, predicted, reading_t, results)
            self._commit(results)
            if self._late_verdict(results, predicted, rejected):
                return True
            if not self._update_or_give_up(t, graph, _values(k, predicted), _stamps(k, t),
                                           [b.imu_factor]):
                return True
            new_indices = self._smoother.getISAM2Result().getNewFactorsIndices()
            kf = _Keyframe(k, t, reading_t, predicted, a.absolute_updates, int(new_indices[0]),
                           a.checks)
            b.imu_factor = int(new_indices[1])
            self._keyframes.insert(i, kf)
            self._kf_stamps.insert(i, t)
            self._diag.reprocessed_samples += int(seg_a.mask.sum() + seg_b.mask.sum())
            first, touched = i, [a, kf]
        for later in self._keyframes[first:]:
            later.absolute_updates += accepted
        self._diag.rewinds += 1
        self._refresh(touched + [self._keyframes[-1]])
        return True

    def _late_verdict(self, results: list[UpdateResult], state: State,
                      rejected: list[object]) -> bool:
        """A late measurement's outcomes (at ``state``, its stamp) join the newest keyframe's
        bookkeeping; True when they end a rejection streak in a recovery (the new window is
        rebuilt over the buffered IMU) or a reset: the measurement needs nothing more."""
        newest = self._keyframes[-1]
        newest.checks, action = self._judge(newest.checks, results, state.stamp_ns, state,
                                            rejected)
        if action is None:
            return False
        self._act(action, newest.checks, state, rejected[-1])
        if self._keyframes and self._imu.newest is not None:
            self._advance(self._imu.newest - self._hold_ns)
        return True

    def _update_or_give_up(self, t: int, graph: gtsam.NonlinearFactorGraph,
                           values: gtsam.Values, stamps: KeyTimes,
                           remove: list[int] | None = None) -> bool:
        """One ISAM2 update for a late measurement at ``t``; False (and reset) when ISAM2 fails."""
        assert self._smoother is not None
        try:
            self._update(graph, values, stamps, remove)
            return True
        except RuntimeError as err:
            self._diverged(t, f"ISAM2 failed: {err}".splitlines()[0])
            return False

    def _diverged(self, t: int, reason: str) -> None:
        """Count and log a divergence at ``t``, then back to NOT_INIT."""
        self._diag.divergence_resets += 1
        log_event(self._diag, "divergence_reset",
                  f"smoother diverged at {t} ns ({reason}): back to NOT_INIT, restarting from "
                  f"the newest fixes", logging.ERROR, t)
        self._give_up(t, diverged=True)

    def _check_imu_factor(self, index: int, ka: int, kb: int) -> None:
        """The graph slot we are about to remove must hold the IMU factor k_a -> k_b."""
        assert self._smoother is not None
        factor = self._smoother.getFactors().at(index)
        want = [X(ka), V(ka), X(kb), V(kb), B(ka), B(kb)]
        if factor is None or list(factor.keys()) != want:
            raise RuntimeError(f"smoother: graph slot {index} does not hold the IMU factor "
                               f"{ka} -> {kb} (gtsam factor indexing changed?)")

    def _refresh(self, keyframes: list[_Keyframe]) -> None:
        """Re-read the current estimate and joint marginal of these keyframes (those in the
        window), so later outputs and ``state_at`` start from it."""
        assert self._smoother is not None
        estimate = self._smoother.calculateEstimate()
        unique = {id(kf): kf for kf in keyframes if estimate.exists(X(kf.k))}
        live = list(unique.values())
        if not live:
            return
        for kf, P in zip(live, self._joint_covariances(estimate, [kf.k for kf in live])):
            kf.state = self._state_from(estimate, kf.k, kf.stamp_ns, P)

    def _commit(self, results: list[UpdateResult]) -> None:
        for r in results:
            self._diag.count(r)
        self._results.extend(results)

    def _add_factor(self, graph: gtsam.NonlinearFactorGraph, k: int, updater: BaseUpdater,
                    predicted: State, measurement: object, results: list[UpdateResult]) -> bool:
        """Gate against ``predicted`` (mean and covariance), then add the updater's model as a
        CustomFactor on keyframe k; True for an accepted absolute (DA4AD / GNSS) factor."""
        lin = updater.linearize(predicted, measurement)
        if isinstance(lin, UpdateResult):
            results.append(lin)
            return False
        ok, nis, S = updater.gate.check(lin, predicted.P)
        dof = lin.residual.shape[0]
        results.append(UpdateResult(updater.kind, lin.stamp_ns,
                                    Outcome.ACCEPTED if ok else Outcome.REJECTED, nis, dof,
                                    normalized_innovation(lin.residual, S)))
        if not ok:
            return False
        graph.add(gtsam.CustomFactor(gtsam.noiseModel.Gaussian.Covariance(lin.R),
                                     [X(k), V(k), B(k)],
                                     _error_function(updater, measurement, predicted)))
        return updater.kind in ("visual", "gnss")

    def _update(self, graph: gtsam.NonlinearFactorGraph | None = None,
                values: gtsam.Values | None = None, stamps: KeyTimes | None = None,
                remove: list[int] | None = None) -> None:
        """One ISAM2 update of the window (without arguments: one more step without new
        factors); the cached marginals go with it."""
        assert self._smoother is not None
        self._marginals = None
        if graph is None or values is None or stamps is None:
            self._smoother.update()
        elif remove is None:
            self._smoother.update(graph, values, stamps)
        else:
            self._smoother.update(graph, values, stamps, remove)

    def _joint_covariances(self, estimate: gtsam.Values, ks: list[int]) -> list[np.ndarray]:
        """Joint marginals of (X, V, B) of keyframes ``ks`` as our 15x15 error covariances
        (one batch marginalization of the window, at ``estimate``: the current one, for all of
        them, kept until the next ISAM2 update)."""
        assert self._smoother is not None
        try:
            marg = self._marginals
            if marg is None:
                marg = self._marginals = gtsam.Marginals(self._smoother.getFactors(), estimate)
            Js = [marg.jointMarginalCovariance(gtsam.KeyVector([X(k), V(k), B(k)])).fullMatrix()
                  for k in ks]
        except RuntimeError:
            Js = []
            for k in ks:
                J = np.zeros((15, 15))
                J[:6, :6] = self._smoother.marginalCovariance(X(k))
                J[6:9, 6:9] = self._smoother.marginalCovariance(V(k))
                J[9:, 9:] = self._smoother.marginalCovariance(B(k))
                Js.append(J)
        out = []
        for k, J in zip(ks, Js):
            R = estimate.atPose3(X(k)).rotation().matrix()
            # gtsam order [omega, v_body, vel, ba, bg] -> ours [dp_world, dv, dtheta, dba, dbg].
            T = np.zeros((15, 15))
            T[IDX_P, 3:6] = R
            T[IDX_TH, 0:3] = np.eye(3)
            T[IDX_V, 6:9] = np.eye(3)
            T[9:15, 9:15] = np.eye(6)
            P = T @ J @ T.T
            out.append(0.5 * (P + P.T))
        return out

    def _state_from(self, estimate: gtsam.Values, k: int, t: int, P: np.ndarray) -> State:
        pose = estimate.atPose3(X(k))
        bias = estimate.atConstantBias(B(k))
        return State(t, np.array(pose.translation()), np.array(estimate.atVector(V(k))),
                     pose.rotation().matrix(), np.array(bias.accelerometer()),
                     np.array(bias.gyroscope()),
                     np.array([0.0, 0.0, -self.config.propagation.gravity]), P)

    def _record_leaving(self, horizon_s: float) -> None:
        """Store the final smoothed estimate of the keyframes about to leave the window."""
        if self._smoother is None:
            return
        leaving = [kf for kf in self._keyframes if kf.stamp_ns * 1e-9 < horizon_s and
                   kf.k not in self._smoothed]
        if not leaving:
            return
        estimate = self._smoother.calculateEstimate()
        leaving = [kf for kf in leaving if estimate.exists(X(kf.k))]
        if not leaving:
            return
        for kf, P in zip(leaving, self._joint_covariances(estimate, [kf.k for kf in leaving])):
            kf.state = self._state_from(estimate, kf.k, kf.stamp_ns, P)
            self._smoothed[kf.k] = self._fused(kf.state, self._capped(kf) is None)

    def _window_estimates(self) -> dict[int, FusedState]:
        """Current estimates of the keyframes still in the window (covariance: the one stored
        with the keyframe), by key."""
        if self._smoother is None:
            return {}
        estimate = self._smoother.calculateEstimate()
        out = {}
        for kf in self._keyframes:
            if kf.k in self._smoothed or not estimate.exists(X(kf.k)):
                continue
            state = self._state_from(estimate, kf.k, kf.stamp_ns, kf.state.P)
            out[kf.k] = self._fused(state, self._capped(kf) is None)
        return out

    def _prune(self) -> None:
        horizon = self._kf_stamps[-1] - max(self._history_ns,
                                            _ns(self.config.smoother.lag_s))
        n = 0
        while n < len(self._keyframes) - 1 and self._kf_stamps[n + 1] < horizon:
            n += 1
        if n:
            del self._keyframes[:n]
            del self._kf_stamps[:n]
        self._imu.prune_before(self._kf_stamps[0])

    def _capped(self, kf: _Keyframe) -> str | None:
        """Why the status is capped at NOT_STABLE over keyframe kf's span (too few absolute
        updates since the window's start, a rejection streak, a NIS window above its bound),
        None when nothing caps it."""
        hc = self.config.health
        checks = kf.checks
        if checks.rejections_in_row >= hc.suspect_after_rejections:
            return f"{checks.rejections_in_row} absolute measurements rejected in a row"
        if checks.health.on_probation(kf.stamp_ns, hc):
            return (f"probation: re-anchored onto {checks.health.probation_kind} fixes not yet "
                    f"cross-checked")
        for kind in _ABSOLUTE:
            if checks.health.inconsistent(kind, hc) and not (
                    kind == "visual" and checks.health.visual_down(kf.stamp_ns)):
                return f"the {kind} NIS window above its bound"
        if kf.absolute_updates < self.config.status.stable_after_updates:
            return f"{kf.absolute_updates} absolute updates since the start"
        return None

    def _fused(self, state: State, stable: bool) -> FusedState:
        status = status_of(self.config.status, state.P[None], state.R[None], stable)
        return state.to_fused(FilterStatus(int(status[0])))

    def _fused_many(self, states: list[State], stable: list[bool]) -> list[FusedState]:
        """``_fused`` of each state, the status and the quaternions in one batch."""
        if not states:
            return []
        R = np.stack([st.R for st in states])
        status = status_of(self.config.status, np.stack([st.P for st in states]), R,
                           np.array(stable))
        return [FusedState(st.stamp_ns, st.p.copy(), st.v.copy(), q, st.ba.copy(), st.bg.copy(),
                           st.P[:BASE_DIM, :BASE_DIM].copy(), FilterStatus(code))
                for st, q, code in zip(states, quaternion_from_rotation(R), status.tolist())]

    def _status_change(self, stamp_ns: int, status: int, reason: str) -> None:
        """Log and count a change of the published status."""
        if status == self._last_status:
            return
        old = "none" if self._last_status is None else FilterStatus(self._last_status).name
        self._last_status = status
        self._diag.status_changes += 1
        log_event(self._diag, "status", f"smoother: status {old} -> {FilterStatus(status).name} "
                  f"at {stamp_ns} ns ({reason})", logging.INFO, stamp_ns)

    def _emit(self, outs: list[tuple[FusedState, _Keyframe]]) -> None:
        """Publish outputs (each with the keyframe whose bookkeeping gave its status)."""
        if not outs:
            return
        self._emitted_ns = outs[-1][0].stamp_ns
        self._diag.epochs += len(outs)
        self._diag.imu_used += len(outs)
        for o, kf in outs:
            if int(o.status) != self._last_status:
                capped = self._capped(kf)
                self._status_change(o.stamp_ns, int(o.status), capped if capped is not None else
                                    "covariance within status.valid_*" if
                                    o.status == FilterStatus.VALID else "covariance against status.*")
            for cb in self._callbacks:
                cb(o)


def recovery_alignment(imu: ImuLog, t: int, config: InitConfig) -> Alignment | None:
    """The IMU's verdict (at rest or not, roll and pitch) over init.alignment_window_s up to
    ``t`` for a recovery, from its good samples (degraded ones say nothing of the attitude);
    None with fewer than two."""
    times = imu.times
    window = (times >= t - _ns(config.alignment_window_s)) & (times <= t) & (imu.scales == 1.0)
    if int(window.sum()) < 2:
        return None
    rd = imu.readings[window]
    return align(rd[:, :3], rd[:, 3:], config.model_copy(update={"alignment": "auto"}))


def recovery_velocity(alignment: Alignment | None, fixes: list[Fix], config: FusionConfig
                      ) -> tuple[np.ndarray | None, np.ndarray, str]:
    """The velocity (3,) m/s world of a recovery and its covariance (3, 3): zero when the IMU
    is at rest; else fitted through the newest fixes (oldest first, at least 0.5 s spanned;
    vertical zero); else None (keep the estimate's) with health.recovery_velocity_sigma.
    The third value says which (for the log)."""
    ic, sig = config.init, config.init.sigmas
    if alignment is not None and alignment.static:
        return np.zeros(3), sig.velocity_static ** 2 * np.eye(3), "at rest"
    if len(fixes) >= 2 and fixes[-1].stamp_ns - fixes[0].stamp_ns >= _ns(0.5):
        fit = fit_velocity(fixes[-5:], np.zeros(2), ic.max_init_acceleration,
                           2.0 * sig.position_xy)
        cov = sig.velocity_moving ** 2 * np.eye(3)
        cov[:2, :2] = fit.covariance
        return np.array([fit.velocity[0], fit.velocity[1], 0.0]), cov, "fitted to the fixes"
    return None, config.health.recovery_velocity_sigma ** 2 * np.eye(3), "kept"


_POSE_IDX = np.r_[IDX_TH, IDX_P]  # our (dtheta, dp) rows in gtsam's Pose3 order


def _pose_tangent_map(R: np.ndarray) -> np.ndarray:
    """(omega, v_body) = T (dtheta, dp_world): v_body = R^T dp."""
    T = np.zeros((6, 6))
    T[:3, :3] = np.eye(3)
    T[3:, 3:] = R.T
    return T


def _to_gtsam(state: State) -> tuple[gtsam.Pose3, np.ndarray, gtsam.imuBias.ConstantBias]:
    return (gtsam.Pose3(gtsam.Rot3(state.R), state.p.copy()), state.v.copy(),
            gtsam.imuBias.ConstantBias(state.ba.copy(), state.bg.copy()))


def _values(k: int, state: State) -> gtsam.Values:
    """Initial values of keyframe k's X, V, B from a state."""
    values = gtsam.Values()
    pose, vel, bias = _to_gtsam(state)
    values.insert(X(k), pose)
    values.insert(V(k), vel)
    values.insert(B(k), bias)
    return values


def _stamps(k: int, stamp_ns: int) -> KeyTimes:
    """The KeyTimestampMap entries (seconds) of keyframe k's variables."""
    ts = stamp_ns * 1e-9
    return {X(k): ts, V(k): ts, B(k): ts}


def _imu_factor(ka: int, kb: int, pim: gtsam.PreintegratedCombinedMeasurements
                ) -> gtsam.CombinedImuFactor:
    return gtsam.CombinedImuFactor(X(ka), V(ka), X(kb), V(kb), B(ka), B(kb), pim)


def _error_function(updater: BaseUpdater, measurement: object, template: State):
    """A CustomFactor error over (X, V, B): e = h(x) - z = -residual of the updater's model;
    Jacobians from the updater's H mapped to gtsam's tangents (dp_world = R v_body)."""

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list[np.ndarray] | None
              ) -> np.ndarray:
        keys = this.keys()
        pose = values.atPose3(keys[0])
        bias = values.atConstantBias(keys[2])
        R = pose.rotation().matrix()
        state = State(template.stamp_ns, np.array(pose.translation()),
                      np.array(values.atVector(keys[1])), R, np.array(bias.accelerometer()),
                      np.array(bias.gyroscope()), template.g, template.P)
        lin = updater.linearize(state, measurement)
        assert isinstance(lin, Linearization)
        if H is not None:
            Hth, Hv, Hb = _to_gtsam_tangent(lin.H)
            H[0] = np.concatenate([Hth, lin.H[:, IDX_P] @ R], axis=1)
            H[1] = Hv
            H[2] = Hb
        return -lin.residual

    return error
