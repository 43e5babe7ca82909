"""The DA4AD training losses, the paper's equations 3-5 (section "Loss").

1. Absolute loss (eq. 3): alpha * (|dx^ - dx*| + |dy^ - dy*| + |dyaw^ - dyaw*|).
2. Concentration loss (eq. 4): beta * (sigma_x + sigma_y + sigma_yaw) with the mean absolute
   deviation of each marginal about the TRUTH, sigma_z = sum_i P(dz_i) |dz_i - dz*|.
3. Similarity loss (eq. 5): sum_p max(P^(p) - C, 0), C = 1.0, where P^(p) is the per-cell net
   output for keypoint p projected with the ground-truth pose, i.e. the regularized matching
   cost of the true correspondence (our volume reads low cost = likely, so this hinge asks the
   true pairs to cost less than C).

Interpretations (the paper leaves them open):
- Units: offsets are (m, m, rad) everywhere in the code, but a radian-weighted yaw term would be
  ~50x weaker than the metre terms. The grids span equal ranges in metres and degrees, so the
  yaw terms of eqs. 3-4 are taken in DEGREES by default (``yaw_scale = 180 / pi``);
  ``yaw_scale=1.0`` gives the equations literally in radians.
- P^(p) is evaluated at the exact true offset (not the nearest grid node), only for keypoints
  that the true pose projects into an online image (the others have no corresponding point).
- Reductions: eq. 5 sums over keypoints as written; every loss is then averaged over the batch.
  :func:`cascade_losses` applies the three losses at every cascade level and sums the levels.

A property of eq. 5 as written: a constant shift of the per-cell net's output meets it without
changing the probability volume (the softmax ignores the shift). Training finds that shift
first: the shipped weights' last biases are -30 to -32 (the cost at distance 0), so a true pair
pays the hinge only past a descriptor distance of about 0.7-1.4 (by level; unit descriptors are
at most 2 apart), and the similarity term fell from 7828 to 0.4
within the first 1800 of 18000 iterations (0.99 at the end); from then on the descriptors learn
mainly through eqs. 3-4.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from da4ad.io.errors import InputError

from .matching import WFM, CascadeResult, KeypointSet, LevelResult, OnlineCamera

DEG_PER_RAD = 180.0 / math.pi


def _axis_scale(truth: torch.Tensor, yaw_scale: float) -> torch.Tensor:
    return truth.new_tensor([1.0, 1.0, yaw_scale])


def absolute_loss(offset: torch.Tensor, truth: torch.Tensor, alpha: float = 1.0,
                  yaw_scale: float = DEG_PER_RAD) -> torch.Tensor:
    """Eq. 3. offset, truth (B, 3) (m, m, rad) -> scalar, the batch mean. The yaw difference is
    wrapped to (-pi, pi] before scaling."""
    if offset.shape != truth.shape or offset.shape[-1] != 3:
        raise InputError(f"absolute_loss: offset and truth must both be (B, 3), got "
                         f"{tuple(offset.shape)} and {tuple(truth.shape)}")
    d = offset - truth.to(offset)
    d = torch.cat([d[..., :2], torch.remainder(d[..., 2:] + math.pi, 2 * math.pi) - math.pi], dim=-1)
    return alpha * (d.abs() * _axis_scale(d, yaw_scale)).sum(-1).mean()


def concentration_loss(marginals: Sequence[torch.Tensor], axes: Sequence[torch.Tensor],
                       truth: torch.Tensor, beta: float = 1.0, yaw_scale: float = DEG_PER_RAD) -> torch.Tensor:
    """Eq. 4. marginals and axes: three (B, n_z) tensors each (probabilities; node offsets in
    m, m, rad), truth (B, 3) -> scalar beta * (sigma_x + sigma_y + sigma_yaw), the batch mean."""
    if len(marginals) != 3 or len(axes) != 3:
        raise InputError("concentration_loss: need three marginals and three axes (x, y, yaw)")
    truth = truth.to(marginals[0])
    scale = (1.0, 1.0, yaw_scale)
    total = truth.new_zeros(truth.shape[0])
    for z in range(3):
        if marginals[z].shape != axes[z].shape:
            raise InputError(f"concentration_loss: axis {z}: marginal {tuple(marginals[z].shape)} and "
                             f"axis {tuple(axes[z].shape)} differ")
        total = total + scale[z] * (marginals[z] * (axes[z] - truth[:, z:z + 1]).abs()).sum(-1)
    return beta * total.mean()


def similarity_loss(costs: torch.Tensor, valid: torch.Tensor, C: float = 1.0) -> torch.Tensor:
    """Eq. 5. costs (B, N): per-cell net outputs of the true correspondences; valid (B, N) bool
    (keypoints with a correspondence) -> scalar: sum over valid p of max(cost - C, 0), batch mean."""
    if costs.shape != valid.shape:
        raise InputError(f"similarity_loss: costs {tuple(costs.shape)} and valid {tuple(valid.shape)} differ")
    hinge = torch.clamp_min(costs - C, 0.0)
    return torch.where(valid, hinge, torch.zeros_like(hinge)).sum(-1).mean()


def level_losses(wfm: WFM, level_index: int, level: LevelResult, keypoints: dict[int, KeypointSet],
                 cameras: Sequence[OnlineCamera], T_world_prior: torch.Tensor, truth: torch.Tensor,
                 alpha: float = 1.0, beta: float = 1.0, C: float = 1.0,
                 yaw_scale: float = DEG_PER_RAD) -> dict[str, torch.Tensor]:
    """The three losses of one cascade level: {"absolute", "concentration", "similarity"}."""
    costs, valid = wfm.keypoint_costs(level_index, keypoints[level.scale], cameras, T_world_prior,
                                      truth[:, None, :])
    return {
        "absolute": absolute_loss(level.offset, truth, alpha, yaw_scale),
        "concentration": concentration_loss(level.marginals, level.axes, truth, beta, yaw_scale),
        "similarity": similarity_loss(costs[:, 0], valid[:, 0], C),
    }


def cascade_losses(wfm: WFM, result: CascadeResult, keypoints: dict[int, KeypointSet],
                   cameras: Sequence[OnlineCamera], T_world_prior: torch.Tensor, truth: torch.Tensor,
                   alpha: float = 1.0, beta: float = 1.0, C: float = 1.0,
                   yaw_scale: float = DEG_PER_RAD) -> dict[str, torch.Tensor]:
    """Losses summed over the cascade levels: the three terms, per-level totals
    ("level0_total", ...) and "total" (what training minimizes)."""
    out: dict[str, torch.Tensor] = {}
    for i, level in enumerate(result.levels):
        parts = level_losses(wfm, i, level, keypoints, cameras, T_world_prior, truth, alpha, beta, C, yaw_scale)
        for k, v in parts.items():
            out[k] = out[k] + v if k in out else v
        out[f"level{i}_total"] = parts["absolute"] + parts["concentration"] + parts["similarity"]
    out["total"] = out["absolute"] + out["concentration"] + out["similarity"]
    return out
