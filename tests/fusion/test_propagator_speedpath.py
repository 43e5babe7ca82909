"""The one-call propagation loop (numba when installed, else its source as plain Python) equals
the reference per-sample path: one IMU step at a time through the numpy propagator, each step
P <- F P F^T + Q, to 1e-12 relative, on random IMU sequences with gaps and per-step noise
scales; the numpy block path does too; a fusion replay gives the same outputs either way."""

from __future__ import annotations

import importlib.util
from dataclasses import replace

import numpy as np
import pytest

from da4ad.fusion import propagator as propagator_module
from da4ad.fusion.dataset import run_dataset
from da4ad.fusion.eskf import Eskf
from da4ad.fusion.propagator import Propagator, PropagatorOptions
from da4ad.core.so3 import log_so3, rotation_from_rpy
from da4ad.fusion.state import State
from da4ad.io.errors import ConfigError
from fusion_testkit import drive_dataset, matched_config

HAVE_NUMBA = importlib.util.find_spec("numba") is not None
FAST = ["loops"] + (["numba"] if HAVE_NUMBA else [])
TOL = 1e-12


def random_case(seed: int, gravity: bool, ce: bool, n_steps: int = 37):
    """A start state with a dense covariance and a random IMU sequence: jittered 200 Hz stamps
    with two gaps, fast turns (some steps past the series' angle), per-step noise scales."""
    rng = np.random.default_rng(seed)
    taus = (0.05, 0.03, 0.08, 0.5, 2.0) if ce else ()
    opts = PropagatorOptions(2e-3, 1.7e-4, 3e-4, 2e-5, "rk4", gravity, taus)
    n = opts.dim
    A = rng.normal(size=(n, n)) * 0.05
    state = State(1_000, rng.normal(size=3), np.array([8.0, -1.0, 0.3]),
                  rotation_from_rpy(0.1, -0.05, 1.0), rng.normal(size=3) * 0.02,
                  rng.normal(size=3) * 1e-3, np.array([0.0, 0.0, -9.81]),
                  A @ A.T + 1e-4 * np.eye(n), rng.normal(size=len(taus)) if ce else None)
    steps = rng.integers(4_000_000, 6_000_000, n_steps)
    steps[7] = 80_000_000  # gaps: degraded steps in the logs
    steps[20] = 35_000_000
    stamps = state.stamp_ns + np.cumsum(steps)
    gyro = rng.normal(0.0, 0.4, (n_steps + 1, 3))
    gyro[12] = [0.0, 0.0, 25.0]  # one step beyond 0.05 rad (the closed form)
    accel = rng.normal(0.0, 2.0, (n_steps + 1, 3)) + [0.0, 0.0, 9.81]
    scales = np.ones(n_steps)
    scales[[7, 20]] = 3.0
    scales[25:28] = 1.7
    return opts, state, stamps, gyro, accel, scales


def per_sample(opts, state, stamps, gyro, accel, scales):
    """The reference: one numpy step at a time (each a block of one)."""
    prop = Propagator(replace(opts, backend="numpy"))
    states = []
    for k in range(stamps.shape[0]):
        state = prop.propagate(state, stamps[k:k + 1], gyro[k:k + 2], accel[k:k + 2],
                               scales[k:k + 1]).state(-1)
        states.append(state)
    return states


def assert_same(block, ref: list[State]) -> None:
    covs = block.covariances()
    for i, r in enumerate(ref):
        s = block.state(i)
        assert s.stamp_ns == r.stamp_ns
        scale = np.sqrt(np.outer(np.diag(r.P), np.diag(r.P)))  # the entries' own size
        np.testing.assert_array_less(np.abs(s.P - r.P), TOL * scale)
        np.testing.assert_array_less(np.abs(covs[i] - r.P), TOL * scale)
        for got, want in ((s.p, r.p), (s.v, r.v)):
            np.testing.assert_array_less(np.abs(got - want), TOL * (1.0 + np.abs(want)))
        assert np.linalg.norm(log_so3(r.R.T @ s.R)) < TOL
        if r.ce is not None:
            np.testing.assert_array_less(np.abs(s.ce - r.ce), TOL * (1.0 + np.abs(r.ce)))
    # the last epoch's covariance is the block's end (the numpy path: two evaluations of it)
    np.testing.assert_array_less(np.abs(block.P_end - covs[-1]), TOL * scale)


@pytest.mark.parametrize("backend", FAST + ["numpy"])
@pytest.mark.parametrize("gravity,ce", [(False, False), (True, True)])
@pytest.mark.parametrize("scheme", ["rk4", "midpoint"])
def test_block_equals_per_sample_reference(backend, gravity, ce, scheme):
    opts, state, stamps, gyro, accel, scales = random_case(3, gravity, ce)
    opts = replace(opts, integration=scheme)
    ref = per_sample(opts, state, stamps, gyro, accel, scales)
    before = state.copy()
    block = Propagator(replace(opts, backend=backend)).propagate(state, stamps, gyro, accel, scales)
    assert_same(block, ref)
    np.testing.assert_array_equal(state.P, before.P)  # the start state is not modified
    # the scales matter: without them the same block differs well beyond the tolerance
    plain = Propagator(replace(opts, backend=backend)).propagate(state, stamps, gyro, accel)
    assert np.abs(plain.P_end - block.P_end).max() > 1e3 * TOL * np.abs(block.P_end).max()


@pytest.mark.parametrize("backend", FAST)
def test_fast_path_equals_numpy_blocks_over_many_blocks(backend):
    """Chained blocks of random lengths (1 to 40 steps) from both paths stay together."""
    opts, state, stamps, gyro, accel, scales = random_case(5, False, True, n_steps=120)
    fast, ref = Propagator(replace(opts, backend=backend)), Propagator(replace(opts, backend="numpy"))
    rng = np.random.default_rng(1)
    a = b = state
    k = 0
    while k < stamps.shape[0]:
        m = min(int(rng.integers(1, 41)), stamps.shape[0] - k)
        args = (stamps[k:k + m], gyro[k:k + m + 1], accel[k:k + m + 1], scales[k:k + m])
        a, b = fast.propagate(a, *args).state(-1), ref.propagate(b, *args).state(-1)
        k += m
    scale = np.sqrt(np.outer(np.diag(b.P), np.diag(b.P)))
    np.testing.assert_array_less(np.abs(a.P - b.P), TOL * scale)
    np.testing.assert_array_less(np.abs(a.p - b.p), TOL * (1.0 + np.abs(b.p)))


def test_backend_choice(monkeypatch):
    with pytest.raises(ConfigError, match="backend"):
        Propagator(PropagatorOptions(2e-3, 1.7e-4, 3e-4, 2e-5, backend="fortran"))
    assert Propagator(PropagatorOptions(2e-3, 1.7e-4, 3e-4, 2e-5, backend="numpy"))._kernel is None
    monkeypatch.setattr(propagator_module, "_COMPILED", {})
    monkeypatch.setitem(__import__("sys").modules, "numba", None)  # as if not installed
    assert Propagator(PropagatorOptions(2e-3, 1.7e-4, 3e-4, 2e-5))._kernel is None  # auto: numpy
    with pytest.raises(ConfigError, match="numba is not installed"):
        Propagator(PropagatorOptions(2e-3, 1.7e-4, 3e-4, 2e-5, backend="numba"))


@pytest.mark.skipif(not HAVE_NUMBA, reason="numba not installed (the numpy path is the default)")
def test_replay_same_outputs_with_either_path():
    ds, _ = drive_dataset(60.0, seed=1, clip_s=4.0)
    cfg = matched_config()
    runs = []
    for backend in ("numba", "numpy"):
        f = Eskf(cfg, ds.height_map)
        f.propagator = Propagator(replace(f.propagator.options, backend=backend))
        runs.append(run_dataset(f, ds))
    a, b = runs
    assert len(a.outputs) == len(b.outputs) > 500
    for x, y in zip(a.outputs, b.outputs):
        assert x.stamp_ns == y.stamp_ns and x.status == y.status
        np.testing.assert_allclose(x.position, y.position, rtol=0, atol=1e-9)
        np.testing.assert_allclose(x.covariance, y.covariance, rtol=1e-9, atol=1e-15)
