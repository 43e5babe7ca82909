"""The error-state Kalman filter with its streaming API: IMU propagation, DA4AD / GNSS updates,
road-plane and non-holonomic pseudo-updates, history with rewind and replay, gating, status,
reinitialization.

Processing model. Inputs are buffered: IMU samples go into the IMU log, absolute measurements
into the measurement log. Processing runs lazily (when ``propagation.batch_size`` IMU samples
are pending, or when a state is asked for) and walks forward from the newest record in
*segments*: a segment ends at the next measurement stamp (an interpolated node when it falls
between IMU samples), at the IMU epoch where the next pseudo-update is due, or at the newest
sample. Each segment is propagated in one batch (:class:`Propagator`), then every measurement
at its end is linearized, gated (chi-square per type) and the accepted ones applied as one
Joseph-form update. A measurement older than the newest record rewinds: the records from its
stamp on are dropped and the segments re-run, so a lagged measurement gives the same result as
in-order processing. Fused outputs go to the callbacks once per IMU epoch, in time order, when
an epoch is first processed (the causal estimate); ``state_at`` answers with the current best.
"""

from __future__ import annotations

import bisect
import logging
import math
import numpy as np

from da4ad.io.errors import InputError
from da4ad.io.records import FilterStatus, FusedState, GnssFix, ImuSample, VisualMeasurement

from .config import FusionConfig, load_fusion_config
from .estimator import Diagnostics, EpochCallback, log_event, status_of
from .health import Health, jump_check
from .history import (Aux, ImuIntake, ImuLog, Intake, MeasurementLog, Record, ResultArchive,
                      Verdict, imu_batch, interpolate, samples_of)
from .initializer import (Fix, Initializer, admit_gnss, admit_visual, align, fit_velocity,
                          given_state, gnss_fix, visual_fix)
from .mounting import ImuMount
from .propagator import Propagator, PropagatorOptions
from da4ad.core.so3 import quaternion_from_rotation, rotation_from_rpy, rpy_of, yaw_and_jacobian, yaw_of
from .state import (BASE_DIM, IDX_BA, IDX_BG, IDX_TH, IDX_V, NOM_BA, NOM_BG, NOM_P, NOM_R, NOM_V,
                    State)
from .updaters import BaseUpdater, Linearization, Outcome, UpdateResult, gate_and_update
from .updaters.gnss import GnssUpdater, with_known_covariance
from .updaters.height import HeightMap, HeightUpdater, LevelUpdater, road_model
from .updaters.nonholonomic import BodyRate, NonholonomicUpdater
from .updaters.visual import PreparedPose2, VisualUpdater, check_shapes

_MAX_SEGMENT = 256  # IMU samples per propagation batch at most (bounds memory per record)
_ABSOLUTE = ("visual", "gnss")
_STATUS = tuple(FilterStatus(i) for i in range(4))
_GNSS_CHECK_NS = 2_000_000_000  # GNSS fixes this recent make the status wait for their checks
log = logging.getLogger("da4ad.fusion")


def _restart_error_states(s: State, P: np.ndarray) -> None:
    """Set ``s.P`` from P (symmetrized) with the correlated measurement errors, if estimated,
    back at zero with their stationary unit covariance and no correlations."""
    if s.ce is not None:
        ce = s.idx_ce
        s.ce = np.zeros(len(s.ce))
        P[ce, :] = 0.0
        P[:, ce] = 0.0
        P[ce, ce] = np.eye(len(s.ce))
    s.P = 0.5 * (P + P.T)


def _ns(seconds: float) -> int:
    return int(round(seconds * 1e9))


class Eskf:
    """Error-state Kalman filter (Sola 2017) fusing IMU with DA4AD, GNSS and road constraints.

    config: the fusion config (default: the packaged default.yaml); height_map: the road
    surface for the height / level pseudo-measurements (default: the plane
    ``height.plane_height``); callbacks receive one FusedState per IMU epoch.
    """

    def __init__(self, config: FusionConfig | None = None, height_map: HeightMap | None = None,
                 callbacks: list[EpochCallback] | None = None) -> None:
        self.config = config if config is not None else load_fusion_config()
        c = self.config
        self.height_map = height_map
        self.propagator = Propagator(PropagatorOptions.from_config(c))
        self.dim = self.propagator.options.dim
        offsets, k = {}, 0  # where each measurement's correlated errors sit in ce
        for kind, n, _ in c.correlated_errors():
            offsets[kind], k = k, k + n
        self.visual = VisualUpdater(c.visual, offsets.get("visual", 0))
        self.gnss = GnssUpdater(c.gnss, offsets.get("gnss", 0))
        road = road_model(c.height, height_map)
        self.height = HeightUpdater(c.height, road=road)
        self.level = LevelUpdater(c.height, road=road)
        self.nonholonomic = NonholonomicUpdater(c.nonholonomic)
        self._history_ns = _ns(c.time.history_s)
        self._max_delay_ns = _ns(c.time.max_measurement_delay_s)
        self._max_gap_ns = _ns(c.time.max_imu_gap_s)
        self._max_jump_ns = _ns(c.time.max_time_jump_s)
        self._max_extrapolation_ns = _ns(c.time.max_extrapolation_s)
        self._hold_ns = _ns(c.time.processing_delay_s)
        intervals = [c.height.interval_s] if c.height.enabled else []
        intervals += [c.nonholonomic.interval_s] if c.nonholonomic.enabled else []
        self._pseudo_ns = _ns(min(intervals)) if intervals else None
        self._callbacks: list[EpochCallback] = list(callbacks or [])
        self._diag = Diagnostics()
        self._imu = ImuLog()
        self._log = MeasurementLog()
        self._records: list[Record] = []
        self._t1s: list[int] = []  # end stamps of the records (for bisect)
        self._archived = ResultArchive()  # the results of the records let go
        self._emitted_ns = -(1 << 62)
        self._pending_imu = 0
        self._intake = ImuIntake(self._max_gap_ns, self._max_jump_ns, c.imu_checks)
        self._mount = ImuMount.from_config(c.imu)
        self._out_pending: list[tuple[Record, np.ndarray]] = []
        self._init = Initializer(c, height_map)
        self._recent: list[Fix] = []  # absolute fixes of the last health.recovery_fix_window_s
        self._recent_gnss: list[int] | None = None  # the stamps of its GNSS fixes (None: stale)
        self._recent_ns = _ns(c.health.recovery_fix_window_s)
        self._last_status: int | None = None
        self._waiting_since: int | None = None  # first IMU stamp without a start
        self._warned_at: int | None = None
        self._restart = False  # a failed recovery asked for a new start
        self._failed_ns: int | None = None  # stamp of the newest reset after a failure (a new
        # start from the recent fixes begins on probation)
        self._seen: dict[str, int] = {}  # newest stamp of each event kind (rewinds re-run them)

    # ------------------------------------------------------------------ streaming API
    def add_callback(self, callback: EpochCallback) -> None:
        """Call ``callback(FusedState)`` once per fused IMU epoch (in time order)."""
        self._callbacks.append(callback)

    @property
    def initialized(self) -> bool:
        return bool(self._records)

    @property
    def diagnostics(self) -> Diagnostics:
        """A snapshot of the counters."""
        return self._diag.copy()

    def update_results(self) -> list[UpdateResult]:
        """Final outcome (with NIS) of every measurement and pseudo-measurement used so far."""
        live = [r for rec in self._records for r in rec.results]
        return self._archived.results() + live

    def feed_imu(self, sample: ImuSample) -> None:
        """One IMU sample. Non-finite samples are rejected, duplicates dropped, late samples
        inserted (rewinding when already processed past), gaps counted, jumps reset."""
        if not self._mount.identity:
            sample = self._mount.to_body(sample)
        for action in self._intake.check(self._imu, sample,
                                         self._t1s[0] if self._records else None, self._diag):
            self._take(action)

    def _take(self, action: Intake) -> None:
        """Apply one verdict of the IMU intake."""
        verdict, t, reading, scale = action.verdict, action.stamp_ns, action.reading, action.scale
        if verdict == Verdict.DROP:
            return
        if verdict == Verdict.INSERT:
            self._imu.insert(t, reading, scale)
            if self._records and t <= self._t1s[-1]:
                self._rewind(t)
            else:
                self._pending_imu += 1
            return
        if verdict == Verdict.JUMP:
            self._time_jump()
        self._imu.append(t, reading, scale)
        self._pending_imu += 1
        if not self._records:
            ic = self.config.init
            self._imu.prune_before(t - _ns(ic.alignment_window_s + ic.max_fix_interval_s *
                                           max(ic.fixes, 2) + 1.0))
            self._try_initialize()
            if not self._records:
                self._waiting(t)
        elif self._pending_imu >= self.config.propagation.batch_size:
            self._run(t - self._hold_ns, partial=False)

    def feed_imu_batch(self, stamps_ns: np.ndarray, angular_velocity: np.ndarray,
                       linear_acceleration: np.ndarray,
                       receive_ns: np.ndarray | None = None) -> None:
        """IMU samples as arrays: stamps (N,) int ns, angular_velocity (N, 3) rad/s,
        linear_acceleration (N, 3) m/s^2 (body). The same result as N feed_imu calls; a batch
        of plain appends after initialization (finite, increasing, newer, no jump) is taken
        in one step instead of sample by sample."""
        t, raw = imu_batch(stamps_ns, angular_velocity, linear_acceleration)
        if t.shape[0] == 0:
            return
        shifted = t + self._intake.offset_ns  # after a clock step back: re-timed
        mount_state = self._mount.state
        readings = raw if self._mount.identity else self._mount.batch_to_body(t, raw)
        if not self._records or not self._intake.check_batch(self._imu, shifted, readings,
                                                             self._diag, receive_ns):
            self._mount.state = mount_state  # the samples go through it one by one instead
            for sample in samples_of(t, raw, receive_ns):
                self.feed_imu(sample)
            return
        self._imu.extend(shifted, readings)
        self._pending_imu += t.shape[0]
        if self._pending_imu >= self.config.propagation.batch_size:
            self._run(int(t[-1]) - self._hold_ns, partial=False)

    def feed_visual(self, meas: VisualMeasurement) -> None:
        """One DA4AD result. N/A: counted, predict only. Late results rewind."""
        check_shapes(meas)
        if not admit_visual(meas, self.visual, self._diag, self._init, bool(self._records),
                            self._try_initialize) or not meas.available:
            return
        if not self.config.visual.enabled:
            self._diag.skipped["visual"] += 1
            return
        prepared = self.visual.prepare(meas)
        if isinstance(prepared, UpdateResult):  # non-finite or impossible covariance
            self._diag.count(prepared)
            self._archived.append(prepared)
            return
        self._remember(visual_fix(self.visual, meas))
        self._add_measurement(int(meas.stamp_ns), "visual", prepared)

    def feed_gnss(self, fix: GnssFix) -> None:
        """One GNSS fix (ENU position and covariance); status < 0 (no fix) is counted."""
        fix = with_known_covariance(fix, self.config.gnss)
        if not admit_gnss(fix, self._diag, self._init, bool(self._records), self._try_initialize):
            return
        if not self.config.gnss.enabled:
            self._diag.skipped["gnss"] += 1
            return
        self._remember(gnss_fix(fix))
        self._add_measurement(int(fix.stamp_ns), "gnss", fix)

    def initialize(self, stamp_ns: int, position: np.ndarray, orientation: np.ndarray,
                   velocity: np.ndarray | None = None,
                   covariance: np.ndarray | None = None) -> None:
        """Start (or restart) from a given pose: position (3,) m world, orientation (4,)
        quaternion (x, y, z, w) of T_world_body, velocity (3,) m/s world (default 0),
        covariance (15, 15), (18, 18) with gravity, or over the full error state (the missing
        blocks at their priors; default from init.sigmas)."""
        state = given_state(self.config, stamp_ns, position, orientation, velocity, covariance)
        self._reset_records()
        self._failed_ns = None  # a given pose is verified by whoever gives it
        self._start(state)

    def flush(self) -> None:
        """Process every buffered IMU sample and every measurement they cover."""
        if self._records:
            self._run()

    def latest(self) -> FusedState | None:
        """The newest estimate (after processing everything buffered), None before init."""
        if not self._records:
            return None
        self._run()
        if not self._records:  # the processing ended in a reset (divergence or failed recovery)
            return None
        rec = self._records[-1]
        return self._fused(rec.end, rec.end_aux)

    def state_at(self, stamp_ns: int) -> FusedState:
        """The estimate at ``stamp_ns``: inside the history (between IMU epochs by a partial
        step), or up to time.max_extrapolation_s past the newest sample (holding the last
        reading). Raises InputError outside that span or before initialization."""
        if not self._records:
            raise InputError(f"state_at({stamp_ns}): the filter is not initialized yet")
        self._run()
        if not self._records:
            raise InputError(f"state_at({stamp_ns}): the filter was reset while processing "
                             f"(see diagnostics.event_log) and is not initialized yet")
        t = int(stamp_ns)
        last = self._records[-1]
        if t >= last.t1:
            if t - last.t1 > self._max_extrapolation_ns:
                raise InputError(f"state_at({t}): {(t - last.t1) * 1e-9:.3f} s past the newest "
                                 f"state (limit time.max_extrapolation_s = "
                                 f"{self.config.time.max_extrapolation_s} s)")
            if t == last.t1:
                return self._fused(last.end, last.end_aux)
            reading = last.readings[-1]
            return self._fused(self._step(last.end, reading, reading, t), last.end_aux)
        if t < self._t1s[0]:
            raise InputError(f"state_at({t}): older than the history (oldest {self._t1s[0]} ns; "
                             f"time.history_s = {self.config.time.history_s} s)")
        rec = self._records[bisect.bisect_left(self._t1s, t)]
        if t == rec.t1:
            return self._fused(rec.end, rec.end_aux)
        assert rec.block is not None
        stamps = rec.block.stamps
        i = int(np.searchsorted(stamps, t))  # stamps[i-1] < t <= stamps[i]
        if int(stamps[i]) == t:
            return self._fused(rec.block.state(i), rec.start_aux)
        base = rec.start if i == 0 else rec.block.state(i - 1)
        r1 = interpolate(base.stamp_ns, rec.readings[i], int(stamps[i]), rec.readings[i + 1], t)
        return self._fused(self._step(base, rec.readings[i], r1, t), rec.start_aux)

    # ------------------------------------------------------------------ internals: input
    def _add_measurement(self, t: int, kind: str, payload: object) -> None:
        newest = self._imu.newest
        if t <= self._t1s[0] or (newest is not None and newest - t > self._max_delay_ns):
            self._diag.measurements_too_old += 1
            return
        self._log.add(t, kind, payload)
        if t <= self._t1s[-1]:
            self._rewind(t)

    def _new(self, kind: str, stamp_ns: int) -> bool:
        """True the first time an event of ``kind`` happens at or after ``stamp_ns`` (a rewind
        re-runs the segments: their events are counted and logged once)."""
        if stamp_ns <= self._seen.get(kind, -(1 << 62)):
            return False
        self._seen[kind] = stamp_ns
        return True

    def _remember(self, fix: Fix | None) -> None:
        """Keep an absolute fix for a recovery (the newest health.recovery_fix_window_s)."""
        if fix is None:
            return
        self._recent.append(fix)
        self._recent_gnss = None
        if len(self._recent) > 1 and fix.stamp_ns < self._recent[-2].stamp_ns:
            self._recent.sort(key=lambda f: f.stamp_ns)
        horizon = self._recent[-1].stamp_ns - self._recent_ns
        while self._recent[0].stamp_ns < horizon:
            self._recent.pop(0)

    def _waiting(self, t: int) -> None:
        """Not started at IMU stamp ``t``: warn (with the initializer's reason) every
        health.not_started_warning_s of data without a start."""
        if self._waiting_since is None:
            self._waiting_since = self._warned_at = t
            return
        assert self._warned_at is not None
        if t - self._warned_at >= _ns(self.config.health.not_started_warning_s):
            self._warned_at = t
            log_event(self._diag, "not_started",
                      f"not initialized after {(t - self._waiting_since) * 1e-9:.1f} s of IMU "
                      f"data: {self._init.reason}", logging.WARNING, t)

    def _time_jump(self) -> None:
        """A jump beyond time.max_time_jump_s: forget everything, wait for a new start."""
        self._reset_records()
        self._imu = ImuLog()
        self._pending_imu = 0
        self._recent.clear()
        self._recent_gnss = None
        self._failed_ns = None

    def _reset_records(self) -> None:
        for rec in self._records:
            self._archived.extend(rec.results)
        self._records.clear()
        self._t1s.clear()
        self._log.clear()
        self._init.clear()

    def _try_initialize(self) -> None:
        state = self._init.try_start(self._imu)
        if state is not None:
            if self._waiting_since is not None:
                log_event(self._diag, "initialized",
                          f"initialized at {state.stamp_ns} ns after "
                          f"{(state.stamp_ns - self._waiting_since) * 1e-9:.1f} s of waiting",
                          logging.INFO, state.stamp_ns)
            else:
                log_event(self._diag, "initialized", f"initialized at {state.stamp_ns} ns",
                          logging.INFO, state.stamp_ns)
            self._waiting_since = self._warned_at = None
            self._start(state)

    def _start(self, state: State) -> None:
        """Create the initial record at the state's stamp and process what is buffered."""
        t = state.stamp_ns
        reading = self._imu.reading_at(t)
        if reading is None:
            reading = np.concatenate([np.zeros(3), -state.R.T @ state.g])
        aux = Aux(0, 0, t, t)
        if self._failed_ns is not None:  # a new start after a failure: on probation
            kind = self._recent[-1].source if self._recent else "gnss"
            aux = Aux(0, 0, t, t, Health().on_trial(kind, t, self.config.health))
            self._failed_ns = None
        at_epoch = self._imu.contains(t)  # the start is an IMU epoch: it is an output too
        rec = Record(t, t, state, aux, None, reading[None, :], state, aux,
                     np.array([at_epoch]))
        self._emit_status(t, int(self._fused(state, aux).status), "initialized")
        self._records.append(rec)
        self._t1s.append(t)
        self._diag.initializations += 1
        self._emitted_ns = max(self._emitted_ns, t - 1)
        self._emit(rec)
        self._log.prune_through(t)
        self._run()

    def _rewind(self, t: int) -> None:
        """Drop the records ending at or after ``t`` (never the first) and re-run."""
        dropped = 0
        while len(self._records) > 1 and self._t1s[-1] >= t:
            rec = self._records.pop()
            self._t1s.pop()
            for result in rec.results:
                self._diag.count(result, -1)
            if rec.block is not None:
                dropped += int(rec.epoch_mask.sum())
        self._diag.rewinds += 1
        self._diag.reprocessed_samples += dropped
        self._diag.imu_used -= dropped
        self._run()

    # ------------------------------------------------------------------ internals: processing
    def _run(self, limit_ns: int | None = None, partial: bool = True) -> None:
        """Process forward from the newest record through the buffered IMU samples (those up
        to ``limit_ns`` when given), then emit the new epochs and prune the history. With
        ``partial`` False a trailing stretch shorter than a batch that ends at no measurement
        is left for later (batch-triggered runs)."""
        while self._records:
            if not self._segment(limit_ns, partial):
                break
        if self._records:
            times = self._imu.times
            self._pending_imu = times.shape[0] - int(np.searchsorted(times, self._t1s[-1], "right"))
        else:
            self._pending_imu = 0
        self._flush_outputs()
        self._prune()

    def _segment(self, limit_ns: int | None, partial: bool) -> bool:
        """Process one segment; False when nothing more can be processed now."""
        rec = self._records[-1]
        state, aux, t_cur = rec.end, rec.end_aux, rec.t1
        times = self._imu.times
        n_imu = times.shape[0]
        if limit_ns is not None:
            n_imu = int(np.searchsorted(times, limit_ns, side="right"))
        i = int(np.searchsorted(times, t_cur, side="right"))
        if i >= n_imu:
            return False
        log = self._log.entries
        ptr = self._log.first_after(t_cur)
        t_meas = log[ptr].stamp_ns if ptr < len(log) else None
        bound = n_imu if t_meas is None else \
            min(n_imu, int(np.searchsorted(times, t_meas, side="right")))
        hi = min(bound, i + _MAX_SEGMENT)
        if self._pseudo_ns is not None:
            due = int(np.searchsorted(times, aux.last_pseudo_ns + self._pseudo_ns, side="left"))
            hi = min(hi, max(due + 1, i + 1))
        interp = (t_meas is not None and hi == bound and bound < n_imu
                  and (hi == i or int(times[hi - 1]) < t_meas))
        if hi == i and not interp:
            return False
        if partial is False and hi == n_imu and not interp and hi - i < _MAX_SEGMENT and \
                (t_meas is None or int(times[hi - 1]) < t_meas) and \
                (self._pseudo_ns is None or int(times[hi - 1]) < aux.last_pseudo_ns + self._pseudo_ns) \
                and hi - i < self.config.propagation.batch_size:
            return False  # only the newest samples are left: wait for more (fewer, longer batches)
        stamps = times[i:hi]
        scales = self._imu.scales[i:hi + 1 if interp else hi]
        readings = np.empty((hi - i + 2 if interp else hi - i + 1, 6))
        readings[0] = rec.readings[-1]
        readings[1:hi - i + 1] = self._imu.readings[i:hi]
        mask = np.ones(hi - i + (1 if interp else 0), dtype=bool)
        if interp:
            assert t_meas is not None
            readings[-1] = interpolate(int(times[hi - 1]) if hi > i else t_cur,
                                       readings[-2], int(times[hi]),
                                       self._imu.readings[hi], t_meas)
            stamps = np.append(stamps, t_meas)
            mask[-1] = False
        block = self.propagator.propagate(state, stamps, readings[:, :3], readings[:, 3:],
                                          scales)
        end = block.state(-1)
        t_end = end.stamp_ns
        new_aux, results, end = self._update_at(end, aux, readings[-1], ptr, t_end)
        self._diag.imu_used += int(mask.sum())
        new = Record(t_cur, t_end, state, aux, block, readings, end, new_aux, mask, results)
        healthy = self._healthy(end)
        if not healthy or self._restart:
            if not healthy and self._new("divergence_reset", t_end):
                self._diag.divergence_resets += 1
                log_event(self._diag, "divergence_reset",
                          f"diverged at {t_end} ns ({self._divergence_reason(end)}): back to "
                          f"NOT_INIT, restarting from the newest fixes", logging.ERROR, t_end)
            for result in results:
                self._diag.count(result)
            self._archived.extend(results)
            self._restart = False
            self._reset_records()
            self._failed_ns = t_end
            self._emit_status(t_end, int(FilterStatus.NOT_INIT), "reset")
            for fix in self._recent:  # a new start from what just came, not from scratch
                self._init.add(fix)
            return False
        self._records.append(new)
        self._t1s.append(t_end)
        for result in results:
            self._diag.count(result)
        self._emit(new)
        return True

    def _update_at(self, state: State, aux: Aux, reading: np.ndarray, ptr: int,
                   t_end: int) -> tuple[Aux, list[UpdateResult], State]:
        """All measurements at ``t_end`` (log entries from ``ptr``) plus the pseudo-updates
        when due: linearize at the propagated state, gate each, apply the accepted together."""
        log = self._log.entries
        items: list[tuple[BaseUpdater, Linearization]] = []
        payloads: list[object] = []
        results: list[UpdateResult] = []
        absolute_seen = False
        health = aux.health
        hc = self.config.health
        while ptr < len(log) and log[ptr].stamp_ns == t_end:
            entry = log[ptr]
            ptr += 1
            absolute_seen = True
            updater = self.visual if entry.kind == "visual" else self.gnss
            lin = updater.linearize(state, entry.payload)
            if isinstance(lin, UpdateResult):
                results.append(lin)
            elif entry.kind == "visual" and health.visual_down(t_end):
                # stood down (judged wrong): compared with the estimate, not fused
                _, nis, _ = updater.gate.check(lin, state.P)
                results.append(UpdateResult("visual", t_end, Outcome.SKIPPED, nis,
                                            lin.residual.shape[0]))
                self._diag.visual_standdown_skipped += 1
            else:
                items.append((updater, lin))
                payloads.append(entry.payload)
        n_absolute = len(items)
        if self._pseudo_ns is not None and (
                absolute_seen or t_end >= aux.last_pseudo_ns + self._pseudo_ns):
            c = self.config
            pseudo: list[tuple[BaseUpdater, object]] = []
            if c.height.enabled:
                pseudo.append((self.height, t_end))
                if c.height.level_enabled:
                    pseudo.append((self.level, t_end))
            if c.nonholonomic.enabled:
                pseudo.append((self.nonholonomic, BodyRate(t_end, reading[:3])))
            for pseudo_updater, meas in pseudo:
                lin = pseudo_updater.linearize(state, meas)
                if isinstance(lin, UpdateResult):
                    results.append(lin)
                else:
                    items.append((pseudo_updater, lin))
            aux = Aux(aux.rejections_in_row, aux.absolute_updates, t_end, aux.last_absolute_ns,
                      aux.health)
        predicted = state
        state, gated = gate_and_update(state, items)
        results.extend(gated)
        if not absolute_seen:
            return aux, results, state
        accepted_abs = sum(1 for g in gated[:n_absolute] if g.outcome == Outcome.ACCEPTED)
        rejected = [p for p, g in zip(payloads, gated[:n_absolute])
                    if g.outcome == Outcome.REJECTED]
        streak = self.config.reinit.max_consecutive_rejections
        before = health
        health = health.observe(results, hc, streak)
        p = hc.reopen_biases_probability
        settled = aux.absolute_updates >= 2 * hc.nis_window  # past the start's transient
        if hc.reopen_biases and settled and any(
                health.inconsistent(k, hc, p, accepted_only=True) and
                not before.inconsistent(k, hc, p, accepted_only=True) for k in ("visual", "gnss")):
            state = self._reopen_biases(state)
        if accepted_abs:
            if aux.rejections_in_row >= streak:  # re-acquired after a long streak: unverified
                kind = next(g.kind for g in gated[:n_absolute] if g.outcome == Outcome.ACCEPTED)
                health = health.on_trial(kind, t_end, hc)
                if self._new("reacquired", t_end):
                    log_event(self._diag, "reacquired",
                              f"{kind} accepted at {t_end} ns after {aux.rejections_in_row} "
                              f"rejections in a row: status NOT_STABLE for "
                              f"{hc.recovery_probation_s:g} s unless cross-checked",
                              logging.WARNING, t_end)
            else:
                health = health.streak_over()
            aux = Aux(0, aux.absolute_updates + accepted_abs, aux.last_pseudo_ns, t_end, health)
        elif rejected:
            health = jump_check(health, self.gnss, predicted, rejected,
                                [g for g in gated[:n_absolute] if g.outcome == Outcome.REJECTED],
                                aux.rejections_in_row == 0, t_end, hc)
            n = aux.rejections_in_row + len(rejected)
            if n >= hc.suspect_after_rejections > aux.rejections_in_row and \
                    self._new("rejection_streak", t_end):
                log_event(self._diag, "rejection_streak",
                          f"{n} absolute measurements rejected in a row at {t_end} ns "
                          f"(newest NIS {[g.nis for g in gated[:n_absolute]][-1]:.1f}, "
                          f"{[g.kind for g in gated[:n_absolute]][-1]}): status capped",
                          logging.WARNING, t_end)
            if hc.reopen_biases and n >= hc.suspect_after_rejections > aux.rejections_in_row \
                    and health.jump_since_ns < 0:
                state = self._reopen_biases(state)  # the estimate drifts away: a bias step?
            aux = Aux(n, aux.absolute_updates, aux.last_pseudo_ns, aux.last_absolute_ns, health)
            if n >= streak and health.jump_held(t_end, hc):
                if self._new("gnss_jump_hold", t_end) and n == streak:
                    log_event(self._diag, "gnss_jump_hold",
                              f"{n} GNSS fixes rejected in a row at {t_end} ns, a constant "
                              f"offset of {math.hypot(*health.jump_offset):.1f} m since "
                              f"{health.jump_since_ns} ns (multipath?): not re-anchored before "
                              f"it outlasts health.gnss_jump_hold_s = {hc.gnss_jump_hold_s:g} s",
                              logging.WARNING, t_end)
            elif n >= streak:
                return self._recover(state, aux, rejected[-1], t_end, results)
        else:
            aux = Aux(aux.rejections_in_row, aux.absolute_updates, aux.last_pseudo_ns,
                      aux.last_absolute_ns, health)
        if not health.visual_down(t_end) and health.visual_wrong(hc):
            until = t_end + _ns(hc.visual_standdown_s)
            if self._new("visual_standdown", t_end):
                self._diag.visual_standdowns += 1
                log_event(self._diag, "visual_standdown",
                          f"DA4AD disagrees with GNSS + IMU beyond its covariance at {t_end} ns "
                          f"(a wrong or changed map?): not fused for {hc.visual_standdown_s:g} s",
                          logging.WARNING, t_end)
            aux = Aux(aux.rejections_in_row, aux.absolute_updates, aux.last_pseudo_ns,
                      aux.last_absolute_ns, health.stand_down_visual(until))
            state = self._forget_visual(state)
        for kind in ("visual", "gnss"):
            if self._window_flag(kind, aux, t_end):
                self._diag.inconsistent_windows += 1
        return aux, results, state

    def _reopen_biases(self, state: State) -> State:
        """A NIS window turned inconsistent: the model is off, and the IMU biases are what
        drifts unseen (a bias step, temperature). Their covariance grows by the initial sigmas,
        so that the next updates can move them."""
        s = state.copy()
        sig = self.config.init.sigmas
        s.P[IDX_BA, IDX_BA] += sig.accel_bias ** 2 * np.eye(3)
        s.P[IDX_BG, IDX_BG] += sig.gyro_bias ** 2 * np.eye(3)
        return s

    def _forget_visual(self, state: State) -> State:
        """DA4AD stands down: what it taught the estimate is suspect. The horizontal position
        covariance grows by the newest GNSS fix's (what GNSS alone would claim), and the
        correlated errors restart at zero with their unit prior (GNSS's had absorbed the
        disagreement as a receiver bias)."""
        s = state.copy()
        P = s.P
        fix = next((f for f in reversed(self._recent) if f.source == "gnss"), None)
        if fix is not None and np.isfinite(fix.position_cov[:2, :2]).all():
            P[0:2, 0:2] += np.asarray(fix.position_cov, dtype=float)[:2, :2] * self.gnss.inflation
        _restart_error_states(s, P)
        return s

    def _window_flag(self, kind: str, aux: Aux, t_end: int) -> bool:
        """The NIS window of ``kind`` is inconsistent now and was not one measurement ago
        (counted and logged once per entry into the inconsistent state)."""
        hc = self.config.health
        if not aux.health.inconsistent(kind, hc):
            return False
        window = aux.health.visual if kind == "visual" else aux.health.gnss
        previous = (window[:-1])[-hc.nis_window:]
        if len(previous) >= hc.nis_window:
            from .health import window_bound
            if sum(e[0] for e in previous) > window_bound(sum(e[1] for e in previous),
                                                          hc.nis_probability):
                return False
        if not self._new("nis_window_" + kind, t_end):
            return False
        log_event(self._diag, "nis_window",
                  f"{kind}: the newest {hc.nis_window} NIS sum above its "
                  f"{hc.nis_probability:g} chi-square bound at {t_end} ns: status capped",
                  logging.INFO, t_end, every=20)
        return True

    def _recover(self, state: State, aux: Aux, payload: object, t_end: int,
                 results: list[UpdateResult]) -> tuple[Aux, list[UpdateResult], State]:
        """A rejection streak: re-anchor position, velocity and tilt and go on, or, after
        health.max_recoveries without a good stretch, ask for a full re-initialization."""
        hc = self.config.health
        if aux.health.recoveries_in_row >= hc.max_recoveries:
            if self._new("full_reinit", t_end):
                self._diag.full_reinitializations += 1
                log_event(self._diag, "full_reinit",
                      f"{aux.health.recoveries_in_row} recoveries at {t_end} ns did not "
                          f"hold: full re-initialization from the newest fixes", logging.ERROR,
                          t_end)
            self._restart = True
            return aux, results, state
        state, what = self._reinit_from(state, payload)
        if self._new("recovery", t_end):
            self._diag.reinitializations += 1
            self._diag.recoveries += 1
            log_event(self._diag, "recovery",
                      f"{aux.rejections_in_row} absolute measurements rejected in a row at "
                      f"{t_end} ns: re-anchored {what}, covariance inflated", logging.WARNING,
                      t_end)
        kind = "visual" if isinstance(payload, PreparedPose2) else "gnss"
        aux = Aux(0, 0, t_end, t_end, aux.health.recovered(kind, t_end, hc))
        return aux, results, state

    def _reinit_from(self, state: State, payload: object) -> tuple[State, str]:
        """Re-anchor on an absolute measurement the gate kept rejecting: the pose (position, and
        yaw from DA4AD) from it, the velocity from the recent fixes (zero at rest by the IMU,
        else a fit through them; else kept with health.recovery_velocity_sigma), roll and pitch
        from the accelerometer when the IMU is at rest (moving, the car's own acceleration
        tilts the mean: kept with health.recovery_tilt_sigma), the IMU biases kept, their
        std at least health.recovery_bias_scale times their initial sigmas (a bias step is
        what most often makes an IMU-held estimate drift away); the correlations of the reset
        components are dropped; the measurements' correlated errors,
        if estimated, restart at zero with their stationary (unit) covariance. Returns the
        state and what was re-anchored (for the log)."""
        s = state.copy()
        P = s.P
        sig = self.config.init.sigmas
        hc = self.config.health
        what = ["position"]
        if isinstance(payload, PreparedPose2):
            z, C = payload.z, payload.whole_R
            dyaw = float(z[2]) - float(yaw_of(s.R))
            c, sn = math.cos(dyaw), math.sin(dyaw)
            Rz = np.array([[c, -sn, 0.0], [sn, c, 0.0], [0.0, 0.0, 1.0]])
            s.R = Rz @ s.R
            s.v = Rz @ s.v
            s.p = np.array([z[0], z[1], s.p[2]])
            idx = np.r_[0:2, IDX_TH]
            keep_th = P[IDX_TH, IDX_TH].copy()
            P[idx, :] = 0.0
            P[:, idx] = 0.0
            P[0:2, 0:2] = C[:2, :2]
            axis = s.R.T @ np.array([0.0, 0.0, 1.0])
            P[IDX_TH, IDX_TH] = keep_th + np.outer(axis, axis) * C[2, 2]
            what.append("yaw")
        else:
            assert isinstance(payload, GnssFix)
            m = self.gnss.rows
            s.p = s.p.copy()
            s.p[:m] = np.asarray(payload.position, dtype=float)[:m] - (s.R @ self.gnss.lever_arm)[:m]
            P[:m, :] = 0.0
            P[:, :m] = 0.0
            P[:m, :m] = np.asarray(payload.covariance, dtype=float)[:m, :m] * self.gnss.inflation
        t = s.stamp_ns
        ic = self.config.init
        window = self._imu.times >= t - _ns(ic.alignment_window_s)
        window &= self._imu.times <= t
        alignment = None
        if int(window.sum()) >= 2:
            rd = self._imu.readings[window]
            alignment = align(rd[:, :3], rd[:, 3:], ic.model_copy(update={"alignment": "auto"}))
        P[IDX_V, :] = 0.0
        P[:, IDX_V] = 0.0
        fixes = [f for f in self._recent if f.stamp_ns <= t]
        span = (fixes[-1].stamp_ns - fixes[0].stamp_ns) * 1e-9 if len(fixes) >= 2 else 0.0
        if alignment is not None and alignment.static:
            s.v = np.zeros(3)
            P[IDX_V, IDX_V] = sig.velocity_static ** 2 * np.eye(3)
            what.append("velocity (at rest)")
        elif span >= 0.5:
            fit = fit_velocity(fixes[-5:], np.zeros(2), ic.max_init_acceleration,
                               2.0 * sig.position_xy)
            s.v = np.array([fit.velocity[0], fit.velocity[1], 0.0])
            P[IDX_V, IDX_V] = sig.velocity_moving ** 2 * np.eye(3)
            P[IDX_V.start:IDX_V.start + 2, IDX_V.start:IDX_V.start + 2] = fit.covariance
            what.append("velocity (fitted to the fixes)")
        else:
            P[IDX_V, IDX_V] = hc.recovery_velocity_sigma ** 2 * np.eye(3)
        if alignment is not None and alignment.static:  # moving, the mean tilts by a / g
            _, _, yaw = rpy_of(s.R)
            s.R = rotation_from_rpy(alignment.roll, alignment.pitch, float(yaw))
            tilt = sig.roll_pitch_moving
            what.append("tilt (accelerometer)")
        else:
            tilt = hc.recovery_tilt_sigma
        _, jy, jz = yaw_and_jacobian(s.R)
        jac = np.array([jy, jz])
        yaw_var = float(jac @ P[IDX_TH.start + 1:IDX_TH.stop, IDX_TH.start + 1:IDX_TH.stop] @ jac)
        P[IDX_TH, :] = 0.0
        P[:, IDX_TH] = 0.0
        axis = s.R.T @ np.array([0.0, 0.0, 1.0])
        P[IDX_TH, IDX_TH] = s.R.T @ np.diag([tilt ** 2, tilt ** 2, 0.0]) @ s.R + \
            np.outer(axis, axis) * max(yaw_var, 1e-8)
        k = hc.recovery_bias_scale  # what drifted unseen is most likely a bias (a step)
        for idx, sigma in ((IDX_BA, sig.accel_bias), (IDX_BG, sig.gyro_bias)):
            var = np.diag(P[idx, idx]).copy()
            grow = np.maximum((k * sigma) ** 2 - var, 0.0)
            P[idx, idx] += np.diag(grow)
        _restart_error_states(s, P)
        return s, ", ".join(what)

    def _divergence_reason(self, state: State) -> str:
        """Why _healthy said no (for the log)."""
        P = state.P
        if not math.isfinite(float(P.sum()) + float(state.p.sum()) + float(state.v.sum())):
            return "non-finite state"
        rc = self.config.reinit
        std = math.sqrt(max(P[0, 0], P[1, 1]))
        return (f"horizontal std {std:.1f} m, limits reinit.divergence_position_std "
                f"{rc.divergence_position_std:g} m / divergence_yaw_std "
                f"{rc.divergence_yaw_std:g} rad")

    def _healthy(self, state: State) -> bool:
        """False when the state is non-finite or its covariance beyond the divergence bounds."""
        P = state.P
        if not math.isfinite(float(P.sum()) + float(state.p.sum()) + float(state.v.sum())
                             + float(state.R.sum())):
            return False
        rc = self.config.reinit
        a, b, c = P[0, 0], P[0, 1], P[1, 1]
        lam = 0.5 * (a + c) + math.sqrt(0.25 * (a - c) ** 2 + b * b)
        _, jy, jz = yaw_and_jacobian(state.R)
        t = IDX_TH.start
        yaw_var = jy * jy * P[t + 1, t + 1] + 2 * jy * jz * P[t + 1, t + 2] + jz * jz * P[t + 2, t + 2]
        return lam < rc.divergence_position_std ** 2 and yaw_var < rc.divergence_yaw_std ** 2

    def _step(self, base: State, r0: np.ndarray, r1: np.ndarray, t: int) -> State:
        """Propagate ``base`` by one partial step to ``t`` with readings r0 (at base) and r1."""
        readings = np.stack([r0, r1])
        block = self.propagator.propagate(base, np.array([t]), readings[:, :3], readings[:, 3:])
        return block.state(-1)

    def _prune(self) -> None:
        """Forget records and samples older than time.history_s (keep at least one record)."""
        if not self._records:
            return
        horizon = self._t1s[-1] - self._history_ns
        k = 0
        while k < len(self._records) - 1 and self._t1s[k + 1] < horizon:
            k += 1
        if k:
            for rec in self._records[:k]:
                self._archived.extend(rec.results)
            del self._records[:k]
            del self._t1s[:k]
        self._log.prune_through(self._t1s[0])
        self._imu.prune_before(self._records[0].t1)

    # ------------------------------------------------------------------ internals: output
    def _stable(self, aux: Aux) -> bool:
        """Enough absolute updates since the (re)start and none of the consistency checks
        failing (a rejection streak, an inconsistent NIS window), and, while GNSS fixes arrive,
        health.gnss_checks_before_ok of them checked against the estimate: else NOT_STABLE."""
        hc = self.config.health
        t = aux.last_pseudo_ns  # the record's time, to a pseudo-update interval
        if len(aux.health.gnss) < hc.gnss_checks_before_ok and self.config.gnss.enabled and \
                self._gnss_near(t):
            return False  # GNSS is arriving: not OK before it could cross-check the estimate
        return aux.absolute_updates >= self.config.status.stable_after_updates and \
            aux.rejections_in_row < hc.suspect_after_rejections and \
            not aux.health.on_probation(t, hc) and \
            not aux.health.inconsistent("gnss", hc) and \
            not (aux.health.inconsistent("visual", hc) and not aux.health.visual_down(
                aux.last_pseudo_ns))

    def _gnss_near(self, t: int) -> bool:
        """A recent GNSS fix within _GNSS_CHECK_NS of ``t`` (either side, exclusive)."""
        stamps = self._recent_gnss
        if stamps is None:  # _recent is sorted by stamp
            stamps = self._recent_gnss = [f.stamp_ns for f in self._recent if f.source == "gnss"]
        i = bisect.bisect_right(stamps, t - _GNSS_CHECK_NS)
        return i < len(stamps) and stamps[i] < t + _GNSS_CHECK_NS

    def _emit_status(self, stamp_ns: int, status: int, reason: str) -> None:
        """Log a change of the emitted status with its reason."""
        if status == self._last_status:
            return
        old = "none" if self._last_status is None else FilterStatus(self._last_status).name
        self._last_status = status
        self._diag.status_changes += 1
        log_event(self._diag, "status", f"status {old} -> {FilterStatus(status).name} at "
                  f"{stamp_ns} ns ({reason})", logging.INFO, stamp_ns)

    def _status_reason(self, status: int, aux: Aux) -> str:
        hc = self.config.health
        if aux.rejections_in_row >= hc.suspect_after_rejections:
            return f"{aux.rejections_in_row} rejections in a row"
        if aux.health.on_probation(aux.last_pseudo_ns, hc):
            return (f"probation: re-anchored onto {aux.health.probation_kind} fixes not yet "
                    f"cross-checked")
        for kind in ("gnss", "visual"):
            if aux.health.inconsistent(kind, hc):
                return f"{kind} NIS window above its bound"
        if aux.absolute_updates < self.config.status.stable_after_updates:
            return f"{aux.absolute_updates} absolute updates since the start"
        return "covariance against status.*" if status != int(FilterStatus.VALID) else \
            "covariance within status.valid_*"

    def _fused(self, state: State, aux: Aux) -> FusedState:
        status = status_of(self.config.status, state.P[None], state.R[None], self._stable(aux))
        return state.to_fused(FilterStatus(int(status[0])))

    def _emit(self, rec: Record) -> None:
        """Queue the record's new IMU epochs for the callbacks (the causal estimate)."""
        stamps = rec.block.stamps if rec.block is not None else np.array([rec.t1])
        new = rec.epoch_mask & (stamps > self._emitted_ns)
        idx = np.flatnonzero(new)
        if idx.shape[0] == 0:
            return
        self._diag.epochs += int(idx.shape[0])
        self._emitted_ns = int(stamps[idx[-1]])
        if self._callbacks:
            self._out_pending.append((rec, idx))

    def _flush_outputs(self) -> None:
        """Build the queued FusedStates in one batch and call the callbacks."""
        if not self._out_pending:
            return
        pending, self._out_pending = self._out_pending, []
        stamps, nominal, covs, stable = [], [], [], []
        for rec, idx in pending:
            block = rec.block
            if block is None:  # the initial record
                stamps.append(np.array([rec.t1]))
                nominal.append(rec.end.pack()[None])
                covs.append(rec.end.P[None])
                stable.append(np.array([self._stable(rec.end_aux)]))
                continue
            last = idx == block.stamps.shape[0] - 1  # the segment's end carries the update
            if (~last).any():
                P = block.covariances()[idx]
            else:
                P = np.empty((idx.shape[0], self.dim, self.dim))
            nom = block.nominal[idx]
            P[last] = rec.end.P
            nom[last] = rec.end.pack()
            stamps.append(block.stamps[idx])
            nominal.append(nom)
            covs.append(P)
            stable.append(np.where(last, self._stable(rec.end_aux), self._stable(rec.start_aux)))
        t = np.concatenate(stamps)
        nom = np.concatenate(nominal)
        P = np.concatenate(covs)
        R = nom[:, NOM_R].reshape(-1, 3, 3)
        status = status_of(self.config.status, P, R, np.concatenate(stable))
        changes = np.flatnonzero(np.diff(status, prepend=-1 if self._last_status is None
                                         else self._last_status))
        if changes.shape[0]:
            ends = [rec.end_aux for rec, idx in pending for _ in range(idx.shape[0])]
            for k in changes.tolist():
                self._emit_status(int(t[k]), int(status[k]),
                                  self._status_reason(int(status[k]), ends[k]))
        quats = quaternion_from_rotation(R)
        P15 = np.ascontiguousarray(P[:, :BASE_DIM, :BASE_DIM])
        callbacks = self._callbacks
        # iterating the arrays yields their row views (what indexing row k gives) in one call
        for stamp, p, v, q, ba, bg, P_k, code in zip(
                t.tolist(), nom[:, NOM_P], nom[:, NOM_V], quats, nom[:, NOM_BA], nom[:, NOM_BG],
                P15, status.tolist()):
            fused = FusedState(stamp, p, v, q, ba, bg, P_k, _STATUS[code])
            for cb in callbacks:
                cb(fused)
