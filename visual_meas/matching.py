"""DA4AD weighted feature matching (WFM), the paper's section "Weighted Feature Matching", with
the L3-Net head: cost volume, per-cell net, marginalization over keypoints, softmax, marginals,
expectation, and a three-level coarse-to-fine cascade.

Read top-down: ``default_conf``, the input/output records, :class:`WFM` (the cascade), one
level of it (:meth:`WFM.match_level`), the per-cell net.

One level, for a batch of B samples, N map keypoints (3-D world points with D-dim descriptors of
that level's scale s) and M = n_x * n_y * n_yaw candidate offsets (dx, dy, dyaw) in the body
frame of the prior (T_world_cand = T_world_prior @ T(dx, dy, dyaw)), centred on the previous
level's estimate:

1. every keypoint is projected into every online camera under every candidate
   (tensors (B, M, N), no Python loop over keypoints or candidates; a loop over the <= 3 cameras);
   with ``KeypointSet.camera`` set, each keypoint only into the camera it was mapped by;
2. the camera's descriptor map at scale s is sampled bilinearly there (``grid_sample``,
   ``align_corners=False``, pixel-centre convention of :mod:`.geometry`);
3. cost scalar per keypoint and candidate: the total L2 distance ||f_online - f_map||_2;
4. the per-cell net Conv3D(8,1,1)-Conv3D(8,1,1)-Conv3D(1,1,1) (channels, kernel, stride) maps
   each scalar to P(p, dT). With kernel 1 and stride 1 it acts on every cell alone, so the
   volume layout only has to put the scalar on the channel axis;
5. masking: a keypoint is valid for a candidate in a camera when it lies in front of it
   (depth > min_depth_m) and projects inside the image. Its cost for that candidate is the mean
   over the cameras where it is valid; a keypoint valid in no camera is left out of that
   candidate's average (weight 0), so each candidate averages over the keypoints it can see.
   A candidate that sees no keypoint gets probability 0; if no candidate sees any, the volume is
   uniform (which any variance-based N/A check then rejects);
6. marginalization over keypoints: "weighted" (weights = map attention, for training with FPS)
   or "reduce" (plain average, for online use with WFPS), configurable per call. Averaging the
   costs and averaging per-keypoint log-probabilities log softmax(-P(p, .)) before
   renormalizing give the same volume (the per-keypoint log-normalizers are constants), so
   the L3-Net variant needs no extra mode;
7. probability volume softmax(-cost) over all M cells (low cost = high probability); marginals
   P(dx), P(dy), P(dyaw); offset = expectation; covariance E[x x^T] - mu mu^T of the volume,
   and the per-axis marginal variances.

Everything is differentiable: gradients reach the online descriptor maps through grid_sample,
the map descriptors and attention weights through the cost, and the per-cell nets.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from da4ad.io.errors import InputError
from da4ad.io.records import CameraInfo

from .geometry import candidate_grid_maps, points_in_body, project_candidates_to_grid, sample_at_grid

default_conf: dict[str, Any] = {
    # Cascade levels, coarse to fine. scale: the LFE scale whose keypoints and descriptor maps
    # the level uses; n_x, n_y, n_yaw: grid nodes per axis; range_*: half-width of the grid
    # (nodes from -range to +range inclusive), in m, m and degrees. Yaw ranges of the finer
    # levels are wider than their translation ranges: one cell is s / fx rad (2.4 deg at s = 8,
    # fx = 192), so the coarse level leaves about 0.3 deg of yaw error that a +-0.5 deg / +-0.15
    # deg cascade cannot recover.
    "levels": (
        {"scale": 8, "n_x": 11, "n_y": 11, "n_yaw": 11, "range_x_m": 2.0, "range_y_m": 2.0, "range_yaw_deg": 2.0},
        {"scale": 4, "n_x": 11, "n_y": 11, "n_yaw": 11, "range_x_m": 0.5, "range_y_m": 0.5, "range_yaw_deg": 1.0},
        {"scale": 2, "n_x": 11, "n_y": 11, "n_yaw": 11, "range_x_m": 0.15, "range_y_m": 0.15, "range_yaw_deg": 0.3},
    ),
    # Marginalization over keypoints: "weighted" (attention-weighted average, training) or
    # "reduce" (plain average, online). A call may override it.
    "marginalization": "reduce",
    # Per-cell net: "conv3d" (the paper's three 1x1x1 Conv3D layers, one net per level) or
    # "identity" (cost = cost_gain * distance, no parameters; for tests and ablations).
    "cell_net": "conv3d",
    # Slope of the untrained cost map (identity) / average slope over distances [0, 2] of the
    # monotone initialization of the conv3d net. Sets how peaked softmax(-cost) starts.
    "cost_gain": 100.0,
    # Keypoints closer than this along the optical axis (m) count as behind the camera.
    "min_depth_m": 0.5,
    # Stop gradients through the centre a level inherits from the previous level's estimate.
    "detach_centres": True,
    # Added under the square root of the L2 distance so its gradient stays finite at 0.
    "distance_eps": 1e-8,
    # Seed of the per-cell nets' initialization (torch's global RNG is left untouched).
    "init_seed": 0,
}

MARGINALIZATIONS = ("weighted", "reduce")
CELL_NETS = ("conv3d", "identity")
# How a level's volume is computed: "torch" (tensor ops, differentiable), "numba" (one compiled
# loop over candidates and keypoints: the same sums without the (B, D, M, N) temporaries; CPU,
# no gradient), "auto" (numba where it applies and numba is installed, else torch).
BACKENDS = ("auto", "numba", "torch")
LEVEL_KEYS = ("scale", "n_x", "n_y", "n_yaw", "range_x_m", "range_y_m", "range_yaw_deg")


@dataclass
class KeypointSet:
    """Map keypoints of one scale, batched (padded to N, with a mask).

    points_world (B, N, 3) float64 m (world ENU); descriptors (B, N, D); weights (B, N) attention
    in [0, 1] or None (= all ones); mask (B, N) bool, False on padding.
    """

    points_world: torch.Tensor
    descriptors: torch.Tensor
    weights: torch.Tensor | None
    mask: torch.Tensor
    # (B, N) int64: the index of the one online camera each keypoint is matched in (its map
    # camera), or -1 for every camera; None = every keypoint in every camera. Skipping the
    # cameras a keypoint cannot reach saves most of the multi-camera matching time.
    camera: torch.Tensor | None = None

    @staticmethod
    def stack(points_world: Sequence[np.ndarray | torch.Tensor],
              descriptors: Sequence[np.ndarray | torch.Tensor],
              weights: Sequence[np.ndarray | torch.Tensor] | None = None,
              device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32) -> "KeypointSet":
        """Batch per-sample arrays (N_b, 3), (N_b, D), (N_b,) by zero padding to max N_b.
        Tensors keep their autograd graph (training passes sampled map descriptors)."""
        B = len(points_world)
        if B == 0 or len(descriptors) != B or (weights is not None and len(weights) != B):
            raise InputError("KeypointSet.stack: need one points, descriptors (and weights) entry per sample")
        pts = [torch.as_tensor(p, dtype=torch.float64, device=device) for p in points_world]
        des = [torch.as_tensor(d, device=device).to(dtype) for d in descriptors]
        for b, (p, d) in enumerate(zip(pts, des)):
            if p.ndim != 2 or p.shape[1] != 3 or d.ndim != 2 or d.shape[0] != p.shape[0]:
                raise InputError(f"KeypointSet.stack: sample {b}: points (N, 3) and descriptors (N, D) "
                                 f"expected, got {tuple(p.shape)} and {tuple(d.shape)}")
        pad = nn.utils.rnn.pad_sequence
        mask = pad([torch.ones(p.shape[0], dtype=torch.bool, device=device) for p in pts], batch_first=True)
        w = None
        if weights is not None:
            w = pad([torch.as_tensor(x, device=device).to(dtype).reshape(-1) for x in weights], batch_first=True)
        return KeypointSet(pad(pts, batch_first=True), pad(des, batch_first=True), w, mask)


@dataclass
class OnlineCamera:
    """One online camera: its CameraInfo and its descriptor maps {s: (B, D, H/s, W/s)}."""

    info: CameraInfo
    descriptors: dict[int, torch.Tensor]

    @staticmethod
    def from_lfe(info: CameraInfo, lfe_out: dict[int, tuple[torch.Tensor, torch.Tensor]]) -> "OnlineCamera":
        """Take the descriptor maps out of an LFE output {s: (desc, heat)}."""
        return OnlineCamera(info, {s: dh[0] for s, dh in lfe_out.items()})


@dataclass
class LevelResult:
    """The output of one cascade level (B samples, grid n_x x n_y x n_yaw).

    centre (B, 3): the offset the grid is centred on; axes: (B, n_x) m, (B, n_y) m, (B, n_yaw) rad,
    the absolute offsets of the nodes; prob (B, n_x, n_y, n_yaw), sums to 1; marginals:
    (B, n_x), (B, n_y), (B, n_yaw); offset (B, 3) the expectation (m, m, rad); covariance
    (B, 3, 3) E[x x^T] - mu mu^T; marginal_variances (B, 3) (= its diagonal, from the marginals);
    cost (B, n_x, n_y, n_yaw) the marginalized cost; visible (B, n_x, n_y, n_yaw) int: keypoints
    valid for each candidate.
    """

    scale: int
    centre: torch.Tensor
    axes: tuple[torch.Tensor, torch.Tensor, torch.Tensor]
    prob: torch.Tensor
    marginals: tuple[torch.Tensor, torch.Tensor, torch.Tensor]
    offset: torch.Tensor
    covariance: torch.Tensor
    marginal_variances: torch.Tensor
    cost: torch.Tensor
    visible: torch.Tensor


@dataclass
class CascadeResult:
    """All levels, coarse to fine; the final estimate is the last level's."""

    levels: list[LevelResult]

    @property
    def offset(self) -> torch.Tensor:
        """(B, 3) final (dx, dy, dyaw) in the prior's body frame (m, m, rad)."""
        return self.levels[-1].offset

    @property
    def covariance(self) -> torch.Tensor:
        """(B, 3, 3) covariance of the final level's probability volume."""
        return self.levels[-1].covariance


class WFM(nn.Module):
    """The cascade of matching levels with one per-cell net per level.

    forward(keypoints, cameras, T_world_prior) with keypoints {s: KeypointSet} (one set per level
    scale; all cameras' keypoints of the map frame together), cameras: the online cameras, each
    with descriptor maps at the level scales, T_world_prior (B, 4, 4) -> CascadeResult.
    """

    def __init__(self, conf: dict[str, Any] | None = None, backend: str = "auto") -> None:
        super().__init__()
        self.conf = conf = {**default_conf, **(conf or {})}
        unknown = set(conf) - set(default_conf)
        if unknown:
            raise ValueError(f"WFM conf: unknown keys {sorted(unknown)}; valid: {sorted(default_conf)}")
        check_choice("backend", backend, BACKENDS)
        self.backend = backend  # BACKENDS; not part of the conf (the weights do not depend on it)
        check_choice("marginalization", conf["marginalization"], MARGINALIZATIONS)
        check_choice("cell_net", conf["cell_net"], CELL_NETS)
        if not conf["levels"]:
            raise ValueError("WFM conf levels: at least one level needed")
        for i, lv in enumerate(conf["levels"]):
            if set(lv) != set(LEVEL_KEYS):
                raise ValueError(f"WFM conf levels[{i}]: keys {sorted(lv)}; expected exactly {sorted(LEVEL_KEYS)}")
            if min(lv["n_x"], lv["n_y"], lv["n_yaw"]) < 2:
                raise ValueError(f"WFM conf levels[{i}]: every axis needs >= 2 nodes")
        self.levels = [dict(lv) for lv in conf["levels"]]
        gain = float(conf["cost_gain"])
        if conf["cell_net"] == "conv3d":
            self.cell_nets = nn.ModuleList(CellNet(gain, int(conf["init_seed"]) + i) for i in range(len(self.levels)))
        else:
            self.cell_nets = nn.ModuleList(IdentityCell(gain) for _ in self.levels)

    def forward(self, keypoints: dict[int, KeypointSet], cameras: Sequence[OnlineCamera],
                T_world_prior: torch.Tensor, marginalization: str | None = None,
                initial_offset: torch.Tensor | None = None) -> CascadeResult:
        """Run the cascade; initial_offset (B, 3) centres the first level (default zeros)."""
        B = T_world_prior.shape[0]
        centre = initial_offset if initial_offset is not None else T_world_prior.new_zeros(B, 3)
        results = []
        for i in range(len(self.levels)):
            if self.conf["detach_centres"]:
                centre = centre.detach()
            res = self.match_level(i, keypoints, cameras, T_world_prior, centre, marginalization)
            results.append(res)
            centre = res.offset
        return CascadeResult(results)

    def grid(self, level: int, dtype: torch.dtype = torch.float32, device: torch.device | str = "cpu"
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Relative node values of a level: (n_x,) m, (n_y,) m, (n_yaw,) rad, each symmetric about 0."""
        lv = self.levels[level]
        mk = lambda r, n: torch.linspace(-r, r, int(n), dtype=dtype, device=device)  # noqa: E731
        return (mk(lv["range_x_m"], lv["n_x"]), mk(lv["range_y_m"], lv["n_y"]),
                mk(math.radians(lv["range_yaw_deg"]), lv["n_yaw"]))

    def match_level(self, level: int, keypoints: dict[int, KeypointSet], cameras: Sequence[OnlineCamera],
                    T_world_prior: torch.Tensor, centre: torch.Tensor,
                    marginalization: str | None = None) -> LevelResult:
        """One level: cost volume around centre (B, 3) -> LevelResult."""
        mode = marginalization or self.conf["marginalization"]
        check_choice("marginalization", mode, MARGINALIZATIONS)
        scale = int(self.levels[level]["scale"])
        kps = self._keypoints(keypoints, scale)
        dtype = kps.descriptors.dtype
        gx, gy, gyaw = self.grid(level, dtype, kps.descriptors.device)
        n = (gx.numel(), gy.numel(), gyaw.numel())
        rel = torch.stack(torch.meshgrid(gx, gy, gyaw, indexing="ij"), dim=-1).reshape(-1, 3)  # (M, 3)
        centre = centre.to(dtype)
        offsets = centre[:, None, :] + rel[None]  # (B, M, 3)
        w = kps.mask.to(dtype) if mode == "reduce" or kps.weights is None else kps.weights * kps.mask
        vol_cost, total, visible = self.volume_costs(level, kps, cameras, T_world_prior, offsets, w)
        seen = total > 0
        logits = torch.where(seen, -vol_cost, torch.full_like(vol_cost, -1e30))
        prob = torch.softmax(logits, dim=-1)  # all cells unseen -> all logits equal -> uniform
        B = prob.shape[0]
        prob3 = prob.reshape(B, *n)
        px, py, pyaw = prob3.sum((2, 3)), prob3.sum((1, 3)), prob3.sum((1, 2))
        axes = (centre[:, 0:1] + gx, centre[:, 1:2] + gy, centre[:, 2:3] + gyaw)
        mean_rel = torch.stack([(p * g).sum(-1) for p, g in zip((px, py, pyaw), (gx, gy, gyaw))], dim=-1)
        d = rel[None] - mean_rel[:, None, :]  # (B, M, 3) deviations from the mean
        cov = torch.einsum("bm,bmi,bmj->bij", prob, d, d)
        var = torch.stack([(p * (g - m[:, None]) ** 2).sum(-1)
                           for p, g, m in zip((px, py, pyaw), (gx, gy, gyaw), mean_rel.unbind(-1))], dim=-1)
        return LevelResult(scale, centre, axes, prob3, (px, py, pyaw), centre + mean_rel, cov, var,
                           vol_cost.reshape(B, *n), visible.reshape(B, *n))

    def volume_costs(self, level: int, kps: KeypointSet, cameras: Sequence[OnlineCamera],
                     T_world_prior: torch.Tensor, offsets: torch.Tensor, w: torch.Tensor
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The marginalized cost of every candidate: offsets (B, M, 3), keypoint weights w (B, N)
        (0 on padding) -> cost (B, M) (the w-weighted mean over the keypoints valid for the
        candidate, 0 where none is), total (B, M) (their summed weight) and visible (B, M) int64
        (their number). The numba backend where :meth:`uses_kernel`, else tensor ops."""
        if self.uses_kernel(level, kps, cameras, offsets, w):
            return self._volume_costs_kernel(level, kps, cameras, T_world_prior, offsets, w)
        dtype = kps.descriptors.dtype
        cost, valid = self.keypoint_costs(level, kps, cameras, T_world_prior, offsets)  # (B, M, N)
        W = torch.where(valid, w[:, None, :], torch.zeros((), dtype=dtype, device=w.device))  # (B, M, N)
        total = W.sum(-1)  # (B, M)
        vol_cost = (W * cost).sum(-1) / total.clamp_min(torch.finfo(dtype).tiny)
        return vol_cost, total, valid.sum(-1)

    def uses_kernel(self, level: int, kps: KeypointSet, cameras: Sequence[OnlineCamera],
                    offsets: torch.Tensor, w: torch.Tensor) -> bool:
        """Whether :meth:`volume_costs` takes the compiled loop: backend numba or auto (auto: when
        numba is installed), no gradient recorded, every tensor float32 on the CPU, the cameras'
        maps of the level's scale of one size. Backend numba where it cannot apply is an
        InputError."""
        if self.backend == "torch":
            return False
        scale = int(self.levels[level]["scale"])
        fmaps = [c.descriptors[scale] for c in cameras if scale in c.descriptors]
        tensors = [kps.points_world, kps.descriptors, offsets, w, *fmaps]
        grad = torch.is_grad_enabled() and any(t.requires_grad for t in [*tensors, *self.parameters()])
        why = ("gradients are recorded" if grad
               else "a tensor is not on the CPU" if any(t.device.type != "cpu" for t in tensors)
               else "descriptors are not float32" if any(t.dtype != torch.float32 for t in [kps.descriptors, *fmaps])
               else "the cameras' descriptor maps differ in size" if len({tuple(f.shape) for f in fmaps}) > 1
               else "")
        if why or _kernel() is None:
            if self.backend == "numba":
                raise InputError(f"WFM backend numba: {why or 'numba is not installed'} (use backend auto or torch)")
            return False
        return True

    def _volume_costs_kernel(self, level: int, kps: KeypointSet, cameras: Sequence[OnlineCamera],
                             T_world_prior: torch.Tensor, offsets: torch.Tensor, w: torch.Tensor
                             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """:meth:`volume_costs` in one compiled loop (see :func:`_volume_loop`)."""
        fmaps = self._camera_maps(level, kps, cameras, T_world_prior)
        B, N, _ = kps.points_world.shape
        p_body = points_in_body(kps.points_world, T_world_prior.to(torch.float64))
        maps = [candidate_grid_maps(offsets, cam.info) for cam in cameras]
        A = torch.stack([a for a, _ in maps]).numpy()  # (C, B, M, 3, 3) float64
        b = torch.stack([v for _, v in maps]).numpy()  # (C, B, M, 3)
        F = torch.stack(fmaps).permute(0, 1, 3, 4, 2).contiguous().numpy()  # (C, B, h, w, D): a sample's D together
        cam_of = (kps.camera if kps.camera is not None else torch.full((B, N), -1)).to(torch.int64).numpy()
        cell = self.cell_nets[level]
        assert isinstance(cell, (CellNet, IdentityCell))  # ModuleList items are typed Module
        pieces = cell.pieces()
        M = offsets.shape[1]
        cost, total = np.empty((B, M), np.float64), np.empty((B, M), np.float64)
        visible = np.empty((B, M), np.int64)
        kernel = _kernel()
        assert kernel is not None  # uses_kernel checked it
        c = np.ascontiguousarray
        args = (c(p_body.numpy()), c(cam_of), c(kps.mask.numpy()), c(w.detach().double().numpy()), A, b, F,
                c(kps.descriptors.detach().numpy()), float(self.conf["min_depth_m"]),
                float(self.conf["distance_eps"]), *pieces, cost, total, visible)
        # torch's thread count splits the candidates (the loop releases the GIL; each candidate's
        # sums are the same whichever thread computes them)
        threads = min(torch.get_num_threads(), B * M)
        bounds = np.linspace(0, B * M, threads + 1).astype(int)
        if threads > 1:
            list(_pool(threads).map(lambda k: kernel(*args, int(bounds[k]), int(bounds[k + 1])), range(threads)))
        else:
            kernel(*args, 0, B * M)
        dtype = kps.descriptors.dtype
        return torch.from_numpy(cost).to(dtype), torch.from_numpy(total).to(dtype), torch.from_numpy(visible)

    def keypoint_costs(self, level: int, kps: KeypointSet, cameras: Sequence[OnlineCamera],
                       T_world_prior: torch.Tensor, offsets: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-cell net output P(p, dT) for every keypoint at arbitrary offsets.

        offsets (B, M, 3) (m, m, rad) in the prior's body frame -> cost (B, M, N) (mean over the
        cameras that see the keypoint; 0 where none does) and valid (B, M, N) bool (seen by at
        least one camera, and not padding). The similarity loss calls it with M = 1, the truth.
        """
        fmaps = self._camera_maps(level, kps, cameras, T_world_prior)
        scale = int(self.levels[level]["scale"])
        dtype = kps.descriptors.dtype
        B, N, _ = kps.points_world.shape
        # float64 for the world -> prior-body step (large ENU coordinates), float32 after it
        p_body = points_in_body(kps.points_world, T_world_prior.to(torch.float64)).to(dtype)
        offsets = offsets.to(dtype)
        cell = self.cell_nets[level]
        zero = torch.zeros((), dtype=dtype, device=p_body.device)
        cost_sum, count = None, None
        for ci, (cam, fmap) in enumerate(zip(cameras, fmaps)):
            cols = None  # keypoint columns matched in this camera (None: all)
            pb, des, mask = p_body, kps.descriptors, kps.mask
            if kps.camera is not None:
                mine = (kps.camera == ci) | (kps.camera < 0)  # (B, N)
                if bool(mine.all()):
                    pass  # every keypoint belongs here: the plain path
                else:
                    cols = torch.nonzero(mine.any(0)).flatten()
                    pb, des, mask = pb[:, cols], des[:, cols], (mask & mine)[:, cols]
            grid, ok = project_candidates_to_grid(pb, offsets, cam.info, float(self.conf["min_depth_m"]))
            ok = ok & mask[:, None, :]  # (B, M, N)
            f_on = sample_at_grid(fmap, grid)  # (B, D, M, N)
            diff = f_on - des.permute(0, 2, 1)[:, :, None, :]
            # in place when no gradient is recorded: the (B, D, M, N) temporaries dominate the
            # CPU time through allocation alone
            sq = diff.square_() if not diff.requires_grad else diff * diff
            dist = torch.sqrt(sq.sum(1) + float(self.conf["distance_eps"]))  # (B, M, N)
            c = torch.where(ok, cell(dist), zero)
            if cols is not None:  # back to all N columns (zero cost, invalid elsewhere)
                c = c.new_zeros(B, c.shape[1], N).index_copy(2, cols, c)
                ok = ok.new_zeros(B, ok.shape[1], N).index_copy(2, cols, ok)
            cost_sum = c if cost_sum is None else cost_sum + c
            count = ok.to(dtype) if count is None else count + ok.to(dtype)
        assert cost_sum is not None and count is not None  # cameras is not empty (checked above)
        valid = count > 0
        return cost_sum / count.clamp_min(1.0), valid

    def _camera_maps(self, level: int, kps: KeypointSet, cameras: Sequence[OnlineCamera],
                     T_world_prior: torch.Tensor) -> list[torch.Tensor]:
        """Each camera's descriptor map at the level's scale, checked against the keypoints and
        the prior (InputError naming what does not fit)."""
        if not cameras:
            raise InputError("WFM: no online camera given")
        scale = int(self.levels[level]["scale"])
        B, D = kps.points_world.shape[0], kps.descriptors.shape[-1]
        if T_world_prior.shape != (B, 4, 4):
            raise InputError(f"WFM: T_world_prior must be ({B}, 4, 4), got {tuple(T_world_prior.shape)}")
        fmaps = []
        for cam in cameras:
            fmap = cam.descriptors.get(scale)
            if fmap is None:
                raise InputError(f"WFM: camera {cam.info.name!r} has no descriptor map at scale {scale}")
            if fmap.shape[0] != B or fmap.shape[1] != D:
                raise InputError(f"WFM: camera {cam.info.name!r} scale {scale}: descriptor map "
                                 f"{tuple(fmap.shape)} does not fit B={B}, D={D}")
            fmaps.append(fmap)
        return fmaps

    def _keypoints(self, keypoints: dict[int, KeypointSet], scale: int) -> KeypointSet:
        kps = keypoints.get(scale)
        if kps is None:
            raise InputError(f"WFM: no map keypoints at scale {scale} (have {sorted(keypoints)})")
        return kps


_COMPILED: dict[str, Callable[..., None] | None] = {}
_POOLS: dict[int, ThreadPoolExecutor] = {}


def _kernel() -> Callable[..., None] | None:
    """:func:`_volume_loop` compiled by numba (serial, releasing the GIL; cached on disk beside
    this module where it can write), None when numba is not installed. Not numba's parallel
    loops: their OpenMP threads beside torch's slow the LFE that runs after them many times."""
    if "volume" not in _COMPILED:
        try:
            import numba
        except ImportError:
            _COMPILED["volume"] = None
        else:
            # reassociated sums and fused multiply-adds (no NaN / infinity assumptions: the
            # validity tests must see them)
            fast = {"contract", "reassoc", "nsz", "arcp"}
            _COMPILED["volume"] = numba.njit(cache=True, nogil=True, fastmath=fast)(_volume_loop)
    return _COMPILED["volume"]


def warm_up() -> str:
    """Compile the level loop into numba's on-disk cache (``__pycache__`` beside this module, or
    ``NUMBA_CACHE_DIR``) by running it once on a tiny volume with the argument types of a real
    match, so that the first localization after an install loads it instead of compiling it
    (``make install`` runs this once). Returns the backend "auto" gets: "numba", or "torch"."""
    kernel = _kernel()
    if kernel is None:
        return "torch"
    B, N, M, C, h, w, D = 1, 2, 2, 1, 4, 4, 8
    kernel(np.zeros((B, N, 3)), np.full((B, N), -1, np.int64), np.ones((B, N), bool), np.ones((B, N)),
           np.zeros((C, B, M, 3, 3)), np.zeros((C, B, M, 3)), np.zeros((C, B, h, w, D), np.float32),
           np.zeros((B, N, D), np.float32), 0.1, 1e-6, np.zeros(0), np.ones(1), np.zeros(1),
           np.empty((B, M)), np.empty((B, M)), np.empty((B, M), np.int64), 0, B * M)
    return "numba"


def _pool(threads: int) -> ThreadPoolExecutor:
    """A thread pool of ``threads`` workers for the compiled loop (one per count, kept)."""
    if threads not in _POOLS:
        _POOLS[threads] = ThreadPoolExecutor(threads, thread_name_prefix="da4ad-wfm")
    return _POOLS[threads]


def _volume_loop(p_body: np.ndarray, cam_of: np.ndarray, mask: np.ndarray, w: np.ndarray, A: np.ndarray,
                 b: np.ndarray, fmaps: np.ndarray, des: np.ndarray, min_depth: float, eps: float,
                 breaks: np.ndarray, slopes: np.ndarray, intercepts: np.ndarray,
                 cost: np.ndarray, total: np.ndarray, visible: np.ndarray, start: int, stop: int) -> None:
    """One level's marginalized costs, the sums of :meth:`WFM.keypoint_costs` and
    :meth:`WFM.volume_costs` per candidate in float64, without their (B, D, M, N) temporaries.

    p_body (B, N, 3) prior-body points; cam_of (B, N) the camera each keypoint is matched in
    (-1: every camera); mask (B, N) bool; w (B, N) keypoint weights; A (C, B, M, 3, 3), b
    (C, B, M, 3) each camera's candidate grid maps (geometry.candidate_grid_maps); fmaps
    (C, B, h, w, D) descriptor maps, channels last; des (B, N, D) map descriptors; the per-cell
    net as the piecewise-linear map it is (:meth:`CellNet.pieces`): breaks (K,) ascending,
    slopes and intercepts (K + 1,) of the pieces below, between and above them. Writes cost,
    total (B, M) float64 and visible (B, M) of the candidates start..stop-1 (flat index
    b * M + m). A keypoint is valid in a camera when its depth exceeds min_depth and its grid
    coordinates lie in [-1, 1); its sample is grid_sample's (bilinear, align_corners=False,
    border padding)."""
    C, M = A.shape[0], A.shape[2]
    N, D = p_body.shape[1], des.shape[2]
    H, W = fmaps.shape[2], fmaps.shape[3]
    K = breaks.shape[0]
    tiny = 1.1754943508222875e-38  # float32's smallest normal, the torch path's clamp
    csum = np.empty(N)
    cnt = np.empty(N, np.int64)
    for i in range(start, stop):
        bi, m = i // M, i % M
        csum[:] = 0.0
        cnt[:] = 0
        for c in range(C):
            a00, a01, a02, a03 = A[c, bi, m, 0, 0], A[c, bi, m, 0, 1], A[c, bi, m, 0, 2], b[c, bi, m, 0]
            a10, a11, a12, a13 = A[c, bi, m, 1, 0], A[c, bi, m, 1, 1], A[c, bi, m, 1, 2], b[c, bi, m, 1]
            a20, a21, a22, a23 = A[c, bi, m, 2, 0], A[c, bi, m, 2, 1], A[c, bi, m, 2, 2], b[c, bi, m, 2]
            f = fmaps[c, bi]  # (h, w, D)
            for n in range(N):
                if not mask[bi, n] or (cam_of[bi, n] >= 0 and cam_of[bi, n] != c):
                    continue
                x, y, z = p_body[bi, n, 0], p_body[bi, n, 1], p_body[bi, n, 2]
                hz = a20 * x + a21 * y + a22 * z + a23
                if not hz > min_depth:
                    continue
                gx = (a00 * x + a01 * y + a02 * z + a03) / hz
                gy = (a10 * x + a11 * y + a12 * z + a13) / hz
                if not (gx >= -1.0 and gx < 1.0 and gy >= -1.0 and gy < 1.0):
                    continue
                ix = min(max(((gx + 1.0) * W - 1.0) * 0.5, 0.0), W - 1.0)
                iy = min(max(((gy + 1.0) * H - 1.0) * 0.5, 0.0), H - 1.0)
                x0, y0 = int(math.floor(ix)), int(math.floor(iy))
                tx, ty = ix - x0, iy - y0
                x1, y1 = min(x0 + 1, W - 1), min(y0 + 1, H - 1)  # the weight there is 0 at the edge
                w00, w01, w10, w11 = (1.0 - ty) * (1.0 - tx), (1.0 - ty) * tx, ty * (1.0 - tx), ty * tx
                d2 = 0.0
                for d in range(D):
                    v = w00 * f[y0, x0, d] + w01 * f[y0, x1, d] + w10 * f[y1, x0, d] + w11 * f[y1, x1, d]
                    e = v - des[bi, n, d]
                    d2 += e * e
                dist = math.sqrt(d2 + eps)
                piece = 0  # the number of breaks below dist, counted without branches
                for k in range(K):
                    piece += breaks[k] < dist
                csum[n] += slopes[piece] * dist + intercepts[piece]
                cnt[n] += 1
        acc, tot, vis = 0.0, 0.0, 0
        for n in range(N):
            if cnt[n] > 0:
                acc += w[bi, n] * (csum[n] / cnt[n])
                tot += w[bi, n]
                vis += 1
        cost[bi, m] = acc / max(tot, tiny)
        total[bi, m] = tot
        visible[bi, m] = vis


def check_choice(name: str, value: str, valid: tuple[str, ...]) -> None:
    """ValueError naming the option and its valid values when value is not one of them."""
    if value not in valid:
        raise ValueError(f"WFM {name}: {value!r} is not one of {valid}")


class CellNet(nn.Module):
    """The per-cell net Conv3D(8,1,1)-Conv3D(8,1,1)-Conv3D(1,1,1) with ReLUs between.

    forward(dist) maps any-shaped distances (...) to costs of the same shape: the distances become
    the single input channel of a (1, 1, L, 1, 1) volume, which a 1x1x1 kernel treats cell by
    cell, so the result equals applying it to the (n_x, n_y, n_yaw) volume of each keypoint.

    Initialization (seeded): increasing in the distance, so an untrained matcher already prefers
    candidates whose descriptors agree. Layer 1 has positive weights and negative thresholds
    (every channel active on distances >= 0), layers 2-3 positive weights, so every ReLU input is
    a positive combination: the map starts linear and increasing on [0, 2], scaled to slope
    ``gain`` and shifted so that f(0) = 0 (a convex start was measured worse: it flattens the
    volume near the optimum). Random parts of the weights and thresholds make the channels differ,
    so training can bend the map channel by channel.
    """

    def __init__(self, gain: float, seed: int) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Conv3d(1, 8, 1, 1), nn.ReLU(), nn.Conv3d(8, 8, 1, 1), nn.ReLU(),
                                 nn.Conv3d(8, 1, 1, 1))
        g = torch.Generator().manual_seed(seed)
        (w1, b1), (w2, b2), (w3, b3) = self._layers()
        with torch.no_grad():
            w1.copy_((1.0 + 0.1 * torch.rand(8, generator=g)).view(8, 1, 1, 1, 1))
            b1.copy_(torch.linspace(0.05, 0.5, 8) + 0.05 * torch.rand(8, generator=g))
            w2.copy_((0.5 * torch.eye(8) + 0.05 * torch.rand(8, 8, generator=g)).view(8, 8, 1, 1, 1))
            b2.zero_()
            w3.copy_((0.1 * (1.0 + torch.rand(8, generator=g))).view(1, 8, 1, 1, 1))
            b3.zero_()
            probe = self(torch.tensor([0.0, 2.0]))
            w3.mul_(2.0 * gain / float(probe[1] - probe[0]))
            b3.copy_(-self(torch.tensor([0.0])))

    def _layers(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """(weight, bias) of the three Conv3d layers (Sequential's items are typed as Module)."""
        out = []
        for i in (0, 2, 4):
            conv = self.net[i]
            assert isinstance(conv, nn.Conv3d) and conv.bias is not None
            out.append((conv.weight, conv.bias))
        return out

    def forward(self, dist: torch.Tensor) -> torch.Tensor:
        """dist (...) -> cost (...), evaluated as the per-cell matrix products that a 1x1x1
        Conv3D is (same weights, same result as :meth:`forward_conv3d`; about 14x faster on CPU
        than oneDNN's conv3d on these thin volumes)."""
        (w1, b1), (w2, b2), (w3, b3) = self._layers()
        x = dist.reshape(1, -1)  # channels first: (8, L) products are 7x faster than (L, 8)
        h = torch.addmm(b1[:, None], w1.view(8, 1), x).relu_()  # relu_ is autograd-safe
        h = torch.addmm(b2[:, None], w2.view(8, 8), h).relu_()
        return torch.addmm(b3[:, None], w3.view(1, 8), h).reshape(dist.shape)

    def pieces(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The net as the piecewise-linear map it is (one input, ReLUs): breaks (K,) ascending,
        the distances where a ReLU switches (layer 1's at -b1 / w1; layer 2's where one of its
        inputs, linear between layer 1's breaks, crosses 0), and slopes, intercepts (K + 1,)
        float64 of the pieces below, between and above them, each line through the net's values
        at two points inside its piece."""
        (w1, b1), (w2, b2), (w3, b3) = (tuple(t.detach().double().cpu().numpy().reshape(t.shape[0], -1)
                                              for t in wb) for wb in self._layers())
        w1, b1, b2, w3, b3 = w1[:, 0], b1[:, 0], b2[:, 0], w3[0], b3[0, 0]

        def layer2_in(d: np.ndarray) -> np.ndarray:  # (len(d), 8)
            return np.maximum(np.outer(d, w1) + b1, 0.0) @ w2.T + b2

        def lines(edges: np.ndarray, f: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            """Per interval of [-inf, *edges, inf]: two inner points, and f's slope and intercept."""
            lo, hi = np.concatenate([[-np.inf], edges]), np.concatenate([edges, [np.inf]])
            with np.errstate(invalid="ignore"):  # where() evaluates the unbounded ends' branches too
                a = np.where(np.isfinite(lo), np.where(np.isfinite(hi), lo + 0.25 * (hi - lo), lo + 1.0),
                             np.where(np.isfinite(hi), hi - 2.0, 0.0))
                c = np.where(np.isfinite(hi), np.where(np.isfinite(lo), lo + 0.75 * (hi - lo), hi - 1.0), a + 1.0)
            fa, fc = f(a), f(c)
            slope = (fc - fa) / (c - a)[:, None] if fa.ndim == 2 else (fc - fa) / (c - a)
            return lo, hi, np.stack([slope, fa - slope * (a[:, None] if fa.ndim == 2 else a)])

        with np.errstate(divide="ignore", invalid="ignore"):
            k1 = -b1 / w1
        k1 = np.unique(k1[np.isfinite(k1)])
        lo, hi, (slope, icpt) = lines(k1, layer2_in)  # layer 2's inputs on each interval: (intervals, 8)
        with np.errstate(divide="ignore", invalid="ignore"):
            z = -icpt / slope
        inside = np.isfinite(z) & (z > lo[:, None]) & (z < hi[:, None])
        breaks = np.unique(np.concatenate([k1, z[inside]]))

        def net(d: np.ndarray) -> np.ndarray:
            return np.maximum(layer2_in(d), 0.0) @ w3 + b3

        _, _, (slopes, intercepts) = lines(breaks, net)
        return breaks, slopes, intercepts

    def forward_conv3d(self, dist: torch.Tensor) -> torch.Tensor:
        """The literal Conv3D evaluation (reference for :meth:`forward`)."""
        return self.net(dist.reshape(1, 1, -1, 1, 1)).reshape(dist.shape)


class IdentityCell(nn.Module):
    """The documented bypass of the per-cell net: cost = gain * distance (no parameters)."""

    def __init__(self, gain: float) -> None:
        super().__init__()
        self.gain = gain

    def forward(self, dist: torch.Tensor) -> torch.Tensor:
        """dist (...) -> gain * dist (...)."""
        return self.gain * dist

    def pieces(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`CellNet.pieces` of gain * dist: no break, one piece."""
        return np.zeros(0), np.array([float(self.gain)]), np.zeros(1)
