"""Camera lenses for the simulator: distortion models, the ray of every pixel, and the remap of an
ideal pinhole render into the distorted image.

The renderer rasterizes pinhole images only. A camera with a lens (``CameraInfo.distortion`` not all
zero) is rendered as an ideal pinhole camera (the *covering* pinhole: same optical frame, no
distortion, large enough to hold every ray the lens sees), then each output pixel is looked up in
that render at its ray: ``cv2.remap`` with maps computed once per camera from
``cv2.undistortPoints`` (``cv2.fisheye.undistortPoints`` for ``equidistant``) on the pixel grid.
Projection through the lens is ``cv2.projectPoints`` (``cv2.fisheye.projectPoints``), so a 3-D point
lands where OpenCV (and any ROS consumer of the CameraInfo) puts it.

Distortion models and coefficient order are ROS's (sensor_msgs/CameraInfo ``D``):
``plumb_bob`` (k1, k2, p1, p2, k3), ``rational_polynomial`` (k1, k2, p1, p2, k3, k4, k5, k6),
``equidistant`` (k1, k2, k3, k4; OpenCV's fisheye model). Pixel centres are at integer coordinates,
as in the renderer's projection convention.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from da4ad.io.errors import ConfigError
from da4ad.io.records import CameraInfo

LensModel = Literal["plumb_bob", "rational_polynomial", "equidistant"]
DISTORTION_SIZES: dict[str, int] = {"plumb_bob": 5, "rational_polynomial": 8, "equidistant": 4}

MAX_RAY_ANGLE_DEG = 80.0  # the covering pinhole render holds rays up to this angle per image axis
MAX_RENDER_PX = 8192  # largest covering pinhole render per edge (a GL texture limit everywhere)
MAX_RESIDUAL_PX = 0.01  # pixels: a ray that reprojects farther from its pixel means no inverse there
_ITERATIONS, _EPS = 100, 1e-12  # cv2.undistortPoints' stopping criteria


def check_distortion(model: str, coefficients: np.ndarray, what: str) -> np.ndarray:
    """The coefficients as float64 (N,) for ``model``; a ConfigError naming ``what`` otherwise."""
    if model not in DISTORTION_SIZES:
        raise ConfigError(f"{what}: distortion_model must be one of {sorted(DISTORTION_SIZES)}, got {model!r}")
    D = np.asarray(coefficients, dtype=np.float64).reshape(-1)
    if D.size != DISTORTION_SIZES[model]:
        raise ConfigError(f"{what}: {model} takes {DISTORTION_SIZES[model]} distortion coefficients "
                          f"(ROS D order), got {D.size}")
    if not np.isfinite(D).all():
        raise ConfigError(f"{what}: distortion coefficients must be finite, got {D.tolist()}")
    return D


def has_lens(info: CameraInfo) -> bool:
    """True when the camera has distortion (it then needs the covering render and the remap)."""
    return bool(np.any(np.asarray(info.distortion, dtype=np.float64) != 0.0))


def project_points(K: np.ndarray, D: np.ndarray, model: str, points: np.ndarray) -> np.ndarray:
    """(N, 2) pixel coordinates of optical-frame points (N, 3) (z > 0) through intrinsics K (3, 3)
    and the ``model`` distortion D."""
    P = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 1, 3))
    K = np.asarray(K, dtype=np.float64)
    D = np.asarray(D, dtype=np.float64).reshape(-1)
    zero = np.zeros(3)
    import cv2  # here, not at import: the sim config loads without OpenCV until a lens projects

    if model == "equidistant":
        uv, _ = cv2.fisheye.projectPoints(P, zero, zero, K, D)
    else:
        uv, _ = cv2.projectPoints(P, zero, zero, K, D)
    return uv.reshape(-1, 2)


def project(info: CameraInfo, points: np.ndarray) -> np.ndarray:
    """(N, 2) pixel coordinates of optical-frame points (N, 3) (z > 0) through the camera's lens."""
    return project_points(info.K, info.distortion, info.distortion_model, points)


def pixel_rays(info: CameraInfo) -> np.ndarray:
    """(H, W, 2) float64: the normalized undistorted coordinates (x/z, y/z) of the ray through each
    pixel centre. A ConfigError naming the camera where the lens has no inverse (its distortion
    folds over inside the image) or sees rays too far off axis for the covering pinhole render."""
    W, H = int(info.width), int(info.height)
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    uv = np.stack([u, v], -1).reshape(-1, 1, 2)
    K = np.asarray(info.K, dtype=np.float64)
    D = np.asarray(info.distortion, dtype=np.float64).reshape(-1)
    import cv2

    criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, _ITERATIONS, _EPS)
    if info.distortion_model == "equidistant":
        xy = cv2.fisheye.undistortPoints(uv, K, D, criteria=criteria)
    else:
        xy = cv2.undistortPoints(uv, K, D, criteria=criteria)
    xy = xy.reshape(-1, 2)
    limit = float(np.tan(np.radians(MAX_RAY_ANGLE_DEG)))
    if not np.isfinite(xy).all() or np.abs(xy).max() > limit:
        raise ConfigError(f"camera {info.name}: the lens sees rays more than {MAX_RAY_ANGLE_DEG:g} deg off "
                          f"axis (horizontally or vertically); a smaller field of view or weaker distortion")
    back = project(info, np.concatenate([xy, np.ones((len(xy), 1))], 1))
    worst = int(np.argmax(np.linalg.norm(back - uv.reshape(-1, 2), axis=1)))
    err = float(np.linalg.norm(back[worst] - uv.reshape(-1, 2)[worst]))
    if err > MAX_RESIDUAL_PX:
        raise ConfigError(f"camera {info.name}: the {info.distortion_model} distortion {D.tolist()} has no inverse at "
                          f"pixel (u, v) = ({worst % W}, {worst // W}) (reprojects {err:.2f} px off): the lens "
                          f"folds over inside the image; weaker distortion or a smaller image")
    return xy.reshape(H, W, 2)


def fx_for_hfov(width: int, hfov_deg: float, model: str, distortion: np.ndarray) -> float:
    """The focal length (pixels) that gives a horizontal field of view of ``hfov_deg`` between the
    rays through the left and right image edges (u = -0.5 and u = width - 0.5 around the centre
    (width - 1) / 2) of the middle row, through the lens."""
    t = float(np.tan(np.radians(hfov_deg) / 2))
    xd = project_points(np.eye(3), distortion, model, np.array([[-t, 0.0, 1.0], [t, 0.0, 1.0]]))[:, 0]
    span = float(xd[1] - xd[0])
    if not span > 0.0:
        raise ConfigError(f"hfov_deg {hfov_deg:g}: the lens maps the image edges onto each other; "
                          f"weaker distortion or a smaller field of view")
    return float(width) / span


@dataclass(frozen=True)
class LensMap:
    """A distorted camera's output pixels looked up in its covering pinhole render.

    ``pinhole``: the CameraInfo to render (same name, frame and mounting, zero distortion);
    ``map_x``, ``map_y``: (H, W) float32 pinhole pixel coordinates of each output pixel's ray;
    ``falloff``: (H, W, 1) float32, 1 - cos^4 of each output pixel's field angle (vignetting)."""

    camera: CameraInfo
    pinhole: CameraInfo
    map_x: np.ndarray
    map_y: np.ndarray
    falloff: np.ndarray

    def apply(self, image: np.ndarray, interpolation: int = 1) -> np.ndarray:
        """The pinhole render (its size, any channels) resampled into the camera's image
        (``interpolation``: an OpenCV flag, 1 = cv2.INTER_LINEAR)."""
        import cv2

        return cv2.remap(image, self.map_x, self.map_y, interpolation, borderMode=cv2.BORDER_REPLICATE)


def lens_map(info: CameraInfo, scale: float = 1.0, margin_px: int = 2) -> LensMap:
    """The covering pinhole of a distorted camera and the remap tables into it. The pinhole has the
    camera's fx, fy times ``scale`` (pixel density at the image centre) and holds every pixel's
    ray with ``margin_px`` pixels to spare (the bilinear lookup's neighbours)."""
    if not scale > 0:
        raise ConfigError(f"camera {info.name}: lens render scale must be > 0, got {scale}")
    rays = pixel_rays(info)
    K = np.asarray(info.K, dtype=np.float64)
    fx, fy = K[0, 0] * scale, K[1, 1] * scale
    lo, hi = rays.reshape(-1, 2).min(0), rays.reshape(-1, 2).max(0)
    cx = margin_px - lo[0] * fx
    cy = margin_px - lo[1] * fy
    W = int(np.ceil(cx + hi[0] * fx)) + margin_px + 1
    H = int(np.ceil(cy + hi[1] * fy)) + margin_px + 1
    if max(W, H) > MAX_RENDER_PX:
        raise ConfigError(f"camera {info.name}: its covering pinhole render would be {W} x {H} px (at most "
                          f"{MAX_RENDER_PX} per edge); a smaller lens render scale or field of view")
    Kp = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    pinhole = CameraInfo(info.name, W, H, Kp, np.asarray(info.T_body_camera, float), np.zeros(5),
                         info.frame_id, "plumb_bob")
    map_x = (rays[..., 0] * fx + cx).astype(np.float32)
    map_y = (rays[..., 1] * fy + cy).astype(np.float32)
    r2 = (rays ** 2).sum(-1)
    falloff = (1.0 - 1.0 / (1.0 + r2) ** 2).astype(np.float32)[..., None]
    return LensMap(info, pinhole, map_x, map_y, falloff)
