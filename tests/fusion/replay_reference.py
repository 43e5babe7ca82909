"""A fixed ESKF replay of a simulated drive recorded as arrays, to hold speed work on the
filter to the same results: the fused state every second epoch, the covariance (upper
triangle) at every twentieth epoch, and every update result (kind, stamp, outcome, NIS, dof, normalized
innovation). Two cases: the 15-state model with DA4AD and GNSS, and the 20-state model
(DA4AD's and GNSS's correlated errors) with GNSS's lever arm.

    .venv/bin/python tests/fusion/replay_reference.py   # writes tests/fusion/data/replay_reference.npz
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from da4ad.fusion.dataset import run_dataset  # noqa: E402
from da4ad.fusion.eskf import Eskf  # noqa: E402
from da4ad.io.records import GnssFix  # noqa: E402
from fusion_testkit import drive_dataset, matched_config  # noqa: E402

DATA = Path(__file__).resolve().parent / "data" / "replay_reference.npz"
CASES = ("base", "correlated")
KINDS = ("visual", "gnss", "height", "level", "nonholonomic")
STATE_EVERY = 2  # epochs between two recorded states
COV_EVERY = 20  # epochs between two recorded covariances


def _config(case: str) -> Any:
    if case == "base":
        return matched_config()
    return matched_config(visual={"error_state": {"enabled": True}},
                          gnss={"error_state": {"enabled": True}, "lever_arm": [0.5, -0.2, 1.2]})


def run_case(case: str) -> dict[str, np.ndarray]:
    """The arrays of one case's replay (6 s of a drive, DA4AD at 10 Hz 30 ms late, GNSS at
    2 Hz from the truth with a seeded error)."""
    ds, traj = drive_dataset(30.0, seed=3, clip_s=6.0)
    rng = np.random.default_rng(7)
    tg = np.arange(traj.start_ns + int(0.25e9), ds.imu[-1].stamp_ns, int(0.5e9))
    sg = traj.sample(tg)
    lever = np.asarray(_config(case).gnss.lever_arm, dtype=float)
    ant = sg.position + np.einsum("nij,j->ni", sg.rotation.as_matrix(), lever)
    cov = np.diag([0.3, 0.3, 0.6]) ** 2
    ds.gnss = [GnssFix(int(t), ant[k] + rng.normal(0.0, [0.3, 0.3, 0.6]), cov)
               for k, t in enumerate(tg.tolist())]
    ds.gnss_delay_ns = int(0.1e9)
    res = run_dataset(Eskf(_config(case), ds.height_map), ds)
    out = res.outputs
    iu = np.triu_indices(out[0].covariance.shape[0])
    width = max((len(u.innovation) for u in res.update_results), default=0)
    inn = np.full((len(res.update_results), width), np.nan)
    for i, u in enumerate(res.update_results):
        inn[i, :len(u.innovation)] = u.innovation
    return {
        "t": np.array([s.stamp_ns for s in out[::STATE_EVERY]], np.int64),
        "state": np.array([np.concatenate([s.position, s.velocity, s.orientation, s.accel_bias,
                                           s.gyro_bias]) for s in out[::STATE_EVERY]]),
        "status": np.array([int(s.status) for s in out], np.int8),
        "cov": np.array([s.covariance[iu] for s in out[::COV_EVERY]]),
        "u_kind": np.array([KINDS.index(u.kind) for u in res.update_results], np.int8),
        "u_stamp": np.array([u.stamp_ns for u in res.update_results], np.int64),
        "u_outcome": np.array([int(u.outcome) for u in res.update_results], np.int8),
        "u_nis": np.array([u.nis for u in res.update_results]),
        "u_dof": np.array([u.dof for u in res.update_results], np.int8),
        "u_innovation": inn,
    }


def main() -> None:
    arrays = {f"{case}/{k}": v for case in CASES for k, v in run_case(case).items()}
    DATA.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(DATA, **arrays)
    print(f"wrote {DATA} ({DATA.stat().st_size / 1024:.0f} KB)")


if __name__ == "__main__":
    main()
