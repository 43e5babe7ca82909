"""`da4ad tune --latency`: a constant camera latency estimated from the recorded DA4AD results
re-stamped by each candidate, with truth (the tune's objective) and without (pooled NIS);
re-stamping; the identifiability warning on a straight constant-speed drive without GNSS; the
profile written with the estimate; the CLI plumbing."""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from da4ad.fusion.dataset import Dataset, Truth
from da4ad.fusion.synthetic import SyntheticVisualOptions, synthetic_visual
from da4ad.fusion.tuning import LatencySearch, TuneSpace, estimate_latency, restamp_visual
from da4ad.fusion.updaters.height import FunctionHeightMap
from da4ad.io.errors import InputError
from da4ad.io.records import ImuSample
from da4ad.sim.gnss import GnssConfig, simulate_gnss

sys.path.insert(0, str(Path(__file__).parent / "fusion"))
from fusion_testkit import ConstantTwist, drive_dataset, matched_config  # noqa: E402

SEARCH = LatencySearch(lo_s=-0.1, hi_s=0.2, step_s=0.04)  # coarse 40 ms grid, then Brent to 1 ms
VISUAL = SyntheticVisualOptions(na_fraction=0.1, outliers=1)
SPACE = TuneSpace(inflation=(0.5, 1.0, 2.0), accelerometer_noise_scale=(1.0,),
                  gyroscope_noise_scale=(1.0,), gate_probability=(0.999,), rounds=1)


def late_drive(latency_s: float, gnss: bool = True) -> Dataset:
    """A 10 s town drive (speed 0..11 m/s, turns) whose synthetic DA4AD results measure the pose
    at each exposure but are stamped ``latency_s`` later; 5 Hz GNSS without bias at the body
    origin."""
    ds, traj = drive_dataset(30.0, seed=21, visual=VISUAL, clip_s=10.0)
    exposure = np.array([m.stamp_ns for m in ds.visual])
    s = traj.sample(exposure)
    vis = synthetic_visual(exposure, s.position, s.rotation.as_matrix(), VISUAL, seed=1021).measurements
    d = int(round(latency_s * 1e9))
    fixes = [f for f in simulate_gnss(traj, GnssConfig(rate_hz=5.0, outage_rate_per_min=0.0, bias_std_m=0.0,
                                                       lever_arm_m=(0.0, 0.0, 0.0)), seed=3)
             if f.stamp_ns <= ds.imu[-1].stamp_ns] if gnss else []
    return replace(ds, visual=[replace(m, stamp_ns=m.stamp_ns + d) for m in vis], gnss=fixes,
                   name=f"late{1e3 * latency_s:.0f}ms")


def straight_drive(latency_s: float) -> Dataset:
    """10 s straight at a constant 10 m/s, no GNSS, DA4AD results stamped ``latency_s`` late."""
    t0 = 10**12
    tw = ConstantTwist([10.0, 0.0, 0.0], np.zeros(3), np.zeros(3), np.eye(3))
    rng = np.random.default_rng(5)
    t = np.arange(0, int(10e9), int(5e6))
    gyro, accel = tw.imu(t * 1e-9)
    gyro = gyro + rng.normal(0.0, 1e-3, gyro.shape)
    accel = accel + rng.normal(0.0, 1e-2, accel.shape)
    imu = [ImuSample(t0 + int(t[k]), gyro[k], accel[k]) for k in range(len(t))]
    poses = [tw.pose(x * 1e-9) for x in np.arange(int(0.05e9), int(9.9e9), int(0.1e9))]
    cam = t0 + np.arange(int(0.05e9), int(9.9e9), int(0.1e9))
    vis = synthetic_visual(cam, np.array([p for p, _, _ in poses]), np.array([R for _, _, R in poses]),
                           VISUAL, seed=7).measurements
    tt = np.arange(0, int(10e9), int(1e7))
    tp = [tw.pose(x * 1e-9) for x in tt]
    truth = Truth(t0 + tt, np.array([p for p, _, _ in tp]),
                  Rotation.from_matrix(np.array([R for _, _, R in tp])).as_quat())
    d = int(round(latency_s * 1e9))
    return Dataset(imu, [replace(m, stamp_ns=m.stamp_ns + d) for m in vis], truth,
                   height_map=FunctionHeightMap(lambda x, y: 0.0 * x), visual_delay_ns=int(0.03e9),
                   name="straight")


@pytest.fixture(scope="module")
def late80() -> Dataset:
    return late_drive(0.08)


def test_restamping_moves_the_stamp_keeps_the_pose_and_the_arrival(late80):
    out = restamp_visual(late80, 0.05)
    a, b = late80.visual[3], out.visual[3]
    assert b.stamp_ns == a.stamp_ns - 50_000_000
    assert np.array_equal(a.prior, b.prior) and np.array_equal(a.offset, b.offset)
    assert out.visual_delay_ns == late80.visual_delay_ns + 50_000_000  # arrives when it did
    assert restamp_visual(late80, -1.0).visual_delay_ns == 0  # never before its new stamp
    assert restamp_visual(late80, 0.0) is late80
    with pytest.raises(InputError, match="latency search"):
        LatencySearch(lo_s=0.1, hi_s=0.0)


@pytest.mark.parametrize("truth", [True, False])
def test_an_80_ms_latency_is_found_with_and_without_truth(late80, truth):
    """With truth the tune's score (RMS with the NEES penalty) sees the along-track shift; without,
    the pooled NIS sees DA4AD disagree with GNSS and with the IMU's speed changes."""
    ds = late80 if truth else replace(late80, truth=None)
    est = estimate_latency([ds], matched_config(), SEARCH, truth=truth)
    assert est.adopted and not est.warning, est.text()
    assert abs(est.latency_s - 0.08) < 0.01, est.text()
    assert est.score < est.score_at_zero and est.resolution_s < SEARCH.max_resolution_s
    assert est.objective == ("truth" if truth else "nis")
    assert "adopted" in est.text() and len(est.evaluated) == len({x for x, _ in est.evaluated})


def test_no_latency_gives_about_zero():
    est = estimate_latency([replace(late_drive(0.0), truth=None)], matched_config(), SEARCH, truth=False)
    assert est.adopted and abs(est.latency_s) < 0.005, est.text()


def test_straight_constant_speed_without_gnss_is_not_identifiable_without_truth():
    """A constant latency there is a constant along-track shift the IMU cannot tell: the pooled
    NIS is flat, the estimate is not adopted and the warning says why; with truth the shift
    itself is seen."""
    ds = straight_drive(0.08)
    blind = estimate_latency([replace(ds, truth=None)], matched_config(), SEARCH, truth=False)
    assert not blind.adopted and blind.applied_s == 0.0
    assert "weakly identifiable" in blind.warning and "\n" not in blind.warning
    assert blind.resolution_s > SEARCH.max_resolution_s
    assert "not adopted" in blind.text() and "warning:" in blind.text()
    seen = estimate_latency([ds], matched_config(), SEARCH, truth=True)
    assert seen.adopted and abs(seen.latency_s - 0.08) < 0.01, seen.text()


def test_tune_main_latency_writes_the_tuned_config_and_a_profile_that_loads(late80, tmp_path, monkeypatch):
    """da4ad.tune.main --latency --profile-out: the report carries the estimate, the noise is
    searched on the re-stamped results, the profile copy (of the simulator's) has cameras[].latency_s
    moved by the estimate and loads back."""
    import da4ad.tune as T
    from da4ad.fusion.config import load_fusion_config
    from da4ad.fusion.tuning import save_config
    from da4ad.io.profile import load_profile
    from da4ad.replay_config import load_replay_config

    monkeypatch.setattr(T, "record_dataset", lambda path, *a, truth=True, **k: late80 if truth else
                        replace(late80, truth=None))
    monkeypatch.setattr(T, "TuneSpace", lambda: SPACE)
    monkeypatch.setattr(T, "LatencySearch", lambda: SEARCH)
    save_config(matched_config(), tmp_path / "base.yaml")
    cfg = load_replay_config(None, {"fusion": str(tmp_path / "base.yaml")})
    with pytest.raises(InputError, match="--profile-out goes with --latency"):
        T.main([tmp_path / "a.mcap"], tmp_path / "m.db", tmp_path / "t.yaml", cfg, profile_out=tmp_path / "p.yaml")
    out, report = T.main([tmp_path / "a.mcap"], tmp_path / "m.db", tmp_path / "tuned.yaml", cfg,
                         latency=True, profile_out=tmp_path / "prof.yaml")
    assert report.latency is not None and report.latency.adopted
    assert abs(report.latency.latency_s - 0.08) < 0.01
    assert report.best.horizontal_rms < 0.1  # the noise search ran on the re-stamped results
    load_fusion_config(out)
    assert "camera latency" in out.read_text()
    prof = load_profile(tmp_path / "prof.yaml")
    assert prof.camera("front").latency_s == pytest.approx(report.latency.latency_s, abs=1e-6)
    assert "camera latency" in (tmp_path / "prof.yaml").read_text().splitlines()[1]


def test_cli_parses_latency_and_profile_out():
    from da4ad.cli import build_parser
    args = build_parser().parse_args(["tune", "a.mcap", "--map", "m.db", "--out", "o.yaml", "--latency",
                                      "--profile-out", "p.yaml"])
    assert args.latency and args.profile_out == "p.yaml"
    assert not build_parser().parse_args(["tune", "a.mcap", "--map", "m.db", "--out", "o.yaml"]).latency
