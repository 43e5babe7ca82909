"""Camera geometry: candidate poses, projection against a hand computation, the fused
projection against the reference chain, pixel-centre sampling."""

import math

import numpy as np
import pytest
import torch

from da4ad.visual_meas.geometry import (
    candidate_camera_points,
    offset_matrix,
    pixels_to_grid,
    points_in_body,
    points_in_candidates,
    project,
    project_candidates_to_grid,
    project_optical,
    project_world_points,
    sample_at_pixels,
)
from vm_synthetic import camera, pose


def test_offset_matrix_is_yaw_rotation_plus_planar_translation() -> None:
    T = offset_matrix(torch.tensor([1.0, -2.0, math.pi / 2], dtype=torch.float64)).numpy()
    expected = np.array([[0, -1, 0, 1], [1, 0, 0, -2], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=float)
    np.testing.assert_allclose(T, expected, atol=1e-15)


def test_projection_matches_hand_computation() -> None:
    # Prior at (10, 5, 0) facing north (yaw 90 deg): body x = north, body y = west.
    # Camera at body (1.5, 0, 1.2), looking forward. Point at world (12, 26.5, 0.2).
    cam = camera(t_body=(1.5, 0.0, 1.2))
    T_prior = pose(10.0, 5.0, 0.0, math.pi / 2)
    uv, depth, valid = project_world_points(np.array([[12.0, 26.5, 0.2]]), T_prior, cam)
    # body coords: forward 21.5, left -2 (the point is east = right), up 0.2
    # camera coords: x = 2, y = 1.2 - 0.2 = 1.0, z = 21.5 - 1.5 = 20
    # u = 192 * 2 / 20 + 191.5 = 210.7, v = 192 * 1 / 20 + 95.5 = 105.1
    np.testing.assert_allclose(uv[0], [210.7, 105.1], atol=1e-9)
    assert depth[0] == pytest.approx(20.0) and valid[0]

    # Candidate offset: 1 m forward, 0.5 m left and 90 deg to the left (now facing west).
    T_cand = T_prior @ offset_matrix(torch.tensor([1.0, 0.5, math.pi / 2], dtype=torch.float64)).numpy()
    # candidate origin: world (10 - 0.5, 5 + 1) = (9.5, 6), facing west: forward = -x, left = -y.
    # point relative (2.5, 20.5, 0.2) -> forward -2.5: behind the camera, invalid
    _, depth_c, valid_c = project_world_points(np.array([[12.0, 26.5, 0.2]]), T_cand, cam)
    assert depth_c[0] == pytest.approx(-2.5 - 1.5) and not valid_c[0]
    # a point 10 m west and 1 m north of the candidate: forward 10, left -1 -> u = 192*1/8.5 + 191.5
    uv2, d2, v2 = project_world_points(np.array([[-0.5, 7.0, 1.2]]), T_cand, cam)
    np.testing.assert_allclose(uv2[0], [191.5 + 192.0 / 8.5, 95.5], atol=1e-9)
    assert d2[0] == pytest.approx(8.5) and v2[0]


def test_points_in_candidates_equals_composed_transform() -> None:
    rng = np.random.default_rng(0)
    T_prior = pose(3.0, -4.0, 0.5, 0.7, 0.02, -0.03)
    pw = rng.uniform(-20, 20, (7, 3))
    offs = np.column_stack([rng.uniform(-2, 2, 5), rng.uniform(-2, 2, 5), rng.uniform(-0.1, 0.1, 5)])
    pb = points_in_body(torch.as_tensor(pw)[None], torch.as_tensor(T_prior)[None])
    q = points_in_candidates(pb, torch.as_tensor(offs)[None])[0].numpy()  # (5, 7, 3)
    for m in range(5):
        T_c = T_prior @ offset_matrix(torch.as_tensor(offs[m])).numpy()
        ref = (np.linalg.inv(T_c) @ np.c_[pw, np.ones(7)].T).T[:, :3]
        np.testing.assert_allclose(q[m], ref, atol=1e-10)


def test_fused_candidate_projection_equals_reference_chain() -> None:
    rng = np.random.default_rng(1)
    cam = camera("left", yaw_deg=55.0, width=200, height=96)
    pb = torch.as_tensor(np.c_[rng.uniform(-30, 30, (2, 40, 2)), rng.uniform(-2, 4, (2, 40, 1))].reshape(2, 40, 3))
    offs = torch.as_tensor(np.concatenate([rng.uniform(-2, 2, (2, 9, 2)), rng.uniform(-0.05, 0.05, (2, 9, 1))], -1))
    grid, valid = project_candidates_to_grid(pb, offs, cam)
    uv, _, valid_ref = project_optical(candidate_camera_points(pb, offs, cam), cam)
    uv2, _, valid2 = project(points_in_candidates(pb, offs), cam)
    assert valid.shape == (2, 9, 40) and 0 < int(valid.sum()) < valid.numel()
    assert torch.equal(valid, valid_ref) and torch.equal(valid, valid2)
    torch.testing.assert_close(grid[valid], pixels_to_grid(uv, cam.width, cam.height)[valid])
    torch.testing.assert_close(uv[valid], uv2[valid])


@pytest.mark.parametrize("scale", [1, 2, 8])
def test_sampling_uses_pixel_centres(scale: int) -> None:
    W, H = 64, 32
    h, w = H // scale, W // scale
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    fmap = torch.stack([xs, ys])[None]  # each cell holds its own (column, row)
    # full-resolution pixel u lies at cell coordinate (u + 0.5) / s - 0.5
    uv = torch.tensor([[[5.0, 7.0], [20.25, 3.5], [float(W - 1) - scale / 2, float(H - 1) - scale / 2]]],
                      dtype=torch.float64)
    got = sample_at_pixels(fmap, uv, W, H)[0].T
    torch.testing.assert_close(got, (uv[0] + 0.5) / scale - 0.5)
    # at scale 1 an integer pixel samples exactly that pixel
    if scale == 1:
        assert got[0].tolist() == [5.0, 7.0]


def test_image_bounds_and_depth_validity() -> None:
    cam = camera(t_body=(0.0, 0.0, 0.0))  # W = 384, fx = 192, cx = 191.5: half FOV exactly 45 deg
    # body points 10 m ahead: 45 deg left (u = -0.5, the image's left edge, inside), 45 deg right
    # (u = 383.5 = W - 0.5, the right edge, outside), just inside the right edge, behind, too close
    pts = torch.tensor([[10.0, 10.0, 0.0], [10.0, -10.0, 0.0], [10.0, -9.99, 0.0], [-10.0, 0.0, 0.0],
                        [0.4, 0.0, 0.0]], dtype=torch.float64)
    uv, z, valid = project(pts, cam, min_depth_m=0.5)
    np.testing.assert_allclose(uv[:3, 0].numpy(), [-0.5, 383.5, 191.5 + 192 * 0.999], atol=1e-9)
    assert valid.tolist() == [True, False, True, False, False]
    assert float(z[3]) == -10.0 and float(z[4]) == pytest.approx(0.4)
