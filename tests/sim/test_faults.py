"""Sensor faults (sim/faults.py): each fault class visible in the arrays and in the written log as
designed, determinism from the seed, the ideal preset equal to the fault-free output, and strict
validation of every fault key."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from da4ad.io.errors import ConfigError
from da4ad.io.reader import LogReader
from da4ad.sim.config import load_sim_config
from da4ad.sim.drive import World, simulate_trial, trial_trajectory
from da4ad.sim.faults import (FAULTS_METADATA, RTK_STATUS, SEVERITIES, FaultsConfig, apply_exposure,
                              apply_gnss_faults, apply_imu_faults, camera_plan, draw_schedule,
                              fault_preset_names, load_fault_preset, read_fault_truth)
from da4ad.sim.gnss import GnssConfig, simulate_gnss, simulate_gnss_track
from da4ad.sim.imu import simulate_imu_arrays
from da4ad.sim.render import Renderer
from da4ad.sim.trajectory import demo_trajectory

PERIOD_NS = 5_000_000  # the 200 Hz IMU
TINY_CAMERA = [{"name": "front", "width": 64, "height": 32, "fx": 32.0, "fy": 32.0}]
SHORT = {"quiet_start_s": 2.0, "quiet_end_s": 2.0}  # margins that fit an 8 s clip


def _cfg(faults, gnss_rate_hz: float = 5.0):
    return load_sim_config(None, {"faults": faults, "cameras": TINY_CAMERA, "camera_sets": {},
                                  "gnss": {"rate_hz": gnss_rate_hz, "outage_rate_per_min": 0.0}})


@pytest.fixture(scope="module")
def world(route, town):
    return World(route, town)


@pytest.fixture(scope="module")
def renderer(town):
    r = Renderer(town, _cfg("ideal").camera_infos())
    yield r
    r.release()


def _simulate(tmp_path: Path, world, renderer, faults, duration_s: float = 8.0, name: str = "log",
              gnss_rate_hz: float = 5.0):
    cfg = _cfg(faults, gnss_rate_hz)
    path = tmp_path / f"{name}.mcap"
    summary = simulate_trial(cfg, world, 1, path, duration_s=duration_s, renderer=renderer, progress=False)
    return cfg, path, summary


def _read(path: Path, topic: str):
    """(header stamps ns, log times ns, decoded messages) of one topic, in file order."""
    stamps, logs, msgs = [], [], []
    with open(path, "rb") as f:
        for _s, _c, message, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
                topics=[topic], log_time_order=False):
            stamps.append(msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec)
            logs.append(message.log_time)
            msgs.append(msg)
    return np.array(stamps, np.int64), np.array(logs, np.int64), msgs


def _imu_arrays(msgs) -> tuple[np.ndarray, np.ndarray]:
    g = np.array([[m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z] for m in msgs])
    a = np.array([[m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z] for m in msgs])
    return g, a


@pytest.fixture(scope="module")
def traj():
    return demo_trajectory(120.0, seed=4)


def _window(traj, seconds: float | None = None) -> tuple[int, int]:
    end = traj.end_ns if seconds is None else traj.start_ns + int(seconds * 1e9)
    return traj.start_ns, end


def _imu(traj, faults: FaultsConfig, seed: int = 11, seconds: float | None = None):
    t, g, a, _ = simulate_imu_arrays(traj, 200.0, load_sim_config().imu.noise, seed=3)
    sched = draw_schedule(faults, seed, _window(traj, seconds), traj.start_ns, PERIOD_NS, np.zeros(0, np.int64))
    return (t, g, a), sched, apply_imu_faults(t, g, a, sched)


def _inline(**blocks) -> FaultsConfig:
    return FaultsConfig.model_validate(dict(SHORT, **blocks))


# --------------------------------------------------------------------------- ideal

def test_ideal_log_holds_exactly_the_fault_free_imu_and_gnss(tmp_path, world, renderer):
    cfg, path, summary = _simulate(tmp_path, world, renderer, "ideal")
    traj = trial_trajectory(cfg, world, 1)
    t0 = traj.start_ns
    t_end = t0 + int(8.0e9)
    seed = cfg.trial_seed(1)
    t, g, a, _ = simulate_imu_arrays(traj, cfg.imu.rate_hz, cfg.imu.noise, seed + 1)  # what drive wrote before faults
    keep = (t >= t0) & (t <= t_end)
    stamps, logs, msgs = _read(path, cfg.topics.imu)
    gyro, accel = _imu_arrays(msgs)
    np.testing.assert_array_equal(stamps, t[keep])
    np.testing.assert_array_equal(logs, t[keep])
    np.testing.assert_array_equal(gyro, g[keep])
    np.testing.assert_array_equal(accel, a[keep])
    fixes = [f for f in simulate_gnss(traj, cfg.gnss, seed + 2) if t0 <= f.stamp_ns <= t_end]
    gs, gl, gmsgs = _read(path, cfg.topics.gnss)
    assert len(fixes) > 10
    np.testing.assert_array_equal(gs, [f.stamp_ns for f in fixes])
    np.testing.assert_array_equal(np.array([m.position_covariance for m in gmsgs]),
                                  np.array([f.covariance.reshape(9) for f in fixes]))
    assert all(m.status.status == 0 for m in gmsgs)
    enu = [f.position for _topic, f in LogReader(path).messages(cfg.topics.gnss)]
    np.testing.assert_allclose(enu, [f.position for f in fixes], atol=1e-6)  # through lat/lon
    assert FAULTS_METADATA not in LogReader(path).metadata() and read_fault_truth(path) is None
    assert summary.faults["preset"] == "ideal" and summary.faults["events"] == []


def test_ideal_arrays_pass_through_bit_for_bit(traj):
    (t, g, a), _sched, out = _imu(traj, load_fault_preset("ideal"))
    for x, y in [(out.stamp_ns, t), (out.log_ns, t), (out.true_ns, t), (out.gyro, g), (out.accel, a)]:
        np.testing.assert_array_equal(x, y)
    assert not load_fault_preset("ideal").active and load_fault_preset("realistic").active


# --------------------------------------------------------------------------- IMU

def test_realistic_default_has_scale_misalignment_bias_instability_and_jitter(traj):
    cfg = load_sim_config()
    assert cfg.faults.preset == "realistic" and cfg.trial_faults(1) == cfg.faults
    (t, g, a), sched, out = _imu(traj, cfg.faults)
    for M in (sched.gyro_matrix, sched.accel_matrix):
        scale = np.abs(np.diag(M) - 1.0) * 1e6
        off = np.abs(M[~np.eye(3, dtype=bool)]) * 1e3
        assert ((scale >= 1000) & (scale <= 5000)).all() and ((off >= 0.5) & (off <= 2.0)).all()
    assert not np.array_equal(sched.gyro_matrix, sched.accel_matrix)
    jitter = out.stamp_ns - t
    assert 20e3 < jitter.std() < 80e3 and np.all(np.diff(out.stamp_ns) > 0)
    resid = out.accel - a @ sched.accel_matrix.T  # what is left: the Gauss-Markov bias
    assert 1e-4 < np.abs(resid).max() < 1e-2
    assert np.abs(resid[-1] - resid[0]).max() > 1e-5  # it changes with time
    assert sched.events == ()


def test_interpolated_dropouts_are_exact_straight_lines_in_gyro_and_accel(traj):
    faults = _inline(imu={"dropouts": {"count": 3, "duration_s": [0.5, 1.5], "fill": "interpolate"}})
    (t, g, a), sched, out = _imu(traj, faults)
    events = sched.of("imu", "dropout_interpolated")
    assert len(events) == 3
    assert len(out.stamp_ns) == len(t)  # nothing missing: every gap is filled
    for e in events:
        i0, i1 = np.searchsorted(t, [e.start_ns, e.end_ns])
        assert 0.5e9 - PERIOD_NS <= e.end_ns - e.start_ns <= 1.5e9 + PERIOD_NS
        np.testing.assert_array_equal(out.stamp_ns[i0:i1], t[i0:i1])  # filler on the nominal grid
        span = slice(i0 - 1, i1 + 1)
        for x, raw in ((out.gyro, g), (out.accel, a)):
            seg, ts = x[span], out.stamp_ns[span].astype(float)
            w = ((ts - ts[0]) / (ts[-1] - ts[0]))[:, None]
            line = seg[0] + w * (seg[-1] - seg[0])
            np.testing.assert_allclose(seg, line, rtol=0, atol=1e-12)
            assert np.abs(seg[1:-1] - raw[i0:i1]).max() > 1e-4  # the noise is gone: not the raw data
    far = np.searchsorted(t, events[0].start_ns) - 10
    np.testing.assert_array_equal(out.gyro[far], g[far])


def test_missing_dropouts_leave_a_gap_in_the_stream(traj):
    faults = _inline(imu={"dropouts": {"count": 2, "duration_s": [0.2, 0.4], "fill": "missing"}})
    (t, _g, _a), sched, out = _imu(traj, faults)
    events = sched.of("imu", "dropout_missing")
    assert len(events) == 2
    lost = sum(e.params["samples"] for e in events)
    assert len(out.stamp_ns) == len(t) - lost
    gaps = np.diff(out.true_ns)
    big = np.flatnonzero(gaps > PERIOD_NS)
    assert len(big) == 2
    for k, e in zip(big, events):
        assert out.true_ns[k] < e.start_ns and out.true_ns[k + 1] == e.end_ns
        assert not np.any((out.true_ns >= e.start_ns) & (out.true_ns < e.end_ns))


def test_mixed_dropouts_are_either_kind(traj):
    faults = _inline(imu={"dropouts": {"count": 8, "duration_s": [0.1, 0.2], "fill": "mixed"}})
    (t, _g, _a), sched, out = _imu(traj, faults)
    kinds = [e.kind for e in sched.of("imu")]
    assert len(kinds) == 8 and {"dropout_interpolated", "dropout_missing"} == set(kinds)
    lost = sum(e.params["samples"] for e in sched.of("imu", "dropout_missing"))
    assert len(out.true_ns) == len(t) - lost


def test_stuck_spells_repeat_one_sample(traj):
    faults = _inline(imu={"stuck": {"count": 2, "duration_s": [0.2, 0.3]}})
    (t, _g, _a), sched, out = _imu(traj, faults)
    for e in sched.of("imu", "stuck"):
        i0, i1 = np.searchsorted(t, [e.start_ns, e.end_ns])
        assert i1 - i0 == e.params["samples"] >= 40
        for x in (out.gyro, out.accel):
            assert (x[i0:i1] == x[i0 - 1]).all() and (x[i1] != x[i0 - 1]).any()
        assert np.all(np.diff(out.stamp_ns[i0 - 1:i1 + 1]) > 0)  # stamps go on


def test_spikes_and_finite_garbage_sit_on_single_samples(traj):
    faults = _inline(imu={"spikes": {"count": 4}, "garbage": {"count": 3, "values": [1.0e30]}})
    (t, g, a), sched, out = _imu(traj, faults)
    changed_g, changed_a = out.gyro != g, out.accel != a
    assert changed_g.sum() + changed_a.sum() == 7
    for e in sched.of("imu", "spike", "garbage"):
        i = np.searchsorted(t, e.start_ns)
        x, raw = (out.gyro, g) if e.params["signal"] == "gyro" else (out.accel, a)
        ax = e.params["axis"]
        if e.kind == "spike":
            assert x[i, ax] - raw[i, ax] == pytest.approx(e.params["delta"])
            lo, hi = (1.0, 5.0) if e.params["signal"] == "gyro" else (20.0, 50.0)
            assert lo <= abs(e.params["delta"]) <= hi
        else:
            assert x[i, ax] == 1.0e30
    assert np.isfinite(out.gyro).all() and np.isfinite(out.accel).all()


def test_clock_steps_move_the_stamps_not_the_arrival_times(traj):
    faults = _inline(imu={"clock_steps": {"offsets_s": [-0.5, 2.0]}})
    (t, _g, _a), sched, out = _imu(traj, faults)
    steps = sched.of("imu", "clock_step")
    assert [e.params["offset_ns"] for e in steps] == [-500_000_000, 2_000_000_000]
    np.testing.assert_array_equal(out.log_ns, t)
    offset = out.stamp_ns - out.log_ns
    i0, i1 = np.searchsorted(t, [steps[0].start_ns, steps[1].start_ns])
    assert (offset[:i0] == 0).all() and (offset[i0:i1] == -500_000_000).all() and (offset[i1:] == 1_500_000_000).all()
    assert out.stamp_ns[i0] - out.stamp_ns[i0 - 1] == PERIOD_NS - 500_000_000  # the stamps jump back


def test_bias_step_persists(traj):
    faults = _inline(imu={"bias_steps": {"count": 1, "gyro_rad_s": [1e-3, 1e-3], "accel_mps2": [0.1, 0.1]}})
    (t, g, a), sched, out = _imu(traj, faults)
    (e,) = sched.of("imu", "bias_step")
    i = np.searchsorted(t, e.start_ns)
    np.testing.assert_array_equal(out.gyro[:i], g[:i])
    np.testing.assert_allclose(out.accel[i:] - a[i:], np.broadcast_to(e.params["accel_mps2"], (len(t) - i, 3)),
                               atol=1e-12)
    assert np.allclose(np.abs(e.params["gyro_rad_s"]), 1e-3)


def test_imu_faults_in_the_written_log(tmp_path, world, renderer):
    faults = dict(SHORT, imu={"dropouts": {"count": 1, "duration_s": [0.5, 0.5], "fill": "interpolate"},
                              "garbage": {"count": 1, "values": [1.0e30]},
                              "clock_steps": {"offsets_s": [-0.5]}})
    cfg, path, summary = _simulate(tmp_path, world, renderer, faults)
    stamps, logs, msgs = _read(path, cfg.topics.imu)
    gyro, accel = _imu_arrays(msgs)
    truth = json.loads(LogReader(path).metadata()[FAULTS_METADATA]["schedule"])
    assert truth == summary.faults == read_fault_truth(path) and truth["preset"] == "inline"
    kinds = {e["kind"]: e for e in truth["events"]}
    assert set(kinds) == {"dropout_interpolated", "garbage", "clock_step"}
    assert np.all(np.diff(logs) > 0)  # the recorder's clock
    back = np.flatnonzero(np.diff(stamps) < 0)  # no jitter inline: log time = true sample time
    assert len(back) == 1 and logs[back[0] + 1] == kinds["clock_step"]["start_ns"]
    assert (stamps[back[0] + 1:] - logs[back[0] + 1:] == -500_000_000).all()
    assert (stamps[:back[0] + 1] == logs[:back[0] + 1]).all()
    assert (np.abs(np.concatenate([gyro, accel], 1)) == 1.0e30).sum() == 1
    d = kinds["dropout_interpolated"]
    inside = np.flatnonzero((logs >= d["start_ns"]) & (logs < d["end_ns"]))
    assert len(inside) == 100
    span = np.r_[inside[0] - 1, inside, inside[-1] + 1]
    for x in (gyro, accel):
        second = x[span][2:] - 2 * x[span][1:-1] + x[span][:-2]  # a straight line on a uniform grid
        assert np.abs(second).max() < 1e-12
    with open(path, "rb") as f:
        assert sum(1 for _ in make_reader(f).iter_messages(topics=[cfg.topics.imu])) == len(logs)


# --------------------------------------------------------------------------- GNSS

def _gnss(traj, faults: FaultsConfig, rate_hz: float = 5.0, seed: int = 11):
    cfg = GnssConfig(enabled=True, rate_hz=rate_hz, outage_rate_per_min=0.0)
    base = simulate_gnss_track(traj, cfg, seed=5)
    sched = draw_schedule(faults, seed, _window(traj), traj.start_ns, PERIOD_NS, np.zeros(0, np.int64))
    return base, sched, apply_gnss_faults(base, sched)


def test_multipath_jumps_keep_the_normal_covariance(traj):
    faults = _inline(gnss={"multipath": {"count": 2, "offset_m": [3.0, 30.0], "duration_s": [2.0, 5.0]}})
    base, sched, out = _gnss(traj, faults)
    events = sched.of("gnss", "multipath")
    assert len(events) == 2
    moved = np.zeros(len(base.t_ns), bool)
    for e in events:
        m = (base.t_ns >= e.start_ns) & (base.t_ns < e.end_ns)
        assert m.sum() >= 10
        np.testing.assert_allclose(out.position[m] - base.position[m], np.broadcast_to(e.params["offset_m"], (m.sum(), 3)))
        assert 3.0 <= np.hypot(*e.params["offset_m"][:2]) <= 30.0
        moved |= m
    np.testing.assert_array_equal(out.position[~moved], base.position[~moved])
    np.testing.assert_array_equal(out.covariance, base.covariance)


@pytest.mark.parametrize("rate_hz", [1.0, 5.0, 10.0])
def test_outage_gap_is_the_same_interval_at_every_fix_rate(traj, rate_hz):
    faults = _inline(gnss={"outages": {"count": 1, "duration_s": [30.0, 40.0]}})
    base, sched, out = _gnss(traj, faults, rate_hz)
    (e,) = sched.of("gnss", "outage")
    assert 30e9 <= e.end_ns - e.start_ns <= 40e9
    kept = out.t_ns[out.keep]
    assert not np.any((kept >= e.start_ns) & (kept < e.end_ns))
    gaps = np.diff(kept)
    period = round(1e9 / rate_hz)
    assert gaps.max() >= e.end_ns - e.start_ns and np.sum(gaps > period + 1) == 1
    np.testing.assert_allclose(np.diff(base.t_ns), period, atol=1)
    # the schedule does not depend on the receiver's rate
    _, again, _ = _gnss(traj, faults, 1.0 if rate_hz != 1.0 else 10.0)
    assert again.truth() == sched.truth()


def test_rtk_modes_set_status_noise_and_honest_covariance(traj):
    faults = _inline(gnss={"rtk": {"enabled": True, "fixed_hold_s": [15.0, 25.0], "float_hold_s": [10.0, 15.0],
                                   "single_hold_s": [10.0, 15.0]}})
    base, sched, out = _gnss(traj, faults)
    spells = sched.of("gnss", "rtk_mode")
    assert {e.params["mode"] for e in spells} == {"fixed", "float", "single"}
    assert spells[0].params["mode"] == "fixed" and spells[0].start_ns == traj.start_ns
    assert all(a.end_ns == b.start_ns and a.params["mode"] != b.params["mode"] for a, b in zip(spells, spells[1:]))
    expect_h = {"fixed": 0.02, "float": 0.3, "single": 1.5}
    for mode in ("fixed", "float", "single"):
        m = np.zeros(len(base.t_ns), bool)
        for e in spells:
            if e.params["mode"] == mode:
                m |= (base.t_ns >= e.start_ns) & (base.t_ns < e.end_ns)
        assert (out.status[m] == RTK_STATUS[mode]).all() and m.sum() >= 20
        np.testing.assert_allclose(np.sqrt(out.covariance[m][:, 0, 0]), expect_h[mode])
        err = out.position[m, :2] - out.truth[m, :2]
        assert 0.6 * expect_h[mode] < err.std() < 1.5 * expect_h[mode]
    assert RTK_STATUS == {"fixed": 2, "float": 1, "single": 0}


def test_overoptimistic_fixes_report_a_smaller_covariance(traj):
    faults = _inline(gnss={"overoptimistic": {"count": 1, "duration_s": [10.0, 10.0], "factor": [5.0, 5.0]}})
    base, sched, out = _gnss(traj, faults)
    (e,) = sched.of("gnss", "overoptimistic")
    m = (base.t_ns >= e.start_ns) & (base.t_ns < e.end_ns)
    np.testing.assert_allclose(out.covariance[m], base.covariance[m] / 25.0)
    np.testing.assert_array_equal(out.covariance[~m], base.covariance[~m])
    np.testing.assert_array_equal(out.position, base.position)


def test_gnss_status_and_covariance_in_the_written_log(tmp_path, world, renderer):
    faults = dict(SHORT, gnss={"rtk": {"enabled": True, "fixed_hold_s": [2.0, 2.0], "float_hold_s": [2.0, 2.0],
                                       "single_hold_s": [2.0, 2.0], "single_std_m": [0.5, 1.0]},
                               "multipath": {"count": 1, "offset_m": [10.0, 10.0], "duration_s": [1.0, 1.0]}})
    cfg, path, summary = _simulate(tmp_path, world, renderer, faults, gnss_rate_hz=10.0)
    stamps, _logs, msgs = _read(path, cfg.topics.gnss)
    assert np.allclose(np.diff(stamps), 1e8, atol=1)  # 10 Hz
    spells = [e for e in summary.faults["events"] if e["kind"] == "rtk_mode"]
    assert len({e["params"]["mode"] for e in spells}) >= 2
    for e in spells:
        m = (stamps >= e["start_ns"]) & (stamps < e["end_ns"])
        assert {msgs[i].status.status for i in np.flatnonzero(m)} == {e["params"]["status"]}
        h = e["params"]["std_m"][0]
        assert all(msgs[i].position_covariance[0] == pytest.approx(h * h) for i in np.flatnonzero(m))
    traj = trial_trajectory(cfg, world, 1)
    (mp,) = [e for e in summary.faults["events"] if e["kind"] == "multipath"]
    records = [r for _topic, r in LogReader(path).messages(cfg.topics.gnss)]
    s = traj.sample(np.array([r.stamp_ns for r in records]))
    err = np.array([r.position for r in records]) - (s.position + s.rotation.apply(np.asarray(cfg.gnss.lever_arm_m)))
    inside = (stamps >= mp["start_ns"]) & (stamps < mp["end_ns"])
    assert np.linalg.norm(err[inside, :2], axis=1).min() > 5.0 and np.linalg.norm(err[~inside, :2], axis=1).max() < 5.0


# --------------------------------------------------------------------------- camera

def test_camera_latency_drops_and_exposure_in_the_written_log(tmp_path, world, renderer):
    faults = dict(SHORT, camera={"latency_s": [0.02, 0.04], "drop_probability": 0.2,
                                 "drop_bursts": {"count": 1, "duration_s": [1.0, 1.0]}})
    cfg, path, summary = _simulate(tmp_path, world, renderer, faults)
    latency = summary.faults["constants"]["camera_latency_ns"]
    assert 20e6 <= latency <= 40e6
    stamps, logs, _ = _read(path, cfg.topics.image.format(camera="front"))
    t0 = trial_trajectory(cfg, world, 1).start_ns
    exposures = stamps - latency
    assert ((exposures - t0) % 100_000_000 == 0).all()  # rendered on the 10 Hz grid, stamped later
    np.testing.assert_array_equal(logs, stamps)
    grid = np.arange(t0, t0 + int(8e9) + 1, 100_000_000)
    dropped = [e for e in summary.faults["events"] if e["kind"] in ("frame_drop", "drop_burst")]
    lost = {int(t) for t in grid if any(e["start_ns"] <= t <= e["end_ns"] if e["kind"] == "frame_drop"
                                        else e["start_ns"] <= t < e["end_ns"] for e in dropped)}
    assert len(lost) >= 10 and set(exposures.tolist()) == set(grid.tolist()) - lost
    info_stamps, _, _ = _read(path, cfg.topics.camera_info.format(camera="front"))
    np.testing.assert_array_equal(info_stamps, stamps)


def test_exposure_jumps_scale_the_brightness():
    faults = _inline(camera={"exposure_jumps": {"count": 2, "duration_s": [1.0, 1.0], "stops": [1.0, 1.0]}})
    cam_t = np.arange(0, int(60e9), 100_000_000, dtype=np.int64)
    sched = draw_schedule(faults, 3, (0, int(60e9)), 0, PERIOD_NS, cam_t)
    plan = camera_plan(cam_t, sched)
    gains = sorted(set(plan.gain.tolist()))
    assert len(sched.of("camera", "exposure_jump")) == 2 and set(gains) <= {0.5, 1.0, 2.0} and len(gains) >= 2
    assert (plan.gain != 1.0).sum() == 20 and plan.keep.all() and (plan.stamp_ns == cam_t).all()
    rgb = np.full((4, 4, 3), 100, np.uint8)
    assert (apply_exposure(rgb, 2.0) == 200).all() and (apply_exposure(rgb, 0.5) == 50).all()
    assert (apply_exposure(np.full((2, 2, 3), 200, np.uint8), 2.0) == 255).all()
    assert apply_exposure(rgb, 1.0) is rgb


# --------------------------------------------------------------------------- determinism, presets

def test_same_seed_same_log_other_seed_other_faults(tmp_path, world, renderer):
    faults = dict(SHORT, imu={"spikes": {"count": 2}, "dropouts": {"count": 1, "duration_s": [0.2, 0.5]}},
                  gnss={"multipath": {"count": 1}}, camera={"latency_s": [0.01, 0.05]})
    digests = []
    for name in ("a", "b"):
        _, path, _ = _simulate(tmp_path, world, renderer, faults, duration_s=5.0, name=name)
        digests.append(hashlib.sha256(path.read_bytes()).hexdigest())
    assert digests[0] == digests[1]
    faults_cfg = load_fault_preset("imu_spikes")
    one = draw_schedule(faults_cfg, 1, (0, int(100e9)), 0, PERIOD_NS, np.zeros(0, np.int64)).truth()
    two = draw_schedule(faults_cfg, 2, (0, int(100e9)), 0, PERIOD_NS, np.zeros(0, np.int64)).truth()
    assert one["events"] != two["events"]


def test_manifest_holds_each_trials_truth(tmp_path):
    from da4ad.sim.drive import main as simulate

    cfg = load_sim_config(None, {"route": {"length_m": 300.0}, "town": {"texture_size": 64, "radius_m": 80.0},
                                 "cameras": TINY_CAMERA, "camera_sets": {},
                                 "faults": dict(SHORT, preset="gnss_multipath", severity="low")})
    manifest = json.loads(simulate(cfg, tmp_path, trials=[1], duration_s=6.0, progress=False).read_text())
    (trial,) = manifest["trials"]
    truth = read_fault_truth(tmp_path / trial["path"])
    assert trial["faults"] == truth and truth["preset"] == "gnss_multipath" and truth["severity"] == "low"
    assert [e["kind"] for e in truth["events"]] == ["multipath", "multipath"]


def test_each_fault_class_has_its_own_random_stream(traj):
    a = _imu(traj, _inline(imu={"spikes": {"count": 3}}))[1]
    b = _imu(traj, _inline(imu={"spikes": {"count": 3}, "stuck": {"count": 2}}))[1]
    assert a.of("imu", "spike") == b.of("imu", "spike")


_KIND_OF = {"imu_dropout_interp": "dropout_interpolated", "imu_dropout_missing": "dropout_missing",
            "imu_stuck": "stuck", "imu_spikes": "spike", "imu_garbage": "garbage", "imu_clock_step": "clock_step",
            "imu_bias_step": "bias_step", "gnss_multipath": "multipath", "gnss_rtk": "rtk_mode",
            "gnss_outage": "outage", "gnss_overoptimistic": "overoptimistic", "camera_drops": "frame_drop",
            "camera_exposure": "exposure_jump"}


def test_every_preset_and_severity_draws_its_fault_class():
    names = fault_preset_names()
    assert {"ideal", "realistic", "camera_latency"} | set(_KIND_OF) <= set(names)
    cam_t = np.arange(0, int(300e9), 100_000_000, dtype=np.int64)
    for name in names:
        levels = SEVERITIES if name not in ("ideal", "realistic") else ("medium",)
        sizes = []
        for level in levels:
            cfg = load_fault_preset(name, level)
            assert cfg.preset == name and cfg.severity == level
            sched = draw_schedule(cfg, 5, (0, int(300e9)), 0, PERIOD_NS, cam_t)
            if name in _KIND_OF:
                events = [e for e in sched.events if e.kind == _KIND_OF[name]]
                assert events, (name, level)
                sizes.append(json.dumps(cfg.model_dump(exclude={"preset", "severity"})))
            if name == "camera_latency":
                assert 10e6 <= sched.camera_latency_ns <= 50e6
            if name.startswith(("imu_", "gnss_", "camera_")):  # built on the realistic IMU
                assert cfg.imu.scale_factor_ppm == (1000.0, 5000.0)
        assert len(set(sizes)) == len(sizes)  # the levels differ
    with pytest.raises(ConfigError, match="no level 'high'"):
        load_fault_preset("realistic", "high")


def test_trial_faults_override_the_config(tmp_path):
    cfg = load_sim_config(None, {"trials": [{"name": "a", "condition": "noon"},
                                            {"name": "b", "condition": "noon", "faults": "ideal"},
                                            {"name": "c", "condition": "noon",
                                             "faults": {"preset": "gnss_outage", "severity": "high",
                                                        "gnss": {"outages": {"count": 2}}}}]})
    assert cfg.trial_faults(0).preset == "realistic" and not cfg.trial_faults(1).active
    c = cfg.trial_faults(2)
    assert (c.preset, c.severity, c.gnss.outages.count, c.gnss.outages.duration_s) == ("gnss_outage", "high", 2, (100.0, 120.0))


@pytest.mark.parametrize("override, message", [
    ({"faults": "nope"}, "faults: fault preset 'nope': unknown preset; valid: camera_drops"),
    ({"faults": 3}, "faults: expected a preset name or a mapping"),
    ({"faults": {"preset": "imu_stuck", "severity": "extreme"}}, "faults.severity: expected one of low, medium, high"),
    ({"faults": {"severity": "high"}}, "faults.severity: needs a preset"),
    ({"faults": {"preset": 4}}, "faults.preset: expected a preset name"),
    ({"faults": {"bogus": 1}}, "faults.bogus: unknown key"),
    ({"faults": {"imu": {"dropouts": {"fill": "zeros"}}}}, "faults.imu.dropouts.fill"),
    ({"faults": {"imu": {"dropouts": {"count": "2"}}}}, "faults.imu.dropouts.count"),
    ({"faults": {"imu": {"dropouts": {"count": 2.0}}}}, "faults.imu.dropouts.count"),
    ({"faults": {"imu": {"stuck": {"duration_s": [0.5, 0.1]}}}}, "faults.imu.stuck.duration_s: Value error, expected [low, high]"),
    ({"faults": {"imu": {"scale_factor_ppm": [-1.0, 5.0]}}}, "faults.imu.scale_factor_ppm.0"),
    ({"faults": {"imu": {"timestamp_jitter_s": 1.0}}}, "faults.imu.timestamp_jitter_s"),
    ({"faults": {"imu": {"garbage": {"values": []}}}}, "faults.imu.garbage.values"),
    ({"faults": {"imu": {"clock_steps": {"offsets_s": 0.5}}}}, "faults.imu.clock_steps.offsets_s"),
    ({"faults": {"imu": {"bias_instability": {"time_s": 0.0}}}}, "faults.imu.bias_instability.time_s"),
    ({"faults": {"gnss": {"rtk": {"enabled": 1}}}}, "faults.gnss.rtk.enabled"),
    ({"faults": {"gnss": {"rtk": {"start_mode": "ppp"}}}}, "faults.gnss.rtk.start_mode"),
    ({"faults": {"gnss": {"multipath": {"offset_m": [3.0]}}}}, "faults.gnss.multipath.offset_m"),
    ({"faults": {"gnss": {"overoptimistic": {"factor": "5"}}}}, "faults.gnss.overoptimistic.factor"),
    ({"faults": {"gnss": {"rtk": {"fixed_std_m": [0.0, 0.03]}}}}, "faults.gnss.rtk.fixed_std_m.0"),
    ({"faults": {"camera": {"drop_probability": 1.0}}}, "faults.camera.drop_probability"),
    ({"faults": {"camera": {"exposure_jumps": {"gain": 2.0}}}}, "faults.camera.exposure_jumps.gain: unknown key"),
    ({"faults": {"quiet_start_s": -1.0}}, "faults.quiet_start_s"),
    ({"trials": [{"name": "a", "condition": "noon", "faults": {"imu": {"stuckk": {}}}}]}, "trials.0.faults.imu.stuckk: unknown key"),
    ({"trials": [{"name": "a", "condition": "noon", "faults": "nope"}]}, "trials.0.faults: fault preset 'nope'"),
])
def test_every_fault_key_is_validated(override, message):
    with pytest.raises(ConfigError) as err:
        load_sim_config(None, override)
    assert message in str(err.value) and "default.yaml" in str(err.value)
    assert "\n" not in str(err.value)


def test_cli_takes_a_preset_and_severity(tmp_path, capsys):
    from da4ad.cli import main

    assert main(["simulate", str(tmp_path / "out"), "--faults", "imu_stuck:extreme", "-q"]) == 2
    err = capsys.readouterr().err
    assert "faults.severity: expected one of low, medium, high, got 'extreme'" in err and err.count("\n") == 1
    assert main(["simulate", str(tmp_path / "out"), "--faults", "nope", "-q"]) == 2
    assert "unknown preset; valid: camera_drops" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_a_bad_preset_file_names_its_file_and_key(tmp_path):
    bad = tmp_path / "mine.yaml"
    bad.write_text("base: realistic\nimu: {stuck: {count: two}}\nseverities: {high: {}}\n")
    with pytest.raises(ConfigError, match=r"mine\.yaml: imu\.stuck\.count"):
        load_fault_preset(str(bad))
    loop = tmp_path / "loop.yaml"
    loop.write_text(f"base: {loop}\n")
    with pytest.raises(ConfigError, match="loops"):
        load_fault_preset(str(loop))
    lv = tmp_path / "lv.yaml"
    lv.write_text("severities: {extreme: {}}\n")
    with pytest.raises(ConfigError, match="severities.extreme: unknown level"):
        load_fault_preset(str(lv))


def test_a_clip_too_short_for_its_events_is_a_config_error():
    faults = load_fault_preset("imu_stuck")  # 10 s quiet margins each side
    with pytest.raises(ConfigError, match="faults.imu.stuck"):
        draw_schedule(faults, 1, (0, int(15e9)), 0, PERIOD_NS, np.zeros(0, np.int64))
