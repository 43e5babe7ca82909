"""The GTSAM fixed-lag smoother on a short clip, its factors' Jacobians in gtsam tangents, and
late measurements inserted into its window (split IMU factors) against in-order processing."""

from __future__ import annotations

from dataclasses import replace

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import B, V, X
from scipy.spatial.transform import Rotation

from da4ad.fusion.config import FusionConfig, GnssConfig, NonholonomicConfig, VisualConfig
from da4ad.fusion.dataset import Dataset, RunResult, evaluate, run_dataset
from da4ad.fusion.estimator import Estimator, make_estimator
from da4ad.fusion.smoother import FixedLagSmoother, _error_function, _to_gtsam
from da4ad.core.so3 import rotation_from_rpy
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


# ---------------------------------------------------------------------- late measurements
LATE_NS = int(0.15e9)  # each DA4AD result delivered 0.15 s after its stamp


def exact_config(delay_s: float, **smoother: float) -> FusionConfig:
    """Keyframes held back by ``delay_s`` and ISAM2 relinearizing every variable whose step
    exceeds 1e-6, so that each run ends at its graph's optimum."""
    return matched_config(estimator="smoother", time={"processing_delay_s": delay_s},
                          smoother={"relinearize_threshold": 1e-6, **smoother})


def pose_differences(a: list, b: list) -> tuple[float, float, float]:
    """Largest position (m), rotation angle (rad) and velocity (m/s) differences of two lists
    of FusedState at the same stamps."""
    assert [s.stamp_ns for s in a] == [s.stamp_ns for s in b]
    dp = max(float(np.linalg.norm(s.position - t.position)) for s, t in zip(a, b))
    dv = max(float(np.linalg.norm(s.velocity - t.velocity)) for s, t in zip(a, b))
    ra = Rotation.from_quat(np.array([s.orientation for s in a]))
    rb = Rotation.from_quat(np.array([s.orientation for s in b]))
    return dp, float(np.max((ra.inv() * rb).magnitude())), dv


def visual_outcomes(results: list) -> set[tuple[int, Outcome]]:
    return {(r.stamp_ns, r.outcome) for r in results if r.kind == "visual"}


@pytest.fixture(scope="module")
def late_clip():
    ds, _ = drive_dataset(30.0, seed=3, visual=SyntheticVisualOptions(na_fraction=0.1, outliers=2),
                          clip_s=4.0, delay_s=0.0)
    return ds


def lagged_and_in_order(ds: Dataset, lag_s: float, interval_s: float, same_keyframes: bool
                        ) -> tuple[FixedLagSmoother, RunResult, FixedLagSmoother, RunResult,
                                   list[int]]:
    """The clip with every DA4AD result 0.15 s late, and in order. IMU-only keyframes come
    every ``interval_s`` when no measurement is queued, so the lagged run builds some while
    results are in flight; with ``same_keyframes`` the in-order run gets N/A results at those
    stamps, so that both graphs hold the same keyframes and factors."""
    late = FixedLagSmoother(exact_config(0.0, lag_s=lag_s, max_keyframe_interval_s=interval_s),
                            ds.height_map)
    res_late = run_dataset(late, replace(ds, visual_delay_ns=LATE_NS))
    camera = {m.stamp_ns for m in ds.visual}
    extra = [s.stamp_ns for s in late.smoothed_trajectory() if s.stamp_ns not in camera]
    visual = list(ds.visual)
    if same_keyframes:
        visual += [VisualMeasurement.unavailable(t, np.zeros(3), "imu-only keyframe")
                   for t in extra]
    # In order: each result arrives right after the IMU sample at its stamp; a 10 ms hold
    # makes sure it is queued before any keyframe reaches that stamp.
    in_order = FixedLagSmoother(exact_config(0.01, lag_s=lag_s,
                                             max_keyframe_interval_s=interval_s), ds.height_map)
    res_in = run_dataset(in_order, replace(ds, visual=sorted(visual, key=lambda m: m.stamp_ns)))
    # Converge: the last update's step came from a linearization point up to one step stale.
    late.refine(2)
    in_order.refine(2)
    return late, res_late, in_order, res_in, extra


@pytest.fixture(scope="module")
def split_pair(late_clip):
    """Lag 10 s (no marginalization in the 4 s clip), IMU-only keyframes every 0.07 s."""
    return lagged_and_in_order(late_clip, 10.0, 0.07, True)


def test_lagged_measurements_split_imu_factors_and_match_in_order(late_clip, split_pair):
    """No marginalization: both runs end at the optimum of the same graph, so the smoothed
    keyframes agree to the solver's precision (measured 1e-9 m, 2e-10 rad)."""
    late, res_late, in_order, res_in, extra = split_pair
    d = res_late.diagnostics
    assert extra and d.rewinds > 20 and d.reprocessed_samples > 100  # factors were split
    assert d.measurements_too_old == 0
    assert res_in.diagnostics.rewinds == 0
    assert visual_outcomes(res_late.update_results) == visual_outcomes(res_in.update_results)
    a, b = late.smoothed_trajectory(), in_order.smoothed_trajectory()
    dp, dth, dv = pose_differences(a, b)
    assert dp < 1e-6 and dth < 1e-8 and dv < 1e-6, (dp, dth, dv)
    # The window really holds the late results: better than the causal outputs.
    start = int(2e9) + a[0].stamp_ns
    causal = [o for o in res_late.outputs if o.stamp_ns in {s.stamp_ns for s in a}]
    assert evaluate(a, late_clip.truth, start_ns=start).horizontal_rms < \
        evaluate(causal, late_clip.truth, start_ns=start).horizontal_rms


def test_lagged_measurements_with_marginalization(late_clip):
    """Lag 1 s: keyframes still in the window agree to 1e-5 (m, rad): ISAM2 marginalized the
    older keyframes at linearization points that differ between the runs (measured 7e-7 m,
    3e-6 rad). Keyframes that left the window differ by millimetres, and should: a
    keyframe's final estimate holds what arrived before it left, 1 s of later results in
    order but only 0.85 s of them when each arrives 0.15 s late."""
    late, res_late, in_order, res_in, _ = lagged_and_in_order(late_clip, 1.0, 0.07, True)
    assert res_late.diagnostics.measurements_too_old == 0
    a, b = late.smoothed_trajectory(), in_order.smoothed_trajectory()
    end = a[-1].stamp_ns
    inside = [i for i, s in enumerate(a) if end - s.stamp_ns <= int(1e9)]
    dp, dth, dv = pose_differences([a[i] for i in inside], [b[i] for i in inside])
    assert dp < 1e-5 and dth < 1e-5 and dv < 1e-4, (dp, dth, dv)
    dp_left, _, _ = pose_differences(a[:inside[0]], b[:inside[0]])
    assert dp_left < 0.02


def test_late_measurement_at_an_existing_keyframe(late_clip):
    """IMU-only keyframes every 0.05 s land on every camera stamp (10 Hz): each late result
    joins its keyframe, no IMU factor is split, the keyframes are those of in-order."""
    late, res_late, in_order, res_in, extra = lagged_and_in_order(late_clip, 10.0, 0.05, False)
    d = res_late.diagnostics
    assert d.reprocessed_samples == 0 and d.measurements_too_old == 0
    accepted_late = sum(1 for r in res_late.update_results
                        if r.kind == "visual" and r.outcome == Outcome.ACCEPTED)
    assert d.rewinds == accepted_late > 20
    a, b = late.smoothed_trajectory(), in_order.smoothed_trajectory()
    assert [s.stamp_ns for s in a] == [s.stamp_ns for s in b]
    assert visual_outcomes(res_late.update_results) == visual_outcomes(res_in.update_results)
    assert res_in.diagnostics.rewinds == 0
    dp, dth, dv = pose_differences(a, b)
    assert dp < 1e-6 and dth < 1e-8 and dv < 1e-6, (dp, dth, dv)


def test_late_outliers_are_rejected(late_clip, split_pair):
    late, res_late, _, _, _ = split_pair
    start = late.smoothed_trajectory()[0].stamp_ns
    outliers = {late_clip.visual[i].stamp_ns for i in late_clip.outlier_indices
                if late_clip.visual[i].stamp_ns > start}
    rejected = {r.stamp_ns for r in res_late.update_results
                if r.kind == "visual" and r.outcome == Outcome.REJECTED}
    assert outliers and outliers <= rejected


# Held back from a clean clip (no N/A, no outliers), by position from the end (0.1 s apart).
_HELD = {"inside": 3, "outlier": 2, "lag": 9, "delay": 16}


@pytest.fixture(scope="module")
def clean_clip():
    ds, _ = drive_dataset(30.0, seed=5, visual=SyntheticVisualOptions(na_fraction=0.0,
                                                                      outliers=0),
                          clip_s=4.0, delay_s=0.0)
    return ds


def held_back_run(ds: Dataset) -> tuple[FixedLagSmoother, dict[str, VisualMeasurement]]:
    """Lag 0.5 s, measurements older than 1 s dropped; the _HELD results are not fed."""
    cfg = matched_config(estimator="smoother",
                         time={"processing_delay_s": 0.0, "max_measurement_delay_s": 1.0},
                         smoother={"lag_s": 0.5})
    n = len(ds.visual)
    held = {name: ds.visual[n - 1 - back] for name, back in _HELD.items()}
    skip = {n - 1 - back for back in _HELD.values()}
    sm = FixedLagSmoother(cfg, ds.height_map)
    run_dataset(sm, replace(ds, visual=[m for i, m in enumerate(ds.visual) if i not in skip]))
    return sm, held


def test_measurements_older_than_the_window_are_dropped(clean_clip):
    sm, held = held_back_run(clean_clip)
    before = sm.smoothed_trajectory()
    n_results = len(sm.update_results())
    # 0.8 s old: k_a marginalized (lag 0.5 s); 1.5 s old: beyond the 1 s delay (and the lag).
    for name in ("lag", "delay"):
        sm.feed_visual(held[name])
    d = sm.diagnostics
    assert d.measurements_too_old == 2 and d.rewinds == 0
    assert len(sm.update_results()) == n_results
    assert pose_differences(sm.smoothed_trajectory(), before) == (0.0, 0.0, 0.0)
    # 0.3 s late: inside the window, a new keyframe between two others.
    m = held["inside"]
    sm.feed_visual(m)
    d = sm.diagnostics
    assert d.measurements_too_old == 2 and d.rewinds == 1 and d.reprocessed_samples > 0
    mine = [r for r in sm.update_results()[n_results:] if r.kind == "visual"]
    assert [(r.stamp_ns, r.outcome) for r in mine] == [(m.stamp_ns, Outcome.ACCEPTED)]
    after = sm.smoothed_trajectory()
    assert len(after) == len(before) + 1 and m.stamp_ns in {s.stamp_ns for s in after}
    truth_p, _ = clean_clip.truth.at(np.array([m.stamp_ns]))
    at_m = next(s for s in after if s.stamp_ns == m.stamp_ns)
    assert np.linalg.norm(at_m.position[:2] - truth_p[0, :2]) < 0.05


def test_late_outlier_is_gated_against_the_current_estimate(clean_clip):
    sm, held = held_back_run(clean_clip)
    # Onto an existing keyframe (the newest camera stamp): rejected, nothing joins the graph.
    newest = clean_clip.visual[-1]
    bad = replace(newest, offset=newest.offset + np.array([3.0, 0.0, 0.0]))
    before = sm.smoothed_trajectory()
    sm.feed_visual(bad)
    last = sm.update_results()[-1]
    assert (last.kind, last.stamp_ns, last.outcome) == ("visual", bad.stamp_ns, Outcome.REJECTED)
    assert last.nis > 16.27  # far beyond the 99.9 % gate of 3 dof
    assert sm.diagnostics.rewinds == 0
    assert pose_differences(sm.smoothed_trajectory(), before) == (0.0, 0.0, 0.0)
    # Between keyframes: rejected; the IMU-only keyframe it makes (as in order) stays on truth.
    m = held["outlier"]
    bad = replace(m, offset=m.offset + np.array([0.0, 2.0, 0.0]))
    sm.feed_visual(bad)
    mine = [r for r in sm.update_results() if r.kind == "visual" and r.stamp_ns == m.stamp_ns]
    assert [r.outcome for r in mine] == [Outcome.REJECTED]
    assert sm.diagnostics.rejected["visual"] == 2
    after = sm.smoothed_trajectory()
    truth_p, _ = clean_clip.truth.at(np.array([m.stamp_ns]))
    at_m = next(s for s in after if s.stamp_ns == m.stamp_ns)
    assert np.linalg.norm(at_m.position[:2] - truth_p[0, :2]) < 0.05


def feed_with_one_late(sm: FixedLagSmoother, ds: Dataset, index: int, late_ns: int | None
                       ) -> tuple[list, int]:
    """Feed ds in arrival order, visual[index] delivered late_ns after its stamp (None: never);
    returns the outputs and how many had been emitted when it arrived."""
    outputs: list = []
    sm.add_callback(outputs.append)
    events = [(s.stamp_ns, 0, i) for i, s in enumerate(ds.imu)]
    for i, m in enumerate(ds.visual):
        if i != index:
            events.append((m.stamp_ns, 1, i))
        elif late_ns is not None:
            events.append((m.stamp_ns + late_ns, 1, i))
    emitted = -1
    for _, kind, i in sorted(events):
        if kind == 0:
            sm.feed_imu(ds.imu[i])
            continue
        if i == index:
            emitted = len(outputs)
        sm.feed_visual(ds.visual[i])
    sm.flush()
    return outputs, emitted


def test_late_measurement_keeps_emitted_outputs_and_moves_later_ones(clean_clip):
    """A result 0.35 s late (three keyframes built after it): the outputs already emitted stay, none is
    emitted twice, the later ones (and the smoothed keyframes) carry it."""
    cfg = matched_config(estimator="smoother", time={"processing_delay_s": 0.0},
                         smoother={"lag_s": 1.0})
    j = len(clean_clip.visual) // 2
    never = FixedLagSmoother(cfg, clean_clip.height_map)
    out_never, _ = feed_with_one_late(never, clean_clip, j, None)
    late = FixedLagSmoother(cfg, clean_clip.height_map)
    out_late, n = feed_with_one_late(late, clean_clip, j, int(0.35e9))
    assert late.diagnostics.rewinds == 1 and late.diagnostics.reprocessed_samples > 0
    stamps = np.array([o.stamp_ns for o in out_late])
    assert np.all(np.diff(stamps) > 0)
    assert stamps.tolist() == [o.stamp_ns for o in out_never]
    for a, b in zip(out_late[:n], out_never[:n]):  # emitted before it arrived: untouched
        np.testing.assert_array_equal(a.position, b.position)
    assert np.linalg.norm(out_late[n].position - out_never[n].position) > 1e-6
    t_j = clean_clip.visual[j].stamp_ns
    smoothed = {s.stamp_ns: s for s in late.smoothed_trajectory()}
    assert t_j in smoothed and t_j not in {s.stamp_ns for s in never.smoothed_trajectory()}
