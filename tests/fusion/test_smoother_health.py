"""The smoother's health checks and recovery (issue 17): degraded IMU steps preintegrated with
the inflated noise, rejection streaks capping the status and restarting the window, divergence
back to NOT_INIT and a new start, every event logged, and never a diverged state published.

The clips are GNSS + IMU drives from the simulator (1 Hz fixes, no images) replayed with the
``gnss_imu`` preset switched to the smoother (white GNSS errors, the receiver's antenna lever
arm), the real car's case among them: IMU drop-outs filled by a driver's straight line."""

from __future__ import annotations

import heapq
import logging
from functools import lru_cache

import gtsam
import numpy as np
import pytest

from da4ad.fusion.config import FusionConfig, load_fusion_config
from da4ad.fusion.dataset import Dataset, Truth, evaluate, run_dataset
from da4ad.fusion.history import ImuLog
from da4ad.fusion.smoother import FixedLagSmoother
from da4ad.fusion.state import IDX_V, State
from da4ad.io.config import deep_merge, packaged_config
from da4ad.io.errors import InputError
from da4ad.io.records import FilterStatus, FusedState, ImuSample
from da4ad.sim.gnss import GnssConfig, simulate_gnss
from da4ad.sim.imu import ImuNoise, simulate_imu_arrays
from fusion_testkit import ConstantTwist, G_WORLD, errors, gnss_imu_drive, silent, trajectory

SEED = 3
ANTENNA = (0.0, 0.0, 1.5)  # m, the simulated receiver's antenna in the body frame
DROPOUTS = ((23.0, 26.0), (30.0, 33.0))  # s: 3 s drop-outs into a turn and an S-bend


def smoother_config(**overrides: object) -> FusionConfig:
    """gnss_imu.yaml with the smoother (which models the GNSS error as white)."""
    base = {"estimator": "smoother",
            "gnss": {"error_state": {"enabled": False}, "lever_arm": list(ANTENNA)}}
    return load_fusion_config(packaged_config("fusion/gnss_imu.yaml"),
                              overrides=deep_merge(base, overrides))


@lru_cache(maxsize=4)
def gnss_clip(clip_s: float, filled: tuple[tuple[float, float], ...] = (),
              outage: tuple[float, float] | None = None) -> tuple[Dataset, int]:
    """The first ``clip_s`` seconds of a 60 s simulated drive (fusion_testkit.gnss_imu_drive: 1 Hz
    GNSS) with the IMU stretches ``filled`` (s from the start) interpolated and no fixes in
    ``outage``. Returns the dataset and the drive's start (ns)."""
    ds, traj, _ = gnss_imu_drive(60.0, SEED, interpolated=filled, until_s=clip_s, outage=outage)
    return ds, traj.start_ns


def event_stamps(diag, kind: str) -> list[int]:
    return [e["stamp_ns"] for e in diag.event_log if e["kind"] == kind]


@pytest.mark.slow
def test_filled_dropouts_with_sparse_fixes_never_lose_the_smoother(caplog):
    ds, start = gnss_clip(45.0, DROPOUTS)
    caplog.set_level(logging.WARNING, logger="da4ad.fusion")
    r = run_dataset(FixedLagSmoother(smoother_config()), ds)
    d = r.diagnostics
    assert d.imu_interpolated > 2 * 500 and d.events["imu_interpolated"] == 2  # 600 samples each
    assert any("straight line" in m for m in caplog.messages)
    assert d.divergence_resets == 0 and d.full_reinitializations == 0 and d.initializations == 1
    t, err, std, status = errors(r.outputs, ds.truth)
    assert np.all(np.diff(t) > 0) and len(t) == sum(1 for s in ds.imu if s.stamp_ns >= t[0])
    assert evaluate(r.outputs, ds.truth).horizontal_rms < 2.0
    assert silent(err, std, status) <= 0.005
    for _, end in DROPOUTS:  # back under 3 sigma within 10 s of each drop-out's end
        later = (t > start + int((end + 10.0) * 1e9)) & (t < start + int((end + 12.0) * 1e9))
        assert later.any() and (err[later] < np.maximum(3 * std[later], 0.5)).all()


@pytest.mark.slow
def test_a_rejection_streak_caps_the_status_and_restarts_the_window(caplog):
    """Without the intake's checks the filled samples count as good data (the smoother of the
    real car): GNSS fixes are rejected in a row, the status is capped, and the recovery's new
    window (position, velocity, tilt and yaw re-anchored) holds."""
    ds, start = gnss_clip(45.0, DROPOUTS)
    caplog.set_level(logging.INFO, logger="da4ad.fusion")
    r = run_dataset(FixedLagSmoother(smoother_config(imu_checks={"enabled": False})), ds)
    d = r.diagnostics
    assert d.imu_interpolated == 0 and d.recoveries >= 1 and d.divergence_resets == 0
    assert d.events["rejection_streak"] >= 1 and d.events["recovery"] == d.recoveries
    assert any("rejected in a row" in m and "status capped" in m for m in caplog.messages)
    assert any("window restarted from a re-anchored position, velocity" in m
               for m in caplog.messages)
    assert d.status_changes == d.events["status"] >= 3
    assert sum("smoother: status" in m for m in caplog.messages) == d.status_changes
    t, err, std, status = errors(r.outputs, ds.truth)
    streak, recovery = event_stamps(d, "rejection_streak")[0], event_stamps(d, "recovery")[0]
    assert streak < recovery
    capped = (t >= streak) & (t <= recovery)
    assert capped.any() and (status[capped] == int(FilterStatus.NOT_STABLE)).all()
    assert np.all(np.diff(t) > 0)  # the new window goes on from the recovery, nothing twice
    held = t > recovery + int(3e9)
    assert held.any() and float(np.sqrt(np.mean(err[held] ** 2))) < 2.0
    assert (err[held] < np.maximum(3 * std[held], 0.5)).all()


def feed_until(sm: FixedLagSmoother, ds: Dataset, start: int, stop: int,
               on_chunk=None, chunk_ns: int = int(0.25e9)) -> None:
    """Feed the inputs arriving in [start, stop) in arrival order (IMU first on ties), calling
    ``on_chunk()`` after each ``chunk_ns`` of arrival time."""
    streams = [((s.stamp_ns, 0, s) for s in ds.imu if start <= s.stamp_ns < stop),
               ((g.stamp_ns + ds.gnss_delay_ns, 1, g) for g in ds.gnss
                if start <= g.stamp_ns + ds.gnss_delay_ns < stop)]
    boundary = start + chunk_ns
    for t, kind, item in heapq.merge(*streams, key=lambda e: (e[0], e[1])):
        while on_chunk is not None and t >= boundary:
            on_chunk()
            boundary += chunk_ns
        if kind == 0:
            sm.feed_imu(item)
        else:
            sm.feed_gnss(item)


@pytest.mark.slow
def test_divergence_resets_to_not_init_and_starts_again(caplog):
    """A GNSS outage grows the covariance past reinit.divergence_position_std: back to NOT_INIT
    (nothing of the diverged keyframe's span published), logged, and a new start from the fixes
    after it. latest() / state_at() whose processing ends in the reset answer without an
    IndexError (the keyframes are held back by time.processing_delay_s, so the latest() call
    builds the diverging keyframe)."""
    ds, start = gnss_clip(50.0, outage=(18.0, 40.0))
    cfg = smoother_config(reinit={"divergence_position_std": 3.0},
                          time={"processing_delay_s": 0.5})
    sm = FixedLagSmoother(cfg)
    outs: list[FusedState] = []
    sm.add_callback(outs.append)
    caplog.set_level(logging.INFO, logger="da4ad.fusion")
    seen: list[tuple[FusedState | None, int]] = []

    def ask() -> None:
        before = sm.diagnostics.divergence_resets
        latest = sm.latest()
        if sm.diagnostics.divergence_resets > before:  # this call's processing diverged
            seen.append((latest, before))
            with pytest.raises(InputError, match="not initialized"):
                sm.state_at(int(ds.imu[-1].stamp_ns))

    feed_until(sm, ds, ds.imu[0].stamp_ns, ds.imu[-1].stamp_ns + 1, ask)
    sm.flush()
    d = sm.diagnostics
    assert d.divergence_resets == 1 and d.initializations == 2 and d.recoveries == 0
    assert seen == [(None, 0)]  # the reset happened inside latest(), which said None
    assert d.events["divergence_reset"] == 1 and d.events["initialized"] == 2
    assert any("diverged" in m and "reinit.divergence_position_std" in m and "NOT_INIT" in m
               for m in caplog.messages)
    reset = event_stamps(d, "divergence_reset")[0]
    assert any(e["kind"] == "status" and "-> NOT_INIT" in e["message"] for e in d.event_log)
    t, err, std, status = errors(outs, ds.truth)
    restart = int(t[t > reset][0])
    assert restart > start + int(40e9)  # from fixes after the outage, not before it
    assert not ((t >= reset) & (t < restart)).any()  # nothing published while NOT_INIT
    assert status[t == restart][0] == int(FilterStatus.NOT_STABLE)
    assert silent(err, std, status) <= 0.005
    again = t > restart + int(3e9)
    assert again.any() and float(np.sqrt(np.mean(err[again] ** 2))) < 2.0
    assert sm.latest() is not None and sm.state_at(int(t[-1])).stamp_ns == int(t[-1])


def test_not_started_is_logged_with_its_reason(caplog):
    """IMU without any fix: the smoother keeps waiting and says why, every
    health.not_started_warning_s of data."""
    sm = FixedLagSmoother(smoother_config())
    caplog.set_level(logging.WARNING, logger="da4ad.fusion")
    twist = ConstantTwist(np.zeros(3), np.zeros(3), np.zeros(3), np.eye(3))
    stamps = np.arange(0, int(21.5e9), int(5e6))
    gyro, accel = twist.imu(stamps * 1e-9)
    rng = np.random.default_rng(7)  # a real sensor's noise (identical readings are stuck data)
    sm.feed_imu_batch(stamps, gyro + rng.normal(0.0, 1e-3, gyro.shape),
                      accel + rng.normal(0.0, 1e-2, accel.shape))
    assert sm.latest() is None and sm.diagnostics.events["not_started"] == 2
    assert sum("not initialized after" in m and "no absolute fix yet" in m
               for m in caplog.messages) == 2
    assert len(sm._imu) < 2000  # the IMU log keeps only what a start can use


def test_degraded_steps_are_preintegrated_with_the_inflated_noise():
    """The IMU factor over degraded samples carries scale^2 times the white noise, as the
    ESKF's propagation does (the same scales reach the propagation block)."""
    cfg = smoother_config()
    scale = cfg.imu_checks.degraded_noise_scale
    twist = ConstantTwist(np.array([10.0, 0.0, 0.0]), np.array([0.0, 0.0, 0.1]), np.zeros(3),
                          np.eye(3))
    stamps = np.arange(0, int(0.5e9) + 1, int(5e6))
    gyro, accel = twist.imu(stamps * 1e-9)
    readings = np.concatenate([gyro, accel], axis=1)
    start = FixedLagSmoother(cfg)
    p, v, R = twist.pose(0.0)
    state = State(0, p, v, R, np.zeros(3), np.zeros(3), G_WORLD.copy(), np.eye(15) * 1e-6)

    def segment(scales: np.ndarray):
        log = ImuLog()
        log.extend(stamps, readings, scales)
        start._imu = log
        return start._segment(state, 0, readings[0], int(stamps[-1]))

    n = len(stamps)
    clean = segment(np.ones(n))
    mixed = segment(np.where(np.arange(n) > n // 2, scale, 1.0))
    degraded = segment(np.full(n, scale))
    reference = gtsam.PreintegratedCombinedMeasurements(start._imu_params(scale),
                                                        gtsam.imuBias.ConstantBias())
    mid = 0.5 * (readings[:-1] + readings[1:])
    for j in range(n - 1):
        reference.integrateMeasurement(mid[j, 3:], mid[j, :3], 5e-3)
    np.testing.assert_allclose(degraded.pim.preintMeasCov(), reference.preintMeasCov(),
                               rtol=1e-9, atol=1e-18)
    np.testing.assert_array_equal(segment(np.ones(n)).pim.preintMeasCov(),
                                  clean.pim.preintMeasCov())  # the shared params untouched
    trace = [float(np.trace(s.pim.preintMeasCov()[:9, :9])) for s in (clean, mixed, degraded)]
    assert trace[0] < trace[1] < trace[2] and trace[2] > 1e3 * trace[0]
    pv = [float(np.trace(s.end.P[IDX_V, IDX_V])) for s in (clean, mixed, degraded)]
    assert pv[0] < pv[1] < pv[2]
    # the predicted means do not depend on the noise
    np.testing.assert_allclose(mixed.end.p, clean.end.p)
    np.testing.assert_allclose(mixed.pim.deltaPij(), clean.pim.deltaPij())


@pytest.mark.slow
def test_a_streak_after_max_recoveries_reinitializes_from_the_fixes(caplog):
    """With health.max_recoveries = 0 the first streak is a failed recovery: back to NOT_INIT,
    logged, and a new start at once from the recent fixes (the rejected ones among them)."""
    ds, _ = gnss_clip(45.0, DROPOUTS)
    caplog.set_level(logging.INFO, logger="da4ad.fusion")
    r = run_dataset(FixedLagSmoother(smoother_config(imu_checks={"enabled": False},
                                                     health={"max_recoveries": 0})), ds)
    d = r.diagnostics
    assert d.full_reinitializations == 1 and d.recoveries == 0 and d.initializations == 2
    assert d.events["full_reinit"] == 1 and d.divergence_resets == 0
    assert any(rec.levelno == logging.ERROR and "full re-initialization" in rec.getMessage()
               for rec in caplog.records)
    assert any(e["kind"] == "status" and "-> NOT_INIT" in e["message"] for e in d.event_log)
    reinit = event_stamps(d, "full_reinit")[0]
    restart = event_stamps(d, "initialized")[1]
    assert reinit <= restart < reinit + int(3e9)  # the fixes it kept rejecting start it again
    t, err, std, status = errors(r.outputs, ds.truth)
    assert np.all(np.diff(t) > 0)
    streak = event_stamps(d, "rejection_streak")[0]
    assert (status[(t >= streak) & (t <= restart)] == int(FilterStatus.NOT_STABLE)).all()
    again = t > restart + int(3e9)
    assert again.any() and float(np.sqrt(np.mean(err[again] ** 2))) < 2.0


def test_a_clock_step_back_starts_a_new_imu_log():
    """A backward step beyond time.max_time_jump_s resets: the old samples go with the old
    timeline (the IMU log stays in time order) and the smoother waits for a new start."""
    sm = FixedLagSmoother(smoother_config())
    twist = ConstantTwist(np.array([5.0, 0.0, 0.0]), np.zeros(3), np.zeros(3), np.eye(3))
    rng = np.random.default_rng(11)
    stamps = np.arange(0, int(3e9), int(5e6))
    gyro, accel = twist.imu(stamps * 1e-9)
    noise = rng.normal(0.0, 1e-3, (len(stamps), 6))
    sm.feed_imu_batch(stamps[:200], gyro[:200] + noise[:200, :3], accel[:200] + noise[:200, 3:])
    p, v, R = twist.pose(0.5)
    sm.initialize(int(stamps[100]), p, np.array([0.0, 0.0, 0.0, 1.0]), v)
    assert sm.latest() is not None
    back = stamps[200:] - int(2e9)  # the clock steps 2 s back and goes on from there
    sm.feed_imu_batch(back, gyro[200:] + noise[200:, :3], accel[200:] + noise[200:, 3:])
    d = sm.diagnostics
    assert d.time_jumps == 1 and d.events["time_jump"] == 1
    assert sm.latest() is None  # reset; no fix to start again from
    times = sm._imu.times
    assert len(times) > 0 and np.all(np.diff(times) > 0) and int(times[0]) >= int(back[0])


@pytest.mark.slow
def test_fast_fixes_are_decorrelated_for_the_white_model():
    """5 Hz fixes share the receiver's persistent error: with smoother.gnss_independent_interval_s
    0.5 s (the gnss_imu_smoother preset) each fix counts for 0.4 of an independent one, the
    covariance stays honest (no silent failure) and is wider than the one that takes every fix
    as independent."""
    traj = trajectory(60.0, SEED)
    t, gyro, accel, _ = simulate_imu_arrays(traj, 200.0, ImuNoise(), SEED)
    end = traj.start_ns + int(25e9)
    imu = [ImuSample(int(t[k]), gyro[k], accel[k]) for k in np.flatnonzero(t <= end)]
    fixes = [f for f in simulate_gnss(traj, GnssConfig(enabled=True, rate_hz=5.0,
                                                       outage_rate_per_min=0.0), SEED + 5)
             if f.stamp_ns <= end]
    tt = np.arange(traj.start_ns, end + int(0.01e9), int(0.01e9))
    s = traj.sample(tt)
    ds = Dataset(imu, [], Truth(tt, s.position, s.rotation.as_quat()), gnss=fixes)
    stds = []
    for interval in (0.5, 0.0):  # the gnss_imu_smoother preset's, and every fix independent
        cfg = load_fusion_config(packaged_config("fusion/gnss_imu_smoother.yaml"), overrides={
            "gnss": {"lever_arm": list(ANTENNA)},
            "smoother": {"gnss_independent_interval_s": interval}})
        r = run_dataset(FixedLagSmoother(cfg), ds)
        _, err, std, status = errors(r.outputs, ds.truth)
        stds.append(float(np.median(std[len(std) // 2:])))
        if interval:
            assert silent(err, std, status) <= 0.005
    assert stds[0] > 1.3 * stds[1]


@pytest.mark.slow
def test_a_multipath_jump_is_held_not_reanchored_onto():
    """1 Hz fixes jump 25 m sideways for 12 s (the receiver keeps its covariance): the smoother
    rejects them, sees one constant offset and holds (no recovery before
    health.gnss_jump_hold_s), takes the good fixes back after the jump and keeps the status
    NOT_STABLE for the probation that follows."""
    import dataclasses

    ds, start = gnss_clip(50.0)
    a, b = start + int(15e9), start + int(27e9)
    fixes = [dataclasses.replace(f, position=np.asarray(f.position) + np.array([18.0, -17.0, 0.0]))
             if a <= f.stamp_ns < b else f for f in ds.gnss]
    r = run_dataset(FixedLagSmoother(smoother_config()), dataclasses.replace(ds, gnss=fixes))
    d = r.diagnostics
    assert d.events.get("gnss_jump_hold") == 1 and d.recoveries == 0
    assert d.events.get("reacquired") == 1
    t, err, std, status = errors(r.outputs, ds.truth)
    inside = (t >= a) & (t < b)
    assert err[inside].max() < 0.6 * np.hypot(18.0, -17.0)  # dead-reckoned, not on the jump
    back = event_stamps(d, "reacquired")[0]
    probation = (t >= back) & (t < back + int(20e9))
    assert probation.any() and (status[probation] == int(FilterStatus.NOT_STABLE)).all()
    assert silent(err, std, status) <= 0.005
