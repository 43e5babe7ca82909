"""core.so3.quaternion_from_rotation's plain-float path for small batches (the filters' per-epoch
outputs) gives scipy's quaternions bit for bit, and hands scipy whatever scipy must judge."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from da4ad.core.so3 import _SCALAR_QUATERNIONS, quaternion_from_rotation


def _scipy(R: np.ndarray) -> np.ndarray:
    R = np.asarray(R, dtype=float)
    q = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat(canonical=True)
    return q.reshape(R.shape[:-2] + (4,))


def _matrices() -> np.ndarray:
    rng = np.random.default_rng(7)
    axes = rng.normal(size=(40, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    special = [np.eye(3), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]),
               np.diag([-1.0, -1.0, 1.0])]
    for angle in (1e-9, 0.3, 3.0, np.pi - 1e-9, np.pi):  # each branch of Markley's choice
        special.extend(Rotation.from_rotvec(angle * axes).as_matrix())
    return np.concatenate([Rotation.random(300, random_state=7).as_matrix(), np.array(special)])


@pytest.mark.parametrize("noise", [0.0, 1e-15, 1e-13, 4e-13, 1e-12, 1e-11, 1e-6])
def test_bit_identical_to_scipy_per_matrix(noise: float) -> None:
    """Round-off around scipy's orthogonality tolerance included: either path, the same bits."""
    R = _matrices()
    R = R + np.random.default_rng(8).normal(scale=noise, size=R.shape)
    for m in R:
        assert np.array_equal(quaternion_from_rotation(m), _scipy(m))


def test_small_and_large_batches_and_shapes() -> None:
    R = _matrices()
    small = R[:_SCALAR_QUATERNIONS].reshape(2, -1, 3, 3)
    assert quaternion_from_rotation(small).shape == small.shape[:-2] + (4,)
    assert np.array_equal(quaternion_from_rotation(small), _scipy(small))
    assert np.array_equal(quaternion_from_rotation(R), _scipy(R))  # scipy's own path
    assert quaternion_from_rotation(np.zeros((0, 3, 3))).shape == (0, 4)
    mixed = R[:3].copy()
    mixed[1] *= 1.01  # one matrix scipy orthogonalizes: the batch goes to scipy
    assert np.array_equal(quaternion_from_rotation(mixed), _scipy(mixed))


def test_invalid_matrices_raise_like_scipy() -> None:
    with pytest.raises(ValueError, match="determinant"):
        quaternion_from_rotation(np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError):
        quaternion_from_rotation(np.full((3, 3), np.nan))
