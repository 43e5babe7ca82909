"""The GTSAM fixed-lag smoother on a short clip, and its factors' Jacobians in gtsam tangents."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import B, V, X

from da4ad.fusion.config import GnssConfig, NonholonomicConfig, VisualConfig
from da4ad.fusion.dataset import evaluate, run_dataset
from da4ad.fusion.estimator import Estimator, make_estimator
from da4ad.fusion.smoother import FixedLagSmoother, _error_function, _to_gtsam
from da4ad.fusion.so3 import rotation_from_rpy
from da4ad.fusion.state import BASE_DIM, State
from da4ad.fusion.synthetic import SyntheticVisualOptions
from da4ad.fusion.updaters import Outcome
from da4ad.fusion.updaters.gnss import GnssUpdater
from da4ad.fusion.updaters.nonholonomic import BodyRate, NonholonomicUpdater
from da4ad.fusion.updaters.visual import VisualUpdater
from da4ad.io.records import GnssFix, VisualMeasurement
from fusion_testkit import G_WORLD, drive_dataset, matched_config


@pytest.fixture(scope="module")
def clip():
    ds, _ = drive_dataset(30.0, seed=3, visual=SyntheticVisualOptions(na_fraction=0.1, outliers=2),
                          clip_s=8.0)
    cfg = matched_config(estimator="smoother", time={"processing_delay_s": 0.1},
                         smoother={"lag_s": 1.0})
    sm = make_estimator(cfg, ds.height_map)
    return ds, sm, run_dataset(sm, ds)


def test_smoother_behind_the_estimator_interface(clip):
    ds, sm, res = clip
    assert isinstance(sm, FixedLagSmoother) and isinstance(sm, Estimator)
    stamps = np.array([o.stamp_ns for o in res.outputs])
    assert np.all(np.diff(stamps) > 0)
    assert len(res.outputs) == sum(1 for s in ds.imu if s.stamp_ns >= stamps[0])
    causal = evaluate(res.outputs, ds.truth, start_ns=int(2e9))
    assert causal.horizontal_rms < 0.05
    assert 0.5 < causal.mean_nees < 6.0


def test_smoothed_trajectory_beats_the_causal_estimate(clip):
    ds, sm, res = clip
    smoothed = sm.smoothed_trajectory()
    n_camera = sum(1 for m in ds.visual if m.stamp_ns > smoothed[0].stamp_ns)
    assert len(smoothed) == n_camera + 1  # a keyframe per camera epoch (N/A: IMU-only)
    keyframe_stamps = {s.stamp_ns for s in smoothed}
    causal_at_kf = [o for o in res.outputs if o.stamp_ns in keyframe_stamps]
    start = int(2e9)
    a = evaluate(smoothed, ds.truth, start_ns=start).horizontal_rms
    b = evaluate(causal_at_kf, ds.truth, start_ns=start).horizontal_rms
    assert a < b


def test_smoother_rejects_outliers(clip):
    ds, _, res = clip
    rejected = {r.stamp_ns for r in res.update_results
                if r.kind == "visual" and r.outcome == Outcome.REJECTED}
    start = res.outputs[0].stamp_ns
    outliers = {ds.visual[i].stamp_ns for i in ds.outlier_indices if ds.visual[i].stamp_ns > start}
    assert outliers <= rejected
    assert res.diagnostics.visual_not_available > 0


def numeric_gtsam_jacobians(factor: gtsam.CustomFactor, values: gtsam.Values, eps=1e-6):
    """Central differences of the unwhitened error over each key's tangent."""
    out = []
    for i, key in enumerate(factor.keys()):
        dim = 3 if i == 1 else 6  # Pose3, velocity, bias
        cols = []
        for j in range(dim):
            d = np.zeros(dim)
            d[j] = eps
            plus, minus = gtsam.Values(values), gtsam.Values(values)
            if i == 0:
                p = values.atPose3(key)
                plus.update(key, p.retract(d))
                minus.update(key, p.retract(-d))
            elif i == 1:
                v = values.atVector(key)
                plus.update(key, v + d)
                minus.update(key, v - d)
            else:
                b = values.atConstantBias(key)
                plus.update(key, b.retract(d))
                minus.update(key, b.retract(-d))
            cols.append((factor.unwhitenedError(plus) - factor.unwhitenedError(minus)) / (2 * eps))
        out.append(np.column_stack(cols))
    return out


@pytest.mark.parametrize("kind", ["visual", "gnss", "nonholonomic"])
def test_custom_factor_jacobians_in_gtsam_tangents(kind):
    state = State(0, np.array([3.0, -2.0, 1.2]), np.array([9.0, 1.5, -0.4]),
                  rotation_from_rpy(0.08, -0.12, 0.7), np.array([0.01, 0.02, -0.01]),
                  np.array([1e-3, -2e-3, 3e-3]), G_WORLD.copy(), np.eye(BASE_DIM) * 0.01)
    if kind == "visual":
        up, meas = VisualUpdater(VisualConfig()), VisualMeasurement(
            0, np.array([3.1, -2.1, 0.69]), np.array([0.1, 0.05, 0.01]), np.eye(3) * 1e-3)
    elif kind == "gnss":
        up = GnssUpdater(GnssConfig(use_z=True, lever_arm=(1.0, -0.4, 1.5)))
        meas = GnssFix(0, np.array([4.0, -1.0, 2.5]), np.eye(3) * 0.04)
    else:
        up = NonholonomicUpdater(NonholonomicConfig(lever_arm=(-1.4, 0.2, -0.3)))
        meas = BodyRate(0, np.array([0.01, -0.02, 0.25]))
    lin = up.linearize(state, meas)
    factor = gtsam.CustomFactor(gtsam.noiseModel.Gaussian.Covariance(lin.R), [X(1), V(1), B(1)],
                                _error_function(up, meas, state))
    values = gtsam.Values()
    pose, vel, bias = _to_gtsam(state)
    values.insert(X(1), pose)
    values.insert(V(1), vel)
    values.insert(B(1), bias)
    np.testing.assert_allclose(factor.unwhitenedError(values), -lin.residual, atol=1e-12)
    numeric = numeric_gtsam_jacobians(factor, values)
    H = [np.zeros(0)] * 3  # the error function fills the unwhitened Jacobians
    _error_function(up, meas, state)(factor, values, H)
    for got, want in zip(H, numeric):
        np.testing.assert_allclose(got, want, atol=1e-7)
