"""A small Monte-Carlo (8 runs x 30 s of the simulator's IMU, synthetic DA4AD measurements with
10 % N/A, 3 gross outliers and a 5 s N/A gap): ANEES inside the chi-square bounds, NIS
consistent, outliers rejected, the gap inside its own 3 sigma, fused error well below the
measurement error. bench/fusion_consistency.py runs the full version (M = 50)."""

from __future__ import annotations


import numpy as np
import pytest

from da4ad.core.consistency import anees_bounds, autocorrelation, chi2_interval, gate
from da4ad.fusion.dataset import evaluate, run_dataset, visual_errors
from da4ad.fusion.eskf import Eskf
from da4ad.fusion.synthetic import SyntheticVisualOptions
from da4ad.fusion.updaters import Outcome
from fusion_testkit import drive_dataset, matched_config

RUNS = 8
GAP = (15.0, 5.0)  # s after the first measurement, N/A throughout


@pytest.fixture(scope="module")
def monte_carlo():
    opts = SyntheticVisualOptions(na_fraction=0.1, outliers=3, na_gaps=(GAP,))
    cfg = matched_config()
    runs = []
    for r in range(RUNS):
        ds, _ = drive_dataset(30.0, seed=100 + r, visual=opts, traj_seed=7, clip_s=30.0)
        res = run_dataset(Eskf(cfg, ds.height_map), ds)
        runs.append((ds, res, evaluate(res.outputs, ds.truth)))
    return runs


def test_anees_inside_chi2_bounds(monte_carlo):
    n = min(len(ev.pose2_nees) for _, _, ev in monte_carlo)
    anees = np.mean([ev.pose2_nees[:n] for _, _, ev in monte_carlo], axis=0)
    lo, hi = anees_bounds(3, RUNS)
    assert (lo, hi) == pytest.approx((1.55, 4.92), abs=0.01)
    epochs = np.arange(600, n, 10)  # after 3 s, every 50 ms
    assert lo < anees[epochs].mean() < hi
    inside = np.mean((anees[epochs] >= lo) & (anees[epochs] <= hi))
    assert inside > 0.85  # 0.95 if perfectly consistent, epochs are correlated


def test_nis_consistent(monte_carlo):
    nis = np.array([u.nis for _, res, _ in monte_carlo for u in res.update_results
                    if u.kind == "visual" and u.outcome == Outcome.ACCEPTED])
    assert len(nis) > 1500
    lo, hi = anees_bounds(3, len(nis))
    truncation = 0.05  # the 99.9 % gate cuts the tail: the mean drops by about this much
    assert lo - truncation < nis.mean() < hi
    a, b = chi2_interval(3, 0.95)
    assert 0.92 < np.mean((nis >= a) & (nis <= b)) < 0.98


def test_outliers_rejected(monte_carlo):
    g = gate(3, matched_config().visual.gate.probability)
    for ds, res, _ in monte_carlo:
        start = res.outputs[0].stamp_ns
        outliers = {ds.visual[i].stamp_ns for i in ds.outlier_indices
                    if ds.visual[i].stamp_ns > start}
        by_stamp = {u.stamp_ns: u for u in res.update_results if u.kind == "visual"}
        for t in outliers:
            assert by_stamp[t].outcome == Outcome.REJECTED and by_stamp[t].nis > g
        rejected = sum(1 for u in by_stamp.values() if u.outcome == Outcome.REJECTED)
        assert rejected - len(outliers) <= 2  # false alarms at a 99.9 % gate
        assert res.diagnostics.reinitializations == 0


def test_na_gap_stays_inside_its_own_three_sigma(monte_carlo):
    for ds, res, ev in monte_carlo:
        first = ds.visual[0].stamp_ns
        rel = (ev.stamps_ns - first) * 1e-9
        in_gap = (rel >= GAP[0]) & (rel < GAP[0] + GAP[1] + 0.1)
        assert in_gap.sum() > 900
        assert ev.sigma_ratio[in_gap].max() < 3.0
        assert np.abs(ev.errors[in_gap, :2]).max() < 0.5
        # The horizontal std (worst direction) grows through the gap and shrinks after it.
        s = np.sqrt(np.linalg.eigvalsh(ev.pose2_cov[:, :2, :2])[:, 1])
        k0, k1 = np.flatnonzero(in_gap)[[0, -1]]
        assert s[k1] > 2 * s[k0]
        assert s[k1 + 400] < 0.5 * s[k1]


def test_fused_error_well_below_measurement_error(monte_carlo):
    """Outside the N/A gap (tested above) the fused horizontal RMS is at most 0.7 x the
    measurements' own RMS (outliers left out of the latter, not of the filter's input)."""
    ratios = []
    for ds, res, ev in monte_carlo:
        meas = visual_errors(ds.visual, ds.truth, skip=set(ds.outlier_indices.tolist()))
        rel = (ev.stamps_ns - ds.visual[0].stamp_ns) * 1e-9
        keep = (rel > 3.0) & ~((rel >= GAP[0]) & (rel < GAP[0] + GAP[1] + 1.0))
        fused = float(np.sqrt(np.mean(np.sum(ev.errors[keep, :2] ** 2, axis=1))))
        ratios.append(fused / meas.horizontal_rms)
    assert max(ratios) <= 0.7, ratios


def test_correlated_errors_are_consistent_with_the_error_state():
    """DA4AD-like errors that persist over frames: 70 / 60 / 80 % of each axis' claimed
    variance from a Gauss-Markov process of 1 s. The white model is far overconfident; with
    visual.error_state matched to that process the ANEES is inside the chi-square bounds and
    the fused error is lower."""
    fraction, tau = (0.7, 0.6, 0.8), 1.0
    opts = SyntheticVisualOptions(na_fraction=0.1, outliers=0, correlated_fraction=fraction,
                                  correlation_time_s=tau)
    configs = {"white": matched_config(),
               "error state": matched_config(visual={"error_state": {
                   "enabled": True, "correlated_fraction": list(fraction),
                   "correlation_time_s": tau}})}
    runs = 6
    anees, rms = {}, {}
    for name, cfg in configs.items():
        nees, err = [], []
        for r in range(runs):
            ds, _ = drive_dataset(30.0, seed=200 + r, visual=opts, traj_seed=7, clip_s=30.0)
            ev = evaluate(run_dataset(Eskf(cfg, ds.height_map), ds).outputs, ds.truth)
            nees.append(ev.pose2_nees[600:5800])  # after 3 s
            err.append(ev.errors[600:5800, :2])
        anees[name] = float(np.mean(nees))
        rms[name] = float(np.sqrt(np.mean(np.sum(np.concatenate(err) ** 2, axis=1))))
    lo, hi = anees_bounds(3, runs)
    assert anees["white"] > 2 * hi, anees  # about 14 against a bound of 5.3
    assert lo < anees["error state"] < hi, anees
    assert rms["error state"] < 0.9 * rms["white"], rms


def test_autocorrelation_of_ar1_white_jittered_and_separate_sequences():
    rng = np.random.default_rng(0)
    n, rho = 20000, 0.7
    x = np.empty((n, 2))
    x[0] = rng.normal(size=2)
    for k in range(1, n):  # column 0: AR(1) with rho per 0.1 s step; column 1 replaced by white
        x[k] = rho * x[k - 1] + np.sqrt(1 - rho ** 2) * rng.normal(size=2)
    x[:, 1] = rng.normal(size=n)
    t = np.arange(n, dtype=np.int64) * 100_000_000 + rng.integers(-5_000_000, 5_000_001, n)  # +-5 ms
    ac = autocorrelation([(x, t)], (0.1, 0.5))
    assert ac[0, 0] == pytest.approx(rho, abs=0.03) and ac[1, 0] == pytest.approx(rho ** 5, abs=0.04)
    assert abs(ac[0, 1]) < 0.03 and abs(ac[1, 1]) < 0.03
    # pairs go by stamp, not by index: blocks of two equal values, the sign flipping from block
    # to block, one frame missing between blocks (an index-based estimate gives about 0 at one
    # step and the sign flip is invisible)
    k = np.arange(3000)
    stamps = (k // 2 * 3 + k % 2) * 100_000_000
    v = np.where((k // 2) % 2 == 0, 1.0, -1.0)[:, None]
    ac = autocorrelation([(v, stamps)], (0.1, 0.2))
    assert ac[0, 0] == pytest.approx(1.0) and ac[1, 0] == pytest.approx(-1.0)
    # two constant sequences of opposite sign: perfectly correlated within each, never paired
    a = (np.ones((10, 1)), t[:10] - t[0])
    b = (-np.ones((10, 1)), t[:10] - t[0])
    assert autocorrelation([a, b], (0.1,))[0, 0] == pytest.approx(1.0)
    assert np.isnan(autocorrelation([(x[:3], t[:3])], (2.0,))).all()  # no pair 2 s apart
    assert np.isnan(autocorrelation([(np.ones((10, 1)), t[:10])], (0.1,))).all()  # constant
    with pytest.raises(ValueError, match="positive"):
        autocorrelation([(x, t)], ())


def test_gnss_error_state_carries_da4ad_gaps():
    """GNSS fixes with the simulator's wandering bias (0.3 m, 60 s, beside 0.5 m white noise) and
    an 8 s DA4AD N/A stretch: the white model averages the fixes into a confident wrong answer;
    with gnss.error_state (the simulator's persistent share, 26 %, 60 s) the bias is learnt
    while DA4AD is there, so through the stretch the error is smaller and inside its own
    covariance."""
    import dataclasses

    from da4ad.sim.gnss import GnssConfig as SimGnss, simulate_gnss

    opts = SyntheticVisualOptions(na_fraction=0.0, outliers=0, na_gaps=((14.0, 8.0),))
    sim = SimGnss(enabled=True, outage_rate_per_min=0.0)
    gnss = {"lever_arm": list(sim.lever_arm_m)}
    configs = {"white": matched_config(gnss=gnss),
               "error state": matched_config(gnss={**gnss, "error_state": {
                   "enabled": True, "correlated_fraction": [0.26, 0.26, 0.08],
                   "correlation_time_s": 60.0}})}
    err = {name: [] for name in configs}
    nees = {name: [] for name in configs}
    for r in range(4):
        ds, traj = drive_dataset(30.0, seed=300 + r, visual=opts, traj_seed=7, clip_s=24.0)
        fixes = [f for f in simulate_gnss(traj, sim, seed=400 + r) if f.stamp_ns <= ds.imu[-1].stamp_ns]
        ds = dataclasses.replace(ds, gnss=fixes)
        for name, cfg in configs.items():
            ev = evaluate(run_dataset(Eskf(cfg, ds.height_map), ds).outputs, ds.truth)
            rel = (ev.stamps_ns - ds.visual[0].stamp_ns) * 1e-9
            gap = (rel > 16.0) & (rel < 22.0)
            err[name].append(ev.errors[gap, :2])
            nees[name].append(ev.pose2_nees[gap])
    rms = {k: float(np.sqrt(np.mean(np.sum(np.concatenate(v) ** 2, axis=1)))) for k, v in err.items()}
    mean_nees = {k: float(np.mean(np.concatenate(v))) for k, v in nees.items()}
    assert rms["error state"] < 0.8 * rms["white"], rms
    # ideal 3; measured: white 6.7, error state 3.6
    assert 1.5 < mean_nees["error state"] < 4.5 < mean_nees["white"], mean_nees
