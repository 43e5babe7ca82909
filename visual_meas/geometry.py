"""Camera geometry for DA4AD: 3-DoF candidate offsets, pinhole projection, and sampling of
feature maps at pixel positions. Torch throughout so that the matcher runs on any device and
stays differentiable; thin numpy wrappers serve map building and tests.

Conventions (DESIGN.md): world ENU, body FLU, camera optical (x right, y down, z forward).
``T_a_b`` (4, 4) maps b-coordinates into a. A candidate offset (dx, dy, dyaw) (m, m, rad) lives
in the body frame of the prior: ``T_world_cand = T_world_prior @ T(dx, dy, dyaw)`` with
``T(dx, dy, dyaw)`` a rotation by dyaw about body z and a translation (dx, dy, 0).

Pixel convention: K maps to pixel coordinates in which integer values are pixel CENTRES
(OpenCV): pixel (i, j) covers [i - 0.5, i + 0.5) x [j - 0.5, j + 0.5), so a W x H image spans
u in [-0.5, W - 0.5), v in [-0.5, H - 0.5). A feature map at scale s has cell c covering
full-resolution pixels [s c - 0.5, s c + s - 0.5), the convention of ``grid_sample`` and
``interpolate`` with ``align_corners=False``. Under it the normalized sampling coordinate of a
full-resolution pixel u is ``(u + 0.5) / W * 2 - 1`` at EVERY scale, which is what
:func:`pixels_to_grid` computes. Map keypoints and online features are sampled with the same
function, so the map and online descriptors of a 3-D point refer to the same image location.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from da4ad.io.records import CameraInfo


def offset_matrix(offsets: torch.Tensor) -> torch.Tensor:
    """T(dx, dy, dyaw) as homogeneous matrices: offsets (..., 3) -> (..., 4, 4)."""
    c, s = torch.cos(offsets[..., 2]), torch.sin(offsets[..., 2])
    zero, one = torch.zeros_like(c), torch.ones_like(c)
    rows = [
        [c, -s, zero, offsets[..., 0]],
        [s, c, zero, offsets[..., 1]],
        [zero, zero, one, zero],
        [zero, zero, zero, one],
    ]
    return torch.stack([torch.stack(r, dim=-1) for r in rows], dim=-2)


def points_in_body(points_world: torch.Tensor, T_world_body: torch.Tensor) -> torch.Tensor:
    """World points into a body frame: points_world (B, N, 3), T_world_body (B, 4, 4) -> (B, N, 3).

    Call it in float64 when world coordinates are large; the result (metres around the car) is
    then safe to cast to float32.
    """
    R = T_world_body[:, :3, :3]
    t = T_world_body[:, :3, 3]
    return torch.einsum("bji,bnj->bni", R, points_world - t[:, None, :])  # R^T (p - t)


def points_in_candidates(points_body: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
    """Prior-body points seen from candidate bodies: q = Rz(dyaw)^T (p - (dx, dy, 0)).

    points_body (B, N, 3) in the prior's body frame; offsets (B, M, 3) -> (B, M, N, 3), the points
    in the body frame of each candidate T_world_prior @ T(offset).
    """
    T = offset_matrix(offsets)  # (B, M, 4, 4) = T_prior_cand
    R, t = T[..., :3, :3], T[..., :3, 3]
    return torch.einsum("bmji,bmnj->bmni", R, points_body[:, None] - t[:, :, None, :])


def candidate_camera_points(points_body: torch.Tensor, offsets: torch.Tensor, camera: CameraInfo
                            ) -> torch.Tensor:
    """Prior-body points in the optical frame of a camera mounted on each candidate body.

    points_body (B, N, 3); offsets (B, M, 3) -> (B, M, N, 3). The chain
    p_cam = R_cb Rz(dyaw)^T (p - t) + t_cb is folded into one affine map per candidate, so the
    (B, M, N) work is a single batched matrix product.
    """
    _, R_cb, t_cb = camera_tensors(camera, points_body.dtype, points_body.device)
    T = offset_matrix(offsets)
    A = R_cb @ T[..., :3, :3].transpose(-1, -2)  # (B, M, 3, 3)
    b = t_cb - (A @ T[..., :3, 3:4])[..., 0]  # (B, M, 3)
    return torch.einsum("bmij,bnj->bmni", A, points_body) + b[:, :, None, :]


def project_candidates_to_grid(points_body: torch.Tensor, offsets: torch.Tensor, camera: CameraInfo,
                               min_depth_m: float = 0.5) -> tuple[torch.Tensor, torch.Tensor]:
    """The matcher's hot path: prior-body points projected from every candidate pose straight
    into ``grid_sample`` coordinates.

    points_body (B, N, 3); offsets (B, M, 3) -> grid (B, M, N, 2) in [-1, 1) where valid
    (align_corners=False, see :func:`pixels_to_grid`), valid (B, M, N) bool (in front of the
    camera by more than min_depth_m and inside the image). Same result as
    :func:`candidate_camera_points` + :func:`project_optical` + :func:`pixels_to_grid`, with the
    candidate transform, K and the pixel-to-grid map folded into one 3x3 affine map per
    candidate so the (B, M, N) work is one batched matrix product and two divisions.
    """
    dt = points_body.dtype
    A, b = candidate_grid_maps(offsets, camera)
    h = torch.matmul(points_body[:, None], A.to(dt).transpose(-1, -2)) + b.to(dt)[:, :, None, :]
    z = h[..., 2]  # K's and to_grid's last rows are (0, 0, 1): the third coordinate is the depth
    grid = h[..., :2] / torch.clamp_min(z, min_depth_m)[..., None]
    valid = (z > min_depth_m) & (grid[..., 0] >= -1.0) & (grid[..., 0] < 1.0) \
        & (grid[..., 1] >= -1.0) & (grid[..., 1] < 1.0)
    return grid, valid


def candidate_grid_maps(offsets: torch.Tensor, camera: CameraInfo) -> tuple[torch.Tensor, torch.Tensor]:
    """The affine maps of :func:`project_candidates_to_grid`, float64: offsets (B, M, 3) ->
    A (B, M, 3, 3), b (B, M, 3) with (h_x / h_z, h_y / h_z) the grid coordinates and h_z the
    depth of a prior-body point p under each candidate, h = A p + b."""
    dev = offsets.device
    _, R_cb, t_cb = camera_tensors(camera, torch.float64, dev)
    K = torch.as_tensor(np.asarray(camera.K, dtype=np.float64), device=dev)
    W, H = camera.width, camera.height
    to_grid = torch.tensor([[2.0 / W, 0.0, 1.0 / W - 1.0], [0.0, 2.0 / H, 1.0 / H - 1.0], [0.0, 0.0, 1.0]],
                           dtype=torch.float64, device=dev)
    T = offset_matrix(offsets.to(torch.float64))
    A = (to_grid @ K @ R_cb) @ T[..., :3, :3].transpose(-1, -2)  # (B, M, 3, 3)
    b = (to_grid @ K @ t_cb) - (A @ T[..., :3, 3:4])[..., 0]  # (B, M, 3)
    return A, b


def sample_at_grid(fmap: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """Bilinear samples at grid_sample coordinates: fmap (B, C, h, w), grid (B, ..., 2) -> (B, C, ...)."""
    B, lead = grid.shape[0], grid.shape[1:-1]
    out = F.grid_sample(fmap, grid.reshape(B, 1, -1, 2).to(fmap.dtype), mode="bilinear",
                        padding_mode="border", align_corners=False)
    return out.reshape(B, fmap.shape[1], *lead)


def camera_tensors(camera: CameraInfo, dtype: torch.dtype, device: torch.device | str
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(K (3, 3), R_camera_body (3, 3), t_camera_body (3,)) of a CameraInfo as tensors."""
    T_cb = np.linalg.inv(np.asarray(camera.T_body_camera, dtype=np.float64))
    as_t = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float64), device=device).to(dtype)  # noqa: E731
    return as_t(camera.K), as_t(T_cb[:3, :3]), as_t(T_cb[:3, 3])


def project(points_body: torch.Tensor, camera: CameraInfo, min_depth_m: float = 0.5
            ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Pinhole projection of body-frame points into a camera (distortion ignored: our cameras
    are ideal pinholes).

    points_body (..., 3) m -> uv (..., 2) pixels (centre convention, module docstring), depth
    (..., ) m along the optical axis, valid (..., ) bool: depth > min_depth_m and the pixel inside
    the image ([-0.5, W - 0.5) x [-0.5, H - 0.5)). uv of invalid points is finite but meaningless.
    """
    _, R, t = camera_tensors(camera, points_body.dtype, points_body.device)
    return project_optical(points_body @ R.T + t, camera, min_depth_m)


def project_optical(points_cam: torch.Tensor, camera: CameraInfo, min_depth_m: float = 0.5
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`project` for points already in the camera's optical frame (..., 3)."""
    K = np.asarray(camera.K, dtype=np.float64)
    z = points_cam[..., 2]
    inv_z = 1.0 / torch.clamp_min(z, min_depth_m)  # no division by ~0 (those points are invalid)
    xn, yn = points_cam[..., 0] * inv_z, points_cam[..., 1] * inv_z
    u = float(K[0, 0]) * xn + float(K[0, 1]) * yn + float(K[0, 2])
    v = float(K[1, 1]) * yn + float(K[1, 2])
    valid = ((z > min_depth_m) & (u >= -0.5) & (u < camera.width - 0.5)
             & (v >= -0.5) & (v < camera.height - 0.5))
    return torch.stack((u, v), dim=-1), z, valid


def pixels_to_grid(uv: torch.Tensor, width: int, height: int) -> torch.Tensor:
    """Full-resolution pixel coordinates (..., 2) -> grid_sample coordinates in [-1, 1]
    (align_corners=False), valid for a feature map of any scale of that image."""
    scale = uv.new_tensor([2.0 / width, 2.0 / height])
    return (uv + 0.5) * scale - 1.0


def sample_at_pixels(fmap: torch.Tensor, uv: torch.Tensor, width: int, height: int) -> torch.Tensor:
    """Bilinear samples of a feature map at full-resolution pixels.

    fmap (B, C, h, w) at any scale of a width x height image; uv (B, ..., 2) pixels -> (B, C, ...).
    Outside the image the border value is repeated (callers mask those samples anyway).
    """
    return sample_at_grid(fmap, pixels_to_grid(uv, width, height))


def project_world_points(points_world: np.ndarray, T_world_body: np.ndarray, camera: CameraInfo,
                         min_depth_m: float = 0.5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """numpy float64 projection of world points (N, 3) from a body pose (4, 4) into a camera:
    returns uv (N, 2) pixels, depth (N,) m, valid (N,) bool (see :func:`project`)."""
    pw = torch.as_tensor(np.asarray(points_world, dtype=np.float64))[None]
    T = torch.as_tensor(np.asarray(T_world_body, dtype=np.float64))[None]
    uv, z, valid = project(points_in_body(pw, T)[0], camera, min_depth_m)
    return uv.numpy(), z.numpy(), valid.numpy()
