"""`da4ad tune --no-truth`: the noise model tuned from NIS and innovation whiteness alone moves a
deliberately mis-scaled DA4AD covariance back to consistency; the objective; the CLI plumbing."""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from da4ad.fusion.config import load_fusion_config
from da4ad.fusion.synthetic import SyntheticVisualOptions
from da4ad.fusion.tuning import TuneSpace, no_truth_objective, tune, tune_no_truth
from da4ad.fusion.updaters import Outcome, UpdateResult
from da4ad.io.errors import InputError

sys.path.insert(0, str(Path(__file__).parent / "fusion"))
from fusion_testkit import drive_dataset, matched_config  # noqa: E402

SPACE = TuneSpace(inflation=(0.2, 1.0, 2.5, 5.0, 10.0), accelerometer_noise_scale=(1.0,),
                  gyroscope_noise_scale=(1.0,), gate_probability=(0.999,), rounds=2)


@pytest.fixture(scope="module")
def drive():
    """A 10 s drive with synthetic DA4AD results whose claimed covariance is their true one."""
    ds, _ = drive_dataset(30.0, seed=21, visual=SyntheticVisualOptions(na_fraction=0.1, outliers=1),
                          clip_s=10.0)
    return ds


@pytest.mark.parametrize("wrong", [0.2, 5.0])
def test_no_truth_tuning_moves_a_misscaled_model_to_consistency(drive, wrong):
    """DA4AD's covariance taken 5x too small (overconfident) or 5x too large: the search never
    reads the truth (the dataset has none) and lands on the true scale; on the same drive with
    its truth the NEES per dof moves to about 1."""
    blind = replace(drive, truth=None, name="blind")
    base = matched_config(visual={"inflation": wrong})
    tuned, report = tune_no_truth([blind], base, SPACE, seed=3, check=[drive])
    base_visual = dict(report.baseline.sensors)["visual"]
    best_visual = dict(report.best.sensors)["visual"]
    assert (base_visual.nis_per_dof > 2.0) if wrong < 1 else (base_visual.nis_per_dof < 0.5)
    assert 0.7 < best_visual.nis_per_dof < 1.5 and best_visual.outside_pct < 15.0
    assert 0.5 <= tuned.visual.inflation <= 2.0  # the true scale is 1
    assert report.best.score < report.baseline.score
    row = report.check[0]
    assert abs(np.log(row.nees_per_dof_after)) < abs(np.log(row.nees_per_dof_before))
    assert 0.6 < row.nees_per_dof_after < 1.6
    text = report.text()
    assert "tuned without truth" in text and "check on drive21 (truth)" in text and "seed 3" in text
    assert len(report.evaluated) == len({c.params for c in report.evaluated})  # each setting once


def _results(nis: np.ndarray, innovation: np.ndarray, kind: str = "visual") -> list[UpdateResult]:
    return [UpdateResult(kind, int(k * 1e8), Outcome.ACCEPTED, float(v), innovation.shape[1],
                         tuple(float(x) for x in innovation[k])) for k, v in enumerate(nis)]


def test_objective_is_small_for_a_consistent_white_sensor_and_large_otherwise():
    rng = np.random.default_rng(2)
    white = rng.normal(size=(600, 3))
    good, sensors = no_truth_objective([_results((white ** 2).sum(1), white)], [0])
    assert dict(sensors)["visual"].count == 600 and good < 0.15
    over, _ = no_truth_objective([_results(4.0 * (white ** 2).sum(1), 2.0 * white)], [0])
    assert over > 1.0  # NIS four times its dof
    ar = np.zeros((600, 3))
    for k in range(1, 600):
        ar[k] = 0.9 * ar[k - 1] + np.sqrt(1 - 0.81) * rng.normal(size=3)
    corr, s = no_truth_objective([_results((ar ** 2).sum(1), ar)], [0])
    assert dict(s)["visual"].whiteness_excess > 0.3 and corr > good + 1.0
    assert no_truth_objective([_results(np.ones(5), np.ones((5, 3)))], [0])[0] == np.inf  # too few


def test_tune_with_truth_refuses_a_dataset_without_and_check_needs_no_truth(drive, tmp_path):
    with pytest.raises(InputError, match="no ground truth"):
        tune([replace(drive, truth=None)], matched_config(), SPACE)
    with pytest.raises(InputError, match="no datasets"):
        tune_no_truth([], matched_config())
    from da4ad.replay_config import load_replay_config
    from da4ad.tune import main
    with pytest.raises(InputError, match="--check goes with --no-truth"):
        main([tmp_path / "a.mcap"], tmp_path / "m.db", tmp_path / "o.yaml", load_replay_config(None),
             check=[tmp_path / "b.mcap"])


def test_tune_main_no_truth_reads_no_truth_and_checks_on_the_check_logs(drive, tmp_path, monkeypatch):
    """da4ad.tune.main --no-truth: the tuned logs are recorded without truth, the --check logs
    with; the written config loads and carries the report (the check's RMS / NEES) as header."""
    import da4ad.tune as T
    from da4ad.replay_config import load_replay_config
    calls = []

    def fake_record(path, map_path, config, weights=None, start_s=None, end_s=None, truth=True, profile=None):
        calls.append((Path(path).name, truth))
        return drive if truth else replace(drive, truth=None, name=Path(path).name)

    monkeypatch.setattr(T, "record_dataset", fake_record)
    monkeypatch.setattr(T, "TuneSpace", lambda: SPACE)
    cfg = load_replay_config(None, {"fusion": str(tmp_path / "base.yaml")})
    from da4ad.fusion.tuning import save_config
    save_config(matched_config(visual={"inflation": 0.2}), tmp_path / "base.yaml")
    out, report = T.main([tmp_path / "fleet.mcap"], tmp_path / "m.db", tmp_path / "tuned.yaml", cfg,
                         keep_imu=True, no_truth=True, check=[tmp_path / "truth.mcap"], seed=1)
    assert calls == [("fleet.mcap", False), ("truth.mcap", True)]
    tuned = load_fusion_config(out)
    assert 0.5 <= tuned.visual.inflation <= 2.0
    header = "\n".join(ln for ln in out.read_text().splitlines() if ln.startswith("#"))
    assert "tuned without truth" in header and "check on drive21 (truth)" in header


def test_cli_parses_no_truth_and_check():
    from da4ad.cli import build_parser
    args = build_parser().parse_args(["tune", "a.mcap", "b.mcap", "--map", "m.db", "--out", "o.yaml",
                                      "--no-truth", "--check", "c.mcap", "--seed", "4"])
    assert args.logs == ["a.mcap", "b.mcap"] and args.no_truth and args.check == ["c.mcap"]
    assert args.seed == 4
