"""Losses (paper eqs. 3-5) against hand-computed values, and their gradients."""

import math

import pytest
import torch

from da4ad.io.errors import InputError
from da4ad.visual_meas.losses import absolute_loss, cascade_losses, concentration_loss, similarity_loss
from da4ad.visual_meas.matching import WFM
from vm_synthetic import DEG, make_scene


def test_absolute_loss_by_hand() -> None:
    est = torch.tensor([[0.1, -0.2, 0.01], [1.0, 1.0, 0.0]])
    truth = torch.tensor([[0.0, 0.0, 0.0], [1.5, 0.0, -0.02]])
    # sample 0: 0.1 + 0.2 + 0.01 = 0.31; sample 1: 0.5 + 1.0 + 0.02 = 1.52; mean 0.915; alpha 2
    assert float(absolute_loss(est, truth, alpha=2.0, yaw_scale=1.0)) == pytest.approx(1.83, abs=1e-6)
    # yaw in degrees (the default): 0.01 rad = 0.5729578 deg, 0.02 rad = 1.1459156 deg
    expected = 2.0 * ((0.3 + 0.01 * 180 / math.pi) + (1.5 + 0.02 * 180 / math.pi)) / 2
    assert float(absolute_loss(est, truth, alpha=2.0)) == pytest.approx(expected, rel=1e-6)
    # the yaw difference is wrapped: pi - 0.01 vs -pi + 0.01 is 0.02 apart, not 2 pi - 0.02
    wrap = absolute_loss(torch.tensor([[0.0, 0.0, math.pi - 0.01]]), torch.tensor([[0.0, 0.0, -math.pi + 0.01]]),
                         yaw_scale=1.0)
    assert float(wrap) == pytest.approx(0.02, abs=1e-5)


def test_concentration_loss_by_hand() -> None:
    m = torch.tensor([[0.2, 0.5, 0.3]])
    ax = torch.tensor([[-1.0, 0.0, 1.0]])
    truth = torch.tensor([[0.5, 0.0, 1.0]])
    # x: 0.2*1.5 + 0.5*0.5 + 0.3*0.5 = 0.7; y: 0.2*1 + 0 + 0.3*1 = 0.5; yaw: 0.2*2 + 0.5*1 + 0 = 0.9
    got = concentration_loss([m, m, m], [ax, ax, ax], truth, beta=3.0, yaw_scale=1.0)
    assert float(got) == pytest.approx(3.0 * (0.7 + 0.5 + 0.9), abs=1e-6)
    got_deg = concentration_loss([m, m, m], [ax, ax, ax], truth, beta=1.0, yaw_scale=10.0)
    assert float(got_deg) == pytest.approx(0.7 + 0.5 + 9.0, abs=1e-5)
    with pytest.raises(InputError, match="three"):
        concentration_loss([m, m], [ax, ax], truth)


def test_similarity_loss_by_hand() -> None:
    costs = torch.tensor([[0.5, 1.5, 3.0], [2.0, 4.0, 0.0]])
    valid = torch.tensor([[True, True, False], [True, True, True]])
    # sample 0: max(0.5-1,0) + max(1.5-1,0) = 0.5 (third masked); sample 1: 1 + 3 + 0 = 4; mean 2.25
    assert float(similarity_loss(costs, valid)) == pytest.approx(2.25)
    assert float(similarity_loss(costs, valid, C=2.0)) == pytest.approx((0.0 + 2.0) / 2)


def test_cascade_losses_on_a_synthetic_scene() -> None:
    truth = (0.5, -0.4, 0.6 * DEG)
    kp, online, T = make_scene(4, truth, n=64)
    wfm = WFM()
    t = torch.tensor([truth], dtype=torch.float32)
    res = wfm(kp, online, T)
    losses = cascade_losses(wfm, res, kp, online, T, t, alpha=1.0, beta=0.5)
    # the terms add up, per level and in total
    total = sum(losses[f"level{i}_total"] for i in range(3))
    torch.testing.assert_close(losses["total"], total)
    torch.testing.assert_close(losses["absolute"], sum(absolute_loss(lv.offset, t) for lv in res.levels))
    # eq. 5 evaluates the per-cell net at the TRUE offset: those costs are lower than at a
    # wrong offset, and the level's similarity term is their hinge sum
    with torch.no_grad():
        costs, valid = wfm.keypoint_costs(2, kp[2], online, T, t[:, None, :])
        wrong, _ = wfm.keypoint_costs(2, kp[2], online, T, (t + torch.tensor([0.3, 0.0, 0.0]))[:, None, :])
    assert int(valid.sum()) > 40
    assert float(costs[valid].mean()) < 0.5 * float(wrong[valid].mean())
    hinge = float(torch.clamp_min(costs[valid] - 1.0, 0.0).sum())
    level2 = losses["level2_total"] - absolute_loss(res.levels[2].offset, t) - concentration_loss(
        res.levels[2].marginals, res.levels[2].axes, t, beta=0.5)
    assert float(level2.detach()) == pytest.approx(hinge, rel=1e-4)
    losses["total"].backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in wfm.parameters())
