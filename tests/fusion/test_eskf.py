"""The streaming ESKF: rewind and replay, the N/A path, IMU faults, gating and reinit, status,
initialization, queries."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy.stats import chi2
import pytest

from da4ad.fusion.dataset import evaluate, run_dataset
from da4ad.fusion.eskf import Eskf
from da4ad.fusion.estimator import make_estimator
from da4ad.core.so3 import quaternion_from_rotation, rotation_from_quaternion, yaw_of
from da4ad.fusion.synthetic import SyntheticVisualOptions
from da4ad.fusion.updaters import Outcome
from da4ad.fusion.updaters.visual import PreparedPose2
from da4ad.io.errors import InputError
from da4ad.io.records import FilterStatus, GnssFix, ImuSample, VisualMeasurement
from fusion_testkit import drive_dataset, matched_config

CLEAN = SyntheticVisualOptions(na_fraction=0.0, outliers=0)


@pytest.fixture(scope="module")
def drive():
    return drive_dataset(12.0, seed=11, visual=SyntheticVisualOptions(na_fraction=0.1, outliers=2))


def feed_all(f: Eskf, imu, visual, delay_ns=0):
    """Feed IMU and measurements in arrival order (measurement at stamp + delay)."""
    j = 0
    for s in imu:
        while j < len(visual) and visual[j].stamp_ns + delay_ns < s.stamp_ns:
            f.feed_visual(visual[j])
            j += 1
        f.feed_imu(s)
    for m in visual[j:]:
        f.feed_visual(m)
    f.flush()


def run_clip(ds, imu, visual=None, cfg=None):
    """An Eskf fed ``imu`` and the measurements (default: the dataset's) up to the last sample;
    returns the filter and its outputs."""
    f = Eskf(cfg or matched_config(), ds.height_map)
    outs = []
    f.add_callback(outs.append)
    vis = ds.visual if visual is None else visual
    feed_all(f, imu, [m for m in vis if m.stamp_ns < imu[-1].stamp_ns])
    return f, outs


def same_state(a, b, tol=1e-9):
    np.testing.assert_allclose(a.position, b.position, atol=tol)
    np.testing.assert_allclose(a.velocity, b.velocity, atol=tol)
    np.testing.assert_allclose(rotation_from_quaternion(a.orientation),
                               rotation_from_quaternion(b.orientation), atol=tol)
    np.testing.assert_allclose(a.covariance, b.covariance, atol=tol, rtol=1e-7)


def test_one_output_per_imu_epoch_and_accuracy(drive):
    ds, _ = drive
    f = Eskf(matched_config(), ds.height_map)
    res = run_dataset(f, ds)
    stamps = np.array([o.stamp_ns for o in res.outputs])
    assert np.all(np.diff(stamps) > 0)
    after_init = sum(1 for s in ds.imu if s.stamp_ns > stamps[0] - 1)
    assert len(res.outputs) == after_init == res.diagnostics.epochs
    ev = evaluate(res.outputs, ds.truth, start_ns=stamps[0] + int(2e9))
    assert ev.horizontal_rms < 0.05  # the measurements' own noise is ~0.05 / 0.03 m
    assert res.diagnostics.visual_not_available > 0
    assert res.diagnostics.accepted["visual"] > 80


ERROR_STATE = {"error_state": {"enabled": True, "correlated_fraction": [0.5, 0.4, 0.6],
                               "correlation_time_s": 0.8}}


@pytest.mark.parametrize("error_state", [False, True])
def test_lagged_measurements_give_the_in_order_result(drive, error_state):
    """80 ms late DA4AD results rewind the history and re-propagate: the final estimate and
    the history equal in-order processing (also with DA4AD's error in the state)."""
    ds, _ = drive
    imu, vis = ds.imu[:1600], [m for m in ds.visual if m.stamp_ns < ds.imu[1600].stamp_ns]
    cfg = matched_config(propagation={"batch_size": 4},
                         visual=ERROR_STATE if error_state else {})
    in_order = Eskf(cfg, ds.height_map)
    feed_all(in_order, imu, vis, delay_ns=0)
    lagged = Eskf(cfg, ds.height_map)
    feed_all(lagged, imu, vis, delay_ns=int(0.08e9))
    assert lagged.diagnostics.rewinds > 50
    assert lagged.diagnostics.reprocessed_samples > 500
    same_state(in_order.latest(), lagged.latest())
    for back_ms in (5, 37, 500, 1500):
        t = imu[-1].stamp_ns - int(back_ms * 1e6)
        same_state(in_order.state_at(t), lagged.state_at(t))
    a = [(r.kind, r.stamp_ns, r.outcome) for r in in_order.update_results()]
    b = [(r.kind, r.stamp_ns, r.outcome) for r in lagged.update_results()]
    assert a == b
    assert in_order.diagnostics.accepted == lagged.diagnostics.accepted
    if error_state:
        a, b = in_order._records[-1].end, lagged._records[-1].end
        assert in_order.dim == 18 and np.abs(a.ce).max() > 1e-4  # estimated, not idle
        np.testing.assert_allclose(a.ce, b.ce, atol=1e-9)
        np.testing.assert_allclose(a.P, b.P, atol=1e-9, rtol=1e-7)


def test_not_available_means_predict_only(drive):
    """An N/A result is counted and changes nothing: same as not sending it at all."""
    ds, _ = drive
    imu = ds.imu[:1200]
    clean = [m for m in ds.visual if m.available and m.stamp_ns < imu[-1].stamp_ns]
    gap = (imu[400].stamp_ns, imu[1000].stamp_ns)
    with_na = [VisualMeasurement.unavailable(m.stamp_ns, m.prior, "N/A")
               if gap[0] <= m.stamp_ns < gap[1] else m for m in clean]
    without = [m for m in clean if not gap[0] <= m.stamp_ns < gap[1]]
    a = Eskf(matched_config(), ds.height_map)
    feed_all(a, imu, with_na)
    b = Eskf(matched_config(), ds.height_map)
    feed_all(b, imu, without)
    same_state(a.latest(), b.latest(), tol=0)
    n_na = sum(1 for m in with_na if not m.available)
    assert n_na >= 25
    assert a.diagnostics.visual_not_available == n_na
    assert a.diagnostics.accepted["visual"] == b.diagnostics.accepted["visual"]


def test_duplicate_out_of_order_and_nan_imu_samples(drive):
    ds, _ = drive
    imu = ds.imu[:1000]
    vis = [m for m in ds.visual if m.stamp_ns < imu[-1].stamp_ns]
    ref = Eskf(matched_config(), ds.height_map)
    feed_all(ref, imu, vis)

    shuffled = list(imu)
    for k in range(300, 900, 50):  # swap neighbours: the later one arrives first
        shuffled[k], shuffled[k + 1] = shuffled[k + 1], shuffled[k]
    noisy = []
    for k, s in enumerate(shuffled):
        noisy.append(s)
        if k % 97 == 0:
            noisy.append(s)  # duplicate
        if k % 131 == 0:
            noisy.append(ImuSample(s.stamp_ns + 1, np.array([np.nan, 0.0, 0.0]),
                                   s.linear_acceleration))
    f = Eskf(matched_config(propagation={"batch_size": 2}), ds.height_map)
    feed_all(f, noisy, vis)
    d = f.diagnostics
    assert d.imu_duplicates == len(range(0, 1000, 97))
    assert d.imu_nonfinite == len(range(0, 1000, 131))
    assert d.imu_out_of_order == len(range(300, 900, 50))
    assert d.rewinds > 0
    same_state(ref.latest(), f.latest())


def feed_batched(f: Eskf, imu, visual, delay_ns=0):
    """As feed_all, with the IMU samples between two measurement arrivals as one batch."""
    j, batch = 0, []

    def push():
        if batch:
            f.feed_imu_batch(np.array([s.stamp_ns for s in batch]),
                             np.array([s.angular_velocity for s in batch]),
                             np.array([s.linear_acceleration for s in batch]))
            batch.clear()

    for s in imu:
        while j < len(visual) and visual[j].stamp_ns + delay_ns < s.stamp_ns:
            push()
            f.feed_visual(visual[j])
            j += 1
        batch.append(s)
    push()
    for m in visual[j:]:
        f.feed_visual(m)
    f.flush()


def test_imu_batches_give_the_per_sample_result(drive):
    """Arrays of IMU samples (clean batches in one step; batches with a NaN, a duplicate or an
    out-of-order sample sample by sample) give the outputs and counters of feed_imu calls (all
    but the rewind counts: the processing runs at other moments)."""
    ds, _ = drive
    imu = list(ds.imu[:1400])
    imu[700], imu[701] = imu[701], imu[700]  # one late sample
    imu.insert(900, imu[899])  # one duplicate
    imu.insert(1000, ImuSample(imu[999].stamp_ns + 1, np.array([np.nan, 0.0, 0.0]),
                               imu[999].linear_acceleration))
    imu = imu[:600] + imu[640:]  # a 0.2 s gap
    vis = [m for m in ds.visual if m.stamp_ns < imu[-1].stamp_ns]
    runs = []
    for feed in (feed_all, feed_batched):
        f = Eskf(matched_config(), ds.height_map)
        outs = []
        f.add_callback(outs.append)
        feed(f, imu, vis, delay_ns=30_000_000)
        runs.append((f, outs))
    (a, oa), (b, ob) = runs
    assert [o.stamp_ns for o in oa] == [o.stamp_ns for o in ob] and len(oa) > 1000
    for x, y in zip(oa[::50] + oa[-1:], ob[::50] + ob[-1:]):
        same_state(x, y)
    da, db = a.diagnostics.as_dict(), b.diagnostics.as_dict()
    for key in ("rewinds", "reprocessed_samples"):  # batches are processed at other moments
        da.pop(key), db.pop(key)
    assert da == db
    assert da["imu_gaps"] == 1 and da["imu_duplicates"] == 1 and da["imu_nonfinite"] == 1
    assert da["imu_out_of_order"] == 1
    with pytest.raises(InputError, match=r"shape \(3, 3\)"):
        b.feed_imu_batch(np.arange(3), np.zeros((3, 3)), np.zeros((2, 3)))


def test_imu_log_extend_grows_and_keeps_order():
    """Batches appended past the capacity (live samples moved, arrays doubled) read back as
    the samples given; pruning then extending keeps the order."""
    from da4ad.fusion.history import ImuLog

    log = ImuLog(capacity=8)
    t = np.arange(1, 31, dtype=np.int64) * 5_000_000
    r = np.arange(30 * 6, dtype=float).reshape(30, 6)
    log.extend(t[:5], r[:5])
    log.append(int(t[5]), r[5].tolist())
    log.extend(t[6:20], r[6:20])  # past the capacity: grows
    log.prune_before(int(t[10]))  # keeps the last sample before it
    log.extend(t[20:], r[20:])
    np.testing.assert_array_equal(log.times, t[9:])
    np.testing.assert_array_equal(log.readings, r[9:])
    assert log.newest == int(t[-1]) and log.oldest == int(t[9])


def test_imu_gap_is_bridged_and_counted(drive):
    ds, _ = drive
    imu = ds.imu[:600] + ds.imu[640:1200]  # 0.2 s without IMU
    vis = [m for m in ds.visual if m.stamp_ns < imu[-1].stamp_ns]
    f = Eskf(matched_config(), ds.height_map)
    feed_all(f, imu, vis)
    d = f.diagnostics
    assert d.imu_gaps == 1
    assert d.max_imu_gap_s == pytest.approx(0.205, abs=1e-6)
    state = f.latest()
    assert state is not None and np.isfinite(state.covariance).all()
    ev = evaluate([state], ds.truth)
    assert ev.horizontal_rms < 0.2


def test_time_jump_resets_and_reinitializes(drive):
    ds, _ = drive
    jump = int(30e9)
    first = ds.imu[:400]
    later = [dataclasses.replace(s, stamp_ns=s.stamp_ns + jump) for s in ds.imu[400:900]]
    vis_first = [m for m in ds.visual if m.stamp_ns < first[-1].stamp_ns]
    vis_later = [dataclasses.replace(m, stamp_ns=m.stamp_ns + jump) for m in ds.visual
                 if ds.imu[400].stamp_ns < m.stamp_ns < ds.imu[899].stamp_ns]
    f = Eskf(matched_config(), ds.height_map)
    feed_all(f, first, vis_first)
    assert f.latest() is not None
    f.feed_imu(later[0])
    assert f.diagnostics.time_jumps == 1
    assert f.latest() is None  # back to NOT_INIT
    feed_all(f, later[1:], vis_later)
    assert f.diagnostics.initializations == 2
    assert f.latest().stamp_ns == later[-1].stamp_ns
    # A sample from before the history is dropped, not a crash.
    f.feed_imu(dataclasses.replace(later[50], stamp_ns=later[50].stamp_ns + 7))
    assert f.diagnostics.imu_too_old == 1
    assert f.latest() is not None
    # A clock that jumps back for good: after a few stale samples, a reset.
    for s in first[:12]:
        f.feed_imu(s)
    assert f.diagnostics.time_jumps == 2
    assert f.latest() is None


def test_outliers_rejected_and_reinit_after_a_map_jump(drive):
    ds, _ = drive
    f = Eskf(matched_config(), ds.height_map)
    res = run_dataset(f, ds)
    rejected = {r.stamp_ns for r in res.update_results
                if r.kind == "visual" and r.outcome == Outcome.REJECTED}
    outlier_stamps = {ds.visual[i].stamp_ns for i in ds.outlier_indices}
    assert outlier_stamps <= rejected
    assert len(rejected) <= len(outlier_stamps) + 1

    # From 6 s on the measurements are 15 m off (a map jump): rejected 10 times, then reinit.
    t_jump = ds.imu[0].stamp_ns + int(6e9)
    shifted = [dataclasses.replace(m, prior=m.prior + np.array([15.0, 0.0, 0.0]))
               if m.stamp_ns >= t_jump else m for m in ds.visual]
    g, outs = run_clip(ds, ds.imu[:2000], shifted)
    assert g.diagnostics.reinitializations == 1
    truth_pos, _ = ds.truth.at(np.array([outs[-1].stamp_ns]))
    assert abs(outs[-1].position[0] - truth_pos[0, 0] - 15.0) < 0.3  # follows the new map
    statuses = [o.status for o in outs if o.stamp_ns > t_jump + int(1.2e9)]
    assert FilterStatus.NOT_STABLE in statuses[:5]


def test_status_progression_and_degradation(drive):
    ds, _ = drive
    cfg = matched_config(height={"enabled": False}, nonholonomic={"enabled": False})
    assert Eskf(cfg, ds.height_map).latest() is None
    t_gap = ds.imu[0].stamp_ns + int(6e9)
    # No measurement after 6 s: 6 s of pure inertial drift.
    f, outs = run_clip(ds, ds.imu, [m for m in ds.visual if m.stamp_ns < t_gap], cfg)
    status = np.array([int(o.status) for o in outs])
    t = np.array([o.stamp_ns for o in outs])
    assert status[0] == FilterStatus.NOT_STABLE
    assert np.all(status[(t > outs[0].stamp_ns + int(1e9)) & (t < t_gap)] == FilterStatus.VALID)
    assert status[-1] < FilterStatus.VALID


def test_state_at_between_epochs_and_limits(drive):
    ds, _ = drive
    f, outs = run_clip(ds, ds.imu[:800])
    a, b = ds.imu[700].stamp_ns, ds.imu[701].stamp_ns
    mid = f.state_at((a + b) // 2)
    sa, sb = f.state_at(a), f.state_at(b)
    assert mid.stamp_ns == (a + b) // 2
    np.testing.assert_allclose(mid.position, 0.5 * (sa.position + sb.position), atol=1e-4)
    assert np.all(np.diag(sa.covariance)[:3] <= np.diag(mid.covariance)[:3] + 1e-15)
    last = f.latest()
    assert f.state_at(last.stamp_ns + int(0.1e9)).stamp_ns == last.stamp_ns + int(0.1e9)
    with pytest.raises(InputError, match="max_extrapolation_s"):
        f.state_at(last.stamp_ns + int(1e9))
    with pytest.raises(InputError, match="history"):
        f.state_at(ds.imu[0].stamp_ns + 10)
    with pytest.raises(InputError, match="shape"):
        f.feed_imu(ImuSample(b + 10**9, np.zeros(2), np.zeros(3)))


def test_static_alignment_at_the_start(drive):
    """The drive starts at rest: roll / pitch from gravity, gyro bias from the mean rate. Three
    DA4AD fixes over 0.2 s cannot prove the car slower than static_max_speed (cruising straight
    looks the same to the IMU), so the velocity is their fit, consistent with zero."""
    ds, traj = drive
    f, outs = run_clip(ds, ds.imu[:100])
    first = outs[0]
    R = rotation_from_quaternion(first.orientation)
    truth = traj.sample(np.array([first.stamp_ns])).rotation.as_matrix()[0]
    tilt = np.arccos(np.clip((np.trace(R.T @ truth) - 1) / 2, -1, 1))
    assert tilt < 0.01  # roll / pitch within ~0.5 deg (yaw from the fix)
    v, Pv = first.velocity[:2], first.covariance[3:5, 3:5]
    assert float(v @ np.linalg.solve(Pv, v)) < chi2.ppf(0.999, 2)  # the truth is at rest
    assert np.linalg.norm(v) < 0.5
    assert np.sqrt(first.covariance[12, 12]) == pytest.approx(
        matched_config().init.sigmas.gyro_bias_static)


def test_in_motion_start_from_two_fixes_and_gnss_heading():
    ds, traj = drive_dataset(20.0, seed=5, visual=CLEAN)
    t0 = ds.imu[0].stamp_ns + int(10e9)  # moving at ~10 m/s
    imu = [s for s in ds.imu if s.stamp_ns >= t0]
    vis = [m for m in ds.visual if m.stamp_ns > t0 + int(0.5e9)]
    f, outs = run_clip(ds, imu[:600], vis)
    s = traj.sample(np.array([outs[0].stamp_ns]))
    assert outs[0].stamp_ns == vis[2].stamp_ns  # initialized at the third consistent fix
    assert np.linalg.norm(outs[0].velocity - s.velocity[0]) < 1.5
    assert np.linalg.norm(outs[-1].velocity - traj.sample(np.array([outs[-1].stamp_ns])).velocity[0]) < 0.2

    g = Eskf(matched_config(), ds.height_map)
    outs = []
    g.add_callback(outs.append)
    tg = np.arange(t0 + int(0.5e9), imu[599].stamp_ns, int(0.2e9))
    sg = traj.sample(tg)
    j = 0
    for smp in imu[:600]:
        while j < len(tg) and tg[j] <= smp.stamp_ns:
            g.feed_gnss(GnssFix(int(tg[j]), sg.position[j], np.eye(3) * 0.01))
            j += 1
        g.feed_imu(smp)
    g.flush()
    assert outs, "a GNSS-only start needs the heading from motion"
    yaw_true = float(yaw_of(traj.sample(np.array([outs[0].stamp_ns])).rotation.as_matrix()[0]))
    yaw_est = float(yaw_of(rotation_from_quaternion(outs[0].orientation)))
    assert abs(math.remainder(yaw_est - yaw_true, 2 * math.pi)) < 0.1
    assert g.diagnostics.accepted["gnss"] > 5


def test_given_initialization(drive):
    ds, traj = drive
    f = Eskf(matched_config(init={"mode": "given"}), ds.height_map)
    feed_all(f, ds.imu[:50], ds.visual[:3])
    assert f.latest() is None  # given mode ignores fixes
    s = traj.sample(np.array([ds.imu[49].stamp_ns]))
    with pytest.raises(InputError, match="covariance"):
        f.initialize(int(s.t_ns[0]), s.position[0], s.rotation.as_quat()[0],
                     covariance=np.eye(4))
    f.initialize(int(s.t_ns[0]), s.position[0], quaternion_from_rotation(
        s.rotation.as_matrix()[0]), s.velocity[0])
    feed_all(f, ds.imu[50:400], [m for m in ds.visual
                                 if ds.imu[50].stamp_ns < m.stamp_ns < ds.imu[399].stamp_ns])
    out = f.latest()
    assert evaluate([out], ds.truth).horizontal_rms < 0.1


def test_estimated_gravity_runs_the_18_state_filter(drive):
    ds, _ = drive
    cfg = matched_config(propagation={"estimate_gravity": True, "gravity": 9.78})  # 2.7 cm/s^2 off
    f, outs = run_clip(ds, ds.imu[:1600], cfg=cfg)
    assert f.dim == 18 and outs[-1].covariance.shape == (15, 15)
    ev = evaluate(outs, ds.truth, start_ns=outs[0].stamp_ns + int(2e9))
    assert ev.horizontal_rms < 0.05
    g = f._records[-1].end.g
    assert abs(np.linalg.norm(g) - 9.80665) < abs(9.78 - 9.80665)  # pulled towards the truth


def test_error_state_with_estimated_gravity_and_a_given_start(drive):
    """Gravity and DA4AD's error together: 21 error states, 15 x 15 outputs; a given 15 x 15
    start covariance gets both blocks at their priors; a reinitialization restarts DA4AD's
    error at zero with its stationary covariance; the smoother refuses the option."""
    ds, traj = drive
    cfg = matched_config(init={"mode": "given"}, propagation={"estimate_gravity": True},
                         visual=ERROR_STATE)
    f = Eskf(cfg, ds.height_map)
    s = traj.sample(np.array([ds.imu[49].stamp_ns]))
    feed_all(f, ds.imu[:50], [])
    P15 = np.eye(15) * 0.01
    f.initialize(int(s.t_ns[0]), s.position[0], s.rotation.as_quat()[0], s.velocity[0], P15)
    start = f._records[0].end
    assert f.dim == 21 and start.P.shape == (21, 21) and np.all(start.ce == 0.0)
    np.testing.assert_allclose(np.diag(start.P)[15:18], 0.02 ** 2)  # gravity_sigma
    np.testing.assert_allclose(np.diag(start.P)[18:], 1.0)  # unit variance
    P18 = np.eye(18) * 0.02  # with gravity, without DA4AD's block: that block at its prior
    f18 = Eskf(cfg, ds.height_map)
    f18.initialize(int(s.t_ns[0]), s.position[0], s.rotation.as_quat()[0], s.velocity[0], P18)
    P = f18._records[0].end.P
    np.testing.assert_allclose(P[:18, :18], P18)
    np.testing.assert_allclose(P[18:, 18:], np.eye(3))
    feed_all(f, ds.imu[50:1200], [m for m in ds.visual
                                  if ds.imu[50].stamp_ns < m.stamp_ns < ds.imu[1199].stamp_ns])
    out = f.latest()
    assert out.covariance.shape == (15, 15)
    assert evaluate([out], ds.truth).horizontal_rms < 0.1
    end = f._records[-1].end
    moved, _ = f._reinit_from(end, PreparedPose2(end.stamp_ns, np.array([*end.p[:2], 0.3]),
                                              np.eye(3) * 0.01, ds.visual[0], np.eye(3)))
    assert np.all(moved.ce == 0.0)
    np.testing.assert_allclose(moved.P[:2, :2], np.eye(2) * 1.01)  # R + G G^T: the whole error
    np.testing.assert_allclose(moved.P[18:, 18:], np.eye(3))
    assert np.abs(moved.P[18:, :18]).max() == 0.0
    with pytest.raises(InputError, match="visual.error_state"):
        make_estimator(matched_config(estimator="smoother", visual=ERROR_STATE), ds.height_map)
