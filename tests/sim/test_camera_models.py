"""Camera models of the simulator: lenses (ray maps against cv2.projectPoints, rendered markers where
OpenCV projects them), config keys and presets, raw / Bayer images written and read back, and the
default config's logs unchanged."""

from __future__ import annotations

import hashlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from da4ad.io.errors import ConfigError
from da4ad.io.reader import LogReader
from da4ad.io.records import CameraInfo
from da4ad.sim.conditions import Condition
from da4ad.sim.config import CameraConfig, load_sim_config
from da4ad.sim.drive import _fingerprint, build_world, simulate_trial
from da4ad.sim.lens import fx_for_hfov, has_lens, lens_map, pixel_rays, project
from da4ad.sim.render import Renderer
from da4ad.sim.textures import LAYER
from da4ad.sim.town.build import town_from_mesh
from da4ad.sim.town.config import TownConfig
from da4ad.sim.town.mesh import Material, quad_chunk

LENSES = {  # (model, D): strong enough to move the corners by tens of pixels
    "plumb_bob": [-0.3, 0.05, 0.001, -0.0005, 0.0],
    "rational_polynomial": [0.2, 0.0, 0.0005, 0.0005, 0.0, 0.5, 0.0, 0.0],
    "equidistant": [0.05, -0.02, 0.004, -0.001],
}


def _camera(model: str, width: int = 320, height: int = 180, hfov_deg: float = 90.0) -> CameraInfo:
    return CameraConfig(name="c", width=width, height=height, hfov_deg=hfov_deg, distortion_model=model,
                        distortion=tuple(LENSES[model]), position_m=(0.0, 0.0, 0.0), pitch_deg=0.0).info()


# --------------------------------------------------------------------------- lens geometry

def _bilinear(grid: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """grid (H, W, C) sampled at continuous pixel coordinates uv (N, 2), pixel centres on integers."""
    u0, v0 = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    fu, fv = (uv[:, 0] - u0)[:, None], (uv[:, 1] - v0)[:, None]
    return ((1 - fu) * (1 - fv) * grid[v0, u0] + fu * (1 - fv) * grid[v0, u0 + 1]
            + (1 - fu) * fv * grid[v0 + 1, u0] + fu * fv * grid[v0 + 1, u0 + 1])


@pytest.mark.parametrize("model", sorted(LENSES))
def test_pixel_rays_invert_opencv_projection(model):
    """Points projected by OpenCV through (K, D) land on pixels whose ray (bilinear in the ray map)
    is the point's own direction: within 0.05 px once mapped back through fx, fy."""
    info = _camera(model)
    assert info.distortion_model == model and has_lens(info)
    rays = pixel_rays(info)
    rng = np.random.default_rng(4)
    uv_target = rng.uniform([2, 2], [info.width - 3, info.height - 3], (400, 2))
    # points in view: rays of random pixels (from OpenCV's own inverse), at random depths
    K, D = info.K, np.asarray(info.distortion)
    if model == "equidistant":
        xy = cv2.fisheye.undistortPoints(uv_target.reshape(-1, 1, 2), K, D).reshape(-1, 2)
    else:
        xy = cv2.undistortPoints(uv_target.reshape(-1, 1, 2), K, D,
                                 criteria=(cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 50, 1e-12)).reshape(-1, 2)
    z = rng.uniform(1.0, 40.0, len(xy))
    points = np.c_[xy * z[:, None], z]
    uv = project(info, points)
    if model == "equidistant":
        ref, _ = cv2.fisheye.projectPoints(points.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, D)
    else:
        ref, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3), K, D)
    np.testing.assert_allclose(uv, ref.reshape(-1, 2), atol=1e-9)
    looked_up = _bilinear(rays, uv)
    err_px = np.abs(looked_up - points[:, :2] / points[:, 2:]) * [K[0, 0], K[1, 1]]
    assert err_px.max() < 0.05  # the map curves between pixel centres; a half-pixel shift would be 0.5
    # the corners bend: the straight pinhole ray of a corner pixel is far from the lens's ray
    corner = np.array([(0 - K[0, 2]) / K[0, 0], (0 - K[1, 2]) / K[1, 1]])
    assert np.abs(rays[0, 0] - corner).max() * K[0, 0] > 5.0


def test_hfov_sets_the_focal_length_through_the_lens():
    for model, D in LENSES.items():
        fx = fx_for_hfov(320, 90.0, model, np.array(D))
        info = _camera(model)
        assert info.K[0, 0] == pytest.approx(fx) and info.K[1, 1] == pytest.approx(fx)
        # the middle row's edge pixels (u = -0.5, width - 0.5) see rays 90 deg apart
        edges = np.array([[-0.5, info.K[1, 2]], [info.width - 0.5, info.K[1, 2]]]).reshape(-1, 1, 2)
        if model == "equidistant":
            xy = cv2.fisheye.undistortPoints(edges, info.K, np.asarray(info.distortion)).reshape(-1, 2)
        else:
            xy = cv2.undistortPoints(edges, info.K, np.asarray(info.distortion),
                                     criteria=(cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 50, 1e-12)).reshape(-1, 2)
        angle = np.degrees(np.arctan(xy[1, 0]) - np.arctan(xy[0, 0]))
        assert angle == pytest.approx(90.0, abs=0.05)
    pinhole = CameraConfig(name="p", width=384, hfov_deg=90.0).info()
    assert pinhole.K[0, 0] == pytest.approx(192.0) and not has_lens(pinhole)


def test_a_folding_lens_and_too_wide_rays_are_config_errors():
    folding = CameraInfo("fold", 320, 180, np.array([[100.0, 0, 159.5], [0, 100.0, 89.5], [0, 0, 1]]), np.eye(4),
                         np.array([-0.6, 0.0, 0.0, 0.0, 0.0]))
    with pytest.raises(ConfigError, match="camera fold: the plumb_bob distortion .* has no inverse"):
        pixel_rays(folding)
    wide = CameraInfo("wide", 320, 180, np.array([[20.0, 0, 159.5], [0, 20.0, 89.5], [0, 0, 1]]), np.eye(4),
                      np.array([0.01, 0.0, 0.0, 0.0, 0.0]))
    with pytest.raises(ConfigError, match="camera wide: the lens sees rays more than 80 deg"):
        lens_map(wide)


# --------------------------------------------------------------------------- rendering through a lens

def _marker_scene(route, info: CameraInfo, targets_px: np.ndarray, depth_m: float = 5.0):
    """Small squares (0.24 m) facing the camera at the rays of ``targets_px``, before a wall at 30 m;
    returns (town, marker centres (N, 3) in the optical frame)."""
    K, D = info.K, np.asarray(info.distortion)
    if info.distortion_model == "equidistant":
        xy = cv2.fisheye.undistortPoints(targets_px.reshape(-1, 1, 2), K, D).reshape(-1, 2)
    else:
        xy = cv2.undistortPoints(targets_px.reshape(-1, 1, 2), K, D).reshape(-1, 2)
    centres = np.c_[xy, np.ones(len(xy))] * depth_m
    R = info.T_body_camera[:3, :3]
    quads = [c + np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]]) for c, h in
             [(c, 0.12) for c in centres]]
    quads.append(np.array([[-200, -200, 30], [200, -200, 30], [200, 200, 30], [-200, 200, 30]], float))
    quads_w = np.array(quads) @ R.T
    uv0 = np.zeros((len(quads_w), 4, 2))
    verts = np.concatenate([quad_chunk(quads_w, uv0, LAYER["concrete"], Material.WALL),
                            quad_chunk(quads_w[:, ::-1], uv0, LAYER["concrete"], Material.WALL)])
    return town_from_mesh(route, verts, 0, TownConfig(texture_size=64)), centres


@pytest.mark.parametrize("model", ["plumb_bob", "equidistant"])
def test_a_rendered_point_lands_where_opencv_projects_it(route, model):
    info = _camera(model)
    targets = np.array([[160.0, 90.0], [25.0, 18.0], [295.0, 165.0], [40.0, 150.0], [280.0, 30.0],
                        [160.0, 12.0]])
    town, centres = _marker_scene(route, info, targets)
    r = Renderer(town, [info])
    try:
        rgb, depth = r.render(np.eye(4), Condition(), [], 0)["c"]
    finally:
        r.release()
    assert rgb.shape == (180, 320, 3) and depth.shape == (180, 320)
    n, labels, stats, centroids = cv2.connectedComponentsWithStats((depth < 10.0).astype(np.uint8))
    found = centroids[1:]
    assert n - 1 == len(targets)
    expected = project(info, centres)
    dist = np.linalg.norm(found[None] - expected[:, None], axis=2).min(1)
    assert dist.max() < 1.0, dist
    # and the wall's depth stays the optical z of what the pixel sees
    assert np.abs(depth[(depth > 10) & np.isfinite(depth)] - 30.0).max() < 0.05


# --------------------------------------------------------------------------- config keys and presets

def test_camera_preset_and_one_line_config_errors(tmp_path):
    cfg = load_sim_config(None, {"cameras": [{"name": "front", "preset": "plumb_bob_720p", "encoding": "bgr8"}],
                                 "camera_sets": {}})
    cam = cfg.camera("front")
    info = cfg.camera_infos()[0]
    assert (info.width, info.height, cam.encoding, cam.raw) == (1280, 720, "bgr8", True)
    assert info.distortion_model == "plumb_bob" and info.distortion[0] == pytest.approx(-0.3)
    assert cfg.image_topic("front") == "/camera/front/image_raw"
    assert load_sim_config().image_topic("front") == "/camera/front/image/compressed"
    bad = [({"name": "front", "fx": 100.0, "hfov_deg": 80.0}, "give hfov_deg or fx / fy, not both"),
           ({"name": "front", "distortion": [0.1, 0.0]}, "plumb_bob takes 5 distortion coefficients"),
           ({"name": "front", "distortion_model": "fisheye"}, "cameras.0.distortion_model"),
           ({"name": "front", "encoding": "yuv422"}, "cameras.0.encoding"),
           ({"name": "front", "preset": "nope"}, "cameras.0.preset 'nope': unknown preset; valid: .*plumb_bob_720p")]
    for entry, needle in bad:
        with pytest.raises(ConfigError, match=needle) as err:
            load_sim_config(None, {"cameras": [entry], "camera_sets": {}})
        assert "\n" not in str(err.value)


# --------------------------------------------------------------------------- default logs unchanged

TINY = {"route": {"length_m": 300.0}, "town": {"texture_size": 64, "radius_m": 80.0}, "camera_sets": {}}


def test_default_fingerprint_is_the_one_before_camera_models():
    """The default config's trial fingerprint (in every log's metadata) as it was before lenses,
    raw encodings and explicit camera topics existed: a new key at its default must stay out of it
    (drive._fingerprint), or every simulated log changes its bytes."""
    assert _fingerprint(load_sim_config(None, {"route": {"length_m": 300.0}}), 0, ["front"], None) == "222dc33530d03fe3"
    assert _fingerprint(load_sim_config(), 1, ["front", "front_left", "front_right"], 5.0) == "2208617695695f0e"


def test_lens_keys_at_their_defaults_write_the_same_bytes(tmp_path):
    plain = load_sim_config(None, dict(TINY, cameras=[{"name": "front", "width": 64, "height": 32, "fx": 32.0,
                                                       "fy": 32.0}]))
    explicit = load_sim_config(None, dict(TINY, cameras=[{"name": "front", "width": 64, "height": 32, "fx": 32.0,
                                                          "fy": 32.0, "distortion": [0.0] * 5,
                                                          "distortion_model": "plumb_bob", "encoding": "jpeg"}]))
    world = build_world(plain)
    digests = []
    for name, cfg in (("plain", plain), ("explicit", explicit)):
        path = tmp_path / f"{name}.mcap"
        simulate_trial(cfg, world, 1, path, duration_s=1.0, progress=False)
        digests.append(hashlib.sha256(path.read_bytes()).hexdigest())
    assert digests[0] == digests[1]


# --------------------------------------------------------------------------- raw and Bayer images

BAYER_RED_AT = {"bayer_rggb8": (0, 0), "bayer_bggr8": (1, 1), "bayer_gbrg8": (1, 0), "bayer_grbg8": (0, 1)}


def _log_images(path: Path, topic: str):
    reader = LogReader(path)
    frames = [rec for _t, rec in reader.messages(topic)]
    with open(path, "rb") as f:
        raw = [msg for _s, _c, _m, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
            topics=[topic])]
    return frames, raw, reader.camera_infos()


def test_raw_and_bayer_images_are_written_and_read_back(tmp_path):
    """One distorted camera logged as png, bgr8, mono8 and two Bayer patterns: the same render each
    time, so the lossless encodings read back identical, mono8 is OpenCV's grey, each Bayer mosaic
    holds the colour its pattern names at each site, and its demosaiced frame is close to the png;
    every log's CameraInfo carries the lens."""
    camera = {"name": "front", "width": 96, "height": 54, "hfov_deg": 90.0, "distortion": [-0.3, 0.05, 0.0, 0.0, 0.0]}
    cfgs = {enc: load_sim_config(None, dict(TINY, cameras=[dict(camera, encoding=enc)]))
            for enc in ("png", "bgr8", "mono8", "bayer_rggb8", "bayer_gbrg8")}
    world = build_world(cfgs["png"])
    renderer = Renderer(world.town, cfgs["png"].camera_infos())
    logs = {}
    try:
        for enc, cfg in cfgs.items():
            path = tmp_path / f"{enc}.mcap"
            simulate_trial(cfg, world, 1, path, duration_s=0.3, renderer=renderer, progress=False)
            topic = cfg.image_topic("front")
            assert topic == ("/camera/front/image/compressed" if enc == "png" else "/camera/front/image_raw")
            logs[enc] = _log_images(path, topic)
    finally:
        renderer.release()
    ref = np.stack([f.image for f in logs["png"][0]])
    assert len(ref) == 4 and ref.shape[1:] == (54, 96, 3)
    for enc, (frames, raw, infos) in logs.items():
        info = infos["front"]
        assert info.distortion_model == "plumb_bob" and info.distortion.tolist() == camera["distortion"]
        assert info.K[0, 0] == pytest.approx(fx_for_hfov(96, 90.0, "plumb_bob", np.array(camera["distortion"])))
        images = np.stack([f.image for f in frames])
        assert images.shape == ref.shape and images.dtype == np.uint8
        assert all(f.encoding == enc for f in frames)
        if enc == "png":
            continue
        assert all(m.encoding == enc and (m.width, m.height) == (96, 54) for m in raw)
        if enc == "bgr8":
            np.testing.assert_array_equal(images, ref)
            np.testing.assert_array_equal(np.frombuffer(raw[0].data, np.uint8).reshape(54, 96, 3), ref[0][..., ::-1])
        elif enc == "mono8":
            grey = np.stack([cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) for im in ref])
            np.testing.assert_array_equal(images, np.repeat(grey[..., None], 3, -1))
        else:
            mosaic = np.frombuffer(raw[0].data, np.uint8).reshape(54, 96)
            r0, c0 = BAYER_RED_AT[enc]
            np.testing.assert_array_equal(mosaic[r0::2, c0::2], ref[0][r0::2, c0::2, 0])  # red sites
            np.testing.assert_array_equal(mosaic[1 - r0::2, 1 - c0::2], ref[0][1 - r0::2, 1 - c0::2, 2])  # blue
            np.testing.assert_array_equal(mosaic[r0::2, 1 - c0::2], ref[0][r0::2, 1 - c0::2, 1])  # green
            err = np.abs(images.astype(int) - ref.astype(int))[:, 2:-2, 2:-2].mean()
            assert err < 10.0, err
