"""The causal GTSAM reference of the fault-matrix bench (bench/gtsam_reference.py): accurate at
withheld fixes with exact IMU, pure INS without fixes, causal, withheld fixes never in the graph,
a Huber option against multipath, and the MCAP clip runner."""

from __future__ import annotations

import importlib.util
import sys
from functools import lru_cache
from pathlib import Path
from types import ModuleType

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import B, V, X
from scipy.spatial.transform import Rotation

from da4ad.fusion.dataset import Truth
from da4ad.io.errors import InputError, LogError
from da4ad.io.records import GnssFix, ImuSample, PoseStamped
from da4ad.io.topics import TopicConfig
from da4ad.io.writer import LogWriter
from da4ad.sim.imu import ideal_imu, imu_times
from da4ad.sim.trajectory import GRAVITY
from fusion_testkit import ConstantTwist, trajectory

BENCH = Path(__file__).resolve().parents[2] / "bench" / "gtsam_reference.py"
LEVER = np.array([0.3, 0.0, 1.5])  # m, antenna in the body frame


def _load() -> ModuleType:
    spec = importlib.util.spec_from_file_location("gtsam_reference", BENCH)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["gtsam_reference"] = mod
    spec.loader.exec_module(mod)
    return mod


G = _load()


@lru_cache(maxsize=2)
def _drive() -> tuple[np.ndarray, np.ndarray, np.ndarray, Truth, object]:
    """A town drive (standing still, then straight and turning) with exact 200 Hz IMU."""
    traj = trajectory(40.0, 3)
    t = imu_times(traj, 200.0)
    gyro, accel = ideal_imu(traj, t)
    tt = np.arange(traj.start_ns, traj.end_ns + 1, int(0.01e9))
    s = traj.sample(tt)
    return t, gyro, accel, Truth(tt, s.position, s.rotation.as_quat()), traj


def _fixes(traj: object, stamps: np.ndarray, std: float, seed: int) -> list[GnssFix]:
    """Fixes of the antenna at LEVER with white noise of ``std`` m per axis (honest covariance)."""
    s = traj.sample(stamps)  # type: ignore[attr-defined]
    antenna = s.position + s.rotation.apply(LEVER)
    rng = np.random.default_rng(seed)
    noisy = antenna + rng.normal(0.0, std, antenna.shape) if std > 0 else antenna
    return [GnssFix(int(t), p, np.eye(3) * max(std, 0.01) ** 2) for t, p in zip(stamps, noisy)]


def _options(**kw: object) -> object:
    return G.ReferenceOptions(lever_arm=tuple(LEVER), **kw)


def test_withheld_fixes_scored_and_never_in_the_graph() -> None:
    t, gyro, accel, truth, traj = _drive()
    stamps = np.arange(traj.start_ns, traj.end_ns, int(1e9))
    fixes = _fixes(traj, stamps, 0.5, seed=1)
    fed, held = G.split_withheld(fixes, 5)
    assert len(held) == len(fixes) // 5 and not {f.stamp_ns for f in held} & {
        f.stamp_ns for f in fed}
    ref = G.GtsamReference(_options()).run(t, gyro, accel, fed)
    assert ref.start_mode == "at rest"  # the drive stands still for its first seconds
    # Every fed fix but the start's older one is a GPS factor, in iSAM2's graph too; no withheld.
    assert ref.gps_factor_count == len(fed) - 1
    assert ref.graph_gps_factors == ref.gps_factor_count
    with_fix = set(ref.keyframe_stamps_ns[ref.keyframe_has_fix].tolist())
    assert with_fix == {f.stamp_ns for f in fed[1:]}
    # The 2 s gap around each withheld fix is bridged by an IMU-only keyframe at that fix.
    assert {f.stamp_ns for f in held} <= set(ref.keyframe_stamps_ns.tolist()) - with_fix
    assert ref.imu_factor_count == len(ref.keyframes) - 1

    score = G.score_withheld(t, gyro, accel, fixes, truth, 5, options=_options())
    assert score.stamps_ns.size == len(held) and score.gps_factors == ref.gps_factor_count
    err = np.linalg.norm(score.errors[:, :2], axis=1)
    settled = score.stamps_ns >= traj.start_ns + int(15e9)  # heading known once moving
    assert np.sqrt(np.mean(err[settled] ** 2)) < 0.5
    assert err.max() < 2.5  # the start from rest (heading from the first metres of motion)
    assert 0.35 < score.fix_horizontal_rms < 1.1  # the withheld fixes' own noise (0.71 m)


def test_causal_estimate_is_the_batch_optimum_of_its_data() -> None:
    """Each keyframe's recorded state is the optimum (batch Levenberg-Marquardt) of the graph
    cut at that keyframe: iSAM2's current best, not a partly converged one."""
    t, gyro, accel, _, traj = _drive()
    fixes = _fixes(traj, np.arange(traj.start_ns, traj.end_ns, int(1e9)), 0.5, seed=1)
    ref = G.GtsamReference(_options()).run(t, gyro, accel, G.split_withheld(fixes, 5)[0])
    graph, final = ref.graph, ref._isam.calculateEstimate()
    for k in (6, 9, 25, len(ref.keyframes) - 1):  # in the heading's convergence, and later
        cut = gtsam.NonlinearFactorGraph()
        for i in range(graph.size()):
            f = graph.at(i)
            if f is not None and max(gtsam.Symbol(key).index() for key in f.keys()) <= k:
                cut.add(f)
        init = gtsam.Values()
        for j in range(k + 1):
            init.insert(X(j), final.atPose3(X(j)))
            init.insert(V(j), final.atVector(V(j)))
            init.insert(B(j), final.atConstantBias(B(j)))
        best = gtsam.LevenbergMarquardtOptimizer(cut, init).optimize()
        np.testing.assert_allclose(ref.keyframes[k].state.position(),
                                   best.atPose3(X(k)).translation(), atol=2e-3)


def test_without_fixes_it_is_pure_ins() -> None:
    """Two fixes to start (in motion, noise-free), then none: the estimate is the strapdown
    integration of the IMU from the start state, here written independently of gtsam."""
    t, gyro, accel, truth, traj = _drive()
    t0 = traj.start_ns + int(20e9)
    fixes = _fixes(traj, np.array([t0, t0 + int(1e9)]), 0.0, seed=0)
    ref = G.GtsamReference(_options()).run(t, gyro, accel, fixes)
    assert ref.start_mode == "moving" and ref.gps_factor_count == 1
    kf = ref.keyframes[0]
    assert np.diff(ref.keyframe_stamps_ns).max() <= int(1.5e9)
    assert not ref.keyframe_has_fix[1:].any()
    # Independent strapdown: midpoint samples, R Exp(w dt), p and v with g = (0, 0, -9.80665).
    q = kf.stamp_ns + np.array([int(0.37e9), int(5.5e9), int(12.2e9), int(30e9)])
    tr = (t - t[0]).astype(float)
    edges = np.unique(np.concatenate([[kf.stamp_ns], t[(t > kf.stamp_ns) & (t < q[-1])], q]))
    mid = ((edges[:-1] - t[0]) + (edges[1:] - t[0])) / 2
    w = np.column_stack([np.interp(mid, tr, gyro[:, j]) for j in range(3)]) - \
        kf.bias.gyroscope()
    a = np.column_stack([np.interp(mid, tr, accel[:, j]) for j in range(3)]) - \
        kf.bias.accelerometer()
    dt = np.diff(edges) * 1e-9
    R, v, p = kf.state.attitude().matrix(), kf.state.velocity().copy(), kf.state.position().copy()
    g = np.array([0.0, 0.0, -GRAVITY])
    want = []
    for k in range(len(dt)):
        acc = R @ a[k] + g
        p = p + v * dt[k] + 0.5 * acc * dt[k] ** 2
        v = v + acc * dt[k]
        R = R @ Rotation.from_rotvec(w[k] * dt[k]).as_matrix()
        if edges[k + 1] in q:
            want.append(p.copy())
    got = ref.estimate_at(q)
    np.testing.assert_allclose(got, np.array(want), atol=2e-3)
    # And it drifts as that INS does: away from the truth, growing with time.
    drift = np.linalg.norm(truth.at(q)[0] - got, axis=1)
    assert drift[-1] > 3 * drift[0] and drift[-1] > 0.5


def test_estimate_is_causal() -> None:
    """The estimate at t does not change when the data after t change (here: the fixes)."""
    t, gyro, accel, _, traj = _drive()
    stamps = np.arange(traj.start_ns, traj.end_ns, int(1e9))
    fixes = _fixes(traj, stamps, 0.5, seed=2)
    cut = traj.start_ns + int(30.5e9)
    q = traj.start_ns + np.array([int(x * 1e9) for x in (3.2, 10.0, 17.7, 24.0, 30.4)])
    full = G.GtsamReference(_options()).run(t, gyro, accel, fixes).estimate_at(q)
    moved = [GnssFix(f.stamp_ns, f.position + 3.0, f.covariance) if f.stamp_ns > cut else f
             for f in fixes]
    other = G.GtsamReference(_options()).run(t, gyro, accel, moved)
    np.testing.assert_allclose(other.estimate_at(q), full, atol=1e-9)
    later = cut + int(5e9)
    assert np.linalg.norm(other.estimate_at([later]) - G.GtsamReference(_options()).run(
        t, gyro, accel, fixes).estimate_at([later])) > 0.5
    before = G.GtsamReference(_options()).run(t, gyro, accel, fixes[5:]).estimate_at(
        [traj.start_ns + int(3e9)])
    assert np.isnan(before).all()  # no estimate before the start


def test_fixed_lag_window_gives_the_same_estimate() -> None:
    """gtsam's IncrementalFixedLagSmoother (lag_s) keeps only a window of the graph and gives
    the full iSAM2's causal estimate to within a centimetre or two."""
    t, gyro, accel, _, traj = _drive()
    fixes = _fixes(traj, np.arange(traj.start_ns, traj.end_ns, int(1e9)), 0.5, seed=1)
    fed, held = G.split_withheld(fixes, 5)
    q = np.array([f.stamp_ns for f in held])
    full = G.GtsamReference(_options()).run(t, gyro, accel, fed)
    lag = G.GtsamReference(_options(lag_s=10.0)).run(t, gyro, accel, fed)
    assert lag.gps_factor_count == full.gps_factor_count == full.graph_gps_factors
    assert lag.graph_gps_factors <= 11  # the window's, at 1 Hz
    np.testing.assert_allclose(lag.estimate_at(q), full.estimate_at(q), atol=0.03)


def test_huber_limits_multipath() -> None:
    """A single 15 m multipath spike barely moves the Huber reference; after a 3 s jump it
    returns sooner than the Gaussian one (Huber does not redescend: a lasting jump still pulls)."""
    t, gyro, accel, truth, traj = _drive()
    stamps = np.arange(traj.start_ns, traj.end_ns, int(1e9))
    fixes = _fixes(traj, stamps, 0.5, seed=3)
    off = np.array([0.0, 15.0, 0.0])

    def errors(jump: range, huber_k: float | None, q: np.ndarray) -> np.ndarray:
        bad = [GnssFix(f.stamp_ns, f.position + off, f.covariance) if i in jump else f
               for i, f in enumerate(fixes)]
        est = G.GtsamReference(_options(huber_k=huber_k)).run(t, gyro, accel, bad).estimate_at(q)
        return np.linalg.norm((truth.at(q)[0] - est)[:, :2], axis=1)

    spike = stamps[30:31]
    assert errors(range(30, 31), 1.5, spike)[0] < 0.25 * errors(range(30, 31), None, spike)[0]
    after = stamps[35:42]  # 3 s to 9 s after the jump's last fix
    gauss, huber = errors(range(30, 33), None, after), errors(range(30, 33), 1.5, after)
    assert huber.max() < 1.0 and huber.mean() < 0.5 * gauss.mean()


def test_bad_inputs() -> None:
    t, gyro, accel, _, traj = _drive()
    fixes = _fixes(traj, np.arange(traj.start_ns, traj.start_ns + int(10e9), int(1e9)), 0.5, 0)
    back = t.copy()
    back[100] = back[99]
    with pytest.raises(InputError, match="imu_t_ns: not strictly increasing at index 100"):
        G.GtsamReference().run(back, gyro, accel, fixes)
    with pytest.raises(InputError, match=r"gyro: expected \(\d+, 3\)"):
        G.GtsamReference().run(t, gyro[:, :2], accel, fixes)
    with pytest.raises(InputError, match="withhold_every"):
        G.split_withheld(fixes, 1)
    with pytest.raises(InputError, match="init_fixes"):
        G.ReferenceOptions(init_fixes=1)
    nofix = [GnssFix(f.stamp_ns, f.position, np.zeros((3, 3))) if i == 4 else f
             for i, f in enumerate(fixes)]
    nofix.append(GnssFix(fixes[5].stamp_ns + int(0.5e9), np.full(3, np.nan), np.eye(3), status=-1))
    ref = G.GtsamReference(_options()).run(t, gyro, accel, nofix)
    assert ref.fixes_without_covariance == 1 and ref.skipped_fixes == 1
    assert ref.gps_factor_count == len(fixes) - 1
    # A second fix at a keyframe's stamp is one more factor on that keyframe.
    twice = fixes + [GnssFix(fixes[6].stamp_ns, fixes[6].position + 0.1, fixes[6].covariance)]
    ref2 = G.GtsamReference(_options()).run(t, gyro, accel, twice)
    assert ref2.gps_factor_count == ref2.graph_gps_factors == len(fixes)
    np.testing.assert_array_equal(ref2.keyframe_stamps_ns, ref.keyframe_stamps_ns)


def test_reference_on_log(tmp_path: Path) -> None:
    """The clip runner on an MCAP log written with the project's writer: IMU, 1 Hz GNSS (as
    latitude / longitude) and ground truth, a constant-twist drive."""
    ct = ConstantTwist([8.0, 0.0, 0.0], [0.0, 0.0, 0.05], [10.0, -5.0, 0.0], np.eye(3))
    t0 = 1_772_366_400_000_000_000
    ts = np.arange(0.0, 30.0 + 1e-9, 0.01)  # 100 Hz IMU
    gyro, accel = ct.imu(ts)
    rng = np.random.default_rng(4)
    topics = TopicConfig()
    path = tmp_path / "clip.mcap"
    written: list[GnssFix] = []
    with LogWriter(path, datum=(39.9, 116.4, 50.0)) as w:
        for k, s in enumerate(ts):
            stamp = t0 + int(round(s * 1e9))
            w.write_imu(topics.imu, ImuSample(stamp, gyro[k], accel[k]), 1e-8, 1e-6)
            if k % 5 == 0:  # 20 Hz ground truth
                p, v, R = ct.pose(s)
                w.write_odometry(topics.ground_truth, PoseStamped(
                    stamp, p, Rotation.from_matrix(R).as_quat(), linear_velocity=v))
            if k % 100 == 0:  # 1 Hz GNSS
                p, _, R = ct.pose(s)
                written.append(GnssFix(stamp, p + R @ LEVER + rng.normal(0, 0.3, 3),
                                       np.eye(3) * 0.09))
                w.write_gnss(topics.gnss, written[-1])
    score = G.reference_on_log(path, 5, options=_options())
    assert score.withheld_fixes == 6 and score.fed_fixes == 25
    assert score.gps_factors == 24 and score.stamps_ns.size == 6
    assert abs(score.duration_s - 30.0) < 1e-6 and score.s_per_sim_minute > 0
    assert score.extra["log"] == str(path)
    # The same as the arrays written (GNSS back through latitude / longitude and the datum).
    truth = Truth(t0 + np.round(ts[::5] * 1e9).astype(np.int64),
                  np.array([ct.pose(s)[0] for s in ts[::5]]),
                  np.array([Rotation.from_matrix(ct.pose(s)[2]).as_quat() for s in ts[::5]]))
    direct = G.score_withheld(t0 + np.round(ts * 1e9).astype(np.int64), gyro, accel, written,
                              truth, 5, options=_options())
    np.testing.assert_allclose(score.errors, direct.errors, atol=1e-4)
    # In a steady turn heading trades against the longitudinal accelerometer bias: the error
    # stays near the fixes' own (0.42 m horizontal).
    assert score.horizontal_rms < 0.6
    # A window [10 s, 25 s): the same as the arrays cut to it (the start now in motion).
    window = G.reference_on_log(path, 5, options=_options(), start_s=10.0, end_s=25.0)
    assert window.fed_fixes + window.withheld_fixes == 15  # fixes at 10 s, 11 s, ... 24 s
    cut = (ts >= 10.0 - 1e-9) & (ts < 25.0 - 1e-9)
    direct = G.score_withheld(t0 + np.round(ts[cut] * 1e9).astype(np.int64), gyro[cut],
                              accel[cut], written[10:25], truth, 5, options=_options())
    assert window.start_mode == direct.start_mode == "moving"
    np.testing.assert_allclose(window.errors, direct.errors, atol=1e-4)
    with pytest.raises(LogError, match="GNSS topic /nope"):
        G.reference_on_log(path, options=_options(), topics=TopicConfig(gnss="/nope"))
