"""Where a replay's fused covariance is overconfident: NEES per axis and by time since the last
DA4AD result, from `da4ad replay` output folders (the README's split of the held-out NEES).

Reads OUT/fused.mcap (the fused odometry and the log's ground truth, both written by the
replay) and OUT/measurements.csv (which DA4AD results were available). Per axis, the NEES is
e^2 / sigma^2 with the odometry's own covariance (x, y in the world, yaw; ideal 1 each); the
horizontal NEES over (x, y) (ideal 2) is split by the time since the last available DA4AD
result, so the excess can be told apart from drift in N/A stretches.

    .venv/bin/python bench/fused_nees_axes.py OUT_DIR [OUT_DIR ...] [--every 5]
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from da4ad.core.so3 import wrap_angle
from da4ad.io.reader import LogReader

SINCE_BINS_S = ((0.0, 0.5), (0.5, 2.0), (2.0, 5.0), (5.0, np.inf))


def read_run(out: Path, every: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(stamps (N,) ns, errors (N, 3) estimate - truth (x m, y m, yaw rad), covariances (N, 3, 3)
    of (x, y, yaw), available DA4AD stamps (M,) ns) of every ``every``-th fused epoch with truth."""
    est, gt = {}, {}
    for topic, rec in LogReader(out / "fused.mcap").messages(["/da4ad/odometry", "/ground_truth/odometry"]):
        (est if topic == "/da4ad/odometry" else gt)[rec.stamp_ns] = rec
    stamps = np.array(sorted(set(est) & set(gt)), dtype=np.int64)[::every]
    if stamps.size == 0:
        raise SystemExit(f"{out}: no fused epoch with ground truth at the same stamp")
    e_pos = np.array([est[t].position[:2] for t in stamps]) - np.array([gt[t].position[:2] for t in stamps])
    yaw = [Rotation.from_quat([d[t].orientation for t in stamps]).as_euler("ZYX")[:, 0] for d in (est, gt)]
    e_yaw = wrap_angle(yaw[0] - yaw[1])
    C6 = np.array([np.asarray(est[t].covariance).reshape(6, 6) for t in stamps])
    C = C6[:, [0, 1, 5]][:, :, [0, 1, 5]]
    with open(out / "measurements.csv", newline="") as f:
        ok = np.array(sorted(int(r["stamp_ns"]) for r in csv.DictReader(f) if r["available"] == "1"),
                      dtype=np.int64)
    return stamps, np.column_stack([e_pos, e_yaw]), C, ok


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path, help="da4ad replay output folders")
    ap.add_argument("--every", type=int, default=5, help="use every n-th fused epoch")
    args = ap.parse_args()
    print("| run | NEES x | NEES y | NEES yaw | " + " | ".join(
        f"horizontal NEES, {lo:g}-{hi:g} s since DA4AD (share)" for lo, hi in SINCE_BINS_S) + " |")
    print("|---|---:|---:|---:|" + "---:|" * len(SINCE_BINS_S))
    for out in args.runs:
        t, e, C, ok = read_run(out, args.every)
        per_axis = np.mean(e ** 2 / np.diagonal(C, axis1=1, axis2=2), axis=0)
        exy = e[:, :2]
        horizontal = np.einsum("ni,ni->n", exy, np.linalg.solve(C[:, :2, :2], exy[..., None])[..., 0])
        i = np.searchsorted(ok, t, side="right") - 1
        since = np.where(i >= 0, (t - ok[np.maximum(i, 0)]) * 1e-9, np.inf)
        cells = []
        for lo, hi in SINCE_BINS_S:
            sel = (since >= lo) & (since < hi)
            cells.append(f"{horizontal[sel].mean():.2f} ({100 * sel.mean():.0f} %)" if sel.any() else "-")
        print(f"| {out.name} | {per_axis[0]:.2f} | {per_axis[1]:.2f} | {per_axis[2]:.2f} | "
              + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
