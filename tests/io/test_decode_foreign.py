"""Messages written by another tool (rosbags' typestore and its rosbag2 MCAP writer), decoded by
ours: image encodings, CameraInfo distortion models, PointCloud2 layouts, pose sources, TF,
NavSatFix covariance types and status, and the one-line errors for what we cannot read."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from da4ad.fusion.config import FusionConfig, GnssConfig
from da4ad.fusion.eskf import Eskf
from da4ad.fusion.state import BASE_DIM, State
from da4ad.fusion.updaters.gnss import GnssUpdater, with_known_covariance
from da4ad.io import ros2_codec as R2
from da4ad.io.codec_base import DecodeContext
from da4ad.io.codecs import decode_error
from da4ad.io.errors import InputError, LogError
from da4ad.io.geodesy import Datum
from da4ad.io.images import DECODABLE_ENCODINGS
from da4ad.io.reader import LogReader
from da4ad.io.records import CameraFrame, CameraInfo, GnssFix, LidarScan, PoseStamped

STORE = get_typestore(Stores.ROS2_HUMBLE)
T = STORE.types
STAMP_NS = 1_700_000_000_123_456_789
DATUM = Datum(48.0, 11.0, 500.0)


def header(frame_id: str, stamp_ns: int = STAMP_NS) -> Any:
    return T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9),
        frame_id=frame_id)


def cdr(msg: Any, typename: str) -> bytes:
    return bytes(STORE.serialize_cdr(msg, typename))


def ctx() -> DecodeContext:
    return DecodeContext("foreign.mcap", DATUM)


def image_msg(frame_id: str, rows: np.ndarray, width: int, encoding: str,
              is_bigendian: int = 0) -> bytes:
    """sensor_msgs/Image from already laid out rows (H, step) uint8."""
    h, step = rows.shape
    return cdr(T["sensor_msgs/msg/Image"](header=header(frame_id), height=h, width=width,
                                          encoding=encoding, is_bigendian=is_bigendian,
                                          step=step, data=rows.reshape(-1)),
               "sensor_msgs/msg/Image")


def decode_image_msg(data: bytes) -> CameraFrame:
    frame = R2.decode_image(data, 0, ctx())
    assert frame.image.dtype == np.uint8 and frame.image.ndim == 3 and frame.image.shape[2] == 3
    return frame


def smooth_rgb(h: int = 48, w: int = 64) -> np.ndarray:
    y, x = np.mgrid[0:h, 0:w].astype(float)
    return np.stack([128 + 100 * np.sin(x / 9), 128 + 100 * np.cos(y / 7),
                     128 + 80 * np.sin((x + y) / 11)], axis=2).astype(np.uint8)


# --------------------------------------------------------------------------- images

RNG_IMAGE = np.random.default_rng(7).integers(0, 256, (6, 10, 3), dtype=np.uint8)


@pytest.mark.parametrize("encoding, make", [
    ("rgb8", lambda im: im),
    ("bgr8", lambda im: im[:, :, ::-1]),
    ("rgba8", lambda im: np.concatenate([im, np.full(im.shape[:2] + (1,), 9, np.uint8)], 2)),
    ("bgra8", lambda im: np.concatenate([im[:, :, ::-1], np.full(im.shape[:2] + (1,), 9, np.uint8)], 2)),
])
def test_colour_encodings_decode_exactly_with_padded_rows(encoding, make) -> None:
    pixels = make(RNG_IMAGE)
    h, w, ch = pixels.shape
    for pad in (0, 6):  # unpadded and rows padded to `step`, as drivers align them
        rows = np.full((h, w * ch + pad), 0xAB, np.uint8)
        rows[:, :w * ch] = pixels.reshape(h, -1)
        frame = decode_image_msg(image_msg("camera_front", rows, w, encoding))
        np.testing.assert_array_equal(frame.image, RNG_IMAGE)
        assert (frame.camera, frame.encoding, frame.stamp_ns) == ("front", encoding, STAMP_NS)


def test_mono8_and_mono16_both_byte_orders() -> None:
    grey = RNG_IMAGE[:, :, 0]
    h, w = grey.shape
    rows = np.zeros((h, w + 3), np.uint8)
    rows[:, :w] = grey
    np.testing.assert_array_equal(decode_image_msg(image_msg("cam", rows, w, "mono8")).image,
                                  np.repeat(grey[:, :, None], 3, axis=2))
    wide = grey.astype(np.uint16) * 256 + 77  # bytes differ: the byte order shows
    want = np.rint(wide / 257.0).astype(np.uint8)  # the 16-bit range onto 8 bits
    for order, flag in (("<u2", 0), (">u2", 1)):
        raw = np.zeros((h, 2 * w + 4), np.uint8)
        raw[:, :2 * w] = wide.astype(order).view(np.uint8).reshape(h, -1)
        got = decode_image_msg(image_msg("cam", raw, w, "mono16", flag)).image
        np.testing.assert_array_equal(got, np.repeat(want[:, :, None], 3, axis=2))
    # a byte order ignored would read a different picture
    raw = wide.astype(">u2").view(np.uint8).reshape(h, -1)
    assert not np.array_equal(decode_image_msg(image_msg("cam", raw, w, "mono16", 0)).image[:, :, 0],
                              want)


# ROS pattern -> channel (0 R, 1 G, 2 B) of the tile's pixels (0,0), (0,1), (1,0), (1,1), per the
# ROS image_encodings names (read left to right, top to bottom)
BAYER = {"bayer_rggb8": (0, 1, 1, 2), "bayer_bggr8": (2, 1, 1, 0),
         "bayer_gbrg8": (1, 2, 0, 1), "bayer_grbg8": (1, 0, 2, 1)}


@pytest.mark.parametrize("encoding", sorted(BAYER))
def test_bayer_patterns_demosaic_back_to_the_image(encoding) -> None:
    rgb = smooth_rgb()
    mosaic = np.empty(rgb.shape[:2], np.uint8)
    for k, c in enumerate(BAYER[encoding]):
        i, j = divmod(k, 2)
        mosaic[i::2, j::2] = rgb[i::2, j::2, c]
    got = decode_image_msg(image_msg("cam", mosaic, rgb.shape[1], encoding)).image
    err = np.abs(got.astype(int) - rgb)[4:-4, 4:-4]
    assert err.mean() < 2.0, f"{encoding}: mean error {err.mean():.2f}"
    # each other pattern's reading of the same mosaic is far off (the naming matters)
    for other in set(BAYER) - {encoding}:
        wrong = decode_image_msg(image_msg("cam", mosaic, rgb.shape[1], other)).image
        assert np.abs(wrong.astype(int) - rgb)[4:-4, 4:-4].mean() > 20.0


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "rgba8", "bgra8", "mono8", "mono16",
                                      *sorted(BAYER)])
def test_encode_image_is_read_by_rosbags_and_by_us(encoding) -> None:
    rgb = smooth_rgb(12, 16)
    data = R2.encode_image(CameraFrame(STAMP_NS, "front", rgb), encoding)
    msg = STORE.deserialize_cdr(data, "sensor_msgs/msg/Image")  # the foreign reader
    assert (msg.encoding, msg.width, msg.height, msg.header.frame_id) == (encoding, 16, 12,
                                                                         "camera_front")
    back = decode_image_msg(data).image
    if encoding.startswith("bayer"):
        assert np.abs(back.astype(int) - rgb)[2:-2, 2:-2].mean() < 4.0
    elif encoding.startswith("mono"):
        np.testing.assert_array_equal(back[:, :, 0], cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))
    else:
        np.testing.assert_array_equal(back, rgb)


@pytest.mark.parametrize("fmt, ext", [("jpeg", ".jpg"), ("png", ".png")])
def test_compressed_image_jpeg_and_png(fmt, ext) -> None:
    rgb = smooth_rgb()
    ok, buf = cv2.imencode(ext, rgb[:, :, ::-1])
    assert ok
    data = cdr(T["sensor_msgs/msg/CompressedImage"](header=header("camera_left"), format=fmt,
                                                    data=buf.reshape(-1)),
               "sensor_msgs/msg/CompressedImage")
    frame = R2.decode_compressed_image(data, 0, ctx())
    assert frame.camera == "left" and frame.image.shape == rgb.shape
    if fmt == "png":
        np.testing.assert_array_equal(frame.image, rgb)
    else:
        assert np.abs(frame.image.astype(int) - rgb).mean() < 3.0


def _one_line_error(decoder: Any, data: bytes, match: str) -> str:
    with pytest.raises(ValueError) as err:
        decoder(data, 0, ctx())
    wrapped = decode_error("foreign.mcap", "/sensors/cam0/image", 5, "sensor_msgs/msg/Image",
                           err.value)
    text = str(wrapped)
    assert isinstance(wrapped, LogError) and "\n" not in text
    assert "/sensors/cam0/image" in text
    assert match in text, text
    return text


def test_image_errors_are_one_line() -> None:
    rows = np.zeros((4, 8), np.uint8)
    text = _one_line_error(R2.decode_image, image_msg("cam", rows, 4, "yuv422"), "'yuv422'")
    assert all(e in text for e in DECODABLE_ENCODINGS)
    short = image_msg("cam", np.zeros((3, 12), np.uint8), 4, "rgb8")
    msg = STORE.deserialize_cdr(short, "sensor_msgs/msg/Image")
    msg.height = 4  # claims 4 rows of 12 bytes, holds 3
    _one_line_error(R2.decode_image, cdr(msg, "sensor_msgs/msg/Image"),
                    "has 36 bytes, expected 4 rows of 12 bytes")
    _one_line_error(R2.decode_image, image_msg("cam", np.zeros((2, 8), np.uint8), 4, "rgb8"),
                    "step 8 bytes is shorter than a row")
    tiff = cdr(T["sensor_msgs/msg/CompressedImage"](header=header("cam"), format="tiff",
                                                    data=np.frombuffer(b"II*\x00" + bytes(60),
                                                                       np.uint8)),
               "sensor_msgs/msg/CompressedImage")
    _one_line_error(R2.decode_compressed_image, tiff, "unsupported CompressedImage format 'tiff'")
    with pytest.raises(InputError, match="cannot write image encoding 'yuv422'"):
        R2.encode_image(CameraFrame(0, "front", smooth_rgb(4, 4)), "yuv422")


# --------------------------------------------------------------------------- CameraInfo

def camera_info_msg(model: str, d: list[float], frame_id: str = "cam_front_optical") -> bytes:
    K = np.array([[900.0, 0, 640], [0, 905.0, 360], [0, 0, 1]])
    P = np.hstack([K, np.zeros((3, 1))])
    roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0,
                                                do_rectify=False)
    return cdr(T["sensor_msgs/msg/CameraInfo"](
        header=header(frame_id), height=720, width=1280, distortion_model=model,
        d=np.array(d, np.float64), k=K.reshape(9), r=np.eye(3).reshape(9), p=P.reshape(12),
        binning_x=0, binning_y=0, roi=roi), "sensor_msgs/msg/CameraInfo")


@pytest.mark.parametrize("model, d", [
    ("plumb_bob", [-0.3, 0.1, 0.001, -0.002, -0.02]),
    ("rational_polynomial", [-0.3, 0.1, 0.001, -0.002, -0.02, 0.01, 0.02, 0.003]),
    ("equidistant", [0.05, -0.01, 0.002, -0.0005]),
])
def test_camera_info_distortion_models_round_trip(model, d) -> None:
    c = ctx()
    info = R2.decode_camera_info(camera_info_msg(model, d), 0, c)
    assert info.distortion_model == model and info.name == "cam_front_optical"
    np.testing.assert_array_equal(info.distortion, d)
    assert (info.width, info.height, info.K[0, 0], info.K[1, 2]) == (1280, 720, 900.0, 360.0)
    assert c.camera_infos[info.name] is info
    # and our encoder writes what rosbags reads back
    msg = STORE.deserialize_cdr(R2.encode_camera_info(info, STAMP_NS), "sensor_msgs/msg/CameraInfo")
    assert msg.distortion_model == model
    np.testing.assert_array_equal(msg.d, d)
    np.testing.assert_array_equal(msg.p.reshape(3, 4)[:, :3], info.K)


def test_camera_info_without_distortion_and_errors() -> None:
    info = R2.decode_camera_info(camera_info_msg("plumb_bob", []), 0, ctx())
    assert info.distortion_model == "plumb_bob"
    np.testing.assert_array_equal(info.distortion, np.zeros(5))
    assert R2.decode_camera_info(camera_info_msg("", []), 0, ctx()).distortion_model == "plumb_bob"
    for model, d, match in (("plumb_bob", [0.1, 0.2, 0.0, 0.0], "plumb_bob takes 5 coefficients (D), got 4"),
                            ("equidistant", [0.1] * 5, "equidistant takes 4 coefficients (D), got 5"),
                            ("kannala_brandt", [0.1] * 4, "unknown distortion_model 'kannala_brandt'")):
        text = _one_line_error(R2.decode_camera_info, camera_info_msg(model, d), match)
        assert "cam_front_optical" in text
    bad = CameraInfo("front", 64, 32, np.eye(3), np.eye(4), np.zeros(8), distortion_model="plumb_bob")
    with pytest.raises(InputError, match="plumb_bob takes 5 coefficients"):
        R2.encode_camera_info(bad, STAMP_NS)


# --------------------------------------------------------------------------- PointCloud2

def field(name: str, offset: int, datatype: int) -> Any:
    return T["sensor_msgs/msg/PointField"](name=name, offset=offset, datatype=datatype, count=1)


def cloud_msg(arr: np.ndarray, fields: list[Any], height: int, width: int, row_pad: int = 0,
              bigendian: bool = False, stamp_ns: int = STAMP_NS) -> bytes:
    step = arr.dtype.itemsize
    rows = np.zeros((height, width * step + row_pad), np.uint8)
    rows[:, :width * step] = arr.view(np.uint8).reshape(height, -1)
    return cdr(T["sensor_msgs/msg/PointCloud2"](
        header=header("lidar_top", stamp_ns), height=height, width=width, fields=fields,
        is_bigendian=bigendian, point_step=step, row_step=width * step + row_pad,
        data=rows.reshape(-1), is_dense=False), "sensor_msgs/msg/PointCloud2")


def test_cloud_float64_without_intensity_or_ring() -> None:
    rng = np.random.default_rng(1)
    xyz = rng.normal(0, 20, (50, 3))
    dt = np.dtype({"names": ["x", "y", "z"], "formats": ["<f8"] * 3, "offsets": [0, 8, 16],
                   "itemsize": 32})  # 8 bytes of padding per point
    arr = np.zeros(50, dt)
    arr["x"], arr["y"], arr["z"] = xyz.T
    scan = R2.decode_pointcloud(cloud_msg(arr, [field("x", 0, 8), field("y", 8, 8),
                                                field("z", 16, 8)], 1, 50, row_pad=5), 0, ctx())
    assert isinstance(scan, LidarScan) and scan.frame_id == "lidar_top"
    np.testing.assert_array_equal(scan.points, xyz.astype(np.float32))
    assert scan.points.dtype == np.float32 and scan.point_time is None
    np.testing.assert_array_equal(scan.intensity, np.zeros(50, np.float32))
    assert scan.ring.dtype == np.uint16 and not scan.ring.any()


@pytest.mark.parametrize("bigendian", [False, True])
def test_cloud_float32_with_intensity_ring_and_relative_time(bigendian) -> None:
    e = ">" if bigendian else "<"
    n = 40
    rng = np.random.default_rng(2)
    dt = np.dtype({"names": ["x", "y", "z", "intensity", "t", "ring"],
                   "formats": [e + "f4"] * 3 + [e + "u2", e + "u4", "u1"],
                   "offsets": [0, 4, 8, 12, 16, 20], "itemsize": 24})
    arr = np.zeros(n, dt)
    for k in "xyz":
        arr[k] = rng.normal(0, 10, n)
    arr["intensity"] = rng.integers(0, 4000, n)
    arr["t"] = np.linspace(0, 99_000_000, n).astype(np.uint32)  # ns after the stamp (Ouster)
    arr["ring"] = np.arange(n) % 64
    fields = [field("x", 0, 7), field("y", 4, 7), field("z", 8, 7), field("intensity", 12, 4),
              field("t", 16, 6), field("ring", 20, 2)]
    scan = R2.decode_pointcloud(cloud_msg(arr, fields, 1, n, bigendian=bigendian), 0, ctx())
    np.testing.assert_array_equal(scan.points[:, 1], arr["y"].astype(np.float32))
    np.testing.assert_array_equal(scan.intensity, arr["intensity"].astype(np.float32))
    np.testing.assert_array_equal(scan.ring, arr["ring"].astype(np.uint16))
    np.testing.assert_allclose(scan.point_time, arr["t"] * 1e-9, rtol=0, atol=1e-15)


@pytest.mark.parametrize("name, datatype, values, expected", [
    ("time", 7, np.linspace(-0.1, 0.0, 8), np.linspace(-0.1, 0.0, 8)),  # Velodyne: relative s
    ("timestamp", 8, STAMP_NS * 1e-9 + np.linspace(0, 0.1, 8), np.linspace(0, 0.1, 8)),  # abs s
    ("timestamp", 8, STAMP_NS + np.linspace(0, 1e8, 8), np.linspace(0, 0.1, 8)),  # absolute ns
    ("offset_time", 6, np.linspace(0, 1e8, 8), np.linspace(0, 0.1, 8)),  # Livox: relative ns
    ("time_stamp", 8, np.linspace(0, 5e7, 8), np.linspace(0, 0.05, 8)),  # float relative ns
])
def test_cloud_time_fields_relative_or_absolute(name, datatype, values, expected) -> None:
    code = {6: "<u4", 7: "<f4", 8: "<f8"}[datatype]
    dt = np.dtype({"names": ["x", "y", "z", name], "formats": ["<f4"] * 3 + [code],
                   "offsets": [0, 4, 8, 16], "itemsize": 24})
    arr = np.zeros(8, dt)
    arr["x"] = np.arange(8)
    arr[name] = values
    fields = [field("x", 0, 7), field("y", 4, 7), field("z", 8, 7), field(name, 16, datatype)]
    scan = R2.decode_pointcloud(cloud_msg(arr, fields, 1, 8), 0, ctx())
    # float32 relative s keep about 0.01 us, float64 absolute s about 0.2 us
    np.testing.assert_allclose(scan.point_time, expected, rtol=0, atol=1e-6)


def test_cloud_time_far_from_the_stamp_is_an_error() -> None:
    dt = np.dtype({"names": ["x", "y", "z", "time"], "formats": ["<f4"] * 3 + ["<f8"],
                   "offsets": [0, 4, 8, 12], "itemsize": 20})
    arr = np.zeros(4, dt)
    arr["time"] = 5.0e11  # neither within 2 s of the stamp nor a sweep's relative time
    fields = [field("x", 0, 7), field("y", 4, 7), field("z", 8, 7), field("time", 12, 8)]
    with pytest.raises(ValueError, match="time field 'time'"):
        R2.decode_pointcloud(cloud_msg(arr, fields, 1, 4), 0, ctx())


def test_organized_cloud_with_nan_holes_is_flattened() -> None:
    h, w = 4, 6
    dt = np.dtype({"names": ["x", "y", "z", "intensity"], "formats": ["<f4"] * 4,
                   "offsets": [0, 4, 8, 16], "itemsize": 32})
    arr = np.zeros(h * w, dt)
    arr["x"] = np.arange(h * w)
    arr["y"], arr["z"], arr["intensity"] = 1.0, 2.0, np.arange(h * w) * 0.5
    holes = [3, 7, 8, 20]
    arr["y"][holes[:2]] = np.nan
    arr["z"][holes[2:]] = np.nan
    fields = [field("x", 0, 7), field("y", 4, 7), field("z", 8, 7), field("intensity", 16, 7)]
    scan = R2.decode_pointcloud(cloud_msg(arr, fields, h, w, row_pad=7), 0, ctx())
    keep = np.setdiff1d(np.arange(h * w), holes)
    np.testing.assert_array_equal(scan.points[:, 0], keep.astype(np.float32))
    np.testing.assert_array_equal(scan.intensity, keep * 0.5)
    assert np.isfinite(scan.points).all() and scan.ring.shape == (len(keep),)


def test_cloud_errors_are_one_line() -> None:
    dt = np.dtype({"names": ["x", "y", "z"], "formats": ["<i2"] * 3, "offsets": [0, 2, 4],
                   "itemsize": 6})
    ints = cloud_msg(np.zeros(3, dt), [field("x", 0, 3), field("y", 2, 3), field("z", 4, 3)],
                     1, 3)
    _one_line_error(R2.decode_pointcloud, ints, "field 'x' must be FLOAT32 or FLOAT64, got INT16")
    dt = np.dtype({"names": ["x", "y"], "formats": ["<f4"] * 2, "offsets": [0, 4], "itemsize": 8})
    _one_line_error(R2.decode_pointcloud, cloud_msg(np.zeros(3, dt), [field("x", 0, 7),
                                                                      field("y", 4, 7)], 1, 3),
                    "lacks field 'z'")
    msg = STORE.deserialize_cdr(R2.encode_pointcloud(LidarScan(STAMP_NS, np.zeros((5, 3), np.float32),
                                                               np.zeros(5, np.float32),
                                                               np.zeros(5, np.uint16))),
                                "sensor_msgs/msg/PointCloud2")
    msg.width = 6
    msg.row_step = 6 * msg.point_step
    _one_line_error(R2.decode_pointcloud, cdr(msg, "sensor_msgs/msg/PointCloud2"),
                    "data has 90 bytes, expected 1 rows of 108 bytes")


def test_our_cloud_with_point_time_round_trips() -> None:
    rng = np.random.default_rng(3)
    scan = LidarScan(STAMP_NS, rng.normal(size=(9, 3)).astype(np.float32),
                     rng.uniform(0, 1, 9).astype(np.float32), np.arange(9, dtype=np.uint16),
                     "lidar", np.linspace(-0.05, 0.05, 9))
    back = R2.decode_pointcloud(R2.encode_pointcloud(scan), 0, ctx())
    np.testing.assert_array_equal(back.points, scan.points)
    np.testing.assert_array_equal(back.ring, scan.ring)
    np.testing.assert_array_equal(back.point_time, scan.point_time)


# --------------------------------------------------------------------------- poses and TF

def pose_fields(p: tuple[float, float, float], q: tuple[float, float, float, float]) -> Any:
    return T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]),
                                       orientation=T["geometry_msgs/msg/Quaternion"](
                                           x=q[0], y=q[1], z=q[2], w=q[3]))


Q = (0.0, 0.0, np.sin(0.3), np.cos(0.3))


def test_pose_sources() -> None:
    ps = R2.decode_pose_stamped(cdr(T["geometry_msgs/msg/PoseStamped"](
        header=header("map"), pose=pose_fields((1.0, 2.0, 3.0), Q)),
        "geometry_msgs/msg/PoseStamped"), 0, ctx())
    assert isinstance(ps, PoseStamped) and (ps.frame_id, ps.child_frame_id) == ("map", "base_link")
    np.testing.assert_array_equal(ps.position, [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(ps.orientation, Q)
    assert ps.stamp_ns == STAMP_NS and ps.covariance is None

    cov = np.diag(np.arange(1.0, 7.0))
    pwc = R2.decode_pose_with_covariance(cdr(T["geometry_msgs/msg/PoseWithCovarianceStamped"](
        header=header("map"), pose=T["geometry_msgs/msg/PoseWithCovariance"](
            pose=pose_fields((4.0, 5.0, 6.0), Q), covariance=cov.reshape(36))),
        "geometry_msgs/msg/PoseWithCovarianceStamped"), 0, ctx())
    np.testing.assert_array_equal(pwc.covariance, cov)
    np.testing.assert_array_equal(pwc.position, [4.0, 5.0, 6.0])

    v_body = np.array([10.0, 0.5, 0.0])
    odom = R2.decode_odometry(cdr(T["nav_msgs/msg/Odometry"](
        header=header("odom_ins"), child_frame_id="vehicle",
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose_fields((7.0, 8.0, 9.0), Q),
                                                       covariance=cov.reshape(36)),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](
            twist=T["geometry_msgs/msg/Twist"](
                linear=T["geometry_msgs/msg/Vector3"](x=v_body[0], y=v_body[1], z=v_body[2]),
                angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.2)),
            covariance=np.zeros(36))), "nav_msgs/msg/Odometry"), 0, ctx())
    assert (odom.frame_id, odom.child_frame_id) == ("odom_ins", "vehicle")
    yaw = 0.6
    R = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    np.testing.assert_allclose(odom.linear_velocity, R @ v_body, atol=1e-12)  # into frame_id
    np.testing.assert_array_equal(odom.angular_velocity, [0.0, 0.0, 0.2])


def test_tf_message_static_and_dynamic() -> None:
    def ts(parent: str, child: str, x: float, stamp: int) -> Any:
        return T["geometry_msgs/msg/TransformStamped"](
            header=header(parent, stamp), child_frame_id=child,
            transform=T["geometry_msgs/msg/Transform"](
                translation=T["geometry_msgs/msg/Vector3"](x=x, y=0.0, z=0.0),
                rotation=T["geometry_msgs/msg/Quaternion"](x=1.0, y=0.0, z=0.0, w=0.0)))
    data = cdr(T["tf2_msgs/msg/TFMessage"](transforms=[ts("vehicle", "imu_link", 0.4, 0),
                                                       ts("map", "vehicle", 12.0, STAMP_NS)]),
               "tf2_msgs/msg/TFMessage")
    static, dynamic = R2.decode_tf(data, 5, ctx())
    assert (static.parent, static.child, static.stamp_ns) == ("vehicle", "imu_link", 0)
    np.testing.assert_allclose(static.T_parent_child[:3, :3], np.diag([1.0, -1.0, -1.0]))
    assert (dynamic.parent, dynamic.child, dynamic.stamp_ns) == ("map", "vehicle", STAMP_NS)
    assert dynamic.T_parent_child[0, 3] == 12.0


# --------------------------------------------------------------------------- NavSatFix

def navsatfix_msg(cov_type: int, status: int, cov: np.ndarray) -> bytes:
    return cdr(T["sensor_msgs/msg/NavSatFix"](
        header=header("gps_antenna"),
        status=T["sensor_msgs/msg/NavSatStatus"](status=status, service=1),
        latitude=48.0001, longitude=11.0002, altitude=501.0,
        position_covariance=cov.reshape(9), position_covariance_type=cov_type),
        "sensor_msgs/msg/NavSatFix")


FULL = np.array([[0.5, 0.1, 0.0], [0.1, 0.6, 0.02], [0.0, 0.02, 2.0]])


@pytest.mark.parametrize("cov_type", [0, 1, 2, 3])
def test_navsatfix_covariance_types(cov_type) -> None:
    fix = R2.decode_navsatfix(navsatfix_msg(cov_type, 0, FULL), 0, ctx())
    assert isinstance(fix, GnssFix) and fix.covariance_type == cov_type and fix.status == 0
    assert fix.frame_id == "gps_antenna" and np.isfinite(fix.position).all()
    expected = {0: np.full((3, 3), np.nan), 1: FULL, 2: np.diag(np.diag(FULL)), 3: FULL}[cov_type]
    np.testing.assert_array_equal(fix.covariance, expected)
    # the updater: type 0 takes the configured default, the others their own
    cfg = GnssConfig(unknown_covariance_sigma=(2.0, 3.0, 5.0), variance_floor=(0.0, 0.0, 0.0),
                     error_state={"enabled": False})
    used = with_known_covariance(fix, cfg)
    state = State(0, np.zeros(3), np.zeros(3), np.eye(3), np.zeros(3), np.zeros(3),
                  np.array([0.0, 0.0, -9.81]), np.eye(BASE_DIM) * 0.01)
    lin = GnssUpdater(cfg).linearize(state, used)
    want = np.diag([4.0, 9.0]) if cov_type == 0 else expected[:2, :2]
    np.testing.assert_allclose(lin.R, want, rtol=0, atol=1e-15)


def test_navsatfix_without_a_fix_is_counted_not_used(caplog) -> None:
    fix = R2.decode_navsatfix(navsatfix_msg(2, -1, FULL), 0, ctx())
    assert fix.status == -1
    f = Eskf(FusionConfig())
    with caplog.at_level(logging.WARNING, logger="da4ad.fusion"):
        for k in range(3):
            f.feed_gnss(GnssFix(fix.stamp_ns + k, fix.position, fix.covariance, status=-1))
    d = f.diagnostics
    assert d.gnss_received == 3 and d.gnss_not_available == 3
    assert d.measurements_before_init == 0  # not offered as a start fix either
    lines = [r.getMessage() for r in caplog.records if "no fix" in r.getMessage()]
    assert len(lines) == 1 and "status -1" in lines[0]


def test_navsatfix_written_and_read_keeps_its_type() -> None:
    for cov_type in (0, 1, 2, 3):
        fix = GnssFix(STAMP_NS, np.zeros(3), np.diag([0.5, 0.6, 2.0]), status=1,
                      covariance_type=cov_type)
        msg = STORE.deserialize_cdr(R2.encode_navsatfix(fix, 48.0, 11.0, 500.0),
                                    "sensor_msgs/msg/NavSatFix")
        assert msg.position_covariance_type == cov_type and msg.status.status == 1
        assert (not msg.position_covariance.any()) == (cov_type == 0)
    with pytest.raises(InputError, match="covariance_type must be"):
        R2.encode_navsatfix(GnssFix(STAMP_NS, np.zeros(3), np.eye(3), covariance_type=4), 0, 0, 0)


# --------------------------------------------------------------------------- a foreign log

def test_rosbags_log_with_renamed_topics_decodes_by_schema(tmp_path: Path) -> None:
    """A rosbag2 MCAP from rosbags' own writer, topics named as a user's stack names them: the
    reader picks each decoder by schema, whatever the topic."""
    bag = tmp_path / "drive"
    rgb = smooth_rgb(8, 12)
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        def put(topic: str, typename: str, data: bytes, t: int) -> None:
            conn = w.add_connection(topic, typename, typestore=STORE)
            w.write(conn, t, data)
        put("/sensors/cam0/raw", "sensor_msgs/msg/Image",
            R2.encode_image(CameraFrame(STAMP_NS, "cam0", rgb), "bgr8"), STAMP_NS)
        put("/localization/reference", "geometry_msgs/msg/PoseStamped",
            cdr(T["geometry_msgs/msg/PoseStamped"](header=header("map"),
                                                   pose=pose_fields((1.0, 2.0, 0.0), Q)),
                "geometry_msgs/msg/PoseStamped"), STAMP_NS + 1)
        put("/novatel/fix", "sensor_msgs/msg/NavSatFix", navsatfix_msg(0, 0, FULL), STAMP_NS + 2)
    path = next(bag.glob("*.mcap"))
    got = dict(LogReader(path, datum=DATUM).messages())
    assert set(got) == {"/sensors/cam0/raw", "/localization/reference", "/novatel/fix"}
    np.testing.assert_array_equal(got["/sensors/cam0/raw"].image, rgb)
    assert got["/sensors/cam0/raw"].encoding == "bgr8"
    assert isinstance(got["/localization/reference"], PoseStamped)
    assert got["/novatel/fix"].covariance_type == 0
