"""PoseTrack interpolation."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from da4ad.io.errors import InputError
from da4ad.io.poses import PoseTrack


def test_interpolates_position_linearly_and_orientation_by_slerp():
    stamps = np.array([0, 1_000_000_000, 2_000_000_000])
    pos = np.array([[0.0, 0, 0], [1.0, 0, 0], [1.0, 2.0, 0]])
    quats = Rotation.from_euler("z", [[0.0], [0.2], [0.6]]).as_quat()
    track = PoseTrack(stamps, pos, quats)
    p, r = track.interpolate(np.array([500_000_000, 1_500_000_000]))
    np.testing.assert_allclose(p, [[0.5, 0, 0], [1.0, 1.0, 0]])
    np.testing.assert_allclose(r.as_euler("ZYX")[:, 0], [0.1, 0.4])
    T = track.matrix(2_000_000_000)
    np.testing.assert_allclose(T[:3, 3], [1.0, 2.0, 0.0])


def test_unsorted_and_duplicate_stamps_are_cleaned():
    track = PoseTrack(np.array([2, 1, 1, 3]), np.arange(12.0).reshape(4, 3),
                      np.tile([0, 0, 0, 1.0], (4, 1)))
    assert list(track.stamps) == [1, 2, 3]


def test_outside_the_span_is_an_error():
    track = PoseTrack(np.array([0, 10]), np.zeros((2, 3)), np.tile([0, 0, 0, 1.0], (2, 1)))
    with pytest.raises(InputError, match="outside"):
        track.interpolate(np.array([11]))
    with pytest.raises(InputError, match="at least two"):
        PoseTrack(np.array([0]), np.zeros((1, 3)), np.array([[0, 0, 0, 1.0]]))
