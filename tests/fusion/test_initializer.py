"""In-motion initialization: the velocity fit through the start fixes, its outlier test and
covariance, and roll / pitch from the road under the car."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import chi2

from da4ad.fusion.config import load_fusion_config
from da4ad.fusion.initializer import Alignment, Fix, fit_velocity, initial_state, road_attitude
from da4ad.core.so3 import rotation_from_rpy
from da4ad.fusion.state import IDX_V


def fixes_along(t_s: np.ndarray, p0: np.ndarray, v0: np.ndarray, a: np.ndarray,
                sigma: float, rng: np.random.Generator | None = None) -> list[Fix]:
    """Fixes of a constant-acceleration track at times t_s (s), each with std sigma (m)."""
    out = []
    for t in t_s:
        p = p0 + v0 * t + 0.5 * a * t * t
        if rng is not None:
            p = p + rng.normal(0.0, sigma, 2)
        out.append(Fix(int(round(t * 1e9)), np.array([p[0], p[1], math.nan]),
                       np.diag([sigma ** 2, sigma ** 2, math.nan])))
    return out


def with_yaw(fixes: list[Fix], yaw: float, sigma_yaw: float = 0.01) -> list[Fix]:
    """The fixes as DA4AD fixes: with a yaw and an (x, y, yaw) covariance."""
    return [Fix(f.stamp_ns, f.position, f.position_cov, yaw,
                np.diag([f.position_cov[0, 0], f.position_cov[1, 1], sigma_yaw ** 2])) for f in fixes]


class TiltedPlane:
    """z = gx x + gy y (a HeightMap)."""

    def __init__(self, gx: float, gy: float) -> None:
        self.g = (gx, gy)

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return self.g[0] * np.asarray(x) + self.g[1] * np.asarray(y)

    def gradient(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.full(np.shape(x), self.g[0]), np.full(np.shape(y), self.g[1])


def test_fit_is_exact_on_noise_free_accelerating_fixes():
    t = np.arange(5) * 0.1
    a = np.array([1.5, -0.7])
    v0 = np.array([9.0, 2.0])
    fit = fit_velocity(fixes_along(t, np.array([3.0, 4.0]), v0, a, 0.05), a, 0.3, 1.0)
    np.testing.assert_allclose(fit.velocity, v0 + a * t[-1], atol=1e-9)  # at the newest fix
    assert fit.worst_sigmas < 1e-6
    # Without the acceleration the constant-velocity fit is off by a * (t_new - mean t).
    cv = fit_velocity(fixes_along(t, np.zeros(2), v0, a, 0.05), np.zeros(2), 4.0, 1.0)
    np.testing.assert_allclose(cv.velocity, v0 + a * t.mean(), atol=1e-9)


def test_two_fixes_give_the_difference_quotient():
    fixes = fixes_along(np.array([0.0, 0.1]), np.zeros(2), np.array([10.0, 0.0]), np.zeros(2), 0.05)
    fit = fit_velocity(fixes, np.zeros(2), 0.0, 1.0)
    np.testing.assert_allclose(fit.velocity, [10.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(fit.covariance, np.eye(2) * 2 * 0.05 ** 2 / 0.01, rtol=1e-9)


@pytest.mark.parametrize("bad", [0, 2, 4])
def test_one_gross_fix_is_found_wherever_it_sits(bad):
    rng = np.random.default_rng(3)
    fixes = fixes_along(np.arange(5) * 0.1, np.zeros(2), np.array([10.0, 0.0]), np.zeros(2),
                        0.05, rng)
    shifted = fixes[bad].position.copy()
    shifted[0] += 1.1  # DA4AD's worst start-up error on the demo log: 1.1 m along the road
    fixes[bad] = Fix(fixes[bad].stamp_ns, shifted, fixes[bad].position_cov)
    fit = fit_velocity(fixes, np.zeros(2), 0.3, 1.0)
    assert fit.worst == bad
    assert fit.worst_sigmas > 3.0


def test_velocity_covariance_is_consistent_and_clean_fixes_pass():
    """Monte Carlo with position noise and an acceleration error drawn from the claimed sigma:
    the NEES of the fitted velocity is chi2(2) on average; clean fixes rarely look like
    outliers."""
    rng = np.random.default_rng(11)
    a_true = np.array([0.8, 0.0])
    tau = np.array([0.0, 0.1, 0.25, 0.3])  # unevenly spaced (a missed frame)
    runs = 500
    nees, worst = [], []
    for _ in range(runs):
        fixes = fixes_along(tau, np.zeros(2), np.array([8.0, 1.0]), a_true, 0.05, rng)
        fit = fit_velocity(fixes, a_true + rng.normal(0.0, 0.5, 2), 0.5, 1.0)
        e = fit.velocity - (np.array([8.0, 1.0]) + a_true * tau[-1])
        nees.append(float(e @ np.linalg.solve(fit.covariance, e)))
        worst.append(fit.worst_sigmas)
    lo, hi = chi2.ppf([0.025, 0.975], 2 * runs) / runs
    assert lo < np.mean(nees) < hi
    assert np.mean(np.array(worst) > 3.0) < 0.02


@pytest.mark.parametrize("yaw", [0.0, 0.7, -2.5])
def test_road_attitude_puts_the_body_z_on_the_road_normal(yaw):
    plane = TiltedPlane(0.06, -0.03)
    roll, pitch = road_attitude(plane, 10.0, -4.0, yaw)
    R = rotation_from_rpy(roll, pitch, yaw)
    normal = np.array([-0.06, 0.03, 1.0]) / np.linalg.norm([-0.06, 0.03, 1.0])
    np.testing.assert_allclose(R[:, 2], normal, atol=1e-12)  # body z on the road normal
    x_body = R[:, 0]  # in the road plane, pointing along the heading
    assert abs(math.remainder(math.atan2(x_body[1], x_body[0]) - yaw, 2 * math.pi)) < 1e-12


@pytest.mark.parametrize("sigma", [0.05, 0.35])
def test_cruising_start_with_noisy_fixes_keeps_the_fitted_velocity(sigma):
    """Straight at a constant 8.5 m/s the IMU window looks static. With fixes too noisy to prove
    the car slow or moving (0.35 m std over 0.2 s), the start must not claim zero velocity with
    the tight static sigma (a replay started so drifted 8.5 m/s, 37 m, while claiming 0.2 m): the
    velocity is the fit's, with its covariance, consistent with the truth. (0.35 m exercises that
    case; 0.05 m fixes prove motion outright.)"""
    cfg = load_fusion_config()
    v_true = np.array([0.0, 8.5])
    fixes = with_yaw(fixes_along(np.array([0.0, 0.1, 0.2]), np.array([10.0, 5.0]), v_true, np.zeros(2),
                                 sigma, np.random.default_rng(4)), math.pi / 2)
    static_imu = Alignment(True, 0.0, 0.0, np.zeros(3), 0.01, 0.001)
    state = initial_state(fixes, static_imu, cfg, None)
    Pv = state.P[IDX_V, IDX_V][:2, :2]
    e = state.v[:2] - v_true
    assert float(e @ np.linalg.solve(Pv, e)) < chi2.ppf(0.999, 2)
    assert np.linalg.norm(state.v[:2]) > 3.0


def test_start_at_rest_zero_velocity_only_when_the_fixes_prove_it():
    """At rest with a static-looking IMU: fixes that bound the speed under static_max_speed give
    zero velocity with the static sigma; the default acceleration slack (4 m/s^2) leaves the
    bound looser, and the start keeps the fitted velocity (near zero) with its covariance."""
    static_imu = Alignment(True, 0.0, 0.0, np.zeros(3), 0.01, 0.001)
    fixes = with_yaw(fixes_along(np.linspace(0.0, 1.0, 3), np.array([10.0, 5.0]), np.zeros(2), np.zeros(2),
                                 0.01), 0.3)
    proven = load_fusion_config(overrides={"init": {"max_init_acceleration": 0.05}})
    state = initial_state(fixes, static_imu, proven, None)
    np.testing.assert_allclose(state.v, 0.0)
    np.testing.assert_allclose(np.sqrt(np.diag(state.P[IDX_V, IDX_V])), proven.init.sigmas.velocity_static)
    loose = initial_state(fixes, static_imu, load_fusion_config(), None)
    Pv = loose.P[IDX_V, IDX_V][:2, :2]
    assert np.linalg.norm(loose.v[:2]) < 0.1 and np.sqrt(Pv[0, 0]) > 0.5


def test_fitted_start_on_a_slope_carries_the_fit_into_the_vertical_velocity():
    """On a mapped road v_z = grad . v_xy: its variance and its correlation with v_xy follow."""
    cfg = load_fusion_config()
    plane = TiltedPlane(0.05, -0.02)
    fixes = with_yaw(fixes_along(np.array([0.0, 0.1, 0.2]), np.array([10.0, 5.0]), np.array([0.0, 8.5]),
                                 np.zeros(2), 0.35, np.random.default_rng(4)), math.pi / 2)
    static_imu = Alignment(True, 0.0, 0.0, np.zeros(3), 0.01, 0.001)
    state = initial_state(fixes, static_imu, cfg, plane, np.array([0.0, 0.0, 9.80665]))
    P = state.P[IDX_V, IDX_V]
    g = np.array(plane.g)
    np.testing.assert_allclose(state.v[2], g @ state.v[:2])
    np.testing.assert_allclose(P[2, :2], g @ P[:2, :2])
    assert P[2, 2] >= g @ P[:2, :2] @ g
    assert np.all(np.linalg.eigvalsh(P) > 0)


def test_heading_at_rest_comes_from_the_da4ad_fix_not_from_gnss_noise():
    """A car standing (a moving-looking IMU window) with DA4AD fixes (yaw 0.3 rad) interleaved
    with GNSS fixes of 0.58 m std at 5 Hz, the newest a GNSS one: GNSS noise looks like metres
    per second of motion in a random direction (a replay started 117 deg off so and reported
    VALID). The heading must be the DA4AD yaw carried forward by the gyro, with its variance
    grown by the gyro-bias sigma over the gap; a GNSS-only start waits for real motion."""
    cfg = load_fusion_config()
    rng = np.random.default_rng(9)
    moving_imu = Alignment(False, 0.0, 0.0, np.array([0.0, 0.0, 0.02]), 0.2, 0.05)
    gnss = fixes_along(np.array([0.0, 0.2, 0.4]), np.array([10.0, 5.0]), np.zeros(2), np.zeros(2),
                       0.58, rng)
    da4ad = with_yaw(fixes_along(np.array([0.1, 0.3]), np.array([10.0, 5.0]), np.zeros(2),
                                 np.zeros(2), 0.1, rng), 0.3, 0.004)
    mixed = sorted(gnss + da4ad, key=lambda f: f.stamp_ns)
    state = initial_state(mixed[-3:], moving_imu, cfg, None)  # DA4AD, GNSS, GNSS... newest GNSS
    yaw = math.atan2(state.R[1, 0], state.R[0, 0])
    assert abs(yaw - (0.3 + 0.02 * 0.1)) < 1e-9
    P_yaw = state.P[8, 8]  # the world-z angular error (level start)
    np.testing.assert_allclose(P_yaw, 0.004 ** 2 + (cfg.init.sigmas.gyro_bias * 0.1) ** 2, rtol=1e-9)
    # GNSS only and standing: noise is no heading.
    assert initial_state(gnss, moving_imu, cfg, None) is None
    starts = 0
    for seed in range(200):
        r = np.random.default_rng(seed)
        standing = fixes_along(np.array([0.0, 0.2, 0.4]), np.zeros(2), np.zeros(2), np.zeros(2),
                               0.58, r)
        starts += initial_state(standing, moving_imu, cfg, None) is not None
    assert starts <= 2  # speed - 3 sigma above min_speed_for_heading: almost never by chance
    # Driving at 10 m/s with the same fixes: the heading from the motion, its variance from the fit.
    driving = fixes_along(np.array([0.0, 0.2, 0.4, 0.6]), np.zeros(2), np.array([6.0, 8.0]),
                          np.zeros(2), 0.58, np.random.default_rng(1))
    s = initial_state(driving[-3:], moving_imu, cfg, None)
    assert s is not None
    err = math.remainder(math.atan2(s.R[1, 0], s.R[0, 0]) - math.atan2(8.0, 6.0), 2 * math.pi)
    assert err ** 2 / s.P[8, 8] < chi2.ppf(0.999, 1) and math.sqrt(s.P[8, 8]) > 0.03
