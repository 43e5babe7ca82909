"""Logs another tool wrote: a simulated drive rewritten as a rosbag2 MCAP by the ``rosbags``
package (its own writer and typestore, none of this package's writing code) in the conventions
of a real car rather than the simulator's.

What changes between the simulator's log and the foreign one (:func:`convert_log`):
- topics: ``/sensing/...`` and ``/localization/reference`` (:data:`FOREIGN_TOPICS`);
- frame ids: ``base_link``, ``imu_link``, ``gnss_link``, ``lidar_top``, ``camera_front`` (the
  camera's FLU mount) -> ``camera_front_optical`` (a chain of two static transforms);
- the IMU is mounted rotated 180 deg about x (upside down): its samples are rotated into
  ``imu_link`` and ``/tf_static`` holds the mounting;
- images: ``sensor_msgs/Image`` in ``bgr8`` or ``bayer_rggb8`` (the mosaic sampled here from the
  lossless source image), CameraInfo with the lens (plumb_bob D) and a rectified projection P
  from OpenCV (as ROS camera calibration writes it);
- GNSS: NavSatFix as the source has it (covariance type and status kept), frame ``gnss_link``;
- the reference poses (the simulator's ground truth) as ``nav_msgs/Odometry`` named like a
  reference INS;
- LiDAR: PointCloud2 with float64 x, y, z, float32 intensity, no ring, padded to 32 bytes;
- no MCAP metadata records (the simulator's trial record and datum are not carried).
The source must be lossless (png or raw images): the foreign images are the source's pixels.

:func:`foreign_sim_config` is the simulator's config for such a drive: the 1280 x 720 plumb_bob
camera preset with lossless output, GNSS at 1 Hz. Used by tests/test_foreign_logs.py and
bench/foreign_logs.py.
"""

from __future__ import annotations

import dataclasses
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
from mcap.reader import make_reader
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.rosbag2.enums import CompressionFormat, CompressionMode
from rosbags.typesys import Stores, get_typestore
from scipy.spatial.transform import Rotation

from da4ad.io.pointcloud import Field, decode_cloud
from da4ad.io.topics import TopicConfig

ForeignEncoding = Literal["bgr8", "bayer_rggb8"]
FOREIGN_ENCODINGS: tuple[str, ...] = ("bgr8", "bayer_rggb8")

FOREIGN_TOPICS: dict[str, str] = {
    "image": "/sensing/camera/front/image_raw",
    "camera_info": "/sensing/camera/front/camera_info",
    "imu": "/sensing/imu/imu_raw",
    "gnss": "/sensing/gnss/fix",
    "lidar": "/sensing/lidar/points",
    "reference": "/localization/reference",
    "tf_static": "/tf_static",
}
BODY = "base_link"
IMU_FRAME = "imu_link"
GNSS_FRAME = "gnss_link"
LIDAR_FRAME = "lidar_top"
CAMERA_MOUNT = "camera_front"
CAMERA_OPTICAL = "camera_front_optical"
WORLD = "map"

R_BODY_IMU = Rotation.from_euler("x", 180.0, degrees=True)  # the IMU upside down
# camera optical (x right, y down, z forward) in the camera's FLU mount frame (REP-103)
R_MOUNT_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
# the foreign LiDAR layout: float64 x, y, z, float32 intensity, 4 bytes of padding
CLOUD_DTYPE = np.dtype({"names": ["x", "y", "z", "intensity"], "formats": ["<f8", "<f8", "<f8", "<f4"],
                        "offsets": [0, 8, 16, 24], "itemsize": 32})
CLOUD_TIME_DTYPE = np.dtype({"names": ["x", "y", "z", "intensity", "time"],
                             "formats": ["<f8", "<f8", "<f8", "<f4", "<f8"],
                             "offsets": [0, 8, 16, 24, 32], "itemsize": 40})
_POINTFIELD = {"<f8": 8, "<f4": 7}

SIM_CAMERA = "front"
CAMERA_PRESET = "plumb_bob_720p"
GNSS_RATE_HZ = 1.0


class ConvertError(RuntimeError):
    """The source log cannot be converted (one line naming the file and what is wrong)."""


def sim_overrides(foreign: bool) -> dict[str, Any]:
    """Simulator config overrides for a drive: GNSS at 1 Hz; ``foreign``: the front camera as
    the 1280 x 720 plumb_bob preset (its field of view covers the network's view) with lossless
    PNG output (the converter rewrites it raw)."""
    over: dict[str, Any] = {"gnss": {"rate_hz": GNSS_RATE_HZ}}
    if foreign:
        over["cameras"] = [{"name": SIM_CAMERA, "preset": CAMERA_PRESET, "encoding": "png"}]
    return over


def foreign_sim_config(foreign: bool = True, extra: dict[str, Any] | None = None) -> Any:
    """The simulator's config for a drive of the foreign pair (``foreign`` False: the same drive
    with the default camera, for the native comparison); ``extra`` merged on top."""
    from da4ad.io.config import deep_merge
    from da4ad.sim.config import load_sim_config

    over = sim_overrides(foreign)
    if extra:
        over = deep_merge(over, extra)
    return load_sim_config(None, over)


def _store() -> Any:
    return get_typestore(Stores.ROS2_HUMBLE)


def _matrix(tf: Any) -> np.ndarray:
    t, q = tf.transform.translation, tf.transform.rotation
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
    T[:3, 3] = (t.x, t.y, t.z)
    return T


def _transform_msg(ts: Any, header: Any, parent: str, child: str, T: np.ndarray) -> Any:
    G = ts.types
    q = Rotation.from_matrix(T[:3, :3]).as_quat()
    return G["geometry_msgs/msg/TransformStamped"](
        header=dataclasses.replace(header, frame_id=parent), child_frame_id=child,
        transform=G["geometry_msgs/msg/Transform"](
            translation=G["geometry_msgs/msg/Vector3"](x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
            rotation=G["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]),
                                                       w=float(q[3]))))


def _rotate_vec(ts: Any, v: Any, R: np.ndarray) -> Any:
    x = R @ np.array([v.x, v.y, v.z])
    return ts.types["geometry_msgs/msg/Vector3"](x=float(x[0]), y=float(x[1]), z=float(x[2]))


def _rotate_cov(cov: np.ndarray, R: np.ndarray) -> np.ndarray:
    C = np.asarray(cov, dtype=np.float64).reshape(3, 3)
    if C[0, 0] < 0:  # -1: "not given" (the message definition's convention)
        return np.asarray(cov, dtype=np.float64)
    return (R @ C @ R.T).reshape(9)


def mosaic_rggb(bgr: np.ndarray) -> np.ndarray:
    """The bayer_rggb8 mosaic (H, W) of a BGR image: each pixel keeps its own colour of the
    2 x 2 tile R G / G B."""
    out = np.empty(bgr.shape[:2], np.uint8)
    out[0::2, 0::2] = bgr[0::2, 0::2, 2]
    out[0::2, 1::2] = bgr[0::2, 1::2, 1]
    out[1::2, 0::2] = bgr[1::2, 0::2, 1]
    out[1::2, 1::2] = bgr[1::2, 1::2, 0]
    return out


class _Converter:
    """Message-by-message rewrite of one simulator log into the foreign conventions."""

    def __init__(self, src: Path, encoding: str) -> None:
        if encoding not in FOREIGN_ENCODINGS:
            raise ConvertError(f"encoding {encoding!r}: expected one of {', '.join(FOREIGN_ENCODINGS)}")
        self.src, self.encoding, self.ts = src, encoding, _store()
        self.T_body_imu_sim = np.eye(4)  # the simulator's IMU mounting (identity)
        self.R_imu_sim = np.eye(3)  # rotates a vector of the simulator's IMU frame into imu_link
        self.new_P: dict[tuple[int, int], np.ndarray] = {}
        self.counts: dict[str, int] = {}
        sim = TopicConfig()
        self.camera_info_topic = sim.camera_info.format(camera=SIM_CAMERA)

    def _err(self, text: str) -> ConvertError:
        return ConvertError(f"{self.src}: {text}")

    # -- one handler per schema; each returns (foreign topic, type, message) or None

    def tf_static(self, msg: Any) -> tuple[str, str, Any]:
        by_child = {t.child_frame_id: (t.header.frame_id, _matrix(t)) for t in msg.transforms}
        sim = {"imu": "imu", "lidar": "lidar", "camera": f"camera_{SIM_CAMERA}"}
        for key, frame in sim.items():
            if frame not in by_child or by_child[frame][0] != BODY:
                raise self._err(f"/tf_static: no {BODY} -> {frame} transform (the simulator's {key}); "
                                f"it has {sorted(by_child)}")
        self.T_body_imu_sim = by_child["imu"][1]
        T_body_imu = np.eye(4)
        T_body_imu[:3, :3] = R_BODY_IMU.as_matrix()
        T_body_imu[:3, 3] = self.T_body_imu_sim[:3, 3]
        # v_imu_link = R_imu_link_body @ R_body_imu_sim @ v_sim
        self.R_imu_sim = T_body_imu[:3, :3].T @ self.T_body_imu_sim[:3, :3]
        T_body_optical = by_child[sim["camera"]][1]
        T_mount_optical = np.eye(4)
        T_mount_optical[:3, :3] = R_MOUNT_OPTICAL
        T_body_mount = T_body_optical @ np.linalg.inv(T_mount_optical)
        h = msg.transforms[0].header
        tfs = [_transform_msg(self.ts, h, BODY, IMU_FRAME, T_body_imu),
               _transform_msg(self.ts, h, BODY, GNSS_FRAME, np.eye(4)),  # the antenna at the body origin
               _transform_msg(self.ts, h, BODY, LIDAR_FRAME, by_child["lidar"][1]),
               _transform_msg(self.ts, h, BODY, CAMERA_MOUNT, T_body_mount),
               _transform_msg(self.ts, h, CAMERA_MOUNT, CAMERA_OPTICAL, T_mount_optical)]
        return FOREIGN_TOPICS["tf_static"], "tf2_msgs/msg/TFMessage", \
            self.ts.types["tf2_msgs/msg/TFMessage"](transforms=tfs)

    def imu(self, msg: Any) -> tuple[str, str, Any]:
        R = self.R_imu_sim
        out = dataclasses.replace(
            msg, header=dataclasses.replace(msg.header, frame_id=IMU_FRAME),
            angular_velocity=_rotate_vec(self.ts, msg.angular_velocity, R),
            angular_velocity_covariance=_rotate_cov(msg.angular_velocity_covariance, R),
            linear_acceleration=_rotate_vec(self.ts, msg.linear_acceleration, R),
            linear_acceleration_covariance=_rotate_cov(msg.linear_acceleration_covariance, R))
        if msg.orientation_covariance[0] >= 0:  # an orientation given: of imu_link now
            q = msg.orientation
            R_w_imu = Rotation.from_quat([q.x, q.y, q.z, q.w]) * Rotation.from_matrix(R.T)
            x, y, z, w = R_w_imu.as_quat()
            out = dataclasses.replace(out, orientation=self.ts.types["geometry_msgs/msg/Quaternion"](
                x=float(x), y=float(y), z=float(z), w=float(w)))
        return FOREIGN_TOPICS["imu"], "sensor_msgs/msg/Imu", out

    def gnss(self, msg: Any) -> tuple[str, str, Any]:
        return FOREIGN_TOPICS["gnss"], "sensor_msgs/msg/NavSatFix", \
            dataclasses.replace(msg, header=dataclasses.replace(msg.header, frame_id=GNSS_FRAME))

    def odometry(self, msg: Any) -> tuple[str, str, Any]:
        return FOREIGN_TOPICS["reference"], "nav_msgs/msg/Odometry", dataclasses.replace(
            msg, header=dataclasses.replace(msg.header, frame_id=WORLD), child_frame_id=BODY)

    def lidar(self, msg: Any) -> tuple[str, str, Any]:
        fields = [Field(str(f.name), int(f.offset), int(f.datatype), int(f.count)) for f in msg.fields]
        stamp_ns = int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)
        arrays = decode_cloud(fields, msg.data, msg.width, msg.height, msg.point_step, msg.row_step,
                              bool(msg.is_bigendian), stamp_ns)
        dtype = CLOUD_DTYPE if arrays.point_time is None else CLOUD_TIME_DTYPE
        cloud = np.zeros(len(arrays.points), dtype=dtype)
        for k, axis in enumerate("xyz"):
            cloud[axis] = arrays.points[:, k].astype(np.float64)
        cloud["intensity"] = arrays.intensity
        if arrays.point_time is not None:
            cloud["time"] = arrays.point_time
        G = self.ts.types
        out_fields = [G["sensor_msgs/msg/PointField"](name=name, offset=int(dtype.fields[name][1]),
                                                      datatype=_POINTFIELD[dtype.fields[name][0].str], count=1)
                      for name in dtype.names]
        return FOREIGN_TOPICS["lidar"], "sensor_msgs/msg/PointCloud2", G["sensor_msgs/msg/PointCloud2"](
            header=dataclasses.replace(msg.header, frame_id=LIDAR_FRAME), height=1, width=len(cloud),
            fields=out_fields, is_bigendian=False, point_step=dtype.itemsize,
            row_step=dtype.itemsize * len(cloud), data=cloud.view(np.uint8).reshape(-1),
            is_dense=bool(msg.is_dense))

    def camera_info(self, msg: Any) -> tuple[str, str, Any]:
        size = (int(msg.width), int(msg.height))
        if size not in self.new_P:
            K = np.asarray(msg.k, dtype=np.float64).reshape(3, 3)
            D = np.asarray(msg.d, dtype=np.float64)
            newK, _roi = cv2.getOptimalNewCameraMatrix(K, D, size, 0.0)
            P = np.zeros((3, 4))
            P[:, :3] = newK
            self.new_P[size] = P.reshape(12)
        return FOREIGN_TOPICS["camera_info"], "sensor_msgs/msg/CameraInfo", dataclasses.replace(
            msg, header=dataclasses.replace(msg.header, frame_id=CAMERA_OPTICAL), p=self.new_P[size])

    def _bgr(self, typename: str, msg: Any) -> np.ndarray:
        if typename == "sensor_msgs/msg/CompressedImage":
            if msg.format.lower() not in ("png", "rgb8; png compressed bgr8"):
                raise self._err(f"image format {msg.format!r}: the converter needs lossless source images "
                                f"(png or raw)")
            img = cv2.imdecode(np.asarray(msg.data, np.uint8), cv2.IMREAD_COLOR)
            if img is None:
                raise self._err("an image OpenCV cannot decode")
            return img
        h, w = int(msg.height), int(msg.width)
        data = np.asarray(msg.data, np.uint8).reshape(h, int(msg.step))[:, :3 * w].reshape(h, w, 3)
        if msg.encoding == "bgr8":
            return data
        if msg.encoding == "rgb8":
            return data[:, :, ::-1]
        raise self._err(f"raw source image encoding {msg.encoding!r}: expected rgb8 or bgr8")

    def image(self, typename: str, msg: Any) -> tuple[str, str, Any]:
        bgr = np.ascontiguousarray(self._bgr(typename, msg))
        h, w = bgr.shape[:2]
        if self.encoding == "bgr8":
            pixels, step = bgr.reshape(-1), 3 * w
        else:
            pixels, step = mosaic_rggb(bgr).reshape(-1), w
        G = self.ts.types
        return FOREIGN_TOPICS["image"], "sensor_msgs/msg/Image", G["sensor_msgs/msg/Image"](
            header=dataclasses.replace(msg.header, frame_id=CAMERA_OPTICAL), height=h, width=w,
            encoding=self.encoding, is_bigendian=0, step=step, data=pixels)

    def convert(self, schema: str, topic: str, msg: Any) -> tuple[str, str, Any] | None:
        if schema == "sensor_msgs/msg/Imu":
            return self.imu(msg)
        if schema == "sensor_msgs/msg/NavSatFix":
            return self.gnss(msg)
        if schema == "nav_msgs/msg/Odometry":
            return self.odometry(msg)
        if schema == "sensor_msgs/msg/PointCloud2":
            return self.lidar(msg)
        if schema == "sensor_msgs/msg/CameraInfo":
            return self.camera_info(msg) if topic == self.camera_info_topic else None
        if schema in ("sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/Image"):
            return self.image(schema, msg) if f"/{SIM_CAMERA}/" in topic else None
        return None  # e.g. diagnostics: not part of the foreign log


def _source_messages(src: Path) -> Iterator[tuple[str, str, int, bytes]]:
    """(schema, topic, log time ns, CDR bytes) of the simulator's log, in log-time order."""
    with open(src, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=True):
            if schema is None:
                continue
            yield schema.name, channel.topic, int(message.log_time), bytes(message.data)


def convert_log(src: str | Path, bag_dir: str | Path, encoding: str = "bgr8",
                compress: bool = True) -> Path:
    """Rewrite the simulator's log ``src`` as a rosbag2 folder ``bag_dir`` (must not exist)
    holding one MCAP in the foreign conventions (see the module docstring); returns the
    ``.mcap`` path. ``compress``: zstd chunks (rosbag2's storage compression). Log times are
    the source's; header stamps are kept."""
    src, bag_dir = Path(src), Path(bag_dir)
    if not src.is_file():
        raise ConvertError(f"{src}: no such file")
    if bag_dir.exists():
        raise ConvertError(f"{bag_dir}: exists already (the converter writes a new rosbag2 folder)")
    conv = _Converter(src, encoding)
    # written inside a hidden folder beside it, moved into place once complete
    staging = bag_dir.parent / f".{bag_dir.name}.partial"
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    writer = Writer(staging / bag_dir.name, version=9, storage_plugin=StoragePlugin.MCAP)
    if compress:
        writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    try:
        _write_all(conv, src, writer)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    missing = [t for t in FOREIGN_TOPICS.values() if t not in conv.counts
               and t != FOREIGN_TOPICS["lidar"]]  # online drives have no LiDAR
    if missing:
        shutil.rmtree(staging, ignore_errors=True)
        raise ConvertError(f"{src}: the source gave nothing for {', '.join(missing)}")
    (staging / bag_dir.name).rename(bag_dir)
    staging.rmdir()
    return bag_dir / f"{bag_dir.name}.mcap"


def _static_tree(src: Path) -> tuple[int, bytes] | None:
    """(log time ns, CDR bytes) of the source's first /tf_static message."""
    topic = TopicConfig().tf_static
    with open(src, "rb") as f:
        for _schema, _channel, message in make_reader(f).iter_messages(topics=[topic], log_time_order=True):
            return int(message.log_time), bytes(message.data)
    return None


def _write_all(conv: _Converter, src: Path, writer: Writer) -> None:
    tree = _static_tree(src)
    if tree is None:
        raise conv._err(f"no {TopicConfig().tf_static}: the sensors' mountings are not known")
    tf_topic, tf_type, tf_msg = conv.tf_static(conv.ts.deserialize_cdr(tree[1], "tf2_msgs/msg/TFMessage"))
    with writer:
        # the static tree first (a recorder latches it at the start), at the first message's time
        first_ns = min(tree[0], next(_source_messages(src))[2])
        conns: dict[str, Any] = {tf_topic: writer.add_connection(tf_topic, tf_type, typestore=conv.ts)}
        writer.write(conns[tf_topic], first_ns, conv.ts.serialize_cdr(tf_msg, tf_type))
        conv.counts[tf_topic] = 1
        for schema, topic, log_ns, data in _source_messages(src):
            if topic == TopicConfig().tf_static:
                continue
            msg = conv.ts.deserialize_cdr(data, schema)
            out = conv.convert(schema, topic, msg)
            if out is None:
                continue
            ftopic, typename, fmsg = out
            if ftopic not in conns:
                conns[ftopic] = writer.add_connection(ftopic, typename, typestore=conv.ts)
            writer.write(conns[ftopic], log_ns, conv.ts.serialize_cdr(fmsg, typename))
            conv.counts[ftopic] = conv.counts.get(ftopic, 0) + 1
