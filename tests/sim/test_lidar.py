"""The spinning LiDAR: exact ranges, noise, dropouts, frames, intensity, agreement with cameras."""

from __future__ import annotations

import numpy as np
import pytest

from da4ad.io.errors import InputError
from da4ad.sim.conditions import Condition
from da4ad.sim.lidar import Lidar, LidarConfig
from da4ad.sim.render import Renderer, camera_info
from da4ad.sim.route import RouteConfig, build_route
from da4ad.sim.textures import LAYER
from da4ad.sim.town.build import build_town, town_from_mesh
from da4ad.sim.town.config import TownConfig
from da4ad.sim.town.mesh import Material, quad_chunk
from da4ad.sim.town.records import Instance
from da4ad.sim.trajectory import DriveConfig, drive

HALF, TOP = 20.0, 10.0  # the test room: |x|, |y| <= 20 m, floor z = 0, ceiling z = 10


def _room(ceiling: bool) -> np.ndarray:
    """Inward-facing walls, a floor (paint for x < 0, asphalt for x >= 0), optional ceiling."""
    H, T = HALF, TOP
    q = []
    floor_mats = []
    for x0, x1, mat, layer in ((-H, 0.0, Material.PAINT, "paint"), (0.0, H, Material.ROAD, "asphalt")):
        q.append((np.array([[x0, -H, 0], [x1, -H, 0], [x1, H, 0], [x0, H, 0]]), mat, layer))
        floor_mats.append(mat)
    walls = [np.array([[H, -H, 0], [H, H, 0], [H, H, T], [H, -H, T]]),
             np.array([[-H, H, 0], [-H, -H, 0], [-H, -H, T], [-H, H, T]]),
             np.array([[H, H, 0], [-H, H, 0], [-H, H, T], [H, H, T]]),
             np.array([[-H, -H, 0], [H, -H, 0], [H, -H, T], [-H, -H, T]])]
    top = 6.0 if not ceiling else T
    for w in walls:
        w = w.copy()
        w[w[:, 2] > 0, 2] = top
        q.append((w[::-1], Material.WALL, "side_wall"))  # reversed: facing into the room
    if ceiling:
        q.append((np.array([[-H, -H, T], [-H, H, T], [H, H, T], [H, -H, T]]), Material.WALL, "concrete"))
    return np.concatenate([quad_chunk(p[None], np.zeros((1, 4, 2)), LAYER[layer], m) for p, m, layer in q])


def _true_range(origin: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Distance from origin along unit rays d (N,3) to the closed room's surfaces."""
    t = np.full(len(d), np.inf)
    for axis, lo, hi in ((0, -HALF, HALF), (1, -HALF, HALF), (2, 0.0, TOP)):
        with np.errstate(divide="ignore"):
            for plane in (lo, hi):
                tt = (plane - origin[axis]) / d[:, axis]
                t = np.where((tt > 1e-9) & (tt < t), tt, t)
    return t


@pytest.fixture(scope="module")
def route():
    return build_route(RouteConfig(length_m=300.0), 3)


@pytest.fixture(scope="module")
def room_renderer(route):
    r = Renderer(town_from_mesh(route, _room(True), 0, TownConfig(texture_size=64)), [])
    yield r
    r.release()


def test_ranges_are_exact_in_a_closed_room(room_renderer):
    cfg = LidarConfig(range_noise_std_m=0.0, dropout_probability=0.0)
    li = Lidar(cfg, room_renderer)
    scan = li.scan(np.eye(4), 123, [], seed=0)
    assert scan.stamp_ns == 123 and scan.frame_id == "lidar"
    assert scan.points.dtype == np.float32 and scan.ring.dtype == np.uint16
    assert len(scan.points) == cfg.beams * cfg.azimuth_steps  # every beam hits a wall
    assert sorted(np.unique(scan.ring)) == list(range(cfg.beams))
    origin = np.array(cfg.position_m)
    p = scan.points.astype(float)
    r = np.linalg.norm(p, axis=1)
    err = r - _true_range(origin, p / r[:, None])
    assert np.median(np.abs(err)) < 1e-3
    assert np.percentile(np.abs(err), 97) < 5e-3  # the rest: room edges (depth discontinuities)
    # Ring k is at elevation k of the configured fan.
    el = np.degrees(np.arcsin(p[:, 2] / r))
    expect = np.linspace(*cfg.vertical_fov_deg, cfg.beams)[scan.ring]
    assert np.abs(el - expect).max() < 1e-3


def test_noise_dropouts_and_determinism(room_renderer):
    cfg = LidarConfig(range_noise_std_m=0.05, dropout_probability=0.1)
    li = Lidar(cfg, room_renderer)
    a = li.scan(np.eye(4), 0, [], seed=5)
    b = li.scan(np.eye(4), 0, [], seed=5)
    c = li.scan(np.eye(4), 0, [], seed=6)
    assert np.array_equal(a.points, b.points) and np.array_equal(a.intensity, b.intensity)
    assert not np.array_equal(a.points.shape, c.points.shape) or not np.array_equal(a.points, c.points)
    n = cfg.beams * cfg.azimuth_steps
    assert abs((1 - len(a.points) / n) - 0.1) < 0.006  # 5 sigma of a binomial(57600, 0.1)
    p = a.points.astype(float)
    r = np.linalg.norm(p, axis=1)
    err = r - _true_range(np.array(cfg.position_m), p / r[:, None])
    # Robust spread (the few room-edge samples have larger, non-Gaussian errors).
    lo, med, hi = np.percentile(err, [15.87, 50.0, 84.13])
    assert abs((hi - lo) / 2 - 0.05) < 0.002
    assert abs(med) < 0.002


def test_points_are_in_the_lidar_frame_with_its_extrinsics(room_renderer):
    cfg = LidarConfig(range_noise_std_m=0.0, dropout_probability=0.0, position_m=(1.0, 0.5, 1.9),
                      rpy_deg=(0.0, 2.0, 30.0))
    li = Lidar(cfg, room_renderer)
    T_wb = np.eye(4)
    c, s = np.cos(0.3), np.sin(0.3)
    T_wb[:2, :2] = [[c, -s], [s, c]]
    T_wb[:3, 3] = (2.0, -1.0, 0.2)
    scan = li.scan(T_wb, 0, [], seed=1)
    T_wl = T_wb @ cfg.T_body_lidar
    pw = scan.points.astype(float) @ T_wl[:3, :3].T + T_wl[:3, 3]
    d = np.min(np.stack([np.abs(np.abs(pw[:, 0]) - HALF), np.abs(np.abs(pw[:, 1]) - HALF),
                         np.abs(pw[:, 2]), np.abs(pw[:, 2] - TOP)], -1), axis=1)
    assert np.median(d) < 1e-3 and np.percentile(d, 97) < 5e-3
    # The same points read in the body frame (a wrong frame) would miss the walls.
    pb = scan.points.astype(float) @ T_wb[:3, :3].T + T_wb[:3, 3]
    db = np.min(np.stack([np.abs(np.abs(pb[:, 0]) - HALF), np.abs(np.abs(pb[:, 1]) - HALF),
                          np.abs(pb[:, 2]), np.abs(pb[:, 2] - TOP)], -1), axis=1)
    assert np.median(db) > 0.1


def test_no_returns_from_the_sky_and_paint_is_bright(route):
    r = Renderer(town_from_mesh(route, _room(False), 0, TownConfig(texture_size=64)), [])
    try:
        li = Lidar(LidarConfig(range_noise_std_m=0.0, dropout_probability=0.0), r)
        scan = li.scan(np.eye(4), 0, [], seed=2)
    finally:
        r.release()
    p = scan.points
    # Nothing above the open room's walls (beams grazing the top edge may take the edge
    # pixel's depth: at most about one view pixel, ~0.15 m at these ranges).
    assert p[:, 2].max() + 1.9 < 6.0 + 0.2
    assert (p[:, 2] + 1.9 > 6.0 + 0.01).mean() < 0.005
    assert len(p) < li.cfg.beams * li.cfg.azimuth_steps * 0.95  # the upper beams see sky
    floor = np.abs(p[:, 2] + 1.9) < 0.02
    paint = floor & (p[:, 0] < -1.0)
    asphalt = floor & (p[:, 0] > 1.0)
    assert paint.sum() > 500 and asphalt.sum() > 500
    assert scan.intensity[paint].mean() > 3 * scan.intensity[asphalt].mean()
    assert 0.0 <= scan.intensity.min() and scan.intensity.max() <= 1.0


def test_dynamic_objects_appear_in_the_scan(room_renderer):
    li = Lidar(LidarConfig(range_noise_std_m=0.0, dropout_probability=0.0), room_renderer)
    T = np.eye(4)
    T[:3, 3] = (8.0, 0.0, 0.0)
    car = Instance("car_suv", T, (0.5, 0.5, 0.5))
    empty = li.scan(np.eye(4), 0, [], seed=3).points
    full = li.scan(np.eye(4), 0, [car], seed=3).points
    inside = lambda p: ((np.abs(p[:, 0] - 8.0) < 2.5) & (np.abs(p[:, 1]) < 1.1) &  # noqa: E731
                        (p[:, 2] + 1.9 > 0.2) & (p[:, 2] + 1.9 < 1.9))
    assert inside(empty).sum() == 0
    assert inside(full).sum() > 100


def test_bad_configs_are_rejected(room_renderer):
    with pytest.raises(InputError, match="vertical_fov_deg"):
        Lidar(LidarConfig(vertical_fov_deg=(10.0, -10.0)), room_renderer)
    with pytest.raises(InputError, match="Renderer"):
        Lidar(LidarConfig(), object())  # type: ignore[arg-type]


def test_lidar_points_land_on_matching_camera_depth(route):
    """The map builder's use: project LiDAR points with K and T_body_camera into the image;
    where the image is locally planar, the rendered depth agrees within centimetres."""
    town = build_town(route, TownConfig(texture_size=64, radius_m=80.0), 3)
    ego = drive(route, DriveConfig(), 21)
    cam = camera_info("front", 384, 192, 192.0)
    r = Renderer(town, [cam])
    try:
        cfg = LidarConfig(range_noise_std_m=0.0, dropout_probability=0.0)
        li = Lidar(cfg, r)
        errs = []
        for k, t_s in enumerate((10.0, 25.0)):
            t = ego.start_ns + int(t_s * 1e9)
            T = ego.pose_matrix(t)
            inst = town.trial_scene(1, Condition(), ego).instances_at(t, T[:2, 3], 120.0)
            scan = li.scan(T, t, inst, seed=k)
            depth = r.render(T, Condition(), inst, k)["front"][1]
            T_cl = np.linalg.inv(cam.T_body_camera) @ cfg.T_body_lidar
            p = scan.points.astype(float) @ T_cl[:3, :3].T + T_cl[:3, 3]
            p = p[p[:, 2] > 1.0]
            u = cam.K[0, 0] * p[:, 0] / p[:, 2] + cam.K[0, 2]
            v = cam.K[1, 1] * p[:, 1] / p[:, 2] + cam.K[1, 2]
            ok = (u > 1) & (u < cam.width - 2) & (v > 1) & (v < cam.height - 2)
            u, v, z = u[ok], v[ok], p[ok, 2]
            u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
            fu, fv = u - u0, v - v0
            # Inverse depth is affine on a plane: interpolate it bilinearly (sky: 1/inf = 0).
            q = 1.0 / np.stack([depth[v0, u0], depth[v0, u0 + 1], depth[v0 + 1, u0],
                                depth[v0 + 1, u0 + 1]], -1)
            ib = (q[:, 0] * (1 - fu) + q[:, 1] * fu) * (1 - fv) + (q[:, 2] * (1 - fu) + q[:, 3] * fu) * fv
            planar = (q.min(1) > 0) & ((q.max(1) - q.min(1)) < 0.05 * q.mean(1))
            zc = 1.0 / np.where(planar, ib, 1.0)
            errs.append(z[planar] - zc[planar])
        e = np.concatenate(errs)
        assert len(e) > 3000
        assert np.median(np.abs(e)) < 0.01
        assert np.percentile(np.abs(e), 90) < 0.04
    finally:
        r.release()
