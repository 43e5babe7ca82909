"""Rendering: exact pinhole projection and depth, determinism, appearance vs geometry."""

from __future__ import annotations

import numpy as np
import pytest

from da4ad.io.errors import InputError
from da4ad.io.records import CameraInfo
from da4ad.sim.conditions import Condition, load_condition
from da4ad.sim.render import Renderer, camera_info, projection_matrix
from da4ad.sim.textures import LAYER
from da4ad.sim.town.build import town_from_mesh
from da4ad.sim.town.config import TownConfig
from da4ad.sim.town.mesh import Material, quad_chunk
from da4ad.sim.trajectory import DriveConfig, drive

SMALL = TownConfig(texture_size=64, radius_m=80.0)  # the town of conftest.py


@pytest.fixture(scope="module")
def ego(route):
    return drive(route, DriveConfig(), 21)


@pytest.fixture(scope="module")
def renderer(town):
    cams = [camera_info("front", 384, 192, 192.0),
            camera_info("left", 200, 120, 150.0, 140.0, 101.3, 57.6, (1.4, 0.3, 1.6), 60.0, 5.0)]
    r = Renderer(town, cams)
    yield r
    r.release()


def _pose(x: float, y: float, z: float, yaw: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = (x, y, z)
    return T


def test_projection_matrix_maps_pixel_centres_exactly():
    cam = camera_info("c", 384, 192, 192.0, 180.0, 191.5, 96.25)
    P = projection_matrix(cam, 0.1, 500.0)
    X = np.array([[0.3, -0.2, 4.0], [-1.0, 0.5, 17.0], [2.0, 1.0, 2.5]])
    clip = np.c_[X, np.ones(3)] @ P.T
    ndc = clip[:, :3] / clip[:, 3:]
    win = (ndc[:, :2] + 1) / 2 * [384, 192]
    u = 192.0 * X[:, 0] / X[:, 2] + 191.5
    v = 180.0 * X[:, 1] / X[:, 2] + 96.25
    assert np.allclose(win[:, 0], u + 0.5) and np.allclose(win[:, 1], v + 0.5)
    assert np.allclose(ndc[:, 2], (P[2, 2] * X[:, 2] + P[2, 3]) / X[:, 2])


def test_depth_of_a_tilted_wall_is_exact_per_pixel(route):
    """A plane z_o + 0.5 x_o + 0.3 y_o = 10 in the camera's optical frame has depth
    10 / (1 + 0.5 a + 0.3 b) at pixel (u, v), a = (u - cx)/fx, b = (v - cy)/fy: a half-pixel
    shift would cost ~1 cm, float rounding ~0.1 mm."""
    cam = camera_info("c", 320, 160, 200.0, 190.0, 161.0, 79.0, (0.0, 0.0, 0.0), 0.0, 0.0)
    R = cam.T_body_camera[:3, :3]  # optical -> world (body = world here)
    # Plane in optical coords n . X = 10, n = (0.5, 0.3, 1); a big quad on it, in world coords.
    n = np.array([0.5, 0.3, 1.0])
    e1 = np.cross(n, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    e2 /= np.linalg.norm(e2)
    c0 = n * 10 / (n @ n)
    quad_o = np.array([c0 + 60 * (sa * e1 + sb * e2) for sa, sb in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
    quad_w = quad_o @ R.T
    verts = np.concatenate([quad_chunk(quad_w[None], np.zeros((1, 4, 2)), LAYER["concrete"], Material.WALL),
                            quad_chunk(quad_w[None, ::-1], np.zeros((1, 4, 2)), LAYER["concrete"],
                                       Material.WALL)])
    scene = town_from_mesh(route, verts, 0, TownConfig(texture_size=64))
    r = Renderer(scene, [cam])
    try:
        rgb, depth = r.render(np.eye(4), Condition(), [], 0)["c"]
    finally:
        r.release()
    v, u = np.mgrid[0:160, 0:320].astype(float)
    a, b = (u - 161.0) / 200.0, (v - 79.0) / 190.0
    expected = 10.0 / (1.0 + 0.5 * a + 0.3 * b)
    assert np.isfinite(depth).all()
    assert np.abs(depth - expected).max() < 2e-3
    assert rgb.shape == (160, 320, 3) and rgb.dtype == np.uint8


def test_sky_has_infinite_depth_and_ground_depth_matches_terrain(renderer, route):
    """A camera looking straight down from 10 m over the road: the centre pixel's depth is the
    height above the road surface (within a lane-marking's thickness)."""
    cam = CameraInfo("down", 64, 64, np.array([[50.0, 0, 32.0], [0, 50.0, 32.0], [0, 0, 1]]),
                     camera_info("x", 64, 64, 50.0, position_m=(0, 0, 0), pitch_deg=90.0).T_body_camera)
    r = Renderer(renderer.town, [cam, camera_info("up", 64, 64, 50.0, position_m=(0, 0, 0),
                                                   pitch_deg=-80.0)])
    try:
        s = route.length_m / 2
        xy, _, nrm = route.at(np.array([s]))
        p = xy[0] + nrm[0] * -1.75
        zg = float(route.ground_height(p[0], p[1]))
        out = r.render(_pose(p[0], p[1], zg + 10.0), Condition(), [], 0)
    finally:
        r.release()
    d = out["down"][1]
    assert abs(float(d[32, 32]) - 10.0) < 0.02
    assert np.isinf(out["up"][1]).mean() > 0.5  # mostly sky overhead


def test_rendering_is_deterministic_and_seeded(renderer, ego):
    T = ego.pose_matrix(ego.start_ns + 12_000_000_000)
    cond = load_condition("noon")
    a = renderer.render(T, cond, [], 7)
    b = renderer.render(T, cond, [], 7)
    c = renderer.render(T, cond, [], 8)
    for name in ("front", "left"):
        assert np.array_equal(a[name][0], b[name][0])
        assert np.array_equal(a[name][1], b[name][1])
        assert not np.array_equal(a[name][0], c[name][0])  # sensor noise follows the seed
        assert np.array_equal(a[name][1], c[name][1])
    assert a["left"][0].shape == (120, 200, 3) and a["left"][1].shape == (120, 200)


def test_conditions_change_pixels_not_depth(renderer, ego):
    T = ego.pose_matrix(ego.start_ns + 15_000_000_000)
    imgs = {n: renderer.render(T, load_condition(n), [], 1)["front"]
            for n in ("noon", "sunset", "wet", "night", "fog", "foggy_lens")}
    base_rgb, base_depth = imgs["noon"]
    finite = np.isfinite(base_depth)
    assert finite.mean() > 0.5 and (~finite).any()  # ground and buildings, and some sky
    for name, (rgb, depth) in imgs.items():
        assert np.array_equal(depth, base_depth, equal_nan=True), name
        if name != "noon":
            diff = np.abs(rgb.astype(int) - base_rgb.astype(int)).mean()
            assert diff > 8.0, name
    # Night is dark, fog washes out contrast, the foggy lens blurs.
    assert imgs["night"][0].mean() < base_rgb.mean()
    assert imgs["fog"][0].std() < 0.7 * base_rgb.std()
    grad = lambda im: np.abs(np.diff(im.astype(float), axis=1)).mean()  # noqa: E731
    assert grad(imgs["foggy_lens"][0]) < 0.6 * grad(base_rgb)


def test_snow_whitens_upward_surfaces(renderer, ego):
    T = ego.pose_matrix(ego.start_ns + 15_000_000_000)
    cond = Condition(sun_intensity=0.0, ambient_intensity=1.0, auto_exposure=False,
                     sensor_noise_std=0.0, vignetting=0.0)
    dry = renderer.render(T, cond, [], 0)["front"]
    snowy = renderer.render(T, cond.model_copy(update={"snow_coverage": 0.9}), [], 0)["front"]
    ground = np.isfinite(dry[1]) & (np.arange(192)[:, None] > 120)
    assert snowy[0][ground].mean() > dry[0][ground].mean() + 25


def test_dynamic_objects_differ_between_trials(renderer, town, ego):
    cond = load_condition("rush_hour")
    t = ego.start_ns + 15_000_000_000
    T = ego.pose_matrix(t)
    s1 = town.trial_scene(1, cond, ego).instances_at(t, T[:2, 3], 150.0)
    s2 = town.trial_scene(2, cond, ego).instances_at(t, T[:2, 3], 150.0)
    assert len(s1) > 0 and len(s2) > 0
    rgb0, d0 = renderer.render(T, cond, [], 3)["front"]
    rgb1, d1 = renderer.render(T, cond, s1, 3)["front"]
    rgb2, d2 = renderer.render(T, cond, s2, 3)["front"]
    changed1 = ~np.isclose(d1, d0, rtol=0, atol=1e-4, equal_nan=True) & np.isfinite(d0)
    changed2 = ~np.isclose(d2, d0, rtol=0, atol=1e-4, equal_nan=True) & np.isfinite(d0)
    assert changed1.mean() > 0.005 and changed2.mean() > 0.005  # objects occlude the town
    assert (d1[changed1] < d0[changed1]).all()  # only ever in front of the static world
    differ = changed1 ^ changed2
    assert differ.mean() > 0.002
    assert np.abs(rgb1.astype(int) - rgb2.astype(int))[differ].mean() > 10


def test_bad_inputs_are_reported(renderer):
    with pytest.raises(InputError, match="T_world_body"):
        renderer.render(np.eye(3), Condition(), [], 0)
    from da4ad.sim.town.records import Instance
    with pytest.raises(InputError, match="unknown kind"):
        renderer.render(np.eye(4), Condition(), [Instance("tank", np.eye(4), (1, 1, 1))], 0)
