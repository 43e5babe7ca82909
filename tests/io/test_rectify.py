"""Rectifier: known 3-D points imaged through a distorted lens (cv2.projectPoints /
cv2.fisheye.projectPoints) land, after rectification, where the virtual pinhole's K projects them;
the default field of view leaves no black border and is the widest that does; rays past the lens
model's fold stay black; shrinking averages each output pixel's footprint (no aliasing); the
virtual camera is the simulator's (principal point included); a view the camera does not cover
is warned once; the identity is bit-exact; the maps are built once."""

from __future__ import annotations

import logging
import re
from dataclasses import replace

import cv2
import numpy as np
import pytest

from da4ad.io import rectify as RM
from da4ad.io.errors import InputError
from da4ad.io.records import CameraFrame, CameraInfo
from da4ad.io.rectify import TRAINED_VIEW, Rectifier, hfov_deg, widest_hfov_deg
from da4ad.sim.config import load_sim_config

MOUNT = np.array([[0.0, 0.0, 1.0, 1.5], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 1.6],
                  [0.0, 0.0, 0.0, 1.0]])


def camera(model: str, D: list[float], width: int = 320, height: int = 180,
           K: tuple[float, float, float, float] = (200.0, 201.0, 161.3, 88.7)) -> CameraInfo:
    fx, fy, cx, cy = K
    return CameraInfo("front", width, height, np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]),
                      MOUNT, np.array(D), "cam_front_optical", distortion_model=model)


PLUMB_BOB = camera("plumb_bob", [-0.3, 0.09, 0.001, -0.0005, -0.01])
RATIONAL = camera("rational_polynomial", [-0.25, 0.05, 0.0008, 0.0004, 0.0, 0.02, 0.01, 0.0])
EQUIDISTANT = camera("equidistant", [0.05, -0.01, 0.002, -0.0005], K=(150.0, 150.0, 159.0, 90.5))


def distorted_pixels(info: CameraInfo, points: np.ndarray) -> np.ndarray:
    """Where the source camera images 3-D points (camera-optical frame), by OpenCV."""
    K, D, zero = info.K, info.distortion, np.zeros(3)
    if info.distortion_model == "equidistant":
        px, _ = cv2.fisheye.projectPoints(points.reshape(-1, 1, 3), zero, zero, K, D)
    else:
        px, _ = cv2.projectPoints(points, zero, zero, K, D)
    return px.reshape(-1, 2)


def points_in_view(virtual: CameraInfo, n: int, seed: int, margin: float = 3.0) -> np.ndarray:
    """n 3-D points (optical frame, 2-30 m deep) whose virtual projection is inside the image."""
    rng = np.random.default_rng(seed)
    uv = np.column_stack([rng.uniform(margin, virtual.width - 1 - margin, n),
                          rng.uniform(margin, virtual.height - 1 - margin, n)])
    z = rng.uniform(2.0, 30.0, n)
    rays = np.linalg.solve(virtual.K, np.column_stack([uv, np.ones(n)]).T).T
    return rays * z[:, None]


def coordinate_image(info: CameraInfo) -> np.ndarray:
    """(H, W, 2) float32: each source pixel holds its own (u, v): bilinear sampling of it is exact."""
    u, v = np.meshgrid(np.arange(info.width, dtype=np.float32),
                       np.arange(info.height, dtype=np.float32))
    return np.dstack([u, v])


def sample(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear samples of image (H, W, C) at float pixels uv (N, 2), written out."""
    u0, v0 = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    a, b = (uv[:, 0] - u0)[:, None], (uv[:, 1] - v0)[:, None]
    return ((1 - a) * (1 - b) * image[v0, u0] + a * (1 - b) * image[v0, u0 + 1]
            + (1 - a) * b * image[v0 + 1, u0] + a * b * image[v0 + 1, u0 + 1])


@pytest.mark.parametrize("info", [PLUMB_BOB, RATIONAL, EQUIDISTANT],
                         ids=["plumb_bob", "rational_polynomial", "equidistant"])
@pytest.mark.parametrize("hfov", [None, 60.0])
def test_points_land_where_the_virtual_pinhole_projects_them(info: CameraInfo, hfov) -> None:
    rect = Rectifier.for_camera(info, 192, 96, hfov)
    v = rect.virtual
    assert not rect.identity and (v.width, v.height) == (192, 96)
    assert v.name == info.name and v.frame_id == info.frame_id and v.distortion_model == "plumb_bob"
    np.testing.assert_array_equal(v.T_body_camera, info.T_body_camera)
    assert not np.any(v.distortion) and v.K[0, 0] == v.K[1, 1]
    assert (v.K[0, 2], v.K[1, 2]) == (95.5, 47.5)  # pixel centres on integers: (W - 1) / 2
    if hfov is not None:
        assert hfov_deg(v) == pytest.approx(hfov, abs=1e-9)
    points = points_in_view(v, 200, seed=1)
    want_src = distorted_pixels(info, points)  # where the lens put each point
    at_virtual = (v.K @ points.T).T
    at_virtual = at_virtual[:, :2] / at_virtual[:, 2:]  # where the pinhole puts it
    inside = np.all((want_src >= 0) & (want_src <= [info.width - 1, info.height - 1]), axis=1)
    assert inside.sum() > 150
    # the rectified image at the pinhole's projection shows the source pixel of the point
    got_src = sample(rect.apply(coordinate_image(info)), at_virtual[inside])
    err = np.linalg.norm(got_src - want_src[inside], axis=1)
    assert err.max() < 0.05  # px: fixed-point maps step 1/32 px


def test_blobs_at_projected_points_have_their_centroids_at_the_pinhole_projection() -> None:
    """An ordinary image: Gaussian spots drawn at the distorted projections, rectified in uint8."""
    rect = Rectifier.for_camera(PLUMB_BOB, 192, 96, 70.0)
    v = rect.virtual
    rng = np.random.default_rng(5)
    uv_v = np.column_stack([rng.uniform(12, 180, 12), rng.uniform(12, 84, 12)])
    points = np.linalg.solve(v.K, np.column_stack([uv_v, np.ones(12)]).T).T * 10.0
    src = distorted_pixels(PLUMB_BOB, points)
    u, w = np.meshgrid(np.arange(PLUMB_BOB.width), np.arange(PLUMB_BOB.height))
    img = np.zeros((PLUMB_BOB.height, PLUMB_BOB.width))
    for su, sv in src:
        img += np.exp(-((u - su) ** 2 + (w - sv) ** 2) / (2 * 1.5 ** 2))
    rgb = np.repeat(np.clip(img * 250, 0, 255).round().astype(np.uint8)[..., None], 3, axis=2)
    out = rect.apply(rgb).astype(float)[..., 1]
    for uu, vv in uv_v:
        u0, v0 = int(round(uu)), int(round(vv))
        win = out[v0 - 6:v0 + 7, u0 - 6:u0 + 7]
        gu, gv = np.meshgrid(np.arange(u0 - 6, u0 + 7), np.arange(v0 - 6, v0 + 7))
        centroid = np.array([(win * gu).sum(), (win * gv).sum()]) / win.sum()
        assert np.linalg.norm(centroid - [uu, vv]) < 0.2  # px


@pytest.mark.parametrize("info", [PLUMB_BOB, EQUIDISTANT], ids=["plumb_bob", "equidistant"])
def test_the_default_field_of_view_is_the_widest_without_black_borders(info: CameraInfo) -> None:
    white = np.ones((info.height, info.width), np.float32)
    rect = Rectifier.for_camera(info, 160, 120)
    assert rect.apply(white).min() == 1.0  # no pixel reaches outside the source image
    wider = Rectifier.for_camera(info, 160, 120, hfov_deg(rect.virtual) + 1.0)
    assert wider.apply(white).min() < 1.0
    assert widest_hfov_deg(info, 160, 120) == pytest.approx(hfov_deg(rect.virtual), abs=1e-9)


def test_rays_past_the_lens_models_fold_stay_black() -> None:
    """r_d = r (1 + k1 r^2) turns back at r = 1 / sqrt(-3 k1); further rays would fold back into
    the image as a mirrored ghost."""
    k1 = -0.5
    info = camera("plumb_bob", [k1, 0, 0, 0, 0], width=320, height=320, K=(200, 200, 160, 160))
    rect = Rectifier.for_camera(info, 200, 200, 120.0)
    out = rect.apply(np.ones((320, 320), np.float32))
    K = rect.virtual.K
    u, v = np.meshgrid(np.arange(200), np.arange(200))
    r = np.hypot((u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1])
    r_fold = 1.0 / np.sqrt(-3 * k1)
    assert rect.supersample > 1
    # an output pixel averages its footprint: the ones wholly past the fold are black, the ones
    # wholly before it see the source (which covers every ray before the fold), one pixel
    # between them is in part black
    half = np.sqrt(0.5) / K[0, 0]  # the footprint's half diagonal as a ray radius
    assert np.all(out[r - half > r_fold * 1.001] == 0.0)
    assert np.all(out[r + half < r_fold * 0.999] == 1.0)
    assert np.all((out[np.abs(r - r_fold) < half] < 1.0) | (r[np.abs(r - r_fold) < half] < r_fold))
    # without a field of view, the widest stays inside the fold
    assert np.tan(np.radians(widest_hfov_deg(info, 200, 200) / 2)) * np.sqrt(2) <= r_fold


def test_a_pinhole_at_the_size_asked_for_is_the_identity_bit_for_bit() -> None:
    info = camera("plumb_bob", [0, 0, 0, 0, 0], width=192, height=96, K=(90.0, 90.0, 95.5, 47.5))
    img = np.random.default_rng(0).integers(0, 256, (96, 192, 3), dtype=np.uint8)
    rect = Rectifier.for_camera(info, 192, 96)
    assert rect.identity and rect.virtual is info
    out = rect.apply(img)
    assert out is img and out.tobytes() == img.tobytes()
    frame = CameraFrame(7, "front", img, info, "rgb8")
    assert rect.frame(frame).image is img
    assert Rectifier.for_camera(info, 192, 96, hfov_deg(info)).identity
    # another field of view, size or any distortion is not
    assert not Rectifier.for_camera(info, 192, 96, 60.0).identity
    assert not Rectifier.for_camera(info, 96, 48).identity
    assert not Rectifier.for_camera(replace(info, distortion=np.array([1e-4, 0, 0, 0, 0])),
                                    192, 96).identity


@pytest.mark.parametrize("info, name", [(PLUMB_BOB, "initUndistortRectifyMap"),
                                        (EQUIDISTANT, "fisheye.initUndistortRectifyMap")])
def test_the_maps_are_computed_once(info: CameraInfo, name: str, monkeypatch) -> None:
    owner = cv2.fisheye if name.startswith("fisheye") else cv2
    attr = name.split(".")[-1]
    real = getattr(owner, attr)
    calls = []

    def counting(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(owner, attr, counting)
    rect = Rectifier.for_camera(info, 192, 96)
    img = np.zeros((info.height, info.width, 3), np.uint8)
    frame = CameraFrame(1, "front", img, info)
    for _ in range(3):
        assert rect.apply(img).shape == (96, 192, 3)
        assert rect.frame(frame).info is rect.virtual
    assert len(calls) == 1


def test_for_network_gives_the_trained_view_which_is_the_simulators_camera() -> None:
    """The shipped weights' view is the simulator's default camera, principal point included:
    its images pass through for_network untouched (no half-pixel resampling), and a lens camera
    is rectified onto exactly that K."""
    sim = load_sim_config()
    native = sim.camera(sim.resolve_cameras(None)[0]).info()
    assert (TRAINED_VIEW.width, TRAINED_VIEW.height) == (native.width, native.height)
    assert TRAINED_VIEW.hfov_deg == pytest.approx(hfov_deg(native), abs=1e-9)
    rect = Rectifier.for_network(native)
    assert rect.identity and rect.virtual is native
    lens = Rectifier.for_network(PLUMB_BOB)
    assert (lens.virtual.width, lens.virtual.height) == (TRAINED_VIEW.width, TRAINED_VIEW.height)
    np.testing.assert_allclose(lens.virtual.K, native.K, rtol=0, atol=1e-9)
    assert hfov_deg(lens.virtual) == pytest.approx(TRAINED_VIEW.hfov_deg, abs=1e-9)


def test_the_camera_preset_covers_the_network_view_and_a_narrow_lens_is_warned_once(caplog) -> None:
    """configs/sim/cameras/plumb_bob_720p.yaml fits the network's 2:1, 90 deg view without a
    black border; the same lens at 90 deg does not, and for_network says so once per camera."""
    preset = load_sim_config(None, {"cameras": [{"name": "front", "preset": "plumb_bob_720p"}]})
    info = preset.camera("front").info()
    with caplog.at_level(logging.WARNING, logger="da4ad.io.rectify"):
        rect = Rectifier.for_network(info)
    assert rect.outside_share == 0.0 and not caplog.records
    assert rect.apply(np.full((info.height, info.width), 255, np.uint8)).min() == 255
    narrow = load_sim_config(None, {"cameras": [{"name": "front", "preset": "plumb_bob_720p",
                                                 "hfov_deg": 90.0}]}).camera("front").info()
    with caplog.at_level(logging.WARNING, logger="da4ad.io.rectify"):
        rect = Rectifier.for_network(narrow)
        again = Rectifier.for_network(narrow)
    out = rect.apply(np.full((narrow.height, narrow.width), 255, np.uint8))
    black = float(np.mean(out < 255))
    assert 0.01 < rect.outside_share == again.outside_share
    assert black == pytest.approx(rect.outside_share, abs=0.01)
    # the barrel pulls the middle of the top and bottom edges in: there (the near road at the
    # bottom) the 16:9 image ends before the 2:1 view does
    assert np.all(out[[0, -1], 150:234] < 255) and np.all(out[20:-20, 20:-20] == 255)
    assert len(caplog.records) == 1
    assert re.fullmatch(r"camera front: \d+\.\d % of the network's 384x192, 90 deg view lies "
                        r"outside its 1280x720 image .*", caplog.records[0].getMessage())


def test_shrinking_averages_the_output_pixels_footprint_instead_of_aliasing() -> None:
    """A grating finer than the output's pixels (5 source px period, 4 source px per output
    px: above the output's Nyquist limit) is mostly averaged away; one bilinear lookup per
    pixel passes it nearly whole, folded into a false coarse pattern. Where the source is no
    denser than the output, one lookup per pixel is kept."""
    src = camera("plumb_bob", [0, 0, 0, 0, 0], width=768, height=384, K=(384.0, 384.0, 383.5, 191.5))
    u = np.arange(src.width)
    grating = np.repeat((127.5 + 120 * np.sin(2 * np.pi * u / 5.0))[None], src.height, 0)
    img = np.repeat(grating.round().astype(np.uint8)[..., None], 3, axis=2)
    rect = Rectifier.for_camera(src, 192, 96, 90.0)
    assert rect.supersample == 4 and not rect.identity
    plain = Rectifier.for_camera(src, 192, 96, 90.0, supersample=1)
    inner = (slice(4, -4), slice(4, -4))
    amplitude = img.std()
    assert rect.apply(img)[inner].std() < 0.3 * amplitude  # a 4-sample box: 0.25
    assert plain.apply(img)[inner].std() > 0.7 * amplitude  # aliased: 0.81 (a half-pixel lerp)
    # pixels coarser than the output's (upsampling): one lookup
    assert Rectifier.for_camera(src, 1536, 768, 90.0).supersample == 1
    # a barrel lens is densest on the axis: the factor is its density there, rounded up
    assert Rectifier.for_camera(PLUMB_BOB, 96, 48, 70.0).supersample == int(
        np.ceil(PLUMB_BOB.K[1, 1] / Rectifier.for_camera(PLUMB_BOB, 96, 48, 70.0).virtual.K[0, 0]))


def test_a_pinhole_half_a_pixel_off_centre_is_kept_as_it_is() -> None:
    """The (W/2, H/2) principal point of another convention is within half a pixel of the
    centre: resampling it would only blur it; its own K describes it exactly."""
    info = camera("plumb_bob", [0, 0, 0, 0, 0], width=384, height=192, K=(192.0, 192.0, 192.0, 96.0))
    assert Rectifier.for_network(info).identity
    assert Rectifier.for_network(replace(info, K=np.array([[192.01, 0, 192], [0, 192.01, 96],
                                                           [0, 0, 1.0]]))).identity
    assert not Rectifier.for_network(replace(info, K=np.array([[192.0, 0, 193.0], [0, 192.0, 96],
                                                               [0, 0, 1.0]]))).identity
    assert not Rectifier.for_network(replace(info, K=np.array([[196.0, 0, 191.5], [0, 196.0, 95.5],
                                                               [0, 0, 1.0]]))).identity


def test_bad_input_is_a_one_line_error_naming_the_camera() -> None:
    with pytest.raises(InputError, match="camera front: distortion_model 'kannala' is not "
                                         "supported .supported: plumb_bob, rational_polynomial, "
                                         "equidistant."):
        Rectifier.for_camera(replace(PLUMB_BOB, distortion_model="kannala"), 192, 96)
    with pytest.raises(InputError, match="camera front: equidistant distortion needs 4 "
                                         "coefficients, got 5"):
        Rectifier.for_camera(replace(PLUMB_BOB, distortion_model="equidistant"), 192, 96)
    rect = Rectifier.for_camera(PLUMB_BOB, 192, 96)
    with pytest.raises(InputError, match=r"camera front: image of shape \(96, 192, 3\) does not "
                                         "match its camera_info .320x180."):
        rect.apply(np.zeros((96, 192, 3), np.uint8))
    with pytest.raises(InputError, match="rectified size must be positive"):
        Rectifier.for_camera(PLUMB_BOB, 0, 96)
    with pytest.raises(InputError, match="supersample must be an integer in 1..4, got 5"):
        Rectifier(PLUMB_BOB, 192, 96, None, supersample=5)
    with pytest.raises(InputError, match="hfov_deg must be in"):
        Rectifier.for_camera(PLUMB_BOB, 192, 96, 180.0)
    with pytest.raises(InputError, match="optical axis does not land inside"):
        Rectifier.for_camera(camera("plumb_bob", [-0.1, 0, 0, 0, 0], K=(200, 200, -50, 90)), 64, 32)
    assert RM.MODELS == ("plumb_bob", "rational_polynomial", "equidistant")
