"""The replay report without ground truth (NIS per sensor, innovations and their whiteness, GNSS
residuals, covariance, status timeline, DA4AD / GNSS agreement), and the fused NEES with its
frames right: against an independent calculation from fused.mcap and on a record whose
covariance is far from isotropic."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from scipy.spatial.transform import Rotation

from da4ad.core.consistency import whiteness
from da4ad.fusion.dataset import run_dataset
from da4ad.fusion.eskf import Eskf
from da4ad.fusion.synthetic import SyntheticVisualOptions
from da4ad.io.poses import PoseTrack
from da4ad.io.tum import read_tum
from da4ad.io.records import GnssFix
from da4ad.pipeline import measured_pose, world_covariance
from da4ad.replay_config import load_replay_config
from da4ad.replay import main as replay
from da4ad.report import ReplayRecord, compute_metrics, report_markdown, write_report
from da4ad.sim.config import load_sim_config
from da4ad.sim.drive import main as simulate
from da4ad.sinks import FUSED_TOPIC, Recorder

sys.path.insert(0, str(Path(__file__).parent / "fusion"))
from fusion_testkit import drive_dataset, matched_config  # noqa: E402

TRUTH_TOPIC = "/ground_truth/odometry"


# ---- a mapless replay of a short simulated drive, with and without its truth -----------------

@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    root = tmp_path_factory.mktemp("notruth")
    cfg = load_sim_config(None, {"route": {"length_m": 300.0}, "drive": {"start_still_s": 1.0},
                                 "gnss": {"outage_rate_per_min": 0.0}})
    simulate(cfg, root / "logs", trials=[1], duration_s=16.0, progress=False)
    return root, sorted((root / "logs").glob("01_*.mcap"))[0]


@pytest.fixture(scope="module")
def with_truth(drive):
    root, log = drive
    out = root / "truth"
    return out, json.loads(replay(log, None, out, load_replay_config(None), progress=False).read_text())


@pytest.fixture(scope="module")
def without_truth(drive):
    root, log = drive
    out = root / "none"
    cfg = load_replay_config(None, {"topics": {"ground_truth": "/not/in/the/log"}})
    return out, json.loads(replay(log, None, out, cfg, progress=False).read_text())


def _stamp(msg) -> int:
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def _yaw(q) -> float:
    return float(Rotation.from_quat([q.x, q.y, q.z, q.w]).as_euler("ZYX")[0])


def test_fused_nees_matches_an_independent_calculation_from_fused_mcap(with_truth):
    """Read fused.mcap back with mcap_ros2: the fused Odometry's pose covariance over (x, y,
    rot_z) in the world, errors against the truth Odometry (linear / unwrapped-yaw
    interpolation) in the world: the report's mean NEES is the same figure. Errors rotated into
    the truth's body frame against the same world covariance (the old bug) differ by far more
    than the tolerance on this drive."""
    out, m = with_truth
    fused, truth = [], []
    with open(out / "fused.mcap", "rb") as f:
        for _s, ch, _m, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
                topics=[FUSED_TOPIC, TRUTH_TOPIC]):
            p = msg.pose.pose.position
            row = (_stamp(msg), p.x, p.y, _yaw(msg.pose.pose.orientation))
            if ch.topic == FUSED_TOPIC:
                C = np.array(msg.pose.covariance).reshape(6, 6)[np.ix_([0, 1, 5], [0, 1, 5])]
                fused.append((row, C))
            else:
                truth.append(row)
    tr = np.array(sorted(truth))
    ft = np.array([r[0] for r, _ in fused])
    inside = (ft >= tr[0, 0]) & (ft <= tr[-1, 0])
    ts, q = (tr[:, 0] - tr[0, 0]) * 1e-9, (ft[inside] - tr[0, 0]) * 1e-9
    gt = np.column_stack([np.interp(q, ts, tr[:, 1]), np.interp(q, ts, tr[:, 2]),
                          np.interp(q, ts, np.unwrap(tr[:, 3]))])
    est = np.array([r[1:] for r, _ in fused])[inside]
    C = np.array([c for _, c in fused])[inside]
    e = est - gt
    e[:, 2] = (e[:, 2] + np.pi) % (2 * np.pi) - np.pi
    independent = np.einsum("ni,ni->n", e, np.linalg.solve(C, e[..., None])[..., 0])
    assert m["fused_nees"]["epochs"] == len(independent) > 500
    assert m["fused_nees"]["mean"] == pytest.approx(independent.mean(), rel=0.01)
    c, s = np.cos(gt[:, 2]), np.sin(gt[:, 2])
    body = np.column_stack([c * e[:, 0] + s * e[:, 1], -s * e[:, 0] + c * e[:, 1], e[:, 2]])
    wrong = np.einsum("ni,ni->n", body, np.linalg.solve(C, body[..., None])[..., 0]).mean()
    assert abs(wrong - independent.mean()) > 0.03 * independent.mean()


def test_truth_tum_is_written_from_the_logs_truth(with_truth):
    out, m = with_truth
    assert m["ground_truth"] is True
    t, p, q = read_tum(out / "truth.tum")
    assert len(t) > 1000 and np.all(np.diff(t) > 0)
    with open(out / "fused.mcap", "rb") as f:
        first = next(msg for _s, _c, _m, msg in make_reader(
            f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(topics=[TRUTH_TOPIC]))
    np.testing.assert_allclose(p[0], [first.pose.pose.position.x, first.pose.pose.position.y,
                                      first.pose.pose.position.z], atol=1e-6)


def test_replay_without_truth_writes_what_it_can_know(without_truth, with_truth):
    out, m = without_truth
    assert m["ground_truth"] is False and m["table1"] == {} and "fused_nees" not in m
    g = m["nis"]["gnss"]  # the simulator's receiver claims its own noise: NIS near its dof
    assert g["count"] > 30 and g["dof"] == [3]
    assert 0.5 < g["mean_per_dof"] < 2.0 and 70.0 < g["inside_pct"] <= 100.0
    assert g["windows"] == g["count"] // 10
    inn = m["innovation"]["gnss"]
    assert len(inn["mean"]) == 3 and all(0.6 < s < 1.6 for s in inn["std"])
    assert len(inn["whiteness"]["autocorrelation"]) == 5
    res = m["gnss_residual"]
    assert res["compared"] > 30 and 0.05 < res["horizontal_rms_m"] < 2.0
    cov = m["covariance"]
    assert 0.0 < cov["horizontal_sigma_max_m"]["last"] < 2.0 and cov["sigma_yaw_deg"]["max"] > 0.0
    segs = m["status_timeline"]["segments"]
    assert segs and segs[0]["start_s"] == 0.0 and segs[-1]["end_s"] > 5.0
    assert any(e["kind"] == "initialized" for e in m["status_timeline"]["events"])
    assert m["da4ad_gnss_agreement"] is None  # no map, no DA4AD
    # the same fusion as with truth: the truth was never an input
    assert m["fused_epochs"] == with_truth[1]["fused_epochs"]
    assert m["nis"]["gnss"]["mean"] == pytest.approx(with_truth[1]["nis"]["gnss"]["mean"], rel=1e-9)
    md = (out / "report.md").read_text()
    for heading in ("**No ground truth**", "## NIS per sensor", "## Innovations", "## GNSS residuals",
                    "## DA4AD and GNSS agreement", "## Covariance over time", "## Status timeline"):
        assert heading in md, heading
    for name in ("covariance.png", "nis.png", "availability.png"):
        assert (out / name).stat().st_size > 1000, name
    for name in ("truth.tum", "trajectory.png", "errors.png", "error_cdf.png"):
        assert not (out / name).exists(), name


# ---- a record built from a synthetic run (no simulator log) ---------------------------------

def _record(inflation: float, seed: int = 3) -> ReplayRecord:
    """An ESKF run on a simulated drive with synthetic DA4AD results (their claimed covariance
    true) and GNSS fixes at 2 Hz (truth plus noise of the claimed 0.3 m), DA4AD's covariance
    taken ``inflation`` times; as the replay would record it, without truth."""
    ds, _ = drive_dataset(30.0, seed=seed, visual=SyntheticVisualOptions(na_fraction=0.1, outliers=0),
                          clip_s=20.0)
    rng = np.random.default_rng(seed)
    tg = np.arange(ds.truth.stamps_ns[0] + int(0.25e9), ds.truth.stamps_ns[-1], int(0.5e9))
    pos, _ = ds.truth.at(tg)
    cov = np.diag([0.09, 0.09, 0.25])
    ds.gnss = [GnssFix(int(t), p + rng.multivariate_normal(np.zeros(3), cov), cov)
               for t, p in zip(tg, pos)]
    est = Eskf(matched_config(visual={"inflation": inflation}), ds.height_map)
    res = run_dataset(est, ds)
    rec = Recorder()
    for s in res.outputs:
        rec.add_state(s)
    meas = ds.visual
    ups = [u for u in res.update_results if u.dof > 0]
    inn = np.full((len(ups), 3), np.nan)
    for i, u in enumerate(ups):
        inn[i, :len(u.innovation)] = u.innovation
    vis = {u.stamp_ns: u for u in ups if u.kind == "visual"}
    return ReplayRecord(
        t=np.array(rec.t, np.int64), est=np.column_stack([np.array(rec.xyz)[:, :2], rec.yaw]),
        cov3=np.array(rec.cov3), status=np.array(rec.status), est_z=np.array(rec.xyz)[:, 2],
        meas_t=np.array([m.stamp_ns for m in meas], np.int64),
        meas_est=np.array([measured_pose(m) if m.available else [np.nan] * 3 for m in meas]),
        meas_available=np.array([m.available for m in meas]),
        meas_accepted=np.array([m.stamp_ns in vis and vis[m.stamp_ns].outcome == 0 for m in meas]),
        meas_nis=np.array([vis[m.stamp_ns].nis if m.stamp_ns in vis else np.nan for m in meas]),
        meas_cov=np.array([world_covariance(m) if m.available else np.full((3, 3), np.nan) for m in meas]),
        meas_reason=tuple("" if m.available else m.reason for m in meas),
        upd_kind=tuple(u.kind for u in ups), upd_t=np.array([u.stamp_ns for u in ups], np.int64),
        upd_outcome=np.array([int(u.outcome) for u in ups]), upd_nis=np.array([u.nis for u in ups]),
        upd_dof=np.array([u.dof for u in ups]), upd_innovation=inn,
        gnss_t=tg, gnss_xyz=np.array([g.position for g in ds.gnss]),
        gnss_cov=np.array([g.covariance for g in ds.gnss]), gnss_status=np.zeros(len(tg), int),
        diagnostics=res.diagnostics.as_dict(), wall_s=1.0, log_span_s=20.0,
        info={"log": "synthetic.mcap", "map": "", "interrupted": False, "cameras": ["front"],
              "estimator": "Eskf", "latency_mode": "fixed"})


@pytest.fixture(scope="module")
def consistent():
    return _record(1.0)


def test_consistent_synthetic_filter_reports_nis_near_its_dof(consistent, tmp_path):
    m, rows, _ = compute_metrics(consistent)
    assert rows == {} and m["ground_truth"] is False
    v = m["nis"]["visual"]
    assert v["count"] > 150 and tuple(v["dof"]) == (3,)
    assert 0.75 < v["mean_per_dof"] < 1.3 and 85.0 < v["inside_pct"] <= 100.0
    assert m["innovation"]["visual"]["whiteness"]["white"]
    assert all(0.75 < s < 1.3 for s in m["innovation"]["visual"]["std"])
    av = m["availability"]
    assert av["na"] == sum(av["na_reasons"].values()) > 0 and "synthetic N/A" in av["na_reasons"]
    a = m["da4ad_gnss_agreement"]  # both claim their true covariance: chi2(2)
    assert a["pairs"] > 30 and 1.2 < a["mahalanobis2_mean"] < 3.0 and a["inside_95pct_pct"] > 85.0
    assert m["gnss_residual"]["compared"] > 30
    md = report_markdown(m, rows)
    assert "| visual |" in md and "| gnss |" in md and "**No ground truth**" in md
    write_report(tmp_path, consistent)
    assert json.loads((tmp_path / "metrics.json").read_text())["nis"]["visual"]["count"] == v["count"]
    assert (tmp_path / "nis.png").is_file() and not (tmp_path / "errors.png").exists()


def test_overconfident_filter_is_seen_without_truth(consistent):
    """DA4AD's covariance taken 5x too small: its NIS per dof far above the band of the mean,
    most results outside their own band; the consistent run is inside (or near) it."""
    over, _, _ = compute_metrics(_record(0.2))
    good, _, _ = compute_metrics(consistent)
    o, g = over["nis"]["visual"], good["nis"]["visual"]
    assert o["mean_per_dof"] > 2.0 * g["mean_per_dof"] and o["mean_per_dof"] > o["mean_band"][1]
    assert o["inside_pct"] < g["inside_pct"] - 20.0 and o["windows_inside_pct"] < g["windows_inside_pct"]


def test_whiteness_passes_white_noise_and_fails_ar1():
    rng = np.random.default_rng(11)
    white = rng.normal(size=(1500, 3))
    w = whiteness(white, lags=5)
    assert w.white and w.bound == pytest.approx(1.96 / np.sqrt(1500), rel=1e-3)
    assert np.max(np.abs(w.autocorrelation)) < 0.1
    ar = np.zeros((1500, 3))
    for k in range(1, 1500):
        ar[k] = 0.9 * ar[k - 1] + rng.normal(size=3)
    a = whiteness(ar, lags=5)
    assert not a.white and a.outside_pct == 100.0
    np.testing.assert_allclose(np.array(a.autocorrelation)[0], 0.9, atol=0.05)


def test_fused_nees_uses_world_frame_errors_with_the_world_covariance():
    """An anisotropic world-frame covariance (sigma x 1 m, y 0.1 m) on a track turning through
    every heading, errors drawn from it: NEES averages its dof 3. Errors taken in the truth's
    body frame against the same covariance (the old bug) would not."""
    rng = np.random.default_rng(5)
    n = 4000
    t = np.arange(n, dtype=np.int64) * 10_000_000
    yaw = np.linspace(0.0, 4 * np.pi, n)
    truth = np.column_stack([50 * np.cos(yaw), 50 * np.sin(yaw), np.zeros(n)])
    P = np.diag([1.0, 0.01, 1e-4])
    err = rng.multivariate_normal(np.zeros(3), P, n)
    est = np.column_stack([truth[:, :2] + err[:, :2], (yaw + np.pi / 2 + err[:, 2] + np.pi) % (2 * np.pi) - np.pi])
    quat = Rotation.from_euler("z", (yaw + np.pi / 2)[:, None]).as_quat()
    r = ReplayRecord(t=t, est=est, cov3=np.repeat(P[None], n, 0), status=np.full(n, 2),
                     truth=PoseTrack(t, truth, quat),
                     info={"log": "x.mcap", "map": "", "interrupted": False, "cameras": ["front"],
                           "estimator": "Eskf", "latency_mode": "fixed"})
    m, rows, _ = compute_metrics(r)
    assert m["fused_nees"]["mean"] == pytest.approx(3.0, abs=0.2)
    assert rows["fused"].frames == n
