"""IMU propagation: exact kinematics, the step Jacobian F, the block covariance, Q, the reset."""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.common import Q_continuous_white_noise

from da4ad.fusion.propagator import Propagator, PropagatorOptions
from da4ad.core.so3 import exp_so3, log_so3, right_jacobian
from da4ad.fusion.state import BASE_DIM, IDX_TH, State
from da4ad.fusion.state_helper import inject, reset_jacobian
from da4ad.sim.imu import ideal_imu, imu_times
from fusion_testkit import G_WORLD, ConstantTwist, angle_between, trajectory

RATE = 200.0


# Correlation times of correlated-error states (unit variance), when in the state: short, so
# that one 5 ms step decays them visibly; five of them (DA4AD's three, GNSS's two).
CE_TAUS = (0.05, 0.03, 0.08, 0.5, 2.0)


def options(scheme: str = "rk4", gravity: bool = False, ce: bool = False) -> PropagatorOptions:
    return PropagatorOptions(2e-3, 1.7e-4, 3e-4, 2e-5, scheme, gravity, CE_TAUS if ce else ())


def run(prop: Propagator, state: State, t_ns: np.ndarray, gyro: np.ndarray,
        accel: np.ndarray, block: int = 32) -> State:
    """Propagate through readings at t_ns[1:] (reading 0 at the state's time) in blocks."""
    k = 0
    n = len(t_ns) - 1
    while k < n:
        m = min(block, n - k)
        blk = prop.propagate(state, t_ns[k + 1:k + 1 + m], gyro[k:k + m + 1], accel[k:k + m + 1])
        state = blk.state(-1)
        k += m
    return state


def start_state(p, v, R, dim=BASE_DIM, ba=None, bg=None, ce=None) -> State:
    return State(0, np.array(p, float), np.array(v, float), np.array(R, float),
                 np.zeros(3) if ba is None else np.array(ba, float),
                 np.zeros(3) if bg is None else np.array(bg, float), G_WORLD.copy(),
                 np.eye(dim) * 1e-6, None if ce is None else np.array(ce, float))


@pytest.mark.parametrize("scheme", ["rk4", "midpoint"])
def test_constant_twist_matches_exact_kinematics(scheme):
    """Noise-free IMU of a constant twist (10 m/s, 0.2 rad/s yaw plus roll / pitch rates):
    under 1 mm after 10 s."""
    R0 = exp_so3(np.array([0.05, -0.03, 1.0]))
    twist = ConstantTwist([10.0, 0.3, 0.1], [0.02, -0.015, 0.2], [5.0, -3.0, 1.0], R0)
    t_ns = np.arange(0, int(10e9) + 1, int(1e9 / RATE), dtype=np.int64)
    gyro, accel = twist.imu(t_ns * 1e-9)
    p0, v0, _ = twist.pose(0.0)
    state = run(Propagator(options(scheme)), start_state(p0, v0, R0), t_ns, gyro, accel)
    p, v, R = twist.pose(10.0)
    assert np.linalg.norm(state.p - p) < 1e-3
    assert np.linalg.norm(state.v - v) < 1e-4
    assert angle_between(state.R, R) < 1e-8
    assert np.linalg.norm(p - p0) > 80.0  # it really moved


@pytest.mark.parametrize("scheme", ["rk4", "midpoint"])
def test_curved_drive_matches_simulator_truth(scheme):
    """The simulator's town drive (curves, speed changes, hills), noise-free IMU: under 1 mm
    over the 10 s around the sharpest curve."""
    traj = trajectory(60.0, 4)
    t_all = imu_times(traj, RATE)
    yaw_rate = np.abs(traj.sample(t_all).angular_velocity[:, 2])
    k0 = int(np.clip(np.argmax(yaw_rate) - 5 * RATE, 0, len(t_all) - 10 * RATE - 1))
    t_ns = t_all[k0:k0 + int(10 * RATE) + 1]
    gyro, accel = ideal_imu(traj, t_ns)
    s0 = traj.sample(t_ns[:1])
    state = start_state(s0.position[0], s0.velocity[0], s0.rotation.as_matrix()[0])
    state.stamp_ns = int(t_ns[0])
    state = run(Propagator(options(scheme)), state, t_ns, gyro, accel)
    s1 = traj.sample(t_ns[-1:])
    assert np.linalg.norm(state.p - s1.position[0]) < 1e-3
    assert angle_between(state.R, s1.rotation.as_matrix()[0]) < 1e-6
    heading_change = angle_between(s0.rotation.as_matrix()[0], s1.rotation.as_matrix()[0])
    assert heading_change > 0.5  # a real curve: more than ~30 degrees


def error_between(a: State, b: State) -> np.ndarray:
    """Error state of b relative to a: [dp, dv, Log(Ra^T Rb), dba, dbg, (dg), (dce)]."""
    out = [b.p - a.p, b.v - a.v, log_so3(a.R.T @ b.R), b.ba - a.ba, b.bg - a.bg]
    if a.has_gravity:
        out.append(b.g - a.g)
    if a.ce is not None:
        out.append(b.ce - a.ce)
    return np.concatenate(out)


# The optional error-state blocks: (estimate gravity, correlated measurement errors).
EXTRAS = [(False, False), (True, False), (False, True), (True, True)]
CE0 = np.array([0.9, -1.4, 0.3, 0.7, -0.5])  # correlated errors at the start (unitless)


def perturbed(state: State, dx: np.ndarray) -> State:
    s = state.copy()
    inject(s, dx)
    return s


def moving_segment(n: int = 12):
    """A state and n+1 readings of a turning, accelerating, tilted vehicle (dt jittered)."""
    rng = np.random.default_rng(3)
    t = np.cumsum(np.r_[0, rng.uniform(0.004, 0.006, n)])
    gyro = np.column_stack([0.05 * np.sin(3 * t), -0.04 * np.cos(2 * t), 0.3 + 0.2 * t])
    accel = np.column_stack([1.5 - t, 0.8 * np.cos(t), 9.7 + 0.3 * np.sin(5 * t)])
    R0 = exp_so3(np.array([0.1, -0.08, 2.5]))
    return (t * 1e9).astype(np.int64), gyro, accel, R0


@pytest.mark.parametrize("scheme", ["rk4", "midpoint"])
@pytest.mark.parametrize("gravity,ce", EXTRAS)
def test_step_jacobian_matches_numeric(scheme, gravity, ce):
    """Every block of F: central differences of the discrete integrator w.r.t. each error
    component (local angular error) agree with the analytic F to 1e-7."""
    t_ns, gyro, accel, R0 = moving_segment(1)
    prop = Propagator(options(scheme, gravity, ce))
    dim = prop.options.dim
    x0 = start_state([1.0, 2.0, 0.5], [8.0, -1.0, 0.3], R0, dim, ba=[0.02, -0.01, 0.03],
                     bg=[1e-3, -2e-3, 5e-4], ce=CE0 if ce else None)
    dt = np.diff(t_ns) * 1e-9
    F = prop.step_jacobians(prop.integrate(x0, dt, gyro, accel))[0]

    def step(s: State) -> State:
        return prop.propagate(s, t_ns[1:], gyro, accel).state(-1)

    ref = step(x0)
    eps = 1e-6
    num = np.zeros((dim, dim))
    for j in range(dim):
        d = np.zeros(dim)
        d[j] = eps
        num[:, j] = (error_between(ref, step(perturbed(x0, d)))
                     - error_between(ref, step(perturbed(x0, -d)))) / (2 * eps)
    np.testing.assert_allclose(F, num, atol=1e-7)
    assert np.abs(F - np.eye(dim)).max() > 1e-3  # not trivially the identity


@pytest.mark.parametrize("scheme", ["rk4", "midpoint"])
@pytest.mark.parametrize("gravity,ce", EXTRAS)
def test_block_covariance_equals_the_recursion(scheme, gravity, ce):
    """The block's end covariance (backward transitions, square-root noise sum) and its
    on-demand epoch covariances equal the recursion P <- F P F^T + Q at every epoch."""
    n = 40
    t_ns, gyro, accel, R0 = moving_segment(n)
    prop = Propagator(options(scheme, gravity, ce))
    dim = prop.options.dim
    rng = np.random.default_rng(0)
    A = rng.normal(size=(dim, dim)) * 0.05
    x0 = start_state([1.0, 2.0, 0.5], [8.0, -1.0, 0.3], R0, dim, ba=[0.02, -0.01, 0.03],
                     bg=[1e-3, -2e-3, 5e-4], ce=CE0 if ce else None)
    x0.P = A @ A.T + 1e-4 * np.eye(dim)
    dt = np.diff(t_ns) * 1e-9
    F = prop.step_jacobians(prop.integrate(x0, dt, gyro, accel))
    Q = prop.process_noise(dt)
    blk = prop.propagate(x0, t_ns[1:], gyro, accel)
    covs = blk.covariances()
    P = x0.P.copy()
    for k in range(n):
        P = F[k] @ P @ F[k].T + Q[k]
        np.testing.assert_allclose(covs[k], P, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(blk.P_end, P, rtol=1e-10, atol=1e-14)
    assert np.abs(blk.P_end - x0.P).max() > 1e-3  # the segment changed P materially


def test_correlated_errors_decay_and_keep_their_stationary_covariance():
    """The correlated-error states (unit-variance Gauss-Markov, one tau each): the nominal
    decays by exp(-T / tau) over a block (and at every epoch inside it); started at the
    stationary covariance, the block stays there and uncorrelated with the rest."""
    n = 40
    t_ns, gyro, accel, R0 = moving_segment(n)
    prop = Propagator(options(ce=True))
    x0 = start_state([1.0, 2.0, 0.5], [8.0, -1.0, 0.3], R0, prop.options.dim, ce=CE0)
    x0.P[15:, 15:] = np.eye(len(CE_TAUS))
    blk = prop.propagate(x0, t_ns[1:], gyro, accel)
    T = (t_ns[1:] - t_ns[0]) * 1e-9
    end = blk.state(-1)
    decay = np.exp(-T[:, None] / np.array(CE_TAUS))
    np.testing.assert_allclose(end.ce, CE0 * decay[-1], rtol=1e-12)
    np.testing.assert_allclose(blk.state(7).ce, CE0 * decay[7], rtol=1e-12)
    np.testing.assert_allclose(blk.nominal[:, 24:], decay * CE0, rtol=1e-12)
    assert abs(end.ce[1]) < 0.01 * abs(CE0[1])  # six correlation times: nearly gone
    assert abs(end.ce[4]) > 0.9 * abs(CE0[4])  # a tenth of one: nearly all left
    np.testing.assert_allclose(end.P[15:, 15:], np.eye(len(CE_TAUS)), rtol=1e-10)
    assert np.abs(end.P[15:, :15]).max() == 0.0
    # The IMU part is untouched by the extra block.
    blk15 = Propagator(options()).propagate(
        start_state([1.0, 2.0, 0.5], [8.0, -1.0, 0.3], R0), t_ns[1:], gyro, accel)
    np.testing.assert_allclose(end.P[:15, :15], blk15.P_end, rtol=1e-12, atol=1e-18)


def test_process_noise_from_densities():
    """Densities become per-sample variances sigma^2 dt (velocity, angle, bias walks); the
    position / velocity block matches filterpy's Q_continuous_white_noise; the square-root
    factors reproduce Q exactly."""
    prop = Propagator(options())
    dt = np.array([0.005, 0.01])
    Q = prop.process_noise(dt)
    sa, sg, sba, sbg = 2e-3, 1.7e-4, 3e-4, 2e-5
    for k, h in enumerate(dt):
        ref = Q_continuous_white_noise(dim=2, dt=h, spectral_density=sa ** 2)
        np.testing.assert_allclose(Q[k][np.ix_([0, 3], [0, 3])], ref, rtol=1e-12)
        np.testing.assert_allclose(np.diag(Q[k])[6:9], sg ** 2 * h)
        np.testing.assert_allclose(np.diag(Q[k])[9:12], sba ** 2 * h)
        np.testing.assert_allclose(np.diag(Q[k])[12:15], sbg ** 2 * h)
    scale, mix = prop.noise_factors(dt)
    L = np.broadcast_to(np.eye(BASE_DIM), (2, BASE_DIM, BASE_DIM)) * scale
    L[:, :, :3] += np.eye(BASE_DIM)[None, :, 3:6] * mix
    np.testing.assert_allclose(L @ L.transpose(0, 2, 1), Q, rtol=1e-12, atol=1e-20)


def test_reset_jacobian_matches_numeric():
    """After injecting dtheta_hat, the new angular error is Log(Exp(-dth_hat) Exp(dth)); its
    derivative is Jr(dth_hat), which G = I - [dth_hat/2]x matches to first order."""
    a = np.array([0.01, -0.02, 0.015])
    eps = 1e-7
    num = np.zeros((3, 3))
    for j in range(3):
        d = np.zeros(3)
        d[j] = eps
        plus = log_so3(exp_so3(-a) @ exp_so3(a + d))
        minus = log_so3(exp_so3(-a) @ exp_so3(a - d))
        num[:, j] = (plus - minus) / (2 * eps)
    np.testing.assert_allclose(num, right_jacobian(a), atol=1e-8)
    G = reset_jacobian(a, BASE_DIM)
    np.testing.assert_allclose(G[IDX_TH, IDX_TH], num, atol=np.dot(a, a))  # O(|a|^2)
    assert np.abs(G[IDX_TH, IDX_TH] - num).max() < 0.1 * np.abs(np.eye(3) - num).max()
    rest = np.delete(np.arange(BASE_DIM), np.r_[IDX_TH])
    np.testing.assert_array_equal(G[np.ix_(rest, rest)], np.eye(len(rest)))
