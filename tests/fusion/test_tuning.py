"""tune(): an overconfident base config is tuned back to consistency; the result saves and
loads; bad input is refused."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from da4ad.fusion.config import load_fusion_config
from da4ad.fusion.synthetic import SyntheticVisualOptions
from da4ad.fusion.tuning import TuneSpace, normalized_visual_errors, save_config, tune
from da4ad.io.config import packaged_config
from da4ad.io.errors import ConfigError, InputError
from fusion_testkit import drive_dataset, matched_config


def test_tune_restores_consistency_and_saves(tmp_path):
    ds, _ = drive_dataset(30.0, seed=21, visual=SyntheticVisualOptions(na_fraction=0.1, outliers=1),
                          clip_s=10.0)
    # DA4AD's covariance taken 5x too small (inflation 0.2): overconfident, NEES far above 1.
    base = matched_config(visual={"inflation": 0.2})
    space = TuneSpace(inflation=(1.0, 2.5, 5.0, 10.0), accelerometer_noise_scale=(1.0,),
                      gyroscope_noise_scale=(1.0,), gate_probability=(0.999,), rounds=2)
    tuned, report = tune([ds], base, space, nees_tolerance=1.5)
    assert not report.baseline.consistent and report.baseline.nees_per_dof > 1.5
    assert report.best.consistent
    assert tuned.visual.inflation == pytest.approx(0.2 * dict(report.best.params)["inflation"])
    assert tuned.visual.inflation >= 0.5
    assert len(report.evaluated) == 4  # every candidate once, the repeat round from the cache
    assert "horizontal RMS" in report.text() and ds.name in report.text()
    # the synthetic measurements are white with their claimed covariance: no autocorrelation
    # beyond sampling noise (about 90 measurements: 1 / sqrt(n) = 0.1)
    assert list(report.visual_autocorrelation) == [0.1, 0.5, 2.0]
    assert all(abs(v) < 0.4 for row in report.visual_autocorrelation.values() for v in row)
    assert "autocorrelation" in report.text()
    path = save_config(tuned, tmp_path / "tuned.yaml", header=report.text())
    assert load_fusion_config(path) == tuned


def test_tune_refuses_bad_input():
    with pytest.raises(InputError, match="no datasets"):
        tune([], load_fusion_config())
    ds, _ = drive_dataset(30.0, seed=21, clip_s=3.0)
    with pytest.raises(InputError, match="nees_tolerance"):
        tune([ds], load_fusion_config(), nees_tolerance=0.5)
    with pytest.raises(InputError, match="inflation"):
        tune([ds], load_fusion_config(), TuneSpace(inflation=()))
    # the smoother preset is tuned with the smoother, which has no correlated-error states
    smoother = load_fusion_config(packaged_config("fusion/smoother.yaml"))
    with pytest.raises(ConfigError, match="smoother has no correlated-error states"):
        tune([ds], smoother, TuneSpace().with_error_state())


def test_normalized_visual_errors_have_unit_variance():
    """Synthetic DA4AD errors are drawn from the claimed covariance: divided by their std in the
    truth's body frame they have unit variance."""
    ds, _ = drive_dataset(60.0, seed=5, visual=SyntheticVisualOptions(outliers=0), clip_s=60.0)
    t, e = normalized_visual_errors(ds)
    assert e.shape == (len(t), 3) and len(t) > 300
    np.testing.assert_allclose(np.var(e, axis=0), 1.0, atol=0.2)


def test_keeping_imu_evaluates_no_other_imu_density():
    ds, _ = drive_dataset(30.0, seed=21, clip_s=5.0)
    space = TuneSpace(inflation=(1.0, 2.0), gate_probability=(0.999,), rounds=1).keeping_imu()
    tuned, report = tune([ds], matched_config(), space)
    for cand in report.evaluated:
        p = dict(cand.params)
        assert p["accelerometer_noise_scale"] == p["gyroscope_noise_scale"] == 1.0
    assert tuned.imu == matched_config().imu


def test_tune_turns_on_the_error_state_for_correlated_errors(tmp_path):
    """Measurements whose errors persist (70 % of the variance, 1 s): the search with the error
    state picks it over the white model (fraction 0), which is overconfident, and the saved
    config carries it."""
    opts = SyntheticVisualOptions(na_fraction=0.1, outliers=0, correlated_fraction=(0.7, 0.7, 0.7),
                                  correlation_time_s=1.0)
    ds, _ = drive_dataset(30.0, seed=23, visual=opts, clip_s=20.0)
    space = replace(TuneSpace(inflation=(1.0,), gate_probability=(0.999,), rounds=1).keeping_imu()
                    .with_error_state(), visual_correlated_fraction=(0.0, 0.7),
                    visual_correlation_time_s=(1.0,), gnss_correlated_fraction=(),
                    gnss_correlation_time_s=())
    tuned, report = tune([ds], matched_config(), space)
    assert dict(report.baseline.params)["visual_correlated_fraction"] == 0.0
    assert "gnss_correlated_fraction" not in dict(report.baseline.params)
    assert not report.baseline.consistent and report.baseline.nees_per_dof > 2.0
    assert dict(report.best.params)["visual_correlated_fraction"] == 0.7 and report.best.consistent
    assert report.best.horizontal_rms < report.baseline.horizontal_rms
    assert tuned.visual.error_state.enabled and tuned.visual.error_state.correlated_fraction == (0.7,) * 3
    assert "visual.error_state.correlated_fraction: 0.7" in report.text()
    assert load_fusion_config(save_config(tuned, tmp_path / "t.yaml")) == tuned
