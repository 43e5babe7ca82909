"""Route geometry and the exact kinematics of the simulated drive and its IMU."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from da4ad.io.errors import ConfigError
from da4ad.sim.imu import ImuNoise, simulate_imu_arrays
from da4ad.sim.route import RouteConfig, build_route
from da4ad.sim.trajectory import GRAVITY, DriveConfig, demo_trajectory, drive


@pytest.fixture(scope="module")
def route():
    return build_route(RouteConfig(), seed=7)


def test_default_route_is_a_real_town_drive(route):
    assert route.length_m >= 2000.0
    turns = [i.turn for i in route.intersections]
    assert sum(t != 0 for t in turns) >= 3, "needs curves at turns"
    assert sum(t == 0 for t in turns[1:-1]) >= 3, "needs straight-through intersections"
    assert all(len(i.arms) >= 1 for i in route.intersections[1:-1])
    # Curvature is continuous (smoothed fillets): no jumps between 1 m samples.
    assert np.abs(np.diff(route.curvature)).max() < 0.02
    assert np.abs(route.curvature).max() > 1 / 40.0  # there are real curves


def test_route_is_deterministic(route):
    again = build_route(RouteConfig(), seed=7)
    np.testing.assert_array_equal(route.xy, again.xy)
    other = build_route(RouteConfig(), seed=8)
    assert other.xy.shape != route.xy.shape or not np.allclose(other.xy, route.xy)


def test_impossible_route_is_a_config_error():
    with pytest.raises(ConfigError, match="block_max_m"):
        build_route(RouteConfig(block_min_m=100, block_max_m=50), 0)


def test_trials_differ_in_lane_speed_and_stops(route):
    a = drive(route, DriveConfig(), seed=1)
    b = drive(route, DriveConfig(), seed=2)
    assert a.duration_s != b.duration_s
    assert not np.allclose(a.lateral_offset, b.lateral_offset)
    # Offsets stay right of the centreline, within the two right-hand lanes.
    assert (a.lateral_offset < 0).all() and (a.lateral_offset > -2 * 3.5).all()


def test_derivatives_are_consistent():
    traj = demo_trajectory(60.0, seed=3)
    dt = 1e-3
    t = np.arange(traj.start_ns, traj.start_ns + int(30e9), int(dt * 1e9))
    s = traj.sample(t)
    v_num = np.gradient(s.position, dt, axis=0)[2:-2]
    a_num = np.gradient(s.velocity, dt, axis=0)[2:-2]
    np.testing.assert_allclose(v_num, s.velocity[2:-2], atol=1e-5)
    np.testing.assert_allclose(a_num, s.acceleration[2:-2], atol=2e-4)
    # Body rate against the rotation's own finite difference.
    R = s.rotation.as_matrix()
    w_num = Rotation.from_matrix(np.einsum("nji,njk->nik", R[:-1], R[1:])).as_rotvec() / dt
    np.testing.assert_allclose(w_num, 0.5 * (s.angular_velocity[:-1] + s.angular_velocity[1:]), atol=1e-6)
    # A car: no sideways slip, the body x axis is along the velocity when moving.
    speed = np.linalg.norm(s.velocity, axis=1)
    moving = speed > 0.5
    fwd = R[moving, :, 0]
    assert np.min(np.einsum("ni,ni->n", fwd, s.velocity[moving]) / speed[moving]) > 0.9999


def test_noise_free_imu_integrates_back_to_ground_truth_over_60s():
    """Issue 2: integrating the noise-free IMU reproduces the trajectory within 5 cm over 60 s."""
    traj = demo_trajectory(60.0, seed=0)
    rate = 200.0
    t, gyro, accel, _ = simulate_imu_arrays(traj, rate, ImuNoise.noise_free(), seed=0)
    n = int(60 * rate)
    s0 = traj.sample(t[:1])
    R = s0.rotation.as_matrix()[0]
    p, v = s0.position[0].copy(), s0.velocity[0].copy()
    g = np.array([0.0, 0.0, -GRAVITY])
    dt = 1.0 / rate
    dR = Rotation.from_rotvec(0.5 * (gyro[:n] + gyro[1:n + 1]) * dt).as_matrix()
    for k in range(n):  # second-order (trapezoidal) strapdown integration
        R1 = R @ dR[k]
        a0, a1 = R @ accel[k] + g, R1 @ accel[k + 1] + g
        p = p + v * dt + (2 * a0 + a1) / 6 * dt * dt
        v = v + 0.5 * (a0 + a1) * dt
        R = R1
    truth = traj.sample(t[n:n + 1])
    assert np.linalg.norm(p - truth.position[0]) < 0.05
    assert np.linalg.norm(Rotation.from_matrix(R.T @ truth.rotation.as_matrix()[0]).as_rotvec()) < 1e-4
    assert np.linalg.norm(truth.position[0] - s0.position[0]) > 200.0  # it really drove


def test_imu_noise_model_statistics():
    """White noise density sigma gives a per-sample std of sigma*sqrt(rate); biases are drawn."""
    traj = demo_trajectory(30.0, seed=1)
    noise = ImuNoise(accelerometer_noise_density=2e-3, gyroscope_noise_density=1e-4,
                     accelerometer_random_walk=0.0, gyroscope_random_walk=0.0,
                     accelerometer_bias_std=0.0, gyroscope_bias_std=0.0)
    _, g0, a0, _ = simulate_imu_arrays(traj, 200.0, ImuNoise.noise_free(), seed=5)
    _, g1, a1, _ = simulate_imu_arrays(traj, 200.0, noise, seed=5)
    np.testing.assert_allclose((a1 - a0).std(axis=0), 2e-3 * np.sqrt(200.0), rtol=0.05)
    np.testing.assert_allclose((g1 - g0).std(axis=0), 1e-4 * np.sqrt(200.0), rtol=0.05)
    _, _, a2, _ = simulate_imu_arrays(traj, 200.0, noise, seed=5)
    np.testing.assert_array_equal(a1, a2)


def test_imu_at_rest_reads_gravity():
    traj = demo_trajectory(30.0, seed=2)
    t, gyro, accel, _ = simulate_imu_arrays(traj, 200.0, ImuNoise.noise_free(), seed=0)
    still = t < traj.start_ns + int(1.5e9)  # DriveConfig.start_still_s = 2 s
    assert np.allclose(np.linalg.norm(accel[still], axis=1), GRAVITY, atol=1e-6)
    assert np.abs(gyro[still]).max() < 1e-9
    assert accel[still][:, 2].mean() > 9.7  # +z up in FLU: specific force points up at rest
