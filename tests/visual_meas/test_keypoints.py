"""AKS: FPS / WFPS (paper eqs. 1-2), top-K, random; seeding; LiDAR candidates."""

import numpy as np
import pytest
from scipy.spatial.distance import pdist

from da4ad.io.errors import InputError
from da4ad.visual_meas.keypoints import farthest_point_sampling, lidar_candidates, select_keypoints
from vm_synthetic import camera, pose


def test_fps_exact_on_a_line() -> None:
    pts = np.arange(11, dtype=float)[:, None]  # 0..10
    picks = farthest_point_sampling(pts, 4)
    # start 0; farthest is 10; then 5 (distance 5); then the first of the points at distance 2
    assert picks.tolist()[:3] == [0, 10, 5]
    assert picks[3] in (2, 3, 7, 8)


def test_fps_picks_are_spread() -> None:
    rng = np.random.default_rng(0)
    for trial in range(5):
        pts = rng.uniform(0, 384, (2000, 2))
        fps = farthest_point_sampling(pts, 64)
        rand = rng.choice(2000, 64, replace=False)
        assert len(set(fps.tolist())) == 64
        # FPS keeps every pair apart; random subsets have close pairs
        assert pdist(pts[fps]).min() > 3 * pdist(pts[rand]).min()


def test_wfps_is_equation_2_and_prefers_high_weight() -> None:
    # tiny case by hand: S = {p0}; eq. 2 picks argmax w(q) * d(q, p0)
    pts = np.array([[0.0, 0.0], [10.0, 0.0], [4.0, 0.0]])
    w = np.array([1.0, 0.1, 0.5])  # scores: 10 * 0.1 = 1.0 vs 4 * 0.5 = 2.0 -> pick p2
    assert farthest_point_sampling(pts, 2, w, start=0).tolist() == [0, 2]
    assert farthest_point_sampling(pts, 2, None, start=0).tolist() == [0, 1]  # plain FPS: p1
    assert farthest_point_sampling(pts, 1, w).tolist() == [0]  # WFPS starts at the highest weight

    rng = np.random.default_rng(1)
    pts = rng.uniform(0, 100, (3000, 2))
    weight = np.where(pts[:, 0] < 50, 0.9, 0.1)  # left half is salient
    wfps = farthest_point_sampling(pts, 100, weight)
    fps = farthest_point_sampling(pts, 100)
    assert weight[wfps].mean() > weight[fps].mean() + 0.2
    assert (pts[wfps, 0] < 50).mean() > 0.7
    assert pdist(pts[wfps]).min() > 1.0  # still spread, not clustered


def test_select_keypoints_methods_and_seeding() -> None:
    rng = np.random.default_rng(2)
    pix = rng.uniform(0, [384, 192], (5000, 2))
    pw = rng.normal(size=(5000, 3))
    w = rng.uniform(size=5000)
    a = select_keypoints(pix, pw, 64, "fps", num_candidates=1024, rng=np.random.default_rng(7))
    b = select_keypoints(pix, pw, 64, "fps", num_candidates=1024, rng=np.random.default_rng(7))
    c = select_keypoints(pix, pw, 64, "fps", num_candidates=1024, rng=np.random.default_rng(8))
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    top = select_keypoints(pix, pw, 10, "topk", w, num_candidates=5000, rng=np.random.default_rng(0))
    assert set(top.tolist()) == set(np.argsort(-w)[:10].tolist())
    cand = np.random.default_rng(3).permutation(5000)[:100]
    assert np.array_equal(select_keypoints(pix, pw, 100, "random", num_candidates=100,
                                           rng=np.random.default_rng(3)), cand)
    wf = select_keypoints(pix, pw, 64, "wfps", w, num_candidates=1024, rng=np.random.default_rng(7))
    assert w[wf].mean() > w[a].mean()
    world = select_keypoints(pix, pw, 64, "fps", num_candidates=1024, rng=np.random.default_rng(7), space="world")
    assert pdist(pw[world]).min() > pdist(pw[a]).min()  # spread in the space it was asked for
    assert len(select_keypoints(pix[:5], pw[:5], 64, "fps")) == 5  # fewer candidates than asked


def test_select_keypoints_errors() -> None:
    pix, pw = np.zeros((4, 2)), np.zeros((4, 3))
    with pytest.raises(ValueError, match="wfps"):
        select_keypoints(pix, pw, 2, "best")
    with pytest.raises(ValueError, match="pixel"):
        select_keypoints(pix, pw, 2, "fps", space="image")
    with pytest.raises(InputError, match="needs weights"):
        select_keypoints(pix, pw, 2, "wfps")
    with pytest.raises(InputError, match=r"\(N, 3\)"):
        select_keypoints(pix, pw[:3], 2, "fps")
    with pytest.raises(InputError, match="weights"):
        farthest_point_sampling(pix, 2, np.array([1.0, -1.0, 0.0, 0.0]))


def test_fps_stops_when_only_duplicates_remain() -> None:
    pts = np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 1.0]])
    assert farthest_point_sampling(pts, 3).tolist() == [0, 2]


def test_lidar_candidates_keep_nearest_point_per_pixel() -> None:
    cam = camera(t_body=(0.0, 0.0, 0.0))
    T = pose(0.0, 0.0, 0.0, 0.0)
    # two points on the optical axis (same pixel, 10 m and 20 m), one behind, one off-image
    pts = np.array([[20.0, 0.0, 0.0], [10.0, 0.0, 0.0], [-5.0, 0.0, 0.0], [5.0, 50.0, 0.0], [12.0, 1.0, 0.0]])
    pix, pw, depth = lidar_candidates(pts, T, cam)
    assert len(pix) == 2
    order = np.argsort(depth)
    np.testing.assert_allclose(pw[order], pts[[1, 4]])
    np.testing.assert_allclose(pix[order][0], [191.5, 95.5])
