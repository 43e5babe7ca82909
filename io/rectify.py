"""Rectification of a camera into a virtual pinhole: the view the network was trained on.

A :class:`Rectifier` is built once per camera from its CameraInfo (K, ``distortion_model``
``plumb_bob`` / ``rational_polynomial`` / ``equidistant``, D, size) and a requested output
size and horizontal field of view. The virtual camera is a pinhole without distortion, square
pixels (fx = fy) and the principal point at (width / 2, height / 2) (the simulator's convention,
``sim.render.camera_info``); it keeps the source's name, frame id and mounting (no rotation: the
optical axis stays where it is). The remap tables are computed once, by OpenCV
(``cv2.initUndistortRectifyMap``, or ``cv2.fisheye.initUndistortRectifyMap`` for
``equidistant``), as float maps converted to OpenCV's fixed-point form (``cv2.convertMaps``,
1/32 pixel steps) for a faster bilinear ``cv2.remap``.

Field of view. Given (``hfov_deg``), the virtual camera has exactly it, and output pixels whose
ray falls outside the source image are black. Not given, it is the widest horizontal field of view
for which every output pixel's ray lands inside the source image (no black border anywhere):
found by bisection on the half-angle, testing the output image's border pixels and a coarse
interior grid projected through the lens model (``cv2.projectPoints`` /
``cv2.fisheye.projectPoints``). OpenCV's own ``getOptimalNewCameraMatrix(alpha=0)`` answers a
different question (the same size, an off-centre principal point, fx != fy), hence the search.

Lens models fold back: past some field angle the radial part of a strong barrel distortion
(``k1 < 0``) maps rays further out to pixels further in, which would paint a mirrored ghost of
the image into the border. The radius where the radial part stops increasing is found from the
model (sampled with the same OpenCV projection, tangential terms left out), and rays beyond it
count as outside the source image: black with a given field of view, out of the search without.

Identity. A camera without distortion whose size is the one asked for (and whose field of view is
the one asked for, when one is) already is the pinhole asked for: the Rectifier keeps its
CameraInfo as ``virtual`` and ``apply`` returns the image itself, bit for bit.

The network's input: :data:`TRAINED_VIEW` is the view of the shipped weights (they were trained on
the simulator's default camera, ``configs/sim/default.yaml``); :meth:`Rectifier.for_network`
rectifies a camera into it.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from .errors import InputError
from .records import CameraFrame, CameraInfo

MODELS = ("plumb_bob", "rational_polynomial", "equidistant")
_LENGTHS = {"plumb_bob": (5,), "rational_polynomial": (8,), "equidistant": (4,)}
_FOLD_SAMPLES = 20_000  # field angles sampled from 0 to MAX_HALF_ANGLE_DEG for the fold radius
MAX_HALF_ANGLE_DEG = 89.5  # deg: a pinhole's half field of view stays below 90
_GRID_STEP = 16  # px: the interior grid the field-of-view search tests beside the border
_BISECTIONS = 40
_EDGE_MARGIN_PX = 1.0 / 16  # px: clear of the edge by more than a fixed-point map step (1/32)


@dataclass(frozen=True, slots=True)
class NetworkView:
    """The image a network takes: width, height (px) and horizontal field of view (deg) of a
    pinhole with square pixels and the principal point at the image centre."""

    width: int
    height: int
    hfov_deg: float


# The simulator's default camera (configs/sim/default.yaml: 384 x 192 px, fx = 192 px, so
# hfov = 2 atan(192 / 192)), on which the shipped weights were trained (tests check the two agree).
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
    """The horizontal field of view (deg) of a pinhole CameraInfo: both edges from its cx."""
    K = _intrinsics(info)
    left = np.arctan(K[0, 2] / K[0, 0])
    right = np.arctan((info.width - K[0, 2]) / K[0, 0])
    return float(np.degrees(left + right))


def pinhole_K(width: int, height: int, hfov: float) -> np.ndarray:
    """K (3, 3) of the virtual pinhole: fx = fy from the field of view (deg), centre (W/2, H/2)."""
    f = (width / 2.0) / np.tan(np.radians(hfov) / 2.0)
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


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
    """(N, 2) pixel centres: the whole border and a coarse interior grid."""
    u = np.arange(width, dtype=np.float64)
    v = np.arange(height, dtype=np.float64)
    border = np.concatenate([np.column_stack([u, np.zeros_like(u)]),
                             np.column_stack([u, np.full_like(u, height - 1)]),
                             np.column_stack([np.zeros_like(v), v]),
                             np.column_stack([np.full_like(v, width - 1), v])])
    gu, gv = np.meshgrid(u[::_GRID_STEP], v[::_GRID_STEP])
    return np.concatenate([border, np.column_stack([gu.ravel(), gv.ravel()])])


def widest_hfov_deg(info: CameraInfo, width: int, height: int) -> float:
    """The widest horizontal field of view (deg) of a ``width`` x ``height`` virtual pinhole
    whose every pixel's ray lands inside the camera's image (see the module docstring)."""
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
    :meth:`for_camera` or :meth:`for_network`; ``apply`` remaps images of that camera."""

    def __init__(self, source: CameraInfo, width: int, height: int,
                 hfov: float | None = None) -> None:
        if int(width) != width or int(height) != height or width <= 0 or height <= 0:
            raise InputError(f"camera {source.name}: rectified size must be positive integers, "
                             f"got {width}x{height}")
        if hfov is not None and not 0.0 < hfov < 2.0 * MAX_HALF_ANGLE_DEG:
            raise InputError(f"camera {source.name}: hfov_deg must be in (0, "
                             f"{2.0 * MAX_HALF_ANGLE_DEG:g}), got {hfov}")
        width, height = int(width), int(height)
        lens = _Lens(source)
        self.source = source
        self.identity = (not lens.distorted and (source.width, source.height) == (width, height)
                         and (hfov is None or abs(hfov_deg(source) - hfov) < 1e-6))
        self._maps: tuple[np.ndarray, np.ndarray] | None = None
        if self.identity:
            self.virtual = source
            return
        hfov = widest_hfov_deg(source, width, height) if hfov is None else float(hfov)
        K = pinhole_K(width, height, hfov)
        self.virtual = replace(source, width=width, height=height, K=K, distortion=np.zeros(5),
                               distortion_model="plumb_bob")
        self._maps = self._build_maps(lens, K, width, height)

    @staticmethod
    def _build_maps(lens: _Lens, K: np.ndarray, width: int, height: int
                    ) -> tuple[np.ndarray, np.ndarray]:
        init = (cv2.fisheye.initUndistortRectifyMap if lens.model == "equidistant"
                else cv2.initUndistortRectifyMap)
        mx, my = init(lens.K, lens.D, np.eye(3), K, (width, height), cv2.CV_32FC1)
        if np.isfinite(lens.fold_radius):  # rays past the fold: outside the source image
            u, v = np.meshgrid(np.arange(width), np.arange(height))
            past = np.hypot((u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]) >= lens.fold_radius
            mx[past] = -1.0
            my[past] = -1.0
        return cv2.convertMaps(mx, my, cv2.CV_16SC2)

    @classmethod
    def for_camera(cls, info: CameraInfo, width: int, height: int,
                   hfov_deg: float | None = None) -> "Rectifier":
        """Rectify ``info`` into a ``width`` x ``height`` pinhole with ``hfov_deg`` (deg; None:
        the widest without black borders)."""
        return cls(info, width, height, hfov_deg)

    @classmethod
    def for_network(cls, info: CameraInfo, view: NetworkView = TRAINED_VIEW) -> "Rectifier":
        """Rectify ``info`` into the view a network takes (default: the shipped weights')."""
        return cls(info, view.width, view.height, view.hfov_deg)

    def apply(self, image: np.ndarray) -> np.ndarray:
        """The image (H, W) or (H, W, C) of the source camera, remapped (bilinear; black where
        the source has nothing); the image itself when ``identity``."""
        shape = np.shape(image)
        if len(shape) not in (2, 3) or tuple(shape[:2]) != (self.source.height,
                                                           self.source.width):
            raise InputError(f"camera {self.source.name}: image of shape {shape} does not match "
                             f"its camera_info ({self.source.width}x{self.source.height})")
        if self._maps is None:
            return image
        return cv2.remap(np.ascontiguousarray(image), self._maps[0], self._maps[1],
                         cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    def frame(self, frame: CameraFrame) -> CameraFrame:
        """The frame rectified, carrying the virtual CameraInfo."""
        if self.identity:
            return replace(frame, info=self.virtual)
        return replace(frame, image=self.apply(frame.image), info=self.virtual)
