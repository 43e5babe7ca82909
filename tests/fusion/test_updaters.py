"""Measurement models: every Jacobian against central differences, the yaw wrap, the DA4AD
composition, gating, and the EKF update against filterpy's KalmanFilter."""

from __future__ import annotations

import math

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter
from scipy.stats import chi2

from da4ad.fusion.config import GateConfig, GnssConfig, HeightConfig, NonholonomicConfig, VisualConfig
from da4ad.core.so3 import rotation_from_rpy, yaw_jacobian, yaw_of
from da4ad.fusion.state import BASE_DIM, State
from da4ad.fusion.state_helper import ekf_update, inject
from da4ad.fusion.updaters import Gate, Linearization, Outcome, floor_diagonal
from da4ad.fusion.updaters.gnss import GnssUpdater
from da4ad.fusion.updaters.height import FunctionHeightMap, HeightUpdater, LevelUpdater
from da4ad.fusion.updaters.nonholonomic import BodyRate, NonholonomicUpdater
from da4ad.fusion.updaters.visual import VisualUpdater, absolute_pose
from da4ad.io.records import GnssFix, VisualMeasurement
from fusion_testkit import G_WORLD


def tilted_state(yaw: float = 0.7) -> State:
    R = rotation_from_rpy(0.08, -0.12, yaw)
    return State(0, np.array([3.0, -2.0, 1.2]), np.array([9.0, 1.5, -0.4]), R,
                 np.array([0.01, 0.02, -0.01]), np.array([1e-3, -2e-3, 3e-3]), G_WORLD.copy(),
                 np.eye(BASE_DIM) * 0.01)


def numeric_jacobian(h, state: State, eps: float = 1e-6) -> np.ndarray:
    """dh/dx by central differences over the error state (injection = the local error)."""
    cols = []
    for j in range(state.dim):
        d = np.zeros(state.dim)
        d[j] = eps
        plus, minus = state.copy(), state.copy()
        inject(plus, d)
        inject(minus, -d)
        cols.append((h(plus) - h(minus)) / (2 * eps))
    return np.column_stack(cols)


def check_jacobian(updater, meas, state: State, h) -> None:
    lin = updater.linearize(state, meas)
    assert isinstance(lin, Linearization)
    np.testing.assert_allclose(lin.H, numeric_jacobian(h, state), atol=1e-7)


def test_yaw_jacobian_is_exact_with_roll_and_pitch():
    state = tilted_state()
    J = yaw_jacobian(state.R)
    num = numeric_jacobian(lambda s: np.array([yaw_of(s.R)]), state)[0, 6:9]
    np.testing.assert_allclose(J, num, atol=1e-8)
    assert abs(J[1]) > 1e-2  # tilted: not the level-ground row (0, 0, 1)


def visual_meas(prior, offset, cov=None, stamp=0) -> VisualMeasurement:
    return VisualMeasurement(stamp, np.array(prior, float), np.array(offset, float),
                             np.diag([0.05, 0.03, 0.002]) ** 2 if cov is None else cov)


def test_da4ad_composition_rotates_offset_and_covariance():
    m = visual_meas([10.0, 5.0, math.pi / 2], [1.0, 0.5, 0.1],
                    np.diag([0.04, 0.01, 1e-4]))
    z, C = absolute_pose(m)
    np.testing.assert_allclose(z, [10.0 - 0.5, 5.0 + 1.0, math.pi / 2 + 0.1])
    # Longitudinal (body x) variance ends up on world y for a prior facing north.
    np.testing.assert_allclose(np.diag(C), [0.01, 0.04, 1e-4], atol=1e-15)


def test_visual_jacobian_numeric():
    state = tilted_state()
    up = VisualUpdater(VisualConfig())
    meas = visual_meas([3.1, -2.1, 0.69], [0.1, 0.05, 0.01])
    check_jacobian(up, meas, state,
                   lambda s: np.array([s.p[0], s.p[1], yaw_of(s.R)]))


def test_visual_jacobian_numeric_with_the_error_state():
    """With DA4AD's correlated error b (unitless) in the state, h = pose + G b with
    G = J L sqrt(f) (J = blockdiag(Rz(prior yaw), 1), L L^T = inflation x C); R is the white
    rest, so R + G G^T is the whole inflated covariance in the world."""
    base = tilted_state()
    ce = np.array([0.8, -1.2, 0.5])
    state = State(0, base.p, base.v, base.R, base.ba, base.bg, base.g, np.eye(BASE_DIM + 3) * 0.01,
                  ce)
    f = np.array([0.5, 0.3, 0.7])
    config = VisualConfig(inflation=2.0, variance_floor=(0.0, 0.0, 0.0),
                          error_state={"enabled": True, "correlated_fraction": tuple(f)})
    up = VisualUpdater(config)
    C = np.array([[0.05 ** 2, 2e-4, 1e-5], [2e-4, 0.03 ** 2, -5e-6], [1e-5, -5e-6, 0.002 ** 2]])
    meas = visual_meas([3.1, -2.1, 0.69], [0.1, 0.05, 0.01], C)
    c, s = math.cos(0.69), math.sin(0.69)
    J = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    G = J @ np.linalg.cholesky(2.0 * C) * np.sqrt(f)
    check_jacobian(up, meas, state,
                   lambda st: np.array([st.p[0], st.p[1], yaw_of(st.R)]) + G @ st.ce)
    lin = up.linearize(state, meas)
    np.testing.assert_allclose(lin.H[:, 15:], G, atol=1e-15)
    np.testing.assert_allclose(lin.R + G @ G.T, J @ (2.0 * C) @ J.T, atol=1e-15)
    plain = VisualUpdater(VisualConfig(inflation=2.0, variance_floor=(0.0, 0.0, 0.0),
                                       error_state={"enabled": False}))
    ref = plain.linearize(base, meas)
    np.testing.assert_allclose(lin.residual, ref.residual - G @ ce, atol=1e-15)
    np.testing.assert_allclose(ref.R, J @ (2.0 * C) @ J.T, atol=1e-15)
    # A state without the error block (a 15-state filter given this config) takes it all as white.
    np.testing.assert_allclose(up.linearize(base, meas).R, J @ (2.0 * C) @ J.T, atol=1e-15)


def test_yaw_residual_wraps_across_pi():
    state = tilted_state(yaw=math.pi - 0.01)
    state.R = rotation_from_rpy(0.0, 0.0, math.pi - 0.01)
    up = VisualUpdater(VisualConfig())
    meas = visual_meas([state.p[0], state.p[1], -math.pi + 0.01], [0.0, 0.0, 0.0])
    lin = up.linearize(state, meas)
    assert lin.residual[2] == pytest.approx(0.02, abs=1e-12)
    result = up.update(state, meas)
    assert result.outcome == Outcome.ACCEPTED
    # The estimate moved towards the measurement across +-pi, not the long way round.
    yaw = float(yaw_of(state.R))
    assert abs(abs(yaw) - math.pi) < 0.01


def test_gnss_jacobian_numeric_with_its_error_state_behind_da4ads():
    """GNSS's correlated errors (x, y) sit behind DA4AD's three in ce (error_offset 3):
    h = p + R l + G ce[3:5] with G = L sqrt(f), L L^T the fix covariance x inflation; R the rest."""
    base = tilted_state()
    ce = np.array([0.8, -1.2, 0.5, 0.4, -0.9])
    state = State(0, base.p, base.v, base.R, base.ba, base.bg, base.g, np.eye(BASE_DIM + 5) * 0.01,
                  ce)
    cfg = GnssConfig(lever_arm=(1.2, -0.3, 1.5), inflation=1.5, variance_floor=(0.0, 0.0, 0.0),
                     error_state={"enabled": True, "correlated_fraction": (0.3, 0.2, 0.1)})
    up = GnssUpdater(cfg, error_offset=3)
    cov = np.array([[0.34, 0.05, 0.0], [0.05, 0.30, 0.0], [0.0, 0.0, 1.1]])
    fix = GnssFix(0, np.array([4.0, -1.0, 2.5]), cov)
    G = np.linalg.cholesky(1.5 * cov[:2, :2]) * np.sqrt([0.3, 0.2])
    check_jacobian(up, fix, state, lambda s: (s.p + s.R @ np.array(cfg.lever_arm))[:2] + G @ s.ce[3:])
    lin = up.linearize(state, fix)
    np.testing.assert_allclose(lin.H[:, 18:], G, atol=1e-15)
    assert np.all(lin.H[:, 15:18] == 0.0)  # DA4AD's states are not GNSS's
    np.testing.assert_allclose(lin.R + G @ G.T, 1.5 * cov[:2, :2], atol=1e-15)


def test_gnss_lever_arm_jacobian_numeric():
    state = tilted_state()
    cfg = GnssConfig(use_z=True, lever_arm=(1.2, -0.3, 1.5))
    up = GnssUpdater(cfg)
    fix = GnssFix(0, np.array([4.0, -1.0, 2.5]), np.eye(3) * 0.04)
    check_jacobian(up, fix, state, lambda s: s.p + s.R @ np.array(cfg.lever_arm))
    assert up.linearize(state, GnssFix(0, np.zeros(3), np.eye(3), status=-1)).outcome == \
        Outcome.NOT_AVAILABLE
    bad = GnssFix(0, np.array([np.nan, 0.0, 0.0]), np.eye(3))
    assert up.linearize(state, bad).outcome == Outcome.INVALID


def hilly_map() -> FunctionHeightMap:
    return FunctionHeightMap(lambda x, y: 0.05 * x - 0.02 * y + 0.3 * np.sin(0.05 * x),
                             step=1e-3)


def test_height_jacobian_numeric_on_a_slope():
    state = tilted_state()
    hm = hilly_map()
    up = HeightUpdater(HeightConfig(body_height=0.4), hm)
    check_jacobian(up, 0, state,
                   lambda s: np.array([s.p[2] - hm.height(np.array([s.p[0]]),
                                                          np.array([s.p[1]]))[0]]))
    lin = up.linearize(state, 0)
    expected = 0.4 - (state.p[2] - float(hm.height(np.array([3.0]), np.array([-2.0]))[0]))
    assert lin.residual[0] == pytest.approx(expected)


def test_level_jacobian_numeric_on_a_plane():
    """On a planar road (constant normal) the level rows are exact, position included."""
    state = tilted_state()
    plane = FunctionHeightMap(lambda x, y: 0.06 * x + 0.03 * y, lambda x, y: (
        np.full(np.shape(x), 0.06), np.full(np.shape(y), 0.03)))
    up = LevelUpdater(HeightConfig(), plane)
    n = np.array([-0.06, -0.03, 1.0]) / np.linalg.norm([-0.06, -0.03, 1.0])
    check_jacobian(up, 0, state, lambda s: (s.R.T @ n)[:2])
    # A body aligned with the road normal satisfies the constraint exactly.
    z = n
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    aligned = state.copy()
    aligned.R = np.column_stack([x, np.cross(z, x), z])
    np.testing.assert_allclose(up.linearize(aligned, 0).residual, 0.0, atol=1e-15)


def test_nonholonomic_jacobian_numeric_with_lever_arm():
    state = tilted_state()
    cfg = NonholonomicConfig(lever_arm=(-1.4, 0.2, -0.3))
    up = NonholonomicUpdater(cfg)
    gyro = np.array([0.01, -0.02, 0.25])
    l = np.array(cfg.lever_arm)
    check_jacobian(up, BodyRate(0, gyro), state,
                   lambda s: (s.R.T @ s.v + np.cross(gyro - s.bg, l))[1:])
    slow = NonholonomicUpdater(NonholonomicConfig(min_speed=20.0))
    assert slow.linearize(state, BodyRate(0, gyro)).outcome == Outcome.SKIPPED


def test_gate_uses_chi2_quantile_and_counts_outliers():
    gate = Gate(GateConfig(probability=0.99))
    assert gate.threshold(3) == pytest.approx(chi2.ppf(0.99, 3))
    assert gate.threshold(3) == pytest.approx(11.34, abs=0.01)
    state = tilted_state()
    up = VisualUpdater(VisualConfig(gate=GateConfig(probability=0.99)))
    good = visual_meas([state.p[0], state.p[1], float(yaw_of(state.R))], [0.05, 0.0, 0.0])
    outlier = visual_meas([state.p[0], state.p[1], float(yaw_of(state.R))], [5.0, 0.0, 0.0])
    before = state.copy()
    r = up.update(state, outlier)
    assert r.outcome == Outcome.REJECTED and r.nis > gate.threshold(3) and r.dof == 3
    np.testing.assert_array_equal(state.p, before.p)  # a rejected measurement changes nothing
    r = up.update(state, good)
    assert r.outcome == Outcome.ACCEPTED and r.nis < gate.threshold(3)
    assert np.trace(state.P[:2, :2]) < np.trace(before.P[:2, :2])


def test_na_measurement_is_not_available():
    up = VisualUpdater(VisualConfig())
    m = VisualMeasurement.unavailable(5, np.zeros(3), "variance too large")
    assert up.linearize(tilted_state(), m).outcome == Outcome.NOT_AVAILABLE
    bad = visual_meas([0.0, 0.0, 0.0], [np.nan, 0.0, 0.0])
    assert up.linearize(tilted_state(), bad).outcome == Outcome.INVALID


def test_variance_floor():
    R = floor_diagonal(np.diag([1e-8, 0.5, 1e-9]), (1e-4, 1e-4, 1e-6))
    np.testing.assert_allclose(np.diag(R), [1e-4, 0.5, 1e-6])


def test_joseph_update_matches_filterpy_on_a_linear_case():
    """Position / velocity observed linearly: our ESKF update (Joseph form, injection)
    equals filterpy's KalmanFilter.update on the same prior."""
    rng = np.random.default_rng(1)
    state = tilted_state()
    A = rng.normal(size=(6, 6)) * 0.3
    P = np.eye(BASE_DIM) * 0.01
    P[:6, :6] = A @ A.T + 0.05 * np.eye(6)
    state.P = P.copy()
    H = np.zeros((4, BASE_DIM))
    H[:, :6] = rng.normal(size=(4, 6))
    R = np.diag([0.1, 0.2, 0.05, 0.3])
    x6 = np.concatenate([state.p, state.v])
    z = H[:, :6] @ x6 + np.array([0.3, -0.2, 0.1, 0.4])

    kf = KalmanFilter(dim_x=6, dim_z=4)
    kf.x = x6.reshape(6, 1).copy()
    kf.P = P[:6, :6].copy()
    kf.H = H[:, :6]
    kf.R = R
    kf.update(z.reshape(4, 1))

    ekf_update(state, H, z - H[:, :6] @ x6, R)
    np.testing.assert_allclose(np.concatenate([state.p, state.v]), kf.x[:, 0], atol=1e-12)
    np.testing.assert_allclose(state.P[:6, :6], kf.P, atol=1e-12)
    np.testing.assert_allclose(state.P, state.P.T, atol=0)


def test_fast_rotation_helpers_match_scipy():
    from da4ad.core.so3 import exp_single, exp_so3, yaw_and_jacobian
    rng = np.random.default_rng(4)
    for scale in (1e-9, 1e-3, 5e-3, 0.3, 2.5):
        phi = rng.normal(size=3) * scale
        np.testing.assert_allclose(exp_single(phi), exp_so3(phi), atol=2e-16 * 4)
    R = rotation_from_rpy(0.2, -0.3, 2.0)
    yaw, jy, jz = yaw_and_jacobian(R)
    assert yaw == pytest.approx(float(yaw_of(R)))
    np.testing.assert_allclose([0.0, jy, jz], yaw_jacobian(R), atol=1e-15)
