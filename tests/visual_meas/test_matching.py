"""WFM: recovery of a known offset on synthetic scenes, cascade refinement, masking, several
cameras, volume statistics, batching, the per-cell net, and gradients end to end."""

import numpy as np
import pytest
import torch

from da4ad.io.errors import InputError
from da4ad.visual_meas.geometry import project_world_points, sample_at_pixels
from da4ad.visual_meas.losses import cascade_losses
from da4ad.visual_meas.matching import WFM, CellNet, KeypointSet, OnlineCamera
from da4ad.visual_meas.model import LFE
from vm_synthetic import DEG, camera, make_scene, pose, scene_points, true_pose, unit_descriptors

TRUTHS = [(0.38, 1.19, 0.83 * DEG), (-0.82, -0.6, 1.12 * DEG), (-1.48, 0.96, 0.89 * DEG), (-0.1, -0.59, -0.66 * DEG)]


@pytest.fixture(scope="module")
def runs() -> list:
    """Default WFM (conv3d per-cell nets, untrained monotone init, reduce average) on 4 scenes."""
    wfm = WFM()
    out = []
    for seed, truth in enumerate(TRUTHS):
        kp, online, T = make_scene(seed, truth)
        with torch.no_grad():
            out.append((np.array(truth), wfm(kp, online, T)))
    return out


def _err(level, truth: np.ndarray) -> np.ndarray:
    """(dx, dy) error in m and yaw error in degrees."""
    e = level.offset[0].numpy().astype(float) - truth
    return np.array([e[0], e[1], e[2] / DEG])


def test_cascade_recovers_known_offset(runs: list) -> None:
    # coarse cell 0.4 m / 0.4 deg; fine cell 0.03 m / 0.06 deg (one s = 2 feature cell is 0.6 deg).
    # The untrained cell net (slope cost_gain 100) leaves these volumes flat in yaw (fine std
    # 0.14-0.16 deg): the expectation is pulled toward the window's centre, up to 1.4 fine cells.
    for truth, res in runs:
        coarse, fine = _err(res.levels[0], truth), _err(res.levels[-1], truth)
        assert np.all(np.abs(coarse[:2]) <= 0.2) and abs(coarse[2]) <= 0.4, coarse  # half a coarse cell
        assert np.all(np.abs(fine[:2]) <= 0.02) and abs(fine[2]) <= 0.1, fine  # 2/3 of a fine cell in x, y


def test_cascade_recovers_known_offset_within_one_fine_cell() -> None:
    """Identical map and online descriptors, a known offset: with volumes as sharp as a trained
    matcher's (cost slope 300 instead of the untrained 100) the cascade lands within one fine cell
    (0.03 m, 0.06 deg) on every axis of all four scenes."""
    wfm = WFM({"cost_gain": 300.0})
    for seed, truth in enumerate(TRUTHS):
        kp, online, T = make_scene(seed, truth)
        with torch.no_grad():
            res = wfm(kp, online, T)
        fine = _err(res.levels[-1], np.array(truth))
        assert np.all(np.abs(fine[:2]) <= 0.03) and abs(fine[2]) <= 0.06, (seed, fine)


def test_cascade_refines(runs: list) -> None:
    errs = np.array([[_err(lv, truth) for lv in res.levels] for truth, res in runs])  # (scene, level, 3)
    rms = np.sqrt((errs ** 2).mean(0))  # (level, 3)
    assert np.all(rms[1] < rms[0]) and np.all(rms[2] <= rms[1])
    for _, res in runs:
        # lateral and yaw spreads shrink level by level; the longitudinal one is left out: at s = 8
        # it often collapses onto a single node (std under a cell), a quantization, not certainty
        std = [lv.marginal_variances[0, 1:].sqrt() for lv in res.levels]
        assert torch.all(std[1] < std[0]) and torch.all(std[2] < std[1])
        # each level is centred on the previous level's estimate
        torch.testing.assert_close(res.levels[1].centre, res.levels[0].offset)
        torch.testing.assert_close(res.levels[2].centre, res.levels[1].offset)


def test_volume_statistics(runs: list) -> None:
    wfm = WFM()
    for _, res in runs:
        for i, lv in enumerate(res.levels):
            p = lv.prob[0].double()
            assert float(p.sum()) == pytest.approx(1.0, abs=1e-5)
            gx, gy, gyaw = (g.double() for g in wfm.grid(i))
            px, py, pyaw = (m[0].double() for m in lv.marginals)
            torch.testing.assert_close(px, p.sum((1, 2)))
            mu = torch.stack([(px * gx).sum(), (py * gy).sum(), (pyaw * gyaw).sum()]) + lv.centre[0].double()
            torch.testing.assert_close(lv.offset[0].double(), mu, rtol=0, atol=1e-6)
            # covariance from the full volume, by explicit enumeration of the nodes
            nodes = torch.stack(torch.meshgrid(gx, gy, gyaw, indexing="ij"), -1).reshape(-1, 3) + lv.centre[0].double()
            d = nodes - mu
            cov = (p.reshape(-1, 1, 1) * d[:, :, None] * d[:, None, :]).sum(0)
            torch.testing.assert_close(lv.covariance[0].double(), cov, rtol=1e-3, atol=1e-12)
            torch.testing.assert_close(lv.marginal_variances[0].double(), torch.diagonal(cov), rtol=1e-3, atol=1e-12)
            C = lv.covariance[0].double()
            assert torch.allclose(C, C.T) and float(torch.linalg.eigvalsh(C).min()) > 0


def test_identity_cell_option_recovers_too() -> None:
    truth = np.array(TRUTHS[0])
    kp, online, T = make_scene(0, tuple(truth))
    with torch.no_grad():
        res = WFM({"cell_net": "identity"})(kp, online, T)
    e = _err(res.levels[-1], truth)
    assert np.all(np.abs(e[:2]) <= 0.02) and abs(e[2]) <= 0.1


def test_keypoints_behind_or_outside_are_masked_out() -> None:
    kp, online, T = make_scene(1, TRUTHS[1], n=64)
    T_prior = T[0].numpy()
    rng = np.random.default_rng(5)
    behind = scene_points(T_prior, 30, rng, yaw_span_deg=20.0, yaw_centre_deg=180.0)  # behind the car
    padded = {s: KeypointSet.stack([torch.cat([k.points_world[0], torch.as_tensor(behind)])],
                                   [torch.cat([k.descriptors[0], torch.as_tensor(unit_descriptors(30, rng))])])
              for s, k in kp.items()}
    wfm = WFM()
    with torch.no_grad():
        a, b = wfm(kp, online, T), wfm(padded, online, T)
    for la, lb in zip(a.levels, b.levels):
        torch.testing.assert_close(la.prob, lb.prob, rtol=1e-5, atol=1e-7)
        assert torch.equal(la.visible, lb.visible)
    # nothing visible at all: a uniform volume
    only_behind = {s: KeypointSet.stack([behind], [unit_descriptors(30, rng)]) for s in kp}
    with torch.no_grad():
        u = wfm(only_behind, online, T).levels[0]
    torch.testing.assert_close(u.prob, torch.full_like(u.prob, 1.0 / u.prob.numel()))
    assert int(u.visible.max()) == 0


def test_weighted_marginalization_ignores_zero_weight_keypoints() -> None:
    kp, online, T = make_scene(2, TRUTHS[2], n=64)
    rng = np.random.default_rng(9)
    noisy = {}
    for s, k in kp.items():
        junk = scene_points(T[0].numpy(), 64, rng)  # visible, with descriptors that match nothing
        noisy[s] = KeypointSet.stack([torch.cat([k.points_world[0], torch.as_tensor(junk)])],
                                     [torch.cat([k.descriptors[0], torch.as_tensor(unit_descriptors(64, rng))])],
                                     [torch.cat([torch.ones(64), torch.zeros(64)])])
        kp[s] = KeypointSet.stack([k.points_world[0]], [k.descriptors[0]], [torch.ones(64)])
    wfm = WFM()
    with torch.no_grad():
        clean = wfm(kp, online, T, marginalization="weighted")
        weighted = wfm(noisy, online, T, marginalization="weighted")
        reduce = wfm(noisy, online, T, marginalization="reduce")
    torch.testing.assert_close(weighted.levels[0].prob, clean.levels[0].prob, rtol=1e-4, atol=1e-7)
    assert not torch.allclose(reduce.levels[0].prob, clean.levels[0].prob, rtol=1e-2, atol=1e-4)


def test_several_cameras_share_one_volume() -> None:
    truth = (0.6, -0.3, 0.7 * DEG)
    cams = (camera("front"), camera("left", 70.0), camera("right", -70.0))
    # keypoints only to the sides: outside the front camera's +-45 deg field of view
    kp, online, T = make_scene(3, truth, n=128, cams=cams, yaw_centres_deg=(75.0, -75.0), yaw_span_deg=18.0)
    T_true = true_pose(T[0].numpy(), truth)
    pts = kp[8].points_world[0].numpy()
    seen = {c.name: project_world_points(pts, T_true, c)[2] for c in cams}
    assert seen["front"].sum() == 0 and seen["left"].sum() > 30 and seen["right"].sum() > 30
    rng = np.random.default_rng(0)
    online[0] = OnlineCamera(cams[0], {s: torch.nn.functional.normalize(torch.as_tensor(
        rng.normal(size=(1, 8, 192 // s, 384 // s)), dtype=torch.float32), dim=1) for s in (8, 4, 2)})
    wfm = WFM()
    with torch.no_grad():
        res = wfm(kp, online, T)
        costs, valid = wfm.keypoint_costs(0, kp[8], online, T, torch.as_tensor([truth], dtype=torch.float32)[None])
    np.testing.assert_array_equal(valid[0, 0].numpy(), seen["left"] | seen["right"])
    e = _err(res.levels[-1], np.array(truth))
    assert np.all(np.abs(e[:2]) <= 0.03) and abs(e[2]) <= 0.1, e
    # one shared volume: per candidate, the average over the keypoints either side camera sees
    # (no keypoint is seen by both), i.e. the visible-count weighted mean of their costs. (The
    # front camera is left out here: shifted candidates let it see a few side keypoints, whose
    # cost is then the mean over two cameras.)
    with torch.no_grad():
        lv = wfm.match_level(0, kp, online[1:], T, torch.zeros(1, 3))
        left = wfm.match_level(0, kp, online[1:2], T, torch.zeros(1, 3))
        right = wfm.match_level(0, kp, online[2:3], T, torch.zeros(1, 3))
    nl, nr = left.visible.float(), right.visible.float()
    assert torch.equal(lv.visible.float(), nl + nr) and bool(torch.all(nl > 0)) and bool(torch.all(nr > 0))
    torch.testing.assert_close(lv.cost, (nl * left.cost + nr * right.cost) / (nl + nr))


def test_keypoints_match_only_in_their_own_camera() -> None:
    """KeypointSet.camera (the online default, own_camera_only): a keypoint tagged with camera c
    is matched in camera c alone, one tagged -1 in every camera; the shared volume still finds
    the offset. Checked against each camera's costs computed on its own."""
    import dataclasses

    truth = (0.6, -0.3, 0.7 * DEG)
    cams = (camera("front"), camera("left", 70.0), camera("right", -70.0))
    kp, online, T = make_scene(3, truth, n=128, cams=cams, yaw_centres_deg=(75.0, -75.0), yaw_span_deg=18.0)
    T_true = true_pose(T[0].numpy(), truth)
    g = torch.linspace(-0.3, 0.3, 5)
    offsets = (torch.as_tensor(truth, dtype=torch.float32) + torch.stack(
        [g, -g, 0.02 * g], 1))[None]  # (1, 5, 3): candidates through the truth
    wfm = WFM()
    own = {}
    for s, kps in kp.items():
        pts = kps.points_world[0].numpy()
        seen = np.stack([project_world_points(pts, T_true, c)[2] for c in cams])  # (3, N)
        tag = np.where(seen[1], 1, np.where(seen[2], 2, -1))
        tag[::7] = -1  # some keypoints in every camera, as a map without camera ids has
        own[s] = dataclasses.replace(kps, camera=torch.as_tensor(tag)[None])
        assert (tag == 1).sum() > 10 and (tag == 2).sum() > 10
    with torch.no_grad():
        cost, valid = wfm.keypoint_costs(0, own[8], online, T, offsets)
        every, every_ok = wfm.keypoint_costs(0, kp[8], online, T, offsets)
        tag = own[8].camera[0]
        for ci in (1, 2):
            alone, alone_ok = wfm.keypoint_costs(0, kp[8], online[ci:ci + 1], T, offsets)
            cols = tag == ci
            torch.testing.assert_close(cost[..., cols], alone[..., cols])
            assert torch.equal(valid[..., cols], alone_ok[..., cols])
        cols = tag < 0
        torch.testing.assert_close(cost[..., cols], every[..., cols])
        assert torch.equal(valid[..., cols], every_ok[..., cols])
        res = wfm(own, online, T)
    e = _err(res.levels[-1], np.array(truth))
    assert np.all(np.abs(e[:2]) <= 0.03) and abs(e[2]) <= 0.1, e


def test_batch_with_padding_equals_single_runs() -> None:
    kp_a, on_a, T_a = make_scene(0, TRUTHS[0], n=96)
    kp_b, on_b, T_b = make_scene(1, TRUTHS[1], n=48)
    kp = {s: KeypointSet.stack([kp_a[s].points_world[0], kp_b[s].points_world[0]],
                               [kp_a[s].descriptors[0], kp_b[s].descriptors[0]]) for s in kp_a}
    assert kp[8].mask.sum(1).tolist() == [96, 48]
    online = [OnlineCamera(on_a[0].info, {s: torch.cat([on_a[0].descriptors[s], on_b[0].descriptors[s]])
                                          for s in (8, 4, 2)})]
    wfm = WFM()
    with torch.no_grad():
        both = wfm(kp, online, torch.cat([T_a, T_b]))
        a, b = wfm(kp_a, on_a, T_a), wfm(kp_b, on_b, T_b)
    torch.testing.assert_close(both.offset, torch.cat([a.offset, b.offset]), rtol=0, atol=1e-5)
    torch.testing.assert_close(both.covariance, torch.cat([a.covariance, b.covariance]), rtol=1e-4, atol=1e-9)


def test_cell_net_conv3d_equivalence_and_monotone_init() -> None:
    net = CellNet(gain=100.0, seed=0)
    d = torch.linspace(0.0, 2.0, 401)
    f = net(d).detach()
    assert float(f[0]) == pytest.approx(0.0, abs=1e-4)
    assert torch.all(f[1:] > f[:-1])
    assert float(f[-1] - f[0]) / 2.0 == pytest.approx(100.0, rel=1e-4)
    with torch.no_grad():  # arbitrary (non-monotone) weights: both evaluations agree
        g = torch.Generator().manual_seed(1)
        for p in net.parameters():
            p.copy_(torch.randn(p.shape, generator=g))
    x = torch.rand(3, 50, 7, generator=g) * 2
    torch.testing.assert_close(net(x), net.forward_conv3d(x))


def test_conf_and_input_errors() -> None:
    with pytest.raises(ValueError, match="weighted"):
        WFM({"marginalization": "max"})
    with pytest.raises(ValueError, match="identity"):
        WFM({"cell_net": "mlp"})
    with pytest.raises(ValueError, match="unknown keys"):
        WFM({"grid": 3})
    kp, online, T = make_scene(0, TRUTHS[0], n=16, scales=(8,))
    with pytest.raises(InputError, match="scale 4"):
        WFM()(kp, online, T)
    with pytest.raises(InputError, match="no online camera"):
        WFM({"levels": (WFM().levels[0],)})(kp, [], T)
    with pytest.raises(ValueError, match="weighted"):
        WFM({"levels": (WFM().levels[0],)})(kp, online, T, marginalization="sum")


@pytest.mark.parametrize("precision, loss", [("float32", "total"), ("bfloat16", "total"),
                                             ("float32", "absolute"), ("float32", "concentration"),
                                             ("float32", "similarity")])
def test_gradients_reach_lfe_and_cell_nets(precision: str, loss: str) -> None:
    """Training path: LFE on map and online images (float32, or under bfloat16 autocast as
    train.precision does), map descriptors/attention sampled at the keypoints' map pixels,
    weighted marginalization, the three losses at every level; each loss alone reaches the
    encoder, the descriptor heads and every cell net. The attention heads learn through the
    weighted marginalization (eqs. 3-4); eq. 5 scores each keypoint's own cost at the truth and
    does not involve them."""
    torch.manual_seed(0)
    W, H = 128, 64
    cam = camera(width=W, height=H)
    lfe = LFE({"norm": "group"})
    wfm = WFM({"marginalization": "weighted"})
    rng = np.random.default_rng(0)
    g = torch.Generator().manual_seed(0)
    imgs = torch.rand(4, 3, H, W, generator=g)  # map 0, map 1, online 0, online 1
    out = lfe(imgs, precision=precision)
    priors, truths, kps = [], [], {s: ([], [], []) for s in (2, 4, 8)}
    for b in range(2):
        T_map = pose(10.0 * b, 0.0, 0.0, 0.3 * b)
        pts = scene_points(T_map, 40, rng, yaw_span_deg=25.0)
        uv, _, ok = project_world_points(pts, T_map, cam)
        pts, uv = pts[ok], torch.as_tensor(uv[ok], dtype=torch.float32)
        for s, (desc, heat) in out.items():
            kps[s][0].append(pts)
            kps[s][1].append(sample_at_pixels(desc[b:b + 1], uv[None], W, H)[0].T)
            kps[s][2].append(sample_at_pixels(heat[b:b + 1], uv[None], W, H)[0, 0])
        truth = (0.3, -0.2, 0.5 * DEG)
        priors.append(T_map @ np.linalg.inv(true_pose(np.eye(4), truth)))  # prior = map pose offset by -truth
        truths.append(truth)
    keypoints = {s: KeypointSet.stack(*v) for s, v in kps.items()}
    online = [OnlineCamera(cam, {s: dh[0][2:] for s, dh in out.items()})]
    T = torch.as_tensor(np.stack(priors))
    truth = torch.tensor(truths, dtype=torch.float32)
    res = wfm(keypoints, online, T)
    losses = cascade_losses(wfm, res, keypoints, online, T, truth)
    assert set(losses) >= {"absolute", "concentration", "similarity", "total", "level0_total"}
    assert all(torch.isfinite(v) for v in losses.values())
    losses[loss].backward()
    named = dict(lfe.named_parameters())
    heat = ("heat_heads.2.2.weight", "heat_heads.8.2.bias")
    for name in ("encoder.0.0.0.weight", "top.weight", "lateral.2.weight", "desc_heads.2.2.weight",
                 "desc_heads.8.0.weight") + (heat if loss != "similarity" else ()):
        grad = named[name].grad
        assert grad is not None and grad.dtype == torch.float32 and float(grad.abs().sum()) > 0, name
    if loss == "similarity":
        assert all(named[name].grad is None or float(named[name].grad.abs().sum()) == 0 for name in heat)
    for level, net in enumerate(wfm.cell_nets):
        for name, p in net.named_parameters():
            assert p.grad is not None and float(p.grad.abs().sum()) > 0, (level, name)
