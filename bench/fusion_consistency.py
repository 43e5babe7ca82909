"""Monte-Carlo consistency of the ESKF (issue 4, section 4), plus ESKF vs smoother accuracy.

M runs over the simulator's IMU (one drive, independent IMU noise and bias draws per run) with
synthetic DA4AD results (truth + noise drawn from the claimed covariance, 10 % N/A, 3 gross
outliers, a 5 s N/A gap), arriving 30 ms late. Prints: ANEES of (x, y, yaw) against the
chi-square bounds for M, NIS per measurement type, outlier / false-rejection counts, the gap's
3-sigma check, fused vs measurement horizontal RMS, and the smoother side by side on a few runs.

    .venv/bin/python bench/fusion_consistency.py [--runs 50] [--seconds 30] [--smoother-runs 3]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "fusion"))

from da4ad.core.consistency import anees_bounds, chi2_interval  # noqa: E402
from da4ad.fusion.dataset import evaluate, run_dataset, visual_errors  # noqa: E402
from da4ad.fusion.eskf import Eskf  # noqa: E402
from da4ad.fusion.smoother import FixedLagSmoother  # noqa: E402
from da4ad.fusion.synthetic import SyntheticVisualOptions  # noqa: E402
from da4ad.fusion.updaters import Outcome  # noqa: E402
from fusion_testkit import drive_dataset, matched_config  # noqa: E402  (shared with the tests)

GAP = (15.0, 5.0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--smoother-runs", type=int, default=3)
    args = ap.parse_args()
    opts = SyntheticVisualOptions(na_fraction=0.1, outliers=3, na_gaps=(GAP,))
    cfg = matched_config()
    nees, nis, ratios, gap_ratio, gap_err = [], {}, [], [], []
    outliers_total = outliers_rejected = false_rejections = reinits = 0
    wall = 0.0
    data: list = []
    for r in range(args.runs):
        ds, _ = drive_dataset(30.0, seed=100 + r, visual=opts, traj_seed=7, clip_s=args.seconds)
        t0 = time.perf_counter()
        res = run_dataset(Eskf(cfg, ds.height_map), ds)
        wall += time.perf_counter() - t0
        ev = evaluate(res.outputs, ds.truth)
        nees.append(ev.pose2_nees)
        for u in res.update_results:
            if u.outcome == Outcome.ACCEPTED:
                nis.setdefault(u.kind, []).append(u.nis / u.dof)
        start = res.outputs[0].stamp_ns
        outl = {ds.visual[i].stamp_ns for i in ds.outlier_indices if ds.visual[i].stamp_ns > start}
        rej = {u.stamp_ns for u in res.update_results
               if u.kind == "visual" and u.outcome == Outcome.REJECTED}
        outliers_total += len(outl)
        outliers_rejected += len(outl & rej)
        false_rejections += len(rej - outl)
        reinits += res.diagnostics.reinitializations
        rel = (ev.stamps_ns - ds.visual[0].stamp_ns) * 1e-9
        in_gap = (rel >= GAP[0]) & (rel < GAP[0] + GAP[1] + 0.1)
        gap_ratio.append(ev.sigma_ratio[in_gap].max())
        gap_err.append(np.abs(ev.errors[in_gap, :2]).max())
        keep = (rel > 3.0) & ~((rel >= GAP[0]) & (rel < GAP[0] + GAP[1] + 1.0))
        meas = visual_errors(ds.visual, ds.truth, skip=set(ds.outlier_indices.tolist()))
        ratios.append(np.sqrt(np.mean(np.sum(ev.errors[keep, :2] ** 2, axis=1)))
                      / meas.horizontal_rms)
        if r < args.smoother_runs:
            data.append((ds, ev, keep, meas))
    M = args.runs
    n = min(len(x) for x in nees)
    anees = np.mean([x[:n] for x in nees], axis=0)
    epochs = np.arange(600, n, 10)
    lo, hi = anees_bounds(3, M)
    print(f"ESKF Monte-Carlo: M = {M} runs x {args.seconds:.0f} s, 200 Hz IMU, 10 Hz DA4AD "
          f"(10 % N/A, 3 outliers, {GAP[1]:.0f} s N/A gap), replay {wall / M:.2f} s per run")
    print(f"  ANEES (x, y, yaw; n = 3): time-average {anees[epochs].mean():.3f}, "
          f"95 % bounds for M = {M}: [{lo:.3f}, {hi:.3f}], epochs inside: "
          f"{100 * np.mean((anees[epochs] >= lo) & (anees[epochs] <= hi)):.1f} %")
    a, b = chi2_interval(3)
    vis = np.array(nis["visual"]) * 3
    print(f"  NIS visual (m = 3): mean {vis.mean():.3f} (chi2 mean 3), inside the 95 % interval "
          f"[{a:.3f}, {b:.2f}]: {100 * np.mean((vis >= a) & (vis <= b)):.1f} % of {len(vis)}")
    for kind, values in sorted(nis.items()):
        print(f"  NIS/dof {kind:13s}: mean {np.mean(values):.3f} over {len(values)} updates")
    print(f"  outliers rejected: {outliers_rejected} / {outliers_total}; false rejections: "
          f"{false_rejections} (expected at a 99.9 % gate: "
          f"{0.001 * len(vis):.1f}); reinitializations: {reinits}")
    print(f"  {GAP[1]:.0f} s N/A gap: max |error| / own sigma {max(gap_ratio):.2f} (mean of run "
          f"maxima {np.mean(gap_ratio):.2f}), max horizontal error {max(gap_err):.3f} m")
    print(f"  fused / measurement horizontal RMS (outside the gap): mean {np.mean(ratios):.3f}, "
          f"max {max(ratios):.3f} (target <= 0.7)")
    if not data:
        return
    print(f"ESKF vs smoother (lag {cfg.smoother.lag_s} s), {len(data)} runs, horizontal RMS "
          f"outside the gap:")
    sm_cfg = matched_config(estimator="smoother", time={"processing_delay_s": 0.1})
    for k, (ds, ev, keep, meas) in enumerate(data):
        t0 = time.perf_counter()
        sm = FixedLagSmoother(sm_cfg, ds.height_map)
        res = run_dataset(sm, ds)
        el = time.perf_counter() - t0
        ev_s = evaluate(res.outputs, ds.truth)
        sm_keep = np.isin(ev_s.stamps_ns, ev.stamps_ns[keep])
        smoothed = evaluate(sm.smoothed_trajectory(), ds.truth)
        rel = (smoothed.stamps_ns - ds.visual[0].stamp_ns) * 1e-9
        sk = (rel > 3.0) & ~((rel >= GAP[0]) & (rel < GAP[0] + GAP[1] + 1.0))

        def rms(e: np.ndarray) -> float:
            return float(np.sqrt(np.mean(np.sum(e[:, :2] ** 2, axis=1))))

        print(f"  run {k}: measurement {meas.horizontal_rms:.4f} m | ESKF {rms(ev.errors[keep]):.4f}"
              f" m | smoother causal {rms(ev_s.errors[sm_keep]):.4f} m, smoothed (keyframes) "
              f"{rms(smoothed.errors[sk]):.4f} m | smoother replay {el:.1f} s "
              f"({args.seconds / el:.1f}x real time), outputs {len(res.outputs)}")


if __name__ == "__main__":
    main()
