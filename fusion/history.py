"""The filter's bounded memory: the IMU log, the measurement log, and the records of processed
segments (each ends in a full state), which together allow a late measurement to rewind the
filter and re-propagate (robot_localization's smooth_lagged_data)."""

from __future__ import annotations

import bisect
import logging
import math
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any

import numpy as np

from da4ad.io.errors import InputError
from da4ad.io.records import ImuSample

from .config import ImuChecksConfig
from .estimator import log_event
from .health import Health
from .propagator import PropagationBlock
from .state import State
from .updaters import Outcome, UpdateResult


class ImuLog:
    """Time-sorted IMU samples: stamps (int64 ns), readings (6,) = (gyro rad/s, accel m/s^2) and
    a white-noise scale per sample (1 for a good sample; ImuChecksConfig.degraded_noise_scale
    for the step ending at a degraded sample or a gap).

    Appending is O(1) amortized (a growing array), insertion of a late sample O(n) (rare);
    pruning drops the oldest samples."""

    def __init__(self, capacity: int = 4096) -> None:
        self._t = np.empty(capacity, dtype=np.int64)
        self._d = np.empty((capacity, 6))
        self._s = np.empty(capacity)
        self._start = 0
        self._end = 0

    def __len__(self) -> int:
        return self._end - self._start

    @property
    def times(self) -> np.ndarray:
        """(n,) int64 ns, a view."""
        return self._t[self._start:self._end]

    @property
    def readings(self) -> np.ndarray:
        """(n, 6) gyro, accel, a view."""
        return self._d[self._start:self._end]

    @property
    def scales(self) -> np.ndarray:
        """(n,) white-noise scale of the step ending at each sample, a view."""
        return self._s[self._start:self._end]

    @property
    def newest(self) -> int | None:
        return int(self._t[self._end - 1]) if self._end > self._start else None

    @property
    def oldest(self) -> int | None:
        return int(self._t[self._start]) if self._end > self._start else None

    def _make_room(self, extra: int = 1) -> None:
        """Room for ``extra`` more samples at the end: the live samples move to the front of
        new arrays, doubled while they would be more than half full."""
        if self._end + extra <= self._t.shape[0]:
            return
        n = self._end - self._start
        cap = self._t.shape[0]
        while n + extra > cap // 2:
            cap *= 2
        t = np.empty(cap, dtype=np.int64)
        d = np.empty((cap, 6))
        sc = np.empty(cap)
        t[:n] = self._t[self._start:self._end]
        d[:n] = self._d[self._start:self._end]
        sc[:n] = self._s[self._start:self._end]
        self._t, self._d, self._s, self._start, self._end = t, d, sc, 0, n

    def append(self, stamp_ns: int, reading: list[float], scale: float = 1.0) -> None:
        """Add a sample newer than every stored one; reading = 6 floats (gyro, accel)."""
        self._make_room()
        self._t[self._end] = stamp_ns
        self._d[self._end] = reading
        self._s[self._end] = scale
        self._end += 1

    def extend(self, stamps_ns: np.ndarray, readings: np.ndarray,
               scales: np.ndarray | None = None) -> None:
        """Add samples (N,) int ns with readings (N, 6), all newer than every stored one and
        strictly increasing (the caller checked); scales (N,) default 1."""
        n = stamps_ns.shape[0]
        self._make_room(n)
        self._t[self._end:self._end + n] = stamps_ns
        self._d[self._end:self._end + n] = readings
        self._s[self._end:self._end + n] = 1.0 if scales is None else scales
        self._end += n

    def contains(self, stamp_ns: int) -> bool:
        """True when a sample with exactly this stamp is stored."""
        t = self.times
        i = int(np.searchsorted(t, stamp_ns))
        return i < t.shape[0] and int(t[i]) == stamp_ns

    def insert(self, stamp_ns: int, reading: list[float], scale: float = 1.0) -> None:
        """Add a sample anywhere in time order (a late, out-of-order sample)."""
        self._make_room()
        i = self._start + int(np.searchsorted(self.times, stamp_ns))
        self._t[i + 1:self._end + 1] = self._t[i:self._end].copy()
        self._d[i + 1:self._end + 1] = self._d[i:self._end].copy()
        self._s[i + 1:self._end + 1] = self._s[i:self._end].copy()
        self._t[i] = stamp_ns
        self._d[i] = reading
        self._s[i] = scale
        self._end += 1

    def prune_before(self, stamp_ns: int) -> None:
        """Drop samples older than ``stamp_ns`` but keep the last one before it (the reading
        at the start of the oldest record may interpolate from it)."""
        i = int(np.searchsorted(self.times, stamp_ns)) - 1
        if i > 0:
            self._start += i

    def clear_before_last(self) -> None:
        """Keep only the newest sample."""
        if self._end > self._start:
            self._start = self._end - 1

    def reading_at(self, stamp_ns: int) -> np.ndarray | None:
        """The reading at ``stamp_ns`` (6,), linear between the neighbours; a stamp outside the
        stored span gives the nearest end sample (zero-order hold); None when empty."""
        t = self.times
        if t.shape[0] == 0:
            return None
        i = int(np.searchsorted(t, stamp_ns))
        d = self.readings
        if i < t.shape[0] and int(t[i]) == stamp_ns:
            return d[i].copy()
        if i == 0:
            return d[0].copy()
        if i == t.shape[0]:
            return d[-1].copy()
        return interpolate(int(t[i - 1]), d[i - 1], int(t[i]), d[i], stamp_ns)


class Verdict(IntEnum):
    """What to do with an incoming IMU sample."""

    APPEND = 0  # newer than everything: append
    INSERT = 1  # late but inside the history: insert in time order
    DROP = 2  # NaN, impossible, spike, duplicate or too old: counted and dropped
    JUMP = 3  # the clock jumped: reset, then append


@dataclass(frozen=True, slots=True)
class Intake:
    """One action of the intake: what to do with a sample, its stamp, reading (6 floats) and
    the white-noise scale of the step that ends at it."""

    verdict: Verdict
    stamp_ns: int
    reading: list[float]
    scale: float = 1.0


class ImuIntake:
    """Checks of incoming IMU samples shared by the estimators (counts go to ``diag``, events
    to the log).

    Per sample: non-finite or beyond the configured range: dropped; a jump from the previous
    sample beyond spike_* that the next sample does not confirm: a spike, dropped (a confirmed
    one is a real step: both kept); identical readings (stuck) or readings exactly on the line
    through their neighbours (a driver's interpolation of a drop-out) for several samples in a
    row, and the first sample after a gap longer than max_gap: kept, degraded (propagated with
    the degraded noise scale). Time: a forward gap beyond max_jump is a jump (reset); an older
    sample within max_reorder of the newest is inserted; older ones are stale: one alone is
    dropped, ``clock_step_confirm`` in a row are a clock step back, a reset when it is beyond
    max_jump, else the stream is re-timed: every later stamp shifted so that the stream goes on
    one sample period after the newest sample (the stale samples before the confirmation are
    dropped, counted apart)."""

    def __init__(self, max_gap_ns: int, max_jump_ns: int, checks: ImuChecksConfig | None = None,
                 name: str = "imu") -> None:
        self.max_gap_ns = max_gap_ns
        self.max_jump_ns = max_jump_ns
        self.checks = checks if checks is not None else ImuChecksConfig()
        self.max_reorder_ns = int(round(self.checks.max_reorder_s * 1e9))
        ck = self.checks  # per-axis limits (gyro x, y, z, accel x, y, z) for check_batch
        self._range_limits = np.array([ck.gyroscope_range] * 3 + [ck.accelerometer_range] * 3)
        self._spike_limits = np.array([ck.spike_gyro] * 3 + [ck.spike_accel] * 3)
        self.name = name
        self._stale = 0
        self._offset_ns = 0  # added to every stamp after a clock step (re-timing)
        self.clock_step_min_ns = int(round(self.checks.clock_step_min_s * 1e9))
        self._lag_ns: int | None = None  # header minus receive time, when samples carry it
        self._step_held: list[ImuSample] = []  # samples of a suspected clock step
        self._held: Intake | None = None  # a suspected spike, waiting for the next sample
        self._stuck = 0
        self._collinear = 0

    @property
    def offset_ns(self) -> int:
        """What the intake adds to incoming stamps (clock steps back re-timed)."""
        return self._offset_ns

    @property
    def confirm(self) -> int:
        return self.checks.clock_step_confirm

    def reset(self) -> None:
        """Forget the run counters (a new timeline)."""
        self._stale = 0
        self._offset_ns = 0
        self._lag_ns = None
        self._step_held = []
        self._held = None
        self._stuck = 0
        self._collinear = 0

    def check(self, log: ImuLog, sample: ImuSample, oldest_allowed: int | None,
              diag: Any) -> list[Intake]:
        """The actions for one sample, in order (usually one; none while a suspected spike or a
        suspected clock step is held; more when the held ones are released); InputError on
        wrong shapes.

        With the sample's receive time (the recorder's log time) a clock step shows as a
        change of header minus receive time that the next samples confirm: those samples are
        held and, once clock_step_confirm of them agree, re-timed by the step, forward or
        back (a single late arrival is released as it came)."""
        rx = sample.receive_ns
        if rx is None or not self.checks.enabled:
            return self._check(log, sample, oldest_allowed, diag)
        d = int(sample.stamp_ns) + self._offset_ns - int(rx)
        if self._lag_ns is None:
            self._lag_ns = d
        dev = d - self._lag_ns
        if abs(dev) <= self.clock_step_min_ns:
            self._lag_ns += dev // 64  # follow a slowly drifting recorder delay
            out: list[Intake] = []
            for waiting in self._step_held:  # a late arrival, not a step
                out += self._check(log, waiting, oldest_allowed, diag)
            self._step_held = []
            return out + self._check(log, sample, oldest_allowed, diag)
        self._step_held.append(sample)
        devs = [int(s.stamp_ns) + self._offset_ns - int(s_rx) - self._lag_ns
                for s in self._step_held if (s_rx := s.receive_ns) is not None]  # all held ones have it
        if len(devs) < self.confirm or max(devs) - min(devs) > self.clock_step_min_ns:
            return []
        shift = -int(np.median(devs))
        self._offset_ns += shift
        diag.clock_steps += 1
        log_event(diag, "clock_step", f"{self.name}: header stamps stepped {-shift * 1e-9:+.3f} s "
                  f"against the receive time at {sample.stamp_ns} ns: re-timed by "
                  f"{shift * 1e-9:+.3f} s", logging.WARNING)
        held, self._step_held = self._step_held, []
        out = []
        for s in held:
            out += self._check(log, s, oldest_allowed, diag)
        return out

    def _check(self, log: ImuLog, sample: ImuSample, oldest_allowed: int | None,
               diag: Any) -> list[Intake]:
        """check() on the header stamp (plus the re-timing offset)."""
        w, a = sample.angular_velocity, sample.linear_acceleration
        if not (isinstance(w, np.ndarray) and isinstance(a, np.ndarray)):
            w, a = np.asarray(w, dtype=float), np.asarray(a, dtype=float)
        if w.shape != (3,) or a.shape != (3,):
            raise InputError(f"ImuSample at {sample.stamp_ns} ns: expected angular_velocity and "
                             f"linear_acceleration of shape (3,), got {w.shape} and {a.shape}")
        diag.imu_received += 1
        t = int(sample.stamp_ns) + self._offset_ns
        reading = w.tolist() + a.tolist()
        if not math.isfinite(sum(reading)):
            diag.imu_nonfinite += 1
            return []
        ck = self.checks
        if ck.enabled and (max(abs(x) for x in reading[:3]) > ck.gyroscope_range or
                           max(abs(x) for x in reading[3:]) > ck.accelerometer_range):
            diag.imu_out_of_range += 1
            log_event(diag, "imu_out_of_range", f"{self.name}: sample at {t} ns beyond the "
                      f"configured range (imu_checks.*_range): dropped", logging.WARNING,
                      every=100)
            return []
        if log._end == log._start:
            return [Intake(Verdict.APPEND, t, reading)]
        newest = int(log._t[log._end - 1])
        if self._held is not None and t > self._held.stamp_ns:
            newest = self._held.stamp_ns
        if t <= newest:
            return self._older(log, t, reading, newest, oldest_allowed, diag)
        self._stale = 0
        gap = t - newest
        if gap > self.max_jump_ns:
            return self._jump(t, reading, gap, "forward", diag)
        scale = 1.0
        if gap > self.max_gap_ns:
            diag.imu_gaps += 1
            diag.max_imu_gap_s = max(diag.max_imu_gap_s, gap * 1e-9)
            scale = ck.degraded_noise_scale if ck.enabled else 1.0
        if not ck.enabled:
            return [Intake(Verdict.APPEND, t, reading)]
        held, self._held = self._held, None
        prev = np.asarray(held.reading if held is not None else log._d[log._end - 1])
        r = np.asarray(reading)
        jump = np.abs(r - prev)
        if held is None and (jump[:3].max() > ck.spike_gyro or jump[3:].max() > ck.spike_accel):
            self._held = Intake(Verdict.APPEND, t, reading, scale)
            return []
        out: list[Intake] = []
        if held is not None:
            base = np.asarray(log._d[log._end - 1])
            back = np.abs(r - base)
            if back[:3].max() <= ck.spike_gyro and back[3:].max() <= ck.spike_accel:
                diag.imu_spikes += 1
                log_event(diag, "imu_spike", f"{self.name}: spike at {held.stamp_ns} ns "
                          f"(imu_checks.spike_*): dropped", logging.WARNING, every=100)
                prev = base
            else:  # the next sample confirms the step: a real change, both kept
                out.append(held)
        scale = max(scale, self._degraded(log, held, t, r, prev, diag))
        out.append(Intake(Verdict.APPEND, t, reading, scale))
        return out

    def _degraded(self, log: ImuLog, held: Intake | None, t: int, r: np.ndarray,
                  prev: np.ndarray, diag: Any) -> float:
        """The noise scale from the stuck / interpolation runs, updated with this sample."""
        ck = self.checks
        if held is not None or log._end - log._start < 2:
            self._stuck = self._collinear = 0
            return 1.0
        same = (r[:3] == prev[:3]).all() or (r[3:] == prev[3:]).all()
        self._stuck = self._stuck + 1 if same else 0
        t1, t0 = int(log._t[log._end - 1]), int(log._t[log._end - 2])
        r1, r0 = log._d[log._end - 1], log._d[log._end - 2]
        mid = interpolate(t0, r0, t, r, t1)
        tol = ck.collinear_tolerance * (1.0 + np.abs(r1))
        off = np.abs(r1 - mid) <= tol
        line = bool(off[:3].all() or off[3:].all())
        self._collinear = self._collinear + 1 if line else 0
        scale = 1.0
        if self._stuck + 1 >= ck.stuck_samples:
            diag.imu_stuck += 1
            if self._stuck + 1 == ck.stuck_samples:
                log_event(diag, "imu_stuck", f"{self.name}: {ck.stuck_samples} identical "
                          f"readings up to {t} ns: degraded", logging.WARNING, every=20)
            scale = ck.degraded_noise_scale
        if self._collinear + 2 >= ck.collinear_samples:
            diag.imu_interpolated += 1
            if self._collinear + 2 == ck.collinear_samples:
                log_event(diag, "imu_interpolated", f"{self.name}: {ck.collinear_samples} "
                          f"samples on a straight line up to {t} ns (a filled drop-out): degraded",
                          logging.WARNING, every=20)
            scale = ck.degraded_noise_scale
        if scale > 1.0:
            diag.imu_degraded += 1
        return scale

    def _older(self, log: ImuLog, t: int, reading: list[float], newest: int,
               oldest_allowed: int | None, diag: Any) -> list[Intake]:
        """A sample not newer than the newest one."""
        oldest = log.oldest
        stale = (oldest is not None and t < oldest) or newest - t > self.max_reorder_ns or (
            oldest_allowed is not None and t <= oldest_allowed)
        if not stale:
            if log.contains(t) or (self._held is not None and self._held.stamp_ns == t):
                diag.imu_duplicates += 1
                return []
            diag.imu_out_of_order += 1
            return [Intake(Verdict.INSERT, t, reading)]
        self._stale += 1
        if self._stale < self.confirm:
            diag.imu_too_old += 1
            return []
        diag.imu_too_old -= self.confirm - 1  # they were the new timeline
        diag.imu_step_overlap += self.confirm - 1
        self._stale = 0
        step = newest - t
        if step > self.max_jump_ns:
            return self._jump(t, reading, step, "back", diag)
        # time cannot go back: the driver's clock stepped. Re-time the stream so that it goes
        # on one sample period after the newest sample (the samples meant to continue it).
        times = log.times
        period = int(times[-1] - times[-2]) if times.shape[0] >= 2 else self.max_reorder_ns
        shift = step + max(period, 1)
        self._offset_ns += shift
        diag.clock_steps += 1
        log_event(diag, "clock_step", f"{self.name}: clock stepped {step * 1e-9:.3f} s back at "
                  f"{t} ns: the stamps from here on are re-timed by +{shift * 1e-9:.3f} s",
                  logging.WARNING)
        return [Intake(Verdict.APPEND, t + shift, reading)]

    def _jump(self, t: int, reading: list[float], size_ns: int, way: str,
              diag: Any) -> list[Intake]:
        """A jump beyond time.max_time_jump_s: counted, logged, a new timeline (reset)."""
        diag.time_jumps += 1
        log_event(diag, "time_jump", f"{self.name}: clock jumped {size_ns * 1e-9:.3f} s {way} "
                  f"at {t} ns (beyond time.max_time_jump_s): reset", logging.WARNING)
        self.reset()
        return [Intake(Verdict.JUMP, t, reading)]

    def check_batch(self, log: ImuLog, stamps: np.ndarray, readings: np.ndarray, diag: Any,
                    receive_ns: np.ndarray | None = None) -> bool:
        """True (and the batch counted as received, its gaps counted) when every sample would
        be a plain APPEND with nothing to flag: finite, in range, no spike, not stuck or on a
        line, strictly increasing, newer than the stored ones, no jump or long gap. False
        leaves everything untouched: feed the samples one by one."""
        newest = log.newest
        if newest is None or self._held is not None or self._step_held or \
                not np.isfinite(readings).all():
            return False
        m = stamps.shape[0]
        gaps = np.empty(m, dtype=np.int64)
        gaps[0] = stamps[0] - newest
        np.subtract(stamps[1:], stamps[:-1], out=gaps[1:])
        gap_max = int(gaps.max())
        if int(gaps.min()) <= 0 or gap_max > self.max_jump_ns:
            return False
        ck = self.checks
        if ck.enabled:
            if gap_max > self.max_gap_ns or len(log) < 2:
                return False
            # per axis: gyro x, y, z then accel x, y, z against their limits, in few calls
            if (np.abs(readings).max(axis=0) > self._range_limits).any():
                return False
            ext = np.concatenate([log.readings[-2:], readings])
            step = np.abs(ext[2:] - ext[1:-1])  # from the newest stored sample on
            if (step.max(axis=0) > self._spike_limits).any():
                return False
            if (step == 0.0).reshape(m, 2, 3).all(axis=2).any():  # a sensor's reading repeated
                return False
            text = np.concatenate([log.times[-2:], stamps])
            w = ((text[1:-1] - text[:-2]) / (text[2:] - text[:-2]))[:, None]
            mid = (1.0 - w) * ext[:-2] + w * ext[2:]
            on = np.abs(ext[1:-1] - mid) <= ck.collinear_tolerance * (1.0 + np.abs(ext[1:-1]))
            if on.reshape(m, 2, 3).all(axis=2).any():
                return False
            if receive_ns is not None:  # no clock step in it, the recorder delay followed
                if self._lag_ns is None:
                    return False
                lag = self._lag_ns
                for d in (stamps - np.asarray(receive_ns, dtype=np.int64)).tolist():
                    if abs(d - lag) > self.clock_step_min_ns:
                        return False
                    lag += (d - lag) // 64
                self._lag_ns = lag
        diag.imu_received += stamps.shape[0]
        long = gaps > self.max_gap_ns
        if long.any():
            diag.imu_gaps += int(long.sum())
            diag.max_imu_gap_s = max(diag.max_imu_gap_s, float(gaps.max()) * 1e-9)
        self._stale = 0
        self._stuck = self._collinear = 0
        return True


def imu_batch(stamps_ns: np.ndarray, angular_velocity: np.ndarray, linear_acceleration: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
    """Checked arrays of a batch of IMU samples: (stamps (N,) int64 ns, readings (N, 6) gyro
    then accel); InputError on wrong shapes."""
    t = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
    w = np.asarray(angular_velocity, dtype=float)
    a = np.asarray(linear_acceleration, dtype=float)
    if w.shape != (t.shape[0], 3) or a.shape != (t.shape[0], 3):
        raise InputError(f"IMU batch: expected angular_velocity and linear_acceleration of shape "
                         f"({t.shape[0]}, 3) for {t.shape[0]} stamps, got {w.shape} and {a.shape}")
    return t, np.concatenate([w, a], axis=1)


def samples_of(stamps: np.ndarray, readings: np.ndarray,
               receive_ns: np.ndarray | None = None) -> list[ImuSample]:
    """The batch as ImuSample records (the per-sample path); receive_ns (N,) their log times."""
    if receive_ns is None:
        return [ImuSample(int(t), r[:3], r[3:]) for t, r in zip(stamps.tolist(), readings)]
    return [ImuSample(int(t), r[:3], r[3:], "imu", int(rx))
            for t, r, rx in zip(stamps.tolist(), readings, np.asarray(receive_ns).tolist())]


def interpolate(t0: int, r0: np.ndarray, t1: int, r1: np.ndarray, t: int) -> np.ndarray:
    """Linear interpolation of readings (6,) between stamps t0 < t1 at t."""
    w = (t - t0) / (t1 - t0)
    return (1.0 - w) * r0 + w * r1


class ResultArchive:
    """The update results of the records the history let go, kept as columns (kind and
    outcome codes, stamp, NIS, dof, normalized innovation: about 45 bytes a result instead of a
    few hundred as objects). Results collect in a short list and move into column chunks
    ``chunk`` at a time; :meth:`results` gives them back as UpdateResults, equal to those
    archived, in order."""

    def __init__(self, chunk: int = 4096) -> None:
        self.chunk = chunk
        self._pending: list[UpdateResult] = []
        self._chunks: list[tuple[np.ndarray, ...]] = []
        self._kinds: list[str] = []  # code -> kind
        self._codes: dict[str, int] = {}
        self._count = 0

    def __len__(self) -> int:
        return self._count

    def append(self, result: UpdateResult) -> None:
        self._pending.append(result)
        self._count += 1
        if len(self._pending) >= self.chunk:
            self._pack()

    def extend(self, results: list[UpdateResult]) -> None:
        self._pending.extend(results)
        self._count += len(results)
        if len(self._pending) >= self.chunk:
            self._pack()

    def _code(self, kind: str) -> int:
        code = self._codes.get(kind)
        if code is None:
            code = self._codes[kind] = len(self._kinds)
            self._kinds.append(kind)
        return code

    def _pack(self) -> None:
        """Move the pending results into one chunk of columns."""
        rs, self._pending = self._pending, []
        n = len(rs)
        width = max(len(r.innovation) for r in rs)
        inn = np.full((n, width), np.nan)
        lengths = np.zeros(n, dtype=np.int8)
        for i, r in enumerate(rs):
            if r.innovation:
                inn[i, :len(r.innovation)] = r.innovation
                lengths[i] = len(r.innovation)
        self._chunks.append((
            np.array([self._code(r.kind) for r in rs], dtype=np.int8),
            np.array([r.stamp_ns for r in rs], dtype=np.int64),
            np.array([int(r.outcome) for r in rs], dtype=np.int8),
            np.array([r.nis for r in rs], dtype=float),
            np.array([r.dof for r in rs], dtype=np.int16),
            lengths, inn))

    def results(self) -> list[UpdateResult]:
        """Every archived result, oldest first."""
        out: list[UpdateResult] = []
        outcomes = {int(o): o for o in Outcome}
        for kind, stamp, outcome, nis, dof, lengths, inn in self._chunks:
            rows = inn.tolist()
            for k, t, o, v, d, m, row in zip(kind.tolist(), stamp.tolist(), outcome.tolist(),
                                              nis.tolist(), dof.tolist(), lengths.tolist(), rows):
                out.append(UpdateResult(self._kinds[k], t, outcomes[o], v, d, tuple(row[:m])))
        return out + self._pending


@dataclass(frozen=True, slots=True)
class Aux:
    """Bookkeeping that must rewind with the state: consecutive rejections of absolute
    measurements, accepted absolute updates since (re)initialization, the time of the last
    pseudo-update and of the last accepted absolute update (int ns), and the consistency
    bookkeeping (:class:`Health`)."""

    rejections_in_row: int
    absolute_updates: int
    last_pseudo_ns: int
    last_absolute_ns: int
    health: Health = Health()


@dataclass(slots=True)
class Record:
    """One processed segment (t0, t1]: the propagation block (None for the initial record),
    the readings (N+1, 6) at t0 and at each block stamp, the state after the updates at t1,
    the aux at both ends, which block stamps are IMU epochs, and the update results."""

    t0: int
    t1: int
    start: State
    start_aux: Aux
    block: PropagationBlock | None
    readings: np.ndarray
    end: State
    end_aux: Aux
    epoch_mask: np.ndarray
    results: list[UpdateResult] = field(default_factory=list)


@dataclass(slots=True)
class Entry:
    """A measurement in the log: stamp (int ns), arrival order, kind, and the record."""

    stamp_ns: int
    seq: int
    kind: str
    payload: Any


class MeasurementLog:
    """Absolute measurements sorted by (stamp, arrival), kept while they may be re-applied."""

    def __init__(self) -> None:
        self.entries: list[Entry] = []
        self._keys: list[tuple[int, int]] = []
        self._seq = 0

    def add(self, stamp_ns: int, kind: str, payload: Any) -> Entry:
        """Insert in time order (stable for equal stamps)."""
        entry = Entry(int(stamp_ns), self._seq, kind, payload)
        self._seq += 1
        key = (entry.stamp_ns, entry.seq)
        i = bisect.bisect_right(self._keys, key)
        self._keys.insert(i, key)
        self.entries.insert(i, entry)
        return entry

    def first_after(self, stamp_ns: int) -> int:
        """Index of the first entry with stamp > stamp_ns."""
        return bisect.bisect_right(self._keys, (int(stamp_ns), 1 << 62))

    def prune_through(self, stamp_ns: int) -> None:
        """Drop entries with stamp <= stamp_ns (they can never be re-applied)."""
        i = self.first_after(stamp_ns)
        if i:
            del self.entries[:i]
            del self._keys[:i]

    def clear(self) -> None:
        self.entries.clear()
        self._keys.clear()

    def __len__(self) -> int:
        return len(self.entries)
