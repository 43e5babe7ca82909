"""da4ad.core.se2 against 4x4 matrix algebra and a numeric Jacobian."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from da4ad.core.se2 import (body_to_world_covariance, compose_offset, compose_offset_matrix, offset_matrix,
                            planar_pose, pose_matrix)

finite = st.floats(-50.0, 50.0, allow_nan=False)
angle = st.floats(-3.14, 3.14, allow_nan=False)


def _pose(x: float, y: float, yaw: float) -> np.ndarray:
    return pose_matrix(np.array([x, y, 0.0]), Rotation.from_euler("z", yaw).as_quat())


@settings(max_examples=60, deadline=None)
@given(finite, finite, angle, finite, finite, angle)
def test_compose_offset_equals_the_matrix_product(x, y, yaw, dx, dy, dyaw) -> None:
    prior, offset = np.array([x, y, yaw]), np.array([dx, dy, dyaw])
    T = _pose(x, y, yaw) @ offset_matrix(offset)
    got = compose_offset(prior, offset)
    want = planar_pose(T)
    assert np.allclose(got[:2], want[:2], atol=1e-9)
    assert abs(np.angle(np.exp(1j * (got[2] - want[2])))) < 1e-9
    assert -np.pi <= got[2] < np.pi
    assert np.allclose(compose_offset_matrix(_pose(x, y, yaw), offset), T)


def test_compose_offset_is_vectorised() -> None:
    rng = np.random.default_rng(3)
    priors, offsets = rng.normal(size=(20, 3)), rng.normal(size=(20, 3))
    batch = compose_offset(priors, offsets)
    assert np.allclose(batch, [compose_offset(p, o) for p, o in zip(priors, offsets)])
    assert planar_pose(np.stack([_pose(*p) for p in priors])).shape == (20, 3)


def test_body_to_world_covariance_is_the_linearized_composition() -> None:
    """J P J^T with J the numeric Jacobian of compose_offset with respect to the offset."""
    rng = np.random.default_rng(4)
    prior = np.array([3.0, -2.0, 0.7])
    A = rng.normal(size=(3, 3))
    P = A @ A.T + 0.1 * np.eye(3)
    h = 1e-6
    J = np.column_stack([(compose_offset(prior, h * e) - compose_offset(prior, -h * e)) / (2 * h)
                         for e in np.eye(3)])
    assert np.allclose(body_to_world_covariance(P, prior[2]), J @ P @ J.T, atol=1e-8)
