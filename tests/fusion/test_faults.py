"""Real sensor faults against the ESKF: each is detected (counted, logged) and survived.

The clips are GNSS + IMU drives from the simulator (no images): the IMU with its noise, the GNSS
receiver at 1 Hz unless said, faults written in the way a driver would deliver them."""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
import pytest

from da4ad.fusion.config import load_fusion_config
from da4ad.fusion.dataset import Dataset, Truth, evaluate, run_dataset
from da4ad.fusion.eskf import Eskf
from da4ad.fusion.synthetic import SyntheticVisualOptions, synthetic_visual
from da4ad.io.config import packaged_config
from da4ad.io.errors import ConfigError, InputError
from da4ad.io.records import FilterStatus, GnssFix, ImuSample
from da4ad.sim.gnss import GnssConfig, simulate_gnss
from da4ad.sim.imu import ImuNoise, simulate_imu_arrays
from fusion_testkit import errors, height_map, silent_share, trajectory
from fusion_testkit import gnss_imu_drive as clip

GNSS_IMU = packaged_config("fusion/gnss_imu.yaml")


@pytest.fixture(scope="module")
def dropouts():
    """The real car's case: 1.5 s accelerometer + gyro drop-outs filled by interpolation while
    driving, 1 Hz GNSS only."""
    return clip(90.0, 3, interpolated=((20.0, 21.5), (40.0, 41.5), (60.0, 61.5)))


def test_interpolated_dropouts_with_sparse_fixes_never_lose_the_filter(dropouts, caplog):
    ds, traj, _ = dropouts
    caplog.set_level(logging.WARNING, logger="da4ad.fusion")
    r = run_dataset(Eskf(load_fusion_config(GNSS_IMU)), ds)
    d = r.diagnostics
    assert d.imu_interpolated > 3 * 250  # the three stretches seen (300 samples each)
    assert d.events["imu_interpolated"] == 3
    assert any("straight line" in m for m in caplog.messages)
    assert d.divergence_resets == 0 and d.full_reinitializations == 0 and d.initializations == 1
    t, err, std, _ = errors(r.outputs, ds.truth)
    assert evaluate(r.outputs, ds.truth).horizontal_rms < 1.5
    for end in (21.5, 41.5, 61.5):  # back under 3 sigma within 10 s of each drop-out's end
        after = (t > traj.start_ns + int((end + 10.0) * 1e9)) & \
            (t < traj.start_ns + int((end + 15.0) * 1e9))
        assert (err[after] < np.maximum(3 * std[after], 0.5)).all()
    assert silent_share(r.outputs, ds.truth) <= 0.005
    # Without the intake checks the same filter trusts the straight lines and loses the car
    # (the failure the checks exist for).
    off = load_fusion_config(GNSS_IMU, overrides={"imu_checks": {"enabled": False}})
    bad = run_dataset(Eskf(off), ds)
    assert evaluate(bad.outputs, ds.truth).horizontal_rms > 3 * evaluate(r.outputs,
                                                                          ds.truth).horizontal_rms


@pytest.mark.parametrize("rate_hz", [1.0, 5.0, 10.0])
def test_gnss_only_start_in_motion_at_every_receiver_rate(rate_hz):
    ds, traj, _ = clip(30.0, 4, rate_hz=rate_hz)
    r = run_dataset(Eskf(load_fusion_config(GNSS_IMU)), ds)
    assert r.diagnostics.initializations == 1 and r.diagnostics.recoveries == 0
    first = r.outputs[0]
    assert (first.stamp_ns - traj.start_ns) * 1e-9 < 10.0  # the car starts moving after 2 s
    assert evaluate(r.outputs, ds.truth).horizontal_rms < 1.0
    assert silent_share(r.outputs, ds.truth) <= 0.005


def test_gnss_only_start_at_rest_from_1hz_fixes(caplog):
    """12 s standing still, then driving, 1 Hz fixes: GNSS cannot give a heading at rest, so the
    filter waits, says why, and starts within a few seconds of the car moving."""
    from da4ad.sim.route import RouteConfig, build_route
    from da4ad.sim.trajectory import DriveConfig, drive

    route = build_route(RouteConfig(length_m=600.0), 4)
    traj = drive(route, DriveConfig(start_still_s=12.0), 5)
    t, g, a, _ = simulate_imu_arrays(traj, 200.0, ImuNoise(), 4)
    keep = t <= traj.start_ns + int(30e9)
    fixes = simulate_gnss(traj, GnssConfig(enabled=True, rate_hz=1.0, outage_rate_per_min=0.0), 9)
    tt = np.arange(traj.start_ns, traj.start_ns + int(30.02e9), int(0.01e9))
    ts = traj.sample(tt)
    ds = Dataset([ImuSample(int(t[k]), g[k], a[k]) for k in np.flatnonzero(keep)], [],
                 Truth(tt, ts.position, ts.rotation.as_quat()),
                 gnss=[f for f in fixes if f.stamp_ns <= tt[-1]])
    caplog.set_level(logging.WARNING, logger="da4ad.fusion")
    r = run_dataset(Eskf(load_fusion_config(GNSS_IMU)), ds)
    assert r.diagnostics.initializations == 1
    assert any("not initialized after 10.0 s" in m and "heading" in m for m in caplog.messages)
    start_s = (r.outputs[0].stamp_ns - traj.start_ns) * 1e-9
    assert 12.0 < start_s < 18.0
    # the fixes' own horizontal error is about 0.8 m RMS (0.5 m white + 0.3 m bias per axis)
    assert evaluate(r.outputs, ds.truth).horizontal_rms < 1.5
    assert silent_share(r.outputs, ds.truth) <= 0.005


def test_start_from_da4ad_alone():
    traj = trajectory(20.0, 5)
    t, g, a, _ = simulate_imu_arrays(traj, 200.0, ImuNoise(), 5)
    cam = np.arange(traj.start_ns + int(0.05e9), traj.end_ns, int(0.1e9))
    s = traj.sample(cam)
    vis = synthetic_visual(cam, s.position, s.rotation.as_matrix(),
                           SyntheticVisualOptions(na_fraction=0.0, outliers=0), seed=6)
    tt = np.arange(traj.start_ns, traj.end_ns, int(0.01e9))
    ts = traj.sample(tt)
    ds = Dataset([ImuSample(int(t[k]), g[k], a[k]) for k in range(len(t))], vis.measurements,
                 Truth(tt, ts.position, ts.rotation.as_quat()), height_map=height_map(traj))
    cfg = load_fusion_config(overrides={"gnss": {"enabled": False}})
    r = run_dataset(Eskf(cfg, ds.height_map), ds)
    assert r.diagnostics.initializations == 1
    assert (r.outputs[0].stamp_ns - traj.start_ns) * 1e-9 < 1.0
    assert evaluate(r.outputs, ds.truth).horizontal_rms < 0.1


def _with_samples(ds: Dataset, edit) -> Dataset:
    imu = list(ds.imu)
    edit(imu)
    return dataclasses.replace(ds, imu=imu)


@pytest.fixture(scope="module")
def clean():
    ds, traj, x = clip(40.0, 6, rate_hz=5.0)
    r = run_dataset(Eskf(load_fusion_config(GNSS_IMU)), ds)
    return ds, traj, r


def test_finite_garbage_sample_is_dropped_and_counted(clean):
    ds, _, ref = clean
    k = 4000

    def garbage(imu):
        s = imu[k]
        imu[k] = ImuSample(s.stamp_ns, np.array([0.0, 0.0, 1e30]), s.linear_acceleration)

    r = run_dataset(Eskf(load_fusion_config(GNSS_IMU)), _with_samples(ds, garbage))
    assert r.diagnostics.imu_out_of_range == 1
    rms, ref_rms = (evaluate(x.outputs, ds.truth).horizontal_rms for x in (r, ref))
    assert rms < ref_rms + 0.02
    assert silent_share(r.outputs, ds.truth) == 0.0


def test_isolated_spike_is_dropped_but_a_confirmed_step_is_kept(clean):
    ds, _, ref = clean
    k = 5000

    def spike(imu):
        s = imu[k]
        imu[k] = ImuSample(s.stamp_ns, s.angular_velocity,
                           s.linear_acceleration + np.array([80.0, 0.0, 0.0]))

    r = run_dataset(Eskf(load_fusion_config(GNSS_IMU)), _with_samples(ds, spike))
    assert r.diagnostics.imu_spikes == 1
    assert evaluate(r.outputs, ds.truth).horizontal_rms < \
        evaluate(ref.outputs, ds.truth).horizontal_rms + 0.02
    # Two samples in a row far from the previous one: a real change, not dropped.
    f = Eskf(load_fusion_config(GNSS_IMU))
    base = ds.imu[:3]
    for s in base:
        f.feed_imu(s)
    for j in range(3, 6):
        s = ds.imu[j]
        f.feed_imu(ImuSample(s.stamp_ns, s.angular_velocity, s.linear_acceleration + 60.0))
    assert f.diagnostics.imu_spikes == 0
    assert len(f._imu) == 6


def test_stuck_samples_are_degraded(clean):
    ds, _, _ = clean

    def stuck(imu):
        for j in range(6001, 6101):  # 0.5 s of the same reading, stamps advancing
            imu[j] = ImuSample(imu[j].stamp_ns, imu[6000].angular_velocity,
                               imu[6000].linear_acceleration)

    r = run_dataset(Eskf(load_fusion_config(GNSS_IMU)), _with_samples(ds, stuck))
    assert r.diagnostics.imu_stuck >= 98 and r.diagnostics.events["imu_stuck"] == 1
    assert r.diagnostics.imu_degraded >= 98
    assert silent_share(r.outputs, ds.truth) <= 0.005


def test_clock_step_back_is_counted_and_re_timed(clean):
    ds, traj, ref = clean
    k, step = 4000, int(0.5e9)

    def back(imu):
        for j in range(k, len(imu)):
            imu[j] = dataclasses.replace(imu[j], stamp_ns=imu[j].stamp_ns - step)

    r = run_dataset(Eskf(load_fusion_config(GNSS_IMU)), _with_samples(ds, back))
    d = r.diagnostics
    assert d.clock_steps == 1 and d.time_jumps == 0
    assert d.imu_step_overlap == 2  # the stale samples before the step was confirmed
    assert d.imu_too_old == 0 and d.imu_out_of_order == 0 and d.imu_duplicates == 0
    # re-timed: the stream goes on where it was, as good as the clean run
    assert evaluate(r.outputs, ds.truth).horizontal_rms < \
        evaluate(ref.outputs, ds.truth).horizontal_rms + 0.05
    assert silent_share(r.outputs, ds.truth) <= 0.005


def test_clock_step_back_beyond_the_jump_limit_resets(clean):
    ds, _, _ = clean
    k, step = 4000, int(2e9)  # time.max_time_jump_s is 1 s

    def back(imu):
        for j in range(k, len(imu)):
            imu[j] = dataclasses.replace(imu[j], stamp_ns=imu[j].stamp_ns - step)

    r = run_dataset(Eskf(load_fusion_config(GNSS_IMU)), _with_samples(ds, back))
    assert r.diagnostics.time_jumps == 1 and r.diagnostics.clock_steps == 0


def test_wrong_map_makes_da4ad_stand_down(caplog):
    """DA4AD results from a map of another place: each one a plausible pose, off the truth by a
    slowly wandering 1-2 m; GNSS (5 Hz) is right. DA4AD must stop being fused, and no epoch may be
    VALID/OK with an error beyond its covariance."""
    traj = trajectory(80.0, 7)
    t, g, a, _ = simulate_imu_arrays(traj, 200.0, ImuNoise(), 7)
    cam = np.arange(traj.start_ns + int(0.05e9), traj.end_ns, int(0.1e9))
    s = traj.sample(cam)
    tau = (cam - cam[0]) * 1e-9
    off = np.stack([1.5 * np.cos(tau / 7.0), 1.2 * np.sin(tau / 5.0), np.zeros_like(tau)], 1)
    vis = synthetic_visual(cam, s.position + off, s.rotation.as_matrix(),
                           SyntheticVisualOptions(na_fraction=0.0, outliers=0), seed=8)
    fixes = simulate_gnss(traj, GnssConfig(enabled=True, rate_hz=5.0, outage_rate_per_min=0.0),
                          9)
    tt = np.arange(traj.start_ns, traj.end_ns, int(0.01e9))
    ts = traj.sample(tt)
    ds = Dataset([ImuSample(int(t[k]), g[k], a[k]) for k in range(len(t))], vis.measurements,
                 Truth(tt, ts.position, ts.rotation.as_quat()), gnss=fixes,
                 height_map=height_map(traj))
    caplog.set_level(logging.WARNING, logger="da4ad.fusion")
    r = run_dataset(Eskf(load_fusion_config(), ds.height_map), ds)
    d = r.diagnostics
    assert d.visual_standdowns >= 1 and d.visual_standdown_skipped > 100
    assert any("DA4AD disagrees" in m for m in caplog.messages)
    # once stood down: GNSS-level accuracy, not DA4AD's 1-2 m offsets; never confidently wrong
    late = [o for o in r.outputs if o.stamp_ns > traj.start_ns + int(45e9)]
    assert evaluate(late, ds.truth).horizontal_rms < 0.8
    assert silent_share(r.outputs, ds.truth) <= 0.005


def test_divergence_reset_then_state_queries_do_not_crash(clean, caplog):
    """A covariance past reinit.divergence_position_std resets the filter inside the processing
    that state_at / latest trigger: they answer (None / a clear InputError), the reset is logged,
    and the filter starts again from the newest fixes."""
    ds, traj, _ = clean
    cfg = load_fusion_config(GNSS_IMU, overrides={"reinit": {"divergence_position_std": 0.6}})
    f = Eskf(cfg)
    caplog.set_level(logging.INFO, logger="da4ad.fusion")
    fixes = iter(ds.gnss)
    nxt = next(fixes)
    for s in ds.imu[:6000]:
        while nxt is not None and nxt.stamp_ns <= s.stamp_ns:
            f.feed_gnss(nxt)
            nxt = next(fixes, None)
        f.feed_imu(s)
        if f.diagnostics.initializations and s.stamp_ns % int(0.5e9) == 0:
            try:
                f.state_at(s.stamp_ns)
            except InputError as err:
                assert "reset" in str(err) or "not initialized" in str(err)
            f.latest()
    d = f.diagnostics
    assert d.divergence_resets >= 1
    assert d.initializations >= 2  # started again after the reset
    assert any("diverged" in m for m in caplog.messages)
    assert d.events["status"] >= 2


def test_new_config_keys_are_validated():
    for bad in ({"imu_checks": {"stuck_samples": 1}}, {"imu_checks": {"degraded_noise_scale": 0.5}},
                {"imu_checks": {"unknown": 1}}, {"health": {"nis_window": "10"}},
                {"health": {"nis_probability": 1.5}}, {"imu": {"lever_arm": [0, 0]}}):
        with pytest.raises(ConfigError):
            load_fusion_config(overrides=bad)


def test_imu_mounted_upside_down_is_turned_into_the_body_frame(clean):
    """An IMU rotated 180 deg about x (its z down): the readings in its frame, the mounting in
    the config; the fused result equals the body-frame run."""
    ds, _, ref = clean
    flip = np.diag([1.0, -1.0, -1.0])
    imu = [ImuSample(s.stamp_ns, flip @ s.angular_velocity, flip @ s.linear_acceleration)
           for s in ds.imu]
    cfg = load_fusion_config(GNSS_IMU, overrides={"imu": {"rotation_rpy_deg": [180.0, 0.0, 0.0]}})
    r = run_dataset(Eskf(cfg), dataclasses.replace(ds, imu=imu))
    a, b = r.outputs[-1], ref.outputs[-1]
    np.testing.assert_allclose(a.position, b.position, atol=1e-3)  # rounding of Rx(pi), 40 s


@pytest.mark.parametrize("step_s", [2.0, -0.5])
def test_clock_step_against_the_receive_time_is_re_timed(clean, step_s):
    """Samples carrying their receive (log) time: a step of the header stamps, forward beyond
    time.max_time_jump_s or back, is seen against it and re-timed; no reset, no lost time."""
    ds, _, ref = clean
    k, step = 4000, int(step_s * 1e9)
    imu = [dataclasses.replace(s, receive_ns=s.stamp_ns + 2_000_000,
                               stamp_ns=s.stamp_ns + (step if j >= k else 0))
           for j, s in enumerate(ds.imu)]
    r = run_dataset(Eskf(load_fusion_config(GNSS_IMU)), dataclasses.replace(ds, imu=imu))
    d = r.diagnostics
    assert d.clock_steps == 1 and d.time_jumps == 0 and d.imu_step_overlap == 0
    assert d.events["clock_step"] == 1
    # forward: the same run as without the step; back: the dataset feeds the fixes by the IMU's
    # header stamps, so after the step they arrive 0.5 s late (rewinds): as accurate
    if step_s > 0:
        np.testing.assert_allclose(r.outputs[-1].position, ref.outputs[-1].position, atol=1e-6)
    assert evaluate(r.outputs, ds.truth).horizontal_rms < \
        evaluate(ref.outputs, ds.truth).horizontal_rms + 0.05
    # the batch path (receive times as an array) gives the same
    f = Eskf(load_fusion_config(GNSS_IMU))
    t = np.array([s.stamp_ns for s in imu])
    rx = np.array([s.receive_ns for s in imu])
    g = np.array([s.angular_velocity for s in imu])
    a = np.array([s.linear_acceleration for s in imu])
    fixes = iter(ds.gnss)
    nxt = next(fixes)
    lo = 0
    for hi in range(100, len(imu) + 100, 100):
        while nxt is not None and nxt.stamp_ns <= rx[min(hi, len(imu)) - 1] - 2_000_000:
            f.feed_gnss(nxt)
            nxt = next(fixes, None)
        f.feed_imu_batch(t[lo:hi], g[lo:hi], a[lo:hi], rx[lo:hi])
        lo = hi
    assert f.diagnostics.clock_steps == 1 and f.diagnostics.time_jumps == 0


def test_accelerometer_bias_step_reopens_the_bias_estimate(clean):
    """A 0.3 m/s^2 step of the x accelerometer bias mid-drive (5 Hz GNSS): the NIS window goes
    far above its bound, the bias covariance re-opens, and the filter follows the new bias;
    without the re-opening it does worse."""
    ds, _, _ = clean
    k = 4000

    def step(imu):
        for j in range(k, len(imu)):
            s = imu[j]
            imu[j] = ImuSample(s.stamp_ns, s.angular_velocity,
                               s.linear_acceleration + np.array([0.3, 0.0, 0.0]))

    stepped = _with_samples(ds, step)
    r = run_dataset(Eskf(load_fusion_config(GNSS_IMU)), stepped)
    off = run_dataset(Eskf(load_fusion_config(GNSS_IMU, overrides={"health": {"reopen_biases": False}})),
                      stepped)
    rms, rms_off = (evaluate(x.outputs, ds.truth).horizontal_rms for x in (r, off))
    assert rms < rms_off
    assert silent_share(r.outputs, ds.truth) <= 0.005
    assert abs(r.outputs[-1].accel_bias[0] - 0.3) < 0.1


def _shifted_fixes(ds: Dataset, start_ns: int, t0: float, t1: float,
                   offset: tuple[float, float]) -> Dataset:
    """The dataset with the fixes of [t0, t1) s moved by a constant horizontal ``offset`` m
    (a multipath jump: the receiver keeps its covariance)."""
    a, b = start_ns + int(t0 * 1e9), start_ns + int(t1 * 1e9)
    fixes = [dataclasses.replace(f, position=np.asarray(f.position) + np.array([*offset, 0.0]))
             if a <= f.stamp_ns < b else f for f in ds.gnss]
    return dataclasses.replace(ds, gnss=fixes)


@pytest.fixture(scope="module")
def multipath():
    """A 25 m multipath jump lasting 15 s in a 1 Hz GNSS + IMU drive."""
    ds, traj, _ = clip(70.0, 6)
    return _shifted_fixes(ds, traj.start_ns, 20.0, 35.0, (18.0, -17.0)), traj


def _in_truth(outputs, truth):
    return [o for o in outputs if o.stamp_ns <= truth.stamps_ns[-1]]


def test_multipath_jump_is_held_not_reanchored_onto(multipath, caplog):
    """The gate rejects the jumped fixes; the streak begins with a jump and its residuals stay
    one constant offset, so no recovery re-anchors onto them before health.gnss_jump_hold_s:
    the filter dead-reckons (status capped), takes the good fixes back when the jump ends, and
    then stays NOT_STABLE for the probation. With a hold shorter than the jump it re-anchors
    onto the multipath and is off by the jump."""
    ds, traj = multipath
    caplog.set_level(logging.WARNING, logger="da4ad.fusion")
    r = run_dataset(Eskf(load_fusion_config(GNSS_IMU)), ds)
    d = r.diagnostics
    assert d.events.get("gnss_jump_hold") == 1 and d.recoveries == 0
    assert d.events.get("reacquired") == 1
    assert any("constant offset" in m for m in caplog.messages)
    t, err, std, status = errors(_in_truth(r.outputs, ds.truth), ds.truth)
    rel = (t - traj.start_ns) * 1e-9
    assert err[(rel > 20.0) & (rel < 35.0)].max() < 5.0  # never pulled onto the 25 m offset
    assert (status[(rel > 22.0) & (rel < 35.0)] == int(FilterStatus.NOT_STABLE)).all()
    after = rel > 45.0  # back within 10 s of the jump's end
    assert (err[after] < np.maximum(3 * std[after], 0.5)).all()
    assert silent_share(_in_truth(r.outputs, ds.truth), ds.truth) <= 0.005
    short = run_dataset(Eskf(load_fusion_config(GNSS_IMU, overrides={
        "health": {"gnss_jump_hold_s": 5.0}})), ds)
    assert short.diagnostics.recoveries >= 1
    _, err_short, _, _ = errors(_in_truth(short.outputs, ds.truth), ds.truth)
    assert err_short.max() > 15.0


def test_a_recovery_is_on_probation_until_cross_checked(dropouts):
    """Without the intake checks the interpolated drop-outs make the fixes fail the gate in a
    row and the filter re-anchors onto them: with GNSS alone nothing can cross-check those
    fixes, so the status stays NOT_STABLE for health.recovery_probation_s after each
    recovery (never VALID / OK), and is allowed back afterwards."""
    ds, traj, _ = dropouts
    cfg = load_fusion_config(GNSS_IMU, overrides={"imu_checks": {"enabled": False}})
    r = run_dataset(Eskf(cfg), ds)
    d = r.diagnostics
    assert d.recoveries >= 1
    stamps = [e["stamp_ns"] for e in d.event_log if e["kind"] in ("recovery", "reacquired")]
    t, _, _, status = errors(r.outputs, ds.truth)
    probation = int(cfg.health.recovery_probation_s * 1e9)
    for s in stamps:
        inside = (t >= s) & (t < s + probation)
        assert inside.any() and (status[inside] == int(FilterStatus.NOT_STABLE)).all()
    brief = run_dataset(Eskf(load_fusion_config(GNSS_IMU, overrides={
        "imu_checks": {"enabled": False}, "health": {"recovery_probation_s": 1e-3}})), ds)
    t, _, _, status = errors(brief.outputs, ds.truth)
    assert any((status[(t >= s) & (t < s + probation)] >= int(FilterStatus.OK)).any()
               for s in stamps)  # what keeps it NOT_STABLE is the probation


def test_recovery_and_jump_config_keys_are_validated():
    for bad in ({"health": {"recovery_probation_s": 0.0}},
                {"health": {"probation_cross_checks": 0}},
                {"health": {"gnss_jump_factor": 1.0}}, {"health": {"gnss_jump_tolerance": 1.0}},
                {"health": {"gnss_jump_hold_s": -1.0}}, {"health": {"recovery_bias_scale": 0.5}},
                {"smoother": {"gnss_independent_interval_s": -1.0}}):
        with pytest.raises(ConfigError, match=next(iter(next(iter(bad.values())))) ):
            load_fusion_config(overrides=bad)


def test_a_recovery_reopens_the_imu_biases():
    """An IMU bias step (0.4 m/s^2 on x and y, 4 mrad/s about z) with 1 Hz fixes: the
    estimate drifts off, the fixes
    fail the gate in a row and a recovery re-anchors; with the biases opened to
    health.recovery_bias_scale x their initial sigmas it learns the new bias and stays, with
    them kept at the initial sigmas it drifts off again."""
    ds, traj, _ = clip(70.0, 6)
    k = int(np.searchsorted([s.stamp_ns for s in ds.imu], traj.start_ns + int(15e9)))

    def step(imu):
        for j in range(k, len(imu)):
            s = imu[j]
            imu[j] = ImuSample(s.stamp_ns, s.angular_velocity + np.array([0.0, 0.0, 4e-3]),
                               s.linear_acceleration + np.array([0.4, 0.4, 0.0]))

    stepped = _with_samples(ds, step)
    rms = []
    for scale in (5.0, 1.0):
        r = run_dataset(Eskf(load_fusion_config(GNSS_IMU, overrides={
            "health": {"recovery_bias_scale": scale}})), stepped)
        assert r.diagnostics.recoveries >= 1
        late = [o for o in _in_truth(r.outputs, ds.truth)
                if o.stamp_ns > traj.start_ns + int(45e9)]
        rms.append(evaluate(late, ds.truth).horizontal_rms)
        if scale > 1.0:
            assert silent_share(_in_truth(r.outputs, ds.truth), ds.truth) <= 0.005
    assert rms[0] < 0.5 * rms[1]
