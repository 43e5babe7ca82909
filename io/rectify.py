"""Rectification of a camera into a virtual pinhole: the view the network was trained on.

A :class:`Rectifier` is built once per camera from its CameraInfo (K, ``distortion_model``
``plumb_bob`` / ``rational_polynomial`` / ``equidistant``, D, size) and a requested output
size and horizontal field of view. The virtual camera is a pinhole without distortion, square
pixels (fx = fy) and the principal point at the image centre, ((width - 1) / 2, (height - 1) / 2):
pixel centres on integers, the image spanning -0.5 to width - 0.5, as OpenCV, ROS and the
simulator's renderer and camera configs (``sim.config.CameraConfig``) place them; it keeps the
source's name, frame id and mounting (no rotation: the optical axis stays where it is). The
remap tables are computed once, by OpenCV (``cv2.initUndistortRectifyMap``, or
``cv2.fisheye.initUndistortRectifyMap`` for ``equidistant``), as float maps converted to
OpenCV's fixed-point form (``cv2.convertMaps``, 1/32 pixel steps) for a faster bilinear
``cv2.remap``.

Band limit. Shrinking a sharp image with one bilinear lookup per output pixel aliases: detail finer
than the output's pixels folds into false texture, which the network never saw (the simulator
renders the network's size directly, its textures mipmapped). Where the source has more than one
pixel per output pixel, the remap therefore samples an N x N finer grid of each output pixel (the
virtual camera at N times the size) and ``cv2.resize`` with ``INTER_AREA`` averages each N x N
block (a box filter of the output pixel's footprint; bench/rectify_quality.py compares this with
pre-shrinking the source against the simulator's own render). N (``supersample``) is the source's
largest linear pixel density per output pixel over the view, rounded up, at most
:data:`MAX_SUPERSAMPLE`: barrel lenses are densest on the axis, pincushion ones at the edges; the
density is measured through the lens model from pixel-sized steps of the output rays.

Field of view. Given (``hfov_deg``), the virtual camera has exactly it (edge to edge of the
image), and output pixels whose footprint falls outside the source image are black (in part, at
the border's edge); ``outside_share`` is the share of output pixels not fully covered, and
:meth:`Rectifier.for_network` logs a warning once per camera when it is not zero. Not given, it
is the widest horizontal field of view for which every output pixel's whole footprint lands
inside the source image (no black border anywhere): found by bisection on the half-angle,
testing the output image's outer edge and a coarse interior grid projected through the lens
model (``cv2.projectPoints`` / ``cv2.fisheye.projectPoints``). OpenCV's own
``getOptimalNewCameraMatrix(alpha=0)`` answers a different question (the same size, an
off-centre principal point, fx != fy), hence the search.

Lens models fold back: past some field angle the radial part of a strong barrel distortion
(``k1 < 0``) maps rays further out to pixels further in, which would paint a mirrored ghost of
the image into the border. The radius where the radial part stops increasing is found from the
model (sampled with the same OpenCV projection, tangential terms left out), and rays beyond it
count as outside the source image: black with a given field of view, out of the search without.

Identity. A camera without distortion whose size is the one asked for (and, when a field of view
is asked for, whose fx and fy are its focal length within :data:`FOCAL_TOLERANCE` and whose
principal point is within half a pixel of the image centre) already is the pinhole asked for: the
Rectifier keeps its CameraInfo as ``virtual`` and ``apply`` returns the image itself, bit for bit.
Resampling such an image would only blur it (a half-pixel bilinear shift is a low-pass filter),
while its own K describes it exactly.

The network's input: :data:`TRAINED_VIEW` is the view of the shipped weights (they were trained on
the simulator's default camera, ``sim.config.CameraConfig``'s defaults);
:meth:`Rectifier.for_network` rectifies a camera into it.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, replace

import cv2
import numpy as np

from .errors import InputError
from .records import CameraFrame, CameraInfo

log = logging.getLogger(__name__)

MODELS = ("plumb_bob", "rational_polynomial", "equidistant")
_LENGTHS = {"plumb_bob": (5,), "rational_polynomial": (8,), "equidistant": (4,)}
_FOLD_SAMPLES = 20_000  # field angles sampled from 0 to MAX_HALF_ANGLE_DEG for the fold radius
MAX_HALF_ANGLE_DEG = 89.5  # deg: a pinhole's half field of view stays below 90
_GRID_STEP = 16  # px: the interior grid the field-of-view search tests beside the border
_BISECTIONS = 40
_EDGE_MARGIN_PX = 1.0 / 16  # px: clear of the edge by more than a fixed-point map step (1/32)
MAX_SUPERSAMPLE = 4  # the finest sub-grid per output pixel edge (N x N samples averaged)
FOCAL_TOLERANCE = 2e-4  # relative: a pinhole this close to the focal length asked for is kept
_DENSITY_GRID = 9  # output rays per image edge at which the source's pixel density is measured
_WARNED: set[tuple] = set()  # cameras whose black border for_network has logged


@dataclass(frozen=True, slots=True)
class NetworkView:
    """The image a network takes: width, height (px) and horizontal field of view (deg, edge to
    edge) of a pinhole with square pixels and the principal point at the image centre
    ((width - 1) / 2, (height - 1) / 2)."""

    width: int
    height: int
    hfov_deg: float


# The simulator's default camera (sim.config.CameraConfig: 384 x 192 px, fx = 192 px, centre
# (191.5, 95.5), so hfov = 2 atan(192 / 192)), on which the shipped weights were trained (tests
# check the two agree).
TRAINED_VIEW = NetworkView(384, 192, 90.0)


def distortion_model(info: CameraInfo) -> str:
    """The CameraInfo's lens model, checked against :data:`MODELS`."""
    model = info.distortion_model or "plumb_bob"
    if model not in MODELS:
        raise InputError(f"camera {info.name}: distortion_model {model!r} is not supported "
                         f"(supported: {', '.join(MODELS)})")
    return model


def _coefficients(info: CameraInfo, model: str) -> np.ndarray:
    """D as float64 of the model's length (an empty D: no distortion)."""
    D = np.asarray(info.distortion, dtype=np.float64).ravel()
    want = _LENGTHS[model]
    if D.size == 0:
        return np.zeros(want[0])
    if D.size not in want:
        raise InputError(f"camera {info.name}: {model} distortion needs {want[0]} coefficients, "
                         f"got {D.size}")
    if not np.all(np.isfinite(D)):
        raise InputError(f"camera {info.name}: distortion coefficients are not finite")
    return D


def _intrinsics(info: CameraInfo) -> np.ndarray:
    K = np.asarray(info.K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(f"camera {info.name}: K must be a finite (3, 3) matrix with fx, fy > 0")
    if info.width <= 0 or info.height <= 0:
        raise InputError(f"camera {info.name}: width and height must be positive, got "
                         f"{info.width}x{info.height}")
    return K


def hfov_deg(info: CameraInfo) -> float:
    """The horizontal field of view (deg) of a pinhole CameraInfo: between the image's edges
    (u = -0.5 and u = width - 0.5, pixel centres on integers) seen from its cx."""
    K = _intrinsics(info)
    left = np.arctan((K[0, 2] + 0.5) / K[0, 0])
    right = np.arctan((info.width - 0.5 - K[0, 2]) / K[0, 0])
    return float(np.degrees(left + right))


def focal_px(width: int, hfov: float) -> float:
    """The focal length (px) of a centred pinhole ``width`` px wide with ``hfov`` (deg)."""
    return float((width / 2.0) / np.tan(np.radians(hfov) / 2.0))


def pinhole_K(width: int, height: int, hfov: float) -> np.ndarray:
    """K (3, 3) of the virtual pinhole: fx = fy from the field of view (deg), centre
    ((W - 1) / 2, (H - 1) / 2)."""
    f = focal_px(width, hfov)
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def _is_view(info: CameraInfo, width: int, height: int, hfov: float | None) -> bool:
    """The undistorted ``info`` already is the pinhole asked for (module docstring: Identity)."""
    if (info.width, info.height) != (width, height):
        return False
    if hfov is None:
        return True
    K = _intrinsics(info)
    f = focal_px(width, hfov)
    return bool(abs(K[0, 0] - f) <= FOCAL_TOLERANCE * f and abs(K[1, 1] - f) <= FOCAL_TOLERANCE * f
                and K[0, 1] == 0.0 and abs(K[0, 2] - (width - 1) / 2.0) <= 0.5
                and abs(K[1, 2] - (height - 1) / 2.0) <= 0.5)


class _Lens:
    """The source camera's forward model: rays (x/z, y/z) -> source pixels, and its fold."""

    def __init__(self, info: CameraInfo) -> None:
        self.info = info
        self.model = distortion_model(info)
        self.K = _intrinsics(info)
        self.D = _coefficients(info, self.model)
        self.fold_radius = self._fold_radius()

    @property
    def distorted(self) -> bool:
        return bool(np.any(self.D != 0.0))

    def project(self, rays: np.ndarray, D: np.ndarray | None = None) -> np.ndarray:
        """(N, 2) normalized rays -> (N, 2) source pixels (through OpenCV's model)."""
        D = self.D if D is None else D
        pts = np.column_stack([rays, np.ones(len(rays))]).reshape(-1, 1, 3)
        zero = np.zeros(3)
        if self.model == "equidistant":
            px, _ = cv2.fisheye.projectPoints(pts, zero, zero, self.K, D)
        else:
            px, _ = cv2.projectPoints(pts, zero, zero, self.K, D)
        return px.reshape(-1, 2)

    def _fold_radius(self) -> float:
        """The ray radius (tan of the field angle) where the radial part of the distortion stops
        increasing; inf when it increases up to MAX_HALF_ANGLE_DEG."""
        if not self.distorted:
            return float("inf")
        angles = np.radians(np.linspace(0.0, MAX_HALF_ANGLE_DEG, _FOLD_SAMPLES))
        r = np.tan(angles)
        radial = self.D.copy()
        if self.model != "equidistant":
            radial[2:4] = 0.0  # p1, p2: tangential
        u = self.project(np.column_stack([r, np.zeros_like(r)]), radial)[:, 0]
        falling = np.flatnonzero(np.diff(u) <= 0.0)
        return float("inf") if falling.size == 0 else float(r[falling[0]])

    def inside(self, rays: np.ndarray) -> np.ndarray:
        """Which rays land inside the source image (bilinear needs both neighbours: within
        [0, W-1] by a margin) and before the fold."""
        ok = np.hypot(rays[:, 0], rays[:, 1]) < self.fold_radius
        px = self.project(rays)
        m = _EDGE_MARGIN_PX
        ok &= np.all(np.isfinite(px), axis=1)
        ok &= (px[:, 0] >= m) & (px[:, 0] <= self.info.width - 1 - m)
        ok &= (px[:, 1] >= m) & (px[:, 1] <= self.info.height - 1 - m)
        return ok


def _test_pixels(width: int, height: int) -> np.ndarray:
    """(N, 2) image points: the image's outer edge (pixel footprints' outer sides, every half
    pixel) and a coarse interior grid of pixel centres."""
    u = np.arange(-0.5, width, 0.5)
    v = np.arange(-0.5, height, 0.5)
    border = np.concatenate([np.column_stack([u, np.full_like(u, -0.5)]),
                             np.column_stack([u, np.full_like(u, height - 0.5)]),
                             np.column_stack([np.full_like(v, -0.5), v]),
                             np.column_stack([np.full_like(v, width - 0.5), v])])
    gu, gv = np.meshgrid(np.arange(0, width, _GRID_STEP, dtype=np.float64),
                         np.arange(0, height, _GRID_STEP, dtype=np.float64))
    return np.concatenate([border, np.column_stack([gu.ravel(), gv.ravel()])])


def source_density(lens: "_Lens", K: np.ndarray, width: int, height: int) -> float:
    """The largest linear density of source pixels per output pixel over the virtual view (K,
    width x height): source distance covered by one-pixel steps along u and v of the output,
    on a grid of output points before the fold; 0 when none lands in the source."""
    u, v = np.meshgrid(np.linspace(0.0, width - 1.0, _DENSITY_GRID),
                       np.linspace(0.0, height - 1.0, _DENSITY_GRID))
    base = np.column_stack([u.ravel(), v.ravel()])
    rays = [(base + step - K[:2, 2]) / np.diag(K)[:2] for step in ([0.0, 0.0], [0.5, 0.0], [0.0, 0.5])]
    keep = lens.inside(rays[0])
    if not keep.any():
        return 0.0
    px = [lens.project(r[keep]) for r in rays]
    du = np.linalg.norm(px[1] - px[0], axis=1) * 2.0
    dv = np.linalg.norm(px[2] - px[0], axis=1) * 2.0
    return float(max(du.max(), dv.max()))


def widest_hfov_deg(info: CameraInfo, width: int, height: int) -> float:
    """The widest horizontal field of view (deg) of a ``width`` x ``height`` virtual pinhole
    whose every pixel's whole footprint lands inside the camera's image (see the module
    docstring)."""
    lens = _Lens(info)
    pixels = _test_pixels(width, height)

    def fits(half_deg: float) -> bool:
        K = pinhole_K(width, height, 2.0 * half_deg)
        rays = (pixels - K[:2, 2]) / K[0, 0]
        return bool(lens.inside(rays).all())

    lo, hi = 1e-3, MAX_HALF_ANGLE_DEG
    if not fits(lo):
        raise InputError(f"camera {info.name}: the optical axis does not land inside its "
                         f"{info.width}x{info.height} image (principal point "
                         f"{lens.K[0, 2]:g}, {lens.K[1, 2]:g})")
    if fits(hi):
        return 2.0 * hi
    for _ in range(_BISECTIONS):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if fits(mid) else (lo, mid)
    return 2.0 * lo


class Rectifier:
    """One camera rectified into a virtual pinhole (module docstring). Build it with
    :meth:`for_camera` or :meth:`for_network`; ``apply`` remaps images of that camera.

    ``supersample``: samples per output pixel edge (None: from the source's pixel density, see
    the module docstring; 1: one bilinear lookup per output pixel). After construction
    ``supersample`` holds the factor used and ``outside_share`` the share of output pixels
    (at least in part) outside the source image (0 for the identity)."""

    def __init__(self, source: CameraInfo, width: int, height: int,
                 hfov: float | None = None, supersample: int | None = None) -> None:
        if int(width) != width or int(height) != height or width <= 0 or height <= 0:
            raise InputError(f"camera {source.name}: rectified size must be positive integers, "
                             f"got {width}x{height}")
        if hfov is not None and not 0.0 < hfov < 2.0 * MAX_HALF_ANGLE_DEG:
            raise InputError(f"camera {source.name}: hfov_deg must be in (0, "
                             f"{2.0 * MAX_HALF_ANGLE_DEG:g}), got {hfov}")
        if supersample is not None and (int(supersample) != supersample
                                        or not 1 <= supersample <= MAX_SUPERSAMPLE):
            raise InputError(f"camera {source.name}: supersample must be an integer in 1.."
                             f"{MAX_SUPERSAMPLE}, got {supersample}")
        width, height = int(width), int(height)
        lens = _Lens(source)
        self.source = source
        self.identity = not lens.distorted and _is_view(source, width, height, hfov)
        self._maps: tuple[np.ndarray, np.ndarray] | None = None
        self.supersample = 1
        self.outside_share = 0.0
        if self.identity:
            self.virtual = source
            return
        hfov = widest_hfov_deg(source, width, height) if hfov is None else float(hfov)
        K = pinhole_K(width, height, hfov)
        self.virtual = replace(source, width=width, height=height, K=K, distortion=np.zeros(5),
                               distortion_model="plumb_bob")
        if supersample is None:
            density = source_density(lens, K, width, height)
            supersample = min(MAX_SUPERSAMPLE, max(1, math.ceil(density - 1e-6)))
        self.supersample = int(supersample)
        self._maps, self.outside_share = self._build_maps(lens, K, width, height, self.supersample)

    @staticmethod
    def _build_maps(lens: _Lens, K: np.ndarray, width: int, height: int, n: int
                    ) -> tuple[tuple[np.ndarray, np.ndarray], float]:
        """The fixed-point maps onto the n x n finer grid of the output (the virtual camera at
        n times the size: pixel centres (u + (2k + 1) / (2n) - 0.5)) and the share of output
        pixels with a sample outside the source image."""
        Kn = K.copy()
        Kn[:2, :2] *= n
        Kn[:2, 2] = (K[:2, 2] + 0.5) * n - 0.5
        init = (cv2.fisheye.initUndistortRectifyMap if lens.model == "equidistant"
                else cv2.initUndistortRectifyMap)
        mx, my = init(lens.K, lens.D, np.eye(3), Kn, (width * n, height * n), cv2.CV_32FC1)
        if np.isfinite(lens.fold_radius):  # rays past the fold: outside the source image
            u, v = np.meshgrid(np.arange(width * n), np.arange(height * n))
            past = np.hypot((u - Kn[0, 2]) / Kn[0, 0], (v - Kn[1, 2]) / Kn[1, 1]) >= lens.fold_radius
            mx[past] = -1.0
            my[past] = -1.0
        W, H = lens.info.width, lens.info.height
        covered = (mx >= 0.0) & (mx <= W - 1) & (my >= 0.0) & (my <= H - 1)
        whole = covered.reshape(height, n, width, n).all(axis=(1, 3))
        return cv2.convertMaps(mx, my, cv2.CV_16SC2), float(1.0 - whole.mean())

    @classmethod
    def for_camera(cls, info: CameraInfo, width: int, height: int,
                   hfov_deg: float | None = None, supersample: int | None = None) -> "Rectifier":
        """Rectify ``info`` into a ``width`` x ``height`` pinhole with ``hfov_deg`` (deg; None:
        the widest without black borders); ``supersample`` as in the class docstring."""
        return cls(info, width, height, hfov_deg, supersample)

    @classmethod
    def for_network(cls, info: CameraInfo, view: NetworkView = TRAINED_VIEW) -> "Rectifier":
        """Rectify ``info`` into the view a network takes (default: the shipped weights'); logs a
        warning, once per camera calibration, when part of that view lies outside the camera's
        image (black after rectification, where the network saw scene in training)."""
        rect = cls(info, view.width, view.height, view.hfov_deg)
        if rect.outside_share > 0.0:
            key = (info.name, info.width, info.height, info.distortion_model,
                   np.asarray(info.K, float).tobytes(), np.asarray(info.distortion, float).tobytes(), view)
            if key not in _WARNED:
                _WARNED.add(key)
                log.warning("camera %s: %.1f %% of the network's %dx%d, %g deg view lies outside its "
                            "%dx%d image (black after rectification; widest view without a black "
                            "border %.1f deg): a lens with a wider field of view fits it",
                            info.name, 100.0 * rect.outside_share, view.width, view.height,
                            view.hfov_deg, info.width, info.height,
                            widest_hfov_deg(info, view.width, view.height))
        return rect

    def apply(self, image: np.ndarray) -> np.ndarray:
        """The image (H, W) or (H, W, C) of the source camera, remapped (bilinear onto the
        supersampled grid, then its N x N blocks averaged; black where the source has nothing);
        the image itself when ``identity``."""
        shape = np.shape(image)
        if len(shape) not in (2, 3) or tuple(shape[:2]) != (self.source.height,
                                                           self.source.width):
            raise InputError(f"camera {self.source.name}: image of shape {shape} does not match "
                             f"its camera_info ({self.source.width}x{self.source.height})")
        if self._maps is None:
            return image
        out = cv2.remap(np.ascontiguousarray(image), self._maps[0], self._maps[1],
                        cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        if self.supersample > 1:
            out = cv2.resize(out, (self.virtual.width, self.virtual.height),
                             interpolation=cv2.INTER_AREA)
        return out

    def frame(self, frame: CameraFrame) -> CameraFrame:
        """The frame rectified, carrying the virtual CameraInfo."""
        if self.identity:
            return replace(frame, info=self.virtual)
        return replace(frame, image=self.apply(frame.image), info=self.virtual)
