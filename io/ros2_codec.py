"""Typed records <-> ROS 2 messages (CDR): one encoder per type we write, one decoder per
schema we read.

Encoders and decoders are plain functions; the decoders get a
:class:`~da4ad.io.codec_base.DecodeContext` holding what a single message cannot know by itself
(the log's datum for GNSS, the static transforms for camera extrinsics, the latest CameraInfo per
camera for CameraFrame.info).

Hot paths: ``sensor_msgs/msg/Imu`` and ``nav_msgs/msg/Odometry`` are encoded and decoded with
``struct`` directly (fixed layout after the strings, little-endian CDR); every other type goes
through rosbags' generated CDR (de)serializers. The fast decoders check the exact byte length and
fall back to rosbags on anything unexpected (big-endian CDR, trailing data).

Conventions at the ROS boundary (and those of :mod:`da4ad.io.codec_base`):
- Cameras: frames are written with ``header.frame_id = CameraInfo.frame_id`` (by default
  ``camera_<name>``). ``T_body_camera`` is not part of ``sensor_msgs/CameraInfo``: it travels on
  ``/tf_static`` (``base_link`` -> camera frame) and the reader resolves it from there (NaN (4, 4)
  with a warning when the tree lacks it).
- Odometry: ROS gives the twist in ``child_frame_id``; our PoseStamped keeps linear velocity in
  ``frame_id`` (world), so the writer rotates it into the body and the reader rotates it back.
- Covariances: an all-zero ROS covariance means "unknown" and reads back as None.
"""

from __future__ import annotations

import struct
from typing import Any

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from . import schemas as S
from .codec_base import (BODY_FRAME, CAMERA_PREFIX, NS, DecodeContext, Decoder, Diagnostic,
                         as_rigid, as_unit_quaternion, as_vector, camera_frame,
                         camera_name_from_frame, check_distortion, check_stamp,
                         decode_image_bytes, gnss_record, quat_rotate, stamp_or_log_time,
                         transform_matrix)
from .errors import InputError
from .images import RAW_ENCODINGS, raw_to_rgb, rgb_to_raw
from .pointcloud import Field, cloud_layout, decode_cloud
from .records import (CameraFrame, CameraInfo, GnssFix, ImuSample, LidarScan, PoseStamped,
                      StaticTransform)

_CDR_LE = b"\x00\x01\x00\x00"  # encapsulation header: CDR, little-endian, no options


def _stamp_pair(stamp_ns: int) -> tuple[int, int]:
    return stamp_ns // NS, stamp_ns % NS


def _msg(typename: str, **fields: Any) -> Any:
    return S.typestore().types[typename](**fields)


def _header(stamp_ns: int, frame_id: str) -> Any:
    sec, nsec = _stamp_pair(stamp_ns)
    return _msg("std_msgs/msg/Header", stamp=_msg("builtin_interfaces/msg/Time", sec=sec,
                                                   nanosec=nsec), frame_id=frame_id)


def _serialize(msg: Any, typename: str) -> bytes:
    return bytes(S.typestore().serialize_cdr(msg, typename))


def _vec3(v: np.ndarray) -> Any:
    return _msg("geometry_msgs/msg/Vector3", x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _quat(q: np.ndarray) -> Any:
    return _msg("geometry_msgs/msg/Quaternion", x=float(q[0]), y=float(q[1]), z=float(q[2]),
                w=float(q[3]))


def _cdr_string(text: str, what: str) -> bytes:
    raw = text.encode("utf-8")
    if b"\x00" in raw:
        raise InputError(f"{what}: frame id {text!r} contains a NUL byte")
    return raw + b"\x00"


# --------------------------------------------------------------------------- encoders (write)


def _imu_struct(frame: bytes) -> struct.Struct:
    # offsets count from the end of the 4-byte encapsulation header (CDR alignment origin)
    pad = (-(12 + len(frame))) % 8
    return struct.Struct(f"<4siII{len(frame)}s{pad}x37d")


def _odom_struct(frame: bytes, child: bytes) -> struct.Struct:
    end1 = 12 + len(frame)
    pad1 = (-end1) % 4
    end2 = end1 + pad1 + 4 + len(child)
    pad2 = (-end2) % 8
    return struct.Struct(f"<4siII{len(frame)}s{pad1}xI{len(child)}s{pad2}x85d")


_struct_cache: dict[tuple[str, bytes, bytes], struct.Struct] = {}


def _cached_struct(kind: str, frame: bytes, child: bytes = b"") -> struct.Struct:
    key = (kind, frame, child)
    st = _struct_cache.get(key)
    if st is None:
        st = _imu_struct(frame) if kind == "imu" else _odom_struct(frame, child)
        _struct_cache[key] = st
    return st


def encode_imu(sample: ImuSample, gyro_var: float, accel_var: float) -> bytes:
    """sensor_msgs/Imu: rates and specific force with diagonal covariances (rad^2/s^2, m^2/s^4);
    orientation unknown (orientation_covariance[0] = -1, as the message definition asks)."""
    stamp = check_stamp(sample.stamp_ns, "ImuSample")
    w = as_vector(sample.angular_velocity, 3, "ImuSample.angular_velocity")
    a = as_vector(sample.linear_acceleration, 3, "ImuSample.linear_acceleration")
    for name, var in (("gyro_var", gyro_var), ("accel_var", accel_var)):
        if not (np.isfinite(var) and var >= 0.0):
            raise InputError(f"write_imu: {name} must be a finite variance >= 0, got {var!r}")
    frame = _cdr_string(sample.frame_id, "ImuSample.frame_id")
    sec, nsec = _stamp_pair(stamp)
    g, acc = float(gyro_var), float(accel_var)
    return _cached_struct("imu", frame).pack(
        _CDR_LE, sec, nsec, len(frame), frame,
        0.0, 0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
        float(w[0]), float(w[1]), float(w[2]), g, 0.0, 0.0, 0.0, g, 0.0, 0.0, 0.0, g,
        float(a[0]), float(a[1]), float(a[2]), acc, 0.0, 0.0, 0.0, acc, 0.0, 0.0, 0.0, acc)


def _pose_covariance(cov: np.ndarray | None, what: str) -> np.ndarray:
    if cov is None:
        return np.zeros(36)  # all zeros: "unknown" by ROS convention
    arr = np.asarray(cov, dtype=np.float64)
    if arr.shape != (6, 6):
        raise InputError(f"{what}: covariance must be (6, 6), got shape {arr.shape}")
    return arr.reshape(36)


def _pose_parts(pose: PoseStamped, what: str) -> tuple[int, np.ndarray, np.ndarray]:
    stamp = check_stamp(pose.stamp_ns, what)
    p = as_vector(pose.position, 3, f"{what}.position")
    q = as_unit_quaternion(pose.orientation, f"{what}.orientation")
    return stamp, p, q


def encode_odometry(pose: PoseStamped, twist_covariance: np.ndarray | None = None) -> bytes:
    """nav_msgs/Odometry from a PoseStamped: pose + 6x6 covariance (x, y, z, roll, pitch, yaw),
    twist in child_frame_id as ROS specifies (linear velocity rotated from frame_id into the
    body; absent velocities are written as zeros).

    twist_covariance: optional (6, 6) over (v in frame_id, w in child_frame_id), the same
    convention as the record; the writer rotates its linear block into the body frame.
    """
    stamp, p, q = _pose_parts(pose, "Odometry")
    v_world = (np.zeros(3) if pose.linear_velocity is None
               else as_vector(pose.linear_velocity, 3, "PoseStamped.linear_velocity"))
    w_body = (np.zeros(3) if pose.angular_velocity is None
              else as_vector(pose.angular_velocity, 3, "PoseStamped.angular_velocity"))
    v_body = quat_rotate(q, v_world, inverse=True)
    cov = _pose_covariance(pose.covariance, "Odometry pose")
    if twist_covariance is None:
        tcov = np.zeros(36)
    else:
        tc = np.asarray(twist_covariance, dtype=np.float64)
        if tc.shape != (6, 6):
            raise InputError(f"Odometry: twist_covariance must be (6, 6), got shape {tc.shape}")
        J = np.eye(6)
        J[:3, :3] = Rotation.from_quat(q).as_matrix().T
        tcov = (J @ tc @ J.T).reshape(36)
    frame = _cdr_string(pose.frame_id, "PoseStamped.frame_id")
    child = _cdr_string(pose.child_frame_id, "PoseStamped.child_frame_id")
    sec, nsec = _stamp_pair(stamp)
    return _cached_struct("odom", frame, child).pack(
        _CDR_LE, sec, nsec, len(frame), frame, len(child), child,
        *p.tolist(), *q.tolist(), *cov.tolist(), *v_body.tolist(), *w_body.tolist(),
        *tcov.tolist())


def encode_pose_with_covariance(pose: PoseStamped) -> bytes:
    """geometry_msgs/PoseWithCovarianceStamped (the child frame is implicit in ROS)."""
    stamp, p, q = _pose_parts(pose, "PoseWithCovarianceStamped")
    cov = _pose_covariance(pose.covariance, "PoseWithCovarianceStamped")
    msg = _msg(S.POSE_WITH_COVARIANCE_STAMPED, header=_header(stamp, pose.frame_id),
               pose=_msg("geometry_msgs/msg/PoseWithCovariance",
                         pose=_msg("geometry_msgs/msg/Pose",
                                   position=_msg("geometry_msgs/msg/Point", x=float(p[0]),
                                                 y=float(p[1]), z=float(p[2])),
                                   orientation=_quat(q)),
                         covariance=cov))
    return _serialize(msg, S.POSE_WITH_COVARIANCE_STAMPED)


def _rgb_image(frame: CameraFrame) -> np.ndarray:
    img = np.asarray(frame.image)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise InputError(f"CameraFrame {frame.camera}: image must be (H, W, 3) uint8 RGB, got "
                         f"{img.dtype} {img.shape}")
    return img


def _frame_id(frame: CameraFrame) -> str:
    return frame.info.frame_id if frame.info is not None else CAMERA_PREFIX + frame.camera


def encode_compressed_image(frame: CameraFrame, quality: int = 90, fmt: str = "jpeg") -> bytes:
    """sensor_msgs/CompressedImage, JPEG (lossy, ``quality`` 1-100) or PNG (lossless)."""
    stamp = check_stamp(frame.stamp_ns, f"CameraFrame {frame.camera}")
    img = _rgb_image(frame)
    if fmt == "jpeg":
        if not 1 <= int(quality) <= 100:
            raise InputError(f"write_image: jpeg_quality must be in [1, 100], got {quality}")
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR),
                               [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    elif fmt == "png":
        ok, buf = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    else:
        raise InputError(f"write_image: format must be 'jpeg' or 'png', got {fmt!r}")
    if not ok:
        raise InputError(f"CameraFrame {frame.camera}: OpenCV could not encode the image")
    msg = _msg(S.COMPRESSED_IMAGE, header=_header(stamp, _frame_id(frame)), format=fmt,
               data=np.asarray(buf, dtype=np.uint8).reshape(-1))
    return _serialize(msg, S.COMPRESSED_IMAGE)


def encode_image(frame: CameraFrame, encoding: str) -> bytes:
    """sensor_msgs/Image (uncompressed) from an RGB uint8 (H, W, 3) frame, in one of
    :data:`da4ad.io.images.RAW_ENCODINGS` (little-endian, unpadded rows; mono and Bayer
    converted as :mod:`da4ad.io.images` describes)."""
    stamp = check_stamp(frame.stamp_ns, f"CameraFrame {frame.camera}")
    img = _rgb_image(frame)
    if encoding not in RAW_ENCODINGS:
        raise InputError(f"CameraFrame {frame.camera}: cannot write image encoding {encoding!r} "
                         f"(supported: {', '.join(RAW_ENCODINGS)})")
    data, step = rgb_to_raw(img, encoding)
    msg = _msg(S.IMAGE, header=_header(stamp, _frame_id(frame)), height=int(img.shape[0]),
               width=int(img.shape[1]), encoding=encoding, is_bigendian=0, step=step,
               data=np.frombuffer(data, np.uint8))
    return _serialize(msg, S.IMAGE)


def encode_camera_info(info: CameraInfo, stamp_ns: int) -> bytes:
    """sensor_msgs/CameraInfo: K, distortion_model and D (length as the model asks), R = I,
    P = [K | 0]. The extrinsics go on /tf_static, not here."""
    stamp = check_stamp(stamp_ns, f"CameraInfo {info.name}")
    K = np.asarray(info.K, dtype=np.float64)
    if K.shape != (3, 3):
        raise InputError(f"CameraInfo {info.name}: K must be (3, 3), got shape {K.shape}")
    D = check_distortion(info.distortion_model, info.distortion, f"CameraInfo {info.name}",
                         InputError)
    if int(info.width) <= 0 or int(info.height) <= 0:
        raise InputError(f"CameraInfo {info.name}: width and height must be > 0")
    P = np.zeros((3, 4))
    P[:, :3] = K
    roi = _msg("sensor_msgs/msg/RegionOfInterest", x_offset=0, y_offset=0, height=0, width=0,
               do_rectify=False)
    msg = _msg(S.CAMERA_INFO, header=_header(stamp, info.frame_id), height=int(info.height),
               width=int(info.width), distortion_model=info.distortion_model, d=D,
               k=K.reshape(9), r=np.eye(3).reshape(9), p=P.reshape(12), binning_x=0,
               binning_y=0, roi=roi)
    return _serialize(msg, S.CAMERA_INFO)


def encode_pointcloud(scan: LidarScan) -> bytes:
    """sensor_msgs/PointCloud2 (height 1, unordered) in the layout of
    :func:`da4ad.io.pointcloud.cloud_layout`: x, y, z, intensity float32 + ring uint16, and
    time float64 (s after the stamp) when the scan has point_time."""
    stamp = check_stamp(scan.stamp_ns, "LidarScan")
    pts = np.asarray(scan.points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"LidarScan: points must be (N, 3), got shape {pts.shape}")
    n = pts.shape[0]
    intensity = np.asarray(scan.intensity).reshape(-1)
    ring = np.asarray(scan.ring).reshape(-1)
    if intensity.size != n or ring.size != n:
        raise InputError(f"LidarScan: intensity and ring must have N={n} values, got "
                         f"{intensity.size} and {ring.size}")
    times = None if scan.point_time is None else np.asarray(scan.point_time).reshape(-1)
    if times is not None and (times.size != n or not np.all(np.isfinite(times))):
        raise InputError(f"LidarScan: point_time must hold N={n} finite values (s), got "
                         f"{times.size}")
    dtype, layout = cloud_layout(times is not None)
    cloud = np.empty(n, dtype=dtype)
    cloud["x"], cloud["y"], cloud["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    cloud["intensity"] = intensity
    cloud["ring"] = ring
    if times is not None:
        cloud["time"] = times
    fields = [_msg("sensor_msgs/msg/PointField", name=f.name, offset=f.offset,
                   datatype=f.datatype, count=1) for f in layout]
    msg = _msg(S.POINT_CLOUD2, header=_header(stamp, scan.frame_id), height=1, width=n,
               fields=fields, is_bigendian=False, point_step=dtype.itemsize,
               row_step=dtype.itemsize * n,
               data=cloud.view(np.uint8).reshape(-1),
               is_dense=bool(np.all(np.isfinite(pts))))
    return _serialize(msg, S.POINT_CLOUD2)


def encode_navsatfix(fix: GnssFix, lat: float, lon: float, alt: float) -> bytes:
    """sensor_msgs/NavSatFix with the ENU covariance and the record's covariance_type (type 0
    unknown writes zeros), service GPS."""
    stamp = check_stamp(fix.stamp_ns, "GnssFix")
    kind = int(fix.covariance_type)
    if kind not in (0, 1, 2, 3):
        raise InputError(f"GnssFix: covariance_type must be 0 unknown, 1 approximated, "
                         f"2 diagonal known or 3 known, got {kind}")
    cov = np.zeros((3, 3)) if kind == 0 else np.asarray(fix.covariance, dtype=np.float64)
    if cov.shape != (3, 3):
        raise InputError(f"GnssFix: covariance must be (3, 3) m^2 ENU, got shape {cov.shape}")
    status = int(fix.status)
    if not -1 <= status <= 2:
        raise InputError(f"GnssFix: status must be -1, 0, 1 or 2, got {status}")
    msg = _msg(S.NAV_SAT_FIX, header=_header(stamp, fix.frame_id),
               status=_msg("sensor_msgs/msg/NavSatStatus", status=status, service=1),
               latitude=float(lat), longitude=float(lon), altitude=float(alt),
               position_covariance=cov.reshape(9), position_covariance_type=kind)
    return _serialize(msg, S.NAV_SAT_FIX)


def encode_tf(transforms: list[StaticTransform]) -> bytes:
    """tf2_msgs/TFMessage, one TransformStamped per StaticTransform (T_parent_child)."""
    items = []
    for i, tf in enumerate(transforms):
        what = f"StaticTransform[{i}] {tf.parent}->{tf.child}"
        stamp = check_stamp(tf.stamp_ns, what)
        T = as_rigid(tf.T_parent_child, what)
        q = Rotation.from_matrix(T[:3, :3]).as_quat()
        items.append(_msg("geometry_msgs/msg/TransformStamped",
                          header=_header(stamp, tf.parent), child_frame_id=tf.child,
                          transform=_msg("geometry_msgs/msg/Transform",
                                         translation=_vec3(T[:3, 3]), rotation=_quat(q))))
    return _serialize(_msg(S.TF_MESSAGE, transforms=items), S.TF_MESSAGE)


def encode_diagnostics(stamp_ns: int, name: str, level: int, message: str,
                       values: dict[str, str], hardware_id: str = "") -> bytes:
    """diagnostic_msgs/DiagnosticArray holding one DiagnosticStatus."""
    stamp = check_stamp(stamp_ns, f"diagnostics {name}")
    if int(level) not in (0, 1, 2, 3):
        raise InputError(f"diagnostics {name}: level must be 0 OK, 1 WARN, 2 ERROR or 3 STALE, "
                         f"got {level}")
    kvs = []
    for k, v in values.items():
        if not isinstance(k, str) or not isinstance(v, str):
            raise InputError(f"diagnostics {name}: values must be str -> str, got "
                             f"{type(k).__name__} -> {type(v).__name__} for {k!r}")
        kvs.append(_msg("diagnostic_msgs/msg/KeyValue", key=k, value=v))
    status = _msg("diagnostic_msgs/msg/DiagnosticStatus", level=int(level), name=name,
                  message=message, hardware_id=hardware_id, values=kvs)
    return _serialize(_msg(S.DIAGNOSTIC_ARRAY, header=_header(stamp, ""), status=[status]),
                      S.DIAGNOSTIC_ARRAY)


# --------------------------------------------------------------------------- decoders (read)


def _header_stamp(header: Any, log_time: int) -> int:
    return stamp_or_log_time(header.stamp.sec, header.stamp.nanosec, log_time)


def _deserialize(data: bytes, typename: str) -> Any:
    return S.typestore().deserialize_cdr(data, typename)


def _covariance6(values: np.ndarray) -> np.ndarray | None:
    cov = np.array(values, dtype=np.float64).reshape(6, 6)
    return None if not np.any(cov) else cov


_HEAD = struct.Struct("<iII")
_U32 = struct.Struct("<I")


def decode_imu(data: bytes, log_time: int, ctx: DecodeContext) -> ImuSample:
    """sensor_msgs/Imu -> ImuSample (fast struct path, rosbags for anything unusual)."""
    if data[:2] == b"\x00\x01" and len(data) >= 16:
        sec, nsec, slen = _HEAD.unpack_from(data, 4)
        end = 12 + slen
        start = 4 + end + (-end) % 8
        if slen >= 1 and start + 296 <= len(data) <= start + 299 and data[15 + slen] == 0:
            vals = np.frombuffer(data, "<f8", 37, start)
            return ImuSample(stamp_or_log_time(sec, nsec, log_time), vals[13:16].copy(),
                             vals[25:28].copy(), data[16:15 + slen].decode("utf-8"), log_time)
    msg = _deserialize(data, S.IMU)
    w, a = msg.angular_velocity, msg.linear_acceleration
    return ImuSample(_header_stamp(msg.header, log_time), np.array([w.x, w.y, w.z]),
                     np.array([a.x, a.y, a.z]), msg.header.frame_id, log_time)


def _odometry_record(stamp: int, frame: str, child: str, vals: np.ndarray) -> PoseStamped:
    # vals: 85 doubles = position 3, quaternion 4, pose cov 36, twist 6, twist cov 36
    q = vals[3:7].copy()
    return PoseStamped(stamp, vals[0:3].copy(), q, frame, child, quat_rotate(q, vals[43:46]),
                       vals[46:49].copy(), _covariance6(vals[7:43]))


def decode_odometry(data: bytes, log_time: int, ctx: DecodeContext) -> PoseStamped:
    """nav_msgs/Odometry -> PoseStamped (linear velocity rotated back into frame_id)."""
    if data[:2] == b"\x00\x01" and len(data) >= 16:
        sec, nsec, slen = _HEAD.unpack_from(data, 4)
        end1 = 12 + slen
        o2 = 4 + end1 + (-end1) % 4
        if slen >= 1 and o2 + 4 <= len(data):
            (clen,) = _U32.unpack_from(data, o2)
            end2 = o2 - 4 + 4 + clen
            start = 4 + end2 + (-end2) % 8
            if (clen >= 1 and start + 680 <= len(data) <= start + 683
                    and data[15 + slen] == 0 and data[o2 + 3 + clen] == 0):
                vals = np.frombuffer(data, "<f8", 85, start)
                return _odometry_record(stamp_or_log_time(sec, nsec, log_time),
                                        data[16:15 + slen].decode("utf-8"),
                                        data[o2 + 4:o2 + 3 + clen].decode("utf-8"), vals)
    msg = _deserialize(data, S.ODOMETRY)
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    v, w = msg.twist.twist.linear, msg.twist.twist.angular
    vals = np.concatenate([[p.x, p.y, p.z, q.x, q.y, q.z, q.w], msg.pose.covariance,
                           [v.x, v.y, v.z, w.x, w.y, w.z], msg.twist.covariance])
    return _odometry_record(_header_stamp(msg.header, log_time), msg.header.frame_id,
                            msg.child_frame_id, vals)


def decode_pose_with_covariance(data: bytes, log_time: int, ctx: DecodeContext) -> PoseStamped:
    """geometry_msgs/PoseWithCovarianceStamped -> PoseStamped (child frame: base_link)."""
    msg = _deserialize(data, S.POSE_WITH_COVARIANCE_STAMPED)
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    return PoseStamped(_header_stamp(msg.header, log_time), np.array([p.x, p.y, p.z]),
                       np.array([q.x, q.y, q.z, q.w]), msg.header.frame_id, BODY_FRAME,
                       covariance=_covariance6(msg.pose.covariance))


def decode_pose_stamped(data: bytes, log_time: int, ctx: DecodeContext) -> PoseStamped:
    """geometry_msgs/PoseStamped -> PoseStamped (child frame: base_link; no covariance)."""
    msg = _deserialize(data, S.POSE_STAMPED)
    p, q = msg.pose.position, msg.pose.orientation
    return PoseStamped(_header_stamp(msg.header, log_time), np.array([p.x, p.y, p.z]),
                       np.array([q.x, q.y, q.z, q.w]), msg.header.frame_id, BODY_FRAME)


_COMPRESSED_MAGIC = {"jpeg": b"\xff\xd8\xff", "png": b"\x89PNG\r\n\x1a\n"}


def decode_compressed_image(data: bytes, log_time: int, ctx: DecodeContext) -> CameraFrame:
    """sensor_msgs/CompressedImage (JPEG or PNG, told apart by their signatures whatever the
    ``format`` string says) -> CameraFrame with an RGB uint8 (H, W, 3) image."""
    msg = _deserialize(data, S.COMPRESSED_IMAGE)
    head = bytes(np.asarray(msg.data[:8], dtype=np.uint8))
    if not any(head.startswith(magic) for magic in _COMPRESSED_MAGIC.values()):
        raise ValueError(f"unsupported CompressedImage format {msg.format!r}: the data is "
                         f"neither JPEG nor PNG (supported: {', '.join(_COMPRESSED_MAGIC)})")
    image = decode_image_bytes(msg.data, "CompressedImage")
    return camera_frame(_header_stamp(msg.header, log_time), msg.header.frame_id, image, ctx,
                        str(msg.format))


def decode_image(data: bytes, log_time: int, ctx: DecodeContext) -> CameraFrame:
    """sensor_msgs/Image -> CameraFrame with an RGB uint8 (H, W, 3) image (encodings, row
    padding and byte order as :mod:`da4ad.io.images` describes)."""
    msg = _deserialize(data, S.IMAGE)
    image = raw_to_rgb(msg.data, msg.width, msg.height, msg.step, str(msg.encoding),
                       bool(msg.is_bigendian))
    return camera_frame(_header_stamp(msg.header, log_time), msg.header.frame_id, image, ctx,
                        str(msg.encoding))


def camera_info_record(name: str, frame_id: str, width: int, height: int, K: np.ndarray,
                       D: np.ndarray, ctx: DecodeContext,
                       distortion_model: str = "plumb_bob") -> CameraInfo:
    """A CameraInfo with T_body_camera resolved from the static transforms in ``ctx``."""
    T = ctx.lookup(BODY_FRAME, frame_id)
    if T is None:
        ctx.warn_once(f"tf:{frame_id}", f"no static transform {BODY_FRAME} -> {frame_id}: "
                      f"CameraInfo {name!r} gets a NaN T_body_camera")
        T = np.full((4, 4), np.nan)
    return CameraInfo(name, int(width), int(height), np.array(K, dtype=np.float64).reshape(3, 3),
                      T, np.array(D, dtype=np.float64), frame_id, distortion_model)


def decode_camera_info(data: bytes, log_time: int, ctx: DecodeContext) -> CameraInfo:
    """sensor_msgs/CameraInfo -> CameraInfo; also remembered in ctx for later CameraFrames.

    The distortion model must be one of DISTORTION_SIZES with a D of its length (an empty D is
    no distortion); an empty model name is read as plumb_bob when D is empty or 5 long."""
    msg = _deserialize(data, S.CAMERA_INFO)
    frame_id = msg.header.frame_id
    name = camera_name_from_frame(frame_id)
    model = str(msg.distortion_model) or ("plumb_bob" if len(msg.d) in (0, 5) else "")
    D = check_distortion(model, msg.d, f"CameraInfo {frame_id!r}")
    info = camera_info_record(name, frame_id, msg.width, msg.height, msg.k, D, ctx, model)
    ctx.camera_infos[info.name] = info
    return info


def decode_pointcloud(data: bytes, log_time: int, ctx: DecodeContext) -> LidarScan:
    """sensor_msgs/PointCloud2 with any field layout -> LidarScan (see
    :mod:`da4ad.io.pointcloud`: optional intensity, ring and per-point time; organized clouds
    flattened, NaN points dropped)."""
    msg = _deserialize(data, S.POINT_CLOUD2)
    stamp = _header_stamp(msg.header, log_time)
    fields = [Field(str(f.name), int(f.offset), int(f.datatype), int(f.count))
              for f in msg.fields]
    arrays = decode_cloud(fields, msg.data, msg.width, msg.height, msg.point_step,
                          msg.row_step, bool(msg.is_bigendian), stamp)
    return LidarScan(stamp, arrays.points, arrays.intensity, arrays.ring, msg.header.frame_id,
                     arrays.point_time)


def decode_navsatfix(data: bytes, log_time: int, ctx: DecodeContext) -> GnssFix:
    """sensor_msgs/NavSatFix -> GnssFix (ENU position through the datum)."""
    msg = _deserialize(data, S.NAV_SAT_FIX)
    return gnss_record(_header_stamp(msg.header, log_time), msg.header.frame_id, msg.latitude,
                        msg.longitude, msg.altitude, msg.position_covariance,
                        msg.position_covariance_type, msg.status.status, ctx)


def decode_tf(data: bytes, log_time: int, ctx: DecodeContext) -> tuple[StaticTransform, ...]:
    """tf2_msgs/TFMessage -> one StaticTransform per TransformStamped (header stamp kept)."""
    msg = _deserialize(data, S.TF_MESSAGE)
    out = []
    for ts in msg.transforms:
        t, r = ts.transform.translation, ts.transform.rotation
        T = transform_matrix(np.array([t.x, t.y, t.z]), np.array([r.x, r.y, r.z, r.w]))
        out.append(StaticTransform(ts.header.frame_id, ts.child_frame_id, T,
                                   int(ts.header.stamp.sec) * NS + int(ts.header.stamp.nanosec)))
    return tuple(out)


def decode_diagnostics(data: bytes, log_time: int, ctx: DecodeContext) -> tuple[Diagnostic, ...]:
    """diagnostic_msgs/DiagnosticArray -> one Diagnostic per status."""
    msg = _deserialize(data, S.DIAGNOSTIC_ARRAY)
    stamp = _header_stamp(msg.header, log_time)
    return tuple(Diagnostic(stamp, st.name, int(st.level), st.message,
                            {kv.key: kv.value for kv in st.values}, st.hardware_id)
                 for st in msg.status)


ROS2_DECODERS: dict[str, Decoder] = {
    S.IMU: decode_imu,
    S.COMPRESSED_IMAGE: decode_compressed_image,
    S.IMAGE: decode_image,
    S.CAMERA_INFO: decode_camera_info,
    S.POINT_CLOUD2: decode_pointcloud,
    S.NAV_SAT_FIX: decode_navsatfix,
    S.ODOMETRY: decode_odometry,
    S.POSE_WITH_COVARIANCE_STAMPED: decode_pose_with_covariance,
    S.POSE_STAMPED: decode_pose_stamped,
    S.TF_MESSAGE: decode_tf,
    S.DIAGNOSTIC_ARRAY: decode_diagnostics,
}
