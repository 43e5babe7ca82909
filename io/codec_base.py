"""What the ROS 2 and Foxglove codecs share: stamp and array checks, small geometry, the
decode context, and the record builders both message families use.

Conventions at the log boundary:
- Header stamp = record ``stamp_ns`` (int ns); on reading, a zero stamp is replaced by the MCAP
  log time (foreign drivers leave stamps empty) except for transforms.
- Cameras: on reading, the camera name is the frame_id without its ``camera_`` prefix (the whole
  frame_id when it has none).
- GNSS: an unknown NavSatFix covariance (type 0) reads back as NaN (3, 3); the type is kept
  (GnssFix.covariance_type).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any, Callable

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from .errors import InputError
from .geodesy import Datum, geodetic_to_enu
from .records import CameraFrame, CameraInfo, GnssFix, StaticTransform

log = logging.getLogger(__name__)

NS = 1_000_000_000
MAX_STAMP_NS = (2**31) * NS - 1  # builtin_interfaces/Time.sec is int32
WORLD_FRAME = "map"
BODY_FRAME = "base_link"
CAMERA_PREFIX = "camera_"


@dataclass(frozen=True, slots=True)
class Diagnostic:
    """One diagnostic_msgs/DiagnosticStatus. level: 0 OK, 1 WARN, 2 ERROR, 3 STALE."""

    stamp_ns: int
    name: str
    level: int
    message: str
    values: dict[str, str]
    hardware_id: str = ""


def check_stamp(stamp_ns: int, what: str) -> int:
    """An int ns stamp that ROS Time and MCAP log time can both hold, else InputError."""
    if isinstance(stamp_ns, (bool, float)) or not isinstance(stamp_ns, (int, np.integer)):
        raise InputError(f"{what}: stamp_ns must be an int (ns), got {type(stamp_ns).__name__}")
    value = int(stamp_ns)
    if not 0 <= value <= MAX_STAMP_NS:
        raise InputError(f"{what}: stamp_ns must be in [0, {MAX_STAMP_NS}] ns, got {value}")
    return value


def as_vector(value: Any, n: int, what: str, dtype: Any = np.float64) -> np.ndarray:
    """``value`` as a flat (n,) array of ``dtype``, else InputError naming ``what``."""
    try:
        arr = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError):
        raise InputError(f"{what}: expected {n} numbers, got {type(value).__name__}") from None
    if arr.size != n:
        raise InputError(f"{what}: expected {n} values, got shape {arr.shape}")
    return arr.reshape(n)


def as_unit_quaternion(q: Any, what: str) -> np.ndarray:
    """(4,) quaternion (x, y, z, w) of norm 1 within 1e-6, else InputError. Not renormalized,
    so it round-trips bit for bit."""
    arr = as_vector(q, 4, what)
    norm = float(np.linalg.norm(arr))
    if not abs(norm - 1.0) < 1e-6:
        raise InputError(f"{what}: expected a unit quaternion (x, y, z, w), norm is {norm:.6g}")
    return arr


def as_rigid(T: Any, what: str) -> np.ndarray:
    """(4, 4) rigid transform (orthonormal rotation, det +1, last row 0 0 0 1), else InputError."""
    arr = np.asarray(T, dtype=np.float64)
    if arr.shape != (4, 4):
        raise InputError(f"{what}: expected a (4, 4) transform, got shape {arr.shape}")
    R = arr[:3, :3]
    if (not np.all(np.isfinite(arr)) or not np.allclose(arr[3], [0, 0, 0, 1], atol=1e-9)
            or not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0):
        raise InputError(f"{what}: not a rigid transform (rotation must be orthonormal with "
                         "det +1, last row 0 0 0 1)")
    return arr


# sensor_msgs/CameraInfo distortion models -> number of D coefficients
DISTORTION_SIZES: dict[str, int] = {"plumb_bob": 5, "rational_polynomial": 8, "equidistant": 4}


def check_distortion(model: str, coefficients: Any, what: str,
                     error: type[Exception] = ValueError) -> np.ndarray:
    """D as a finite float64 (n,) array for ``model`` (see :data:`DISTORTION_SIZES`), else
    ``error`` naming ``what``. An empty D means no distortion (zeros of the model's length),
    as camera drivers write it for an ideal lens."""
    if model not in DISTORTION_SIZES:
        raise error(f"{what}: unknown distortion_model {model!r} (supported: "
                    f"{', '.join(DISTORTION_SIZES)})")
    n = DISTORTION_SIZES[model]
    try:
        D = np.asarray(coefficients, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise error(f"{what}: distortion must be numbers, got {type(coefficients).__name__}"
                    ) from None
    if D.size == 0:
        return np.zeros(n)
    if D.size != n:
        raise error(f"{what}: distortion_model {model} takes {n} coefficients (D), got {D.size}")
    if not np.all(np.isfinite(D)):
        raise error(f"{what}: distortion coefficients must be finite, got {D.tolist()}")
    return D


def transform_matrix(translation: np.ndarray, quaternion_xyzw: np.ndarray) -> np.ndarray:
    """(4, 4) T from a translation (3,) m and a quaternion (x, y, z, w)."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(quaternion_xyzw).as_matrix()
    T[:3, 3] = translation
    return T


def quat_rotate(q: np.ndarray, v: np.ndarray, inverse: bool = False) -> np.ndarray:
    """Rotate v (3,) by the quaternion q (x, y, z, w) (normalized here), or by its inverse.

    The same as ``Rotation.from_quat(q).apply(v)`` (tested to 1e-15), written out on floats
    because scipy's per-call overhead (about 24 us) dominated Odometry encoding and decoding at
    100+ Hz; a zero quaternion (no orientation) leaves v unchanged.
    """
    x, y, z, w = (float(c) for c in q)
    n = (x * x + y * y + z * z + w * w) ** 0.5
    vx, vy, vz = (float(c) for c in v)
    if n == 0.0:
        return np.array([vx, vy, vz])
    x, y, z, w = x / n, y / n, z / n, w / n
    if inverse:
        x, y, z = -x, -y, -z
    # v' = v + w t + u x t with t = 2 u x v (u the vector part)
    tx, ty, tz = 2.0 * (y * vz - z * vy), 2.0 * (z * vx - x * vz), 2.0 * (x * vy - y * vx)
    return np.array([vx + w * tx + (y * tz - z * ty), vy + w * ty + (z * tx - x * tz),
                     vz + w * tz + (x * ty - y * tx)])


def camera_name_from_frame(frame_id: str) -> str:
    """``camera_front`` -> ``front``; a frame id without the prefix is the name itself."""
    return frame_id[len(CAMERA_PREFIX):] if frame_id.startswith(CAMERA_PREFIX) else frame_id


@dataclass(slots=True)
class DecodeContext:
    """What decoding needs beyond one message. ``static``: (parent, child) -> StaticTransform;
    ``camera_infos``: camera name -> latest CameraInfo; ``datum``: ENU origin or None."""

    source: str
    datum: Datum | None = None
    static: dict[tuple[str, str], StaticTransform] = field(default_factory=dict)
    camera_infos: dict[str, CameraInfo] = field(default_factory=dict)
    _warned: set[str] = field(default_factory=set)

    def warn_once(self, key: str, text: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            log.warning("%s: %s", self.source, text)

    def add_transform(self, tf: StaticTransform) -> None:
        self.static[(tf.parent, tf.child)] = tf

    def lookup(self, target: str, source: str) -> np.ndarray | None:
        """T_target_source (4, 4) through the static tree (edges usable both ways), or None."""
        if target == source:
            return np.eye(4)
        edges: dict[str, list[tuple[str, np.ndarray]]] = {}
        for (parent, child), tf in self.static.items():
            edges.setdefault(parent, []).append((child, tf.T_parent_child))
            edges.setdefault(child, []).append((parent, np.linalg.inv(tf.T_parent_child)))
        # breadth-first from target; T accumulates T_target_node
        frontier: list[tuple[str, np.ndarray]] = [(target, np.eye(4))]
        seen = {target}
        while frontier:
            nxt = []
            for node, T in frontier:
                for other, T_node_other in edges.get(node, []):
                    if other in seen:
                        continue
                    T_other = T @ T_node_other
                    if other == source:
                        return T_other
                    seen.add(other)
                    nxt.append((other, T_other))
            frontier = nxt
        return None


Decoder = Callable[[bytes, int, DecodeContext], Any]


def stamp_or_log_time(sec: int, nsec: int, log_time: int) -> int:
    stamp = int(sec) * NS + int(nsec)
    return stamp if stamp != 0 else log_time


def decode_image_bytes(buf: np.ndarray | bytes, what: str) -> np.ndarray:
    arr = np.frombuffer(buf, dtype=np.uint8) if isinstance(buf, (bytes, bytearray)) else buf
    bgr = cv2.imdecode(np.ascontiguousarray(arr, dtype=np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"{what}: OpenCV cannot decode the image data ({arr.size} bytes)")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def camera_frame(stamp: int, frame_id: str, image: np.ndarray,
                 ctx: DecodeContext, encoding: str = "") -> CameraFrame:
    name = camera_name_from_frame(frame_id)
    return CameraFrame(stamp, name, image, ctx.camera_infos.get(name), encoding)


def gnss_record(stamp: int, frame_id: str, lat: float, lon: float, alt: float,
                cov9: Any, cov_type: int, status: int, ctx: DecodeContext) -> GnssFix:
    """A GnssFix in ENU through ``ctx.datum`` (NaN position without one); covariance type as
    sensor_msgs/NavSatFix: 0 -> NaN (3, 3), 2 -> the diagonal only, 1 and 3 -> as given."""
    if ctx.datum is None:
        ctx.warn_once("datum", "no datum (metadata da4ad.datum) and none given: GnssFix.position "
                      "is NaN")
        position = np.full(3, np.nan)
    else:
        position = geodetic_to_enu(lat, lon, alt, ctx.datum)
    kind = int(cov_type)
    if kind not in (0, 1, 2, 3):
        raise ValueError(f"NavSatFix position_covariance_type must be 0 unknown, 1 "
                         f"approximated, 2 diagonal known or 3 known, got {kind}")
    if kind == 0:
        cov = np.full((3, 3), np.nan)
    else:
        cov = np.array(cov9, dtype=np.float64).reshape(3, 3)
        if kind == 2:  # only the variances are known
            cov = np.diag(np.diag(cov))
    return GnssFix(stamp, position, cov, float(lat), float(lon), float(alt), int(status),
                   frame_id, kind)
