"""Our files decode with other people's readers; other people's (Foxglove) files with ours."""

from __future__ import annotations

import cv2
import pytest
import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.LocationFix_pb2 import LocationFix
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from mcap.reader import make_reader
from mcap.writer import Writer
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader
from scipy.spatial.transform import Rotation

from da4ad.io import schemas as S
from da4ad.io.geodesy import geodetic_to_enu
from da4ad.io.reader import LogReader
from da4ad.io.records import CameraFrame, GnssFix, PoseStamped, StaticTransform


def test_mcap_ros2_decoder_reads_our_log(full_log, h) -> None:
    """mcap's own reader with mcap_ros2's CDR decoder, no code of ours involved."""
    seen: dict[str, list] = {}
    with open(full_log.path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        for schema, channel, message, ros in reader.iter_decoded_messages(log_time_order=True):
            assert schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
            seen.setdefault(channel.topic, []).append((schema.name, message, ros))
    want = full_log.records

    name, msg, imu = seen[h.TOPIC_IMU][7]
    ref = want[h.TOPIC_IMU][7]
    assert name == "sensor_msgs/msg/Imu" and msg.log_time == ref.stamp_ns
    assert imu.header.stamp.sec * 10**9 + imu.header.stamp.nanosec == ref.stamp_ns
    assert imu.header.frame_id == "imu"
    assert [imu.angular_velocity.x, imu.angular_velocity.y, imu.angular_velocity.z] == \
        ref.angular_velocity.tolist()
    assert imu.linear_acceleration.z == ref.linear_acceleration[2]
    assert imu.orientation_covariance[0] == -1.0  # orientation unknown
    np.testing.assert_array_equal(np.reshape(imu.angular_velocity_covariance, (3, 3)),
                                  np.eye(3) * full_log.gyro_var)
    np.testing.assert_array_equal(np.reshape(imu.linear_acceleration_covariance, (3, 3)),
                                  np.eye(3) * full_log.accel_var)

    _n, _m, odom = seen[h.TOPIC_GT][3]
    ref = want[h.TOPIC_GT][3]
    assert odom.child_frame_id == "base_link" and odom.header.frame_id == "map"
    p, q = odom.pose.pose.position, odom.pose.pose.orientation
    assert [p.x, p.y, p.z] == ref.position.tolist()
    assert [q.x, q.y, q.z, q.w] == ref.orientation.tolist()
    np.testing.assert_array_equal(np.reshape(odom.pose.covariance, (6, 6)), ref.covariance)
    v = odom.twist.twist.linear  # ROS: twist in the child (body) frame
    v_body = Rotation.from_quat(ref.orientation).inv().apply(ref.linear_velocity)
    np.testing.assert_allclose([v.x, v.y, v.z], v_body, atol=1e-12)

    _n, _m, img = seen[h.TOPIC_IMAGE][0]
    assert img.format == "jpeg" and img.header.frame_id == "camera_front"
    bgr = cv2.imdecode(np.frombuffer(bytes(img.data), np.uint8), cv2.IMREAD_COLOR)
    assert h.psnr(bgr[:, :, ::-1], want[h.TOPIC_IMAGE][0].image) > 30.0

    _n, _m, ci = seen[h.TOPIC_INFO][0]
    assert (ci.width, ci.height, ci.distortion_model) == (64, 32, "plumb_bob")
    np.testing.assert_array_equal(np.reshape(ci.k, (3, 3)), full_log.info.K)

    _n, _m, cloud = seen[h.TOPIC_LIDAR][1]
    assert [f.name for f in cloud.fields] == ["x", "y", "z", "intensity", "ring"]
    assert cloud.width == 100 and cloud.point_step == 18
    dt = np.dtype({"names": ["x", "y", "z", "intensity", "ring"],
                   "formats": ["<f4"] * 4 + ["<u2"], "offsets": [0, 4, 8, 12, 16],
                   "itemsize": 18})
    arr = np.frombuffer(bytes(cloud.data), dt)
    np.testing.assert_array_equal(arr["y"], want[h.TOPIC_LIDAR][1].points[:, 1])
    np.testing.assert_array_equal(arr["ring"], want[h.TOPIC_LIDAR][1].ring)

    _n, _m, fix = seen[h.TOPIC_GNSS][0]
    enu = geodetic_to_enu(fix.latitude, fix.longitude, fix.altitude, h.DATUM)
    np.testing.assert_allclose(enu, want[h.TOPIC_GNSS][0].position, atol=1e-6)
    assert fix.position_covariance_type == want[h.TOPIC_GNSS][0].covariance_type

    _n, _m, diag = seen[h.TOPIC_DIAG][2]
    ref = want[h.TOPIC_DIAG][2]
    assert diag.status[0].name == "eskf" and diag.status[0].message == ref[3]
    assert {kv.key: kv.value for kv in diag.status[0].values} == ref[4]

    _n, _m, tf = seen["/tf_static"][0]
    assert tf.transforms[0].child_frame_id == "lidar"
    assert seen[h.TOPIC_POSE][0][0] == "geometry_msgs/msg/PoseWithCovarianceStamped"


def test_rosbags_reads_our_log(full_log, h) -> None:
    """rosbags opens the bare .mcap itself (the path evo takes) and deserializes each type."""
    with AnyReader([full_log.path]) as reader:
        topics = {name: t.msgtype for name, t in reader.topics.items()}
        assert topics[h.TOPIC_IMU] == "sensor_msgs/msg/Imu"
        assert topics[h.TOPIC_GT] == "nav_msgs/msg/Odometry"
        counts: dict[str, int] = {}
        first: dict[str, object] = {}
        for conn, t, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
            first.setdefault(conn.topic, (t, msg))
    want = full_log.records
    for topic, recs in want.items():
        assert counts[topic] == len(recs), topic
    t, imu = first[h.TOPIC_IMU]
    assert t == want[h.TOPIC_IMU][0].stamp_ns
    assert imu.angular_velocity.y == want[h.TOPIC_IMU][0].angular_velocity[1]
    _t, pose = first[h.TOPIC_POSE]
    np.testing.assert_array_equal(pose.pose.covariance.reshape(6, 6),
                                  want[h.TOPIC_POSE][0].covariance)
    _t, cloud = first[h.TOPIC_LIDAR]
    assert cloud.data.size == 100 * 18


def _foxglove_log(path, h) -> dict[str, object]:
    """A Foxglove-protobuf MCAP as a non-ROS tool writes it (mcap Writer, FileDescriptorSets)."""
    img = h.smooth_image(11)
    raw = h.smooth_image(12)
    ok, jpeg = cv2.imencode(".jpg", img[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    t = h.T0
    lat, lon, alt = 37.4225, -122.0845, 15.0
    q = Rotation.from_euler("z", 0.7).as_quat()
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="test")
        ids = {}
        for name, cls in S.FOXGLOVE_TYPES.items():
            ids[name] = w.register_schema(name, "protobuf", S.foxglove_descriptor_set(cls))

        def chan(topic: str, schema: str) -> int:
            return w.register_channel(topic, "protobuf", ids[schema])

        c_img = chan("/cam/front/jpeg", S.FOXGLOVE_COMPRESSED_IMAGE)
        c_raw = chan("/cam/left/raw", S.FOXGLOVE_RAW_IMAGE)
        c_bgr = chan("/cam/right/raw", S.FOXGLOVE_RAW_IMAGE)
        c_fix = chan("/gps", S.FOXGLOVE_LOCATION_FIX)
        c_pose = chan("/pose", S.FOXGLOVE_POSE_IN_FRAME)
        c_tf = chan("/tf_static", S.FOXGLOVE_FRAME_TRANSFORM)

        tf = FrameTransform(parent_frame_id="base_link", child_frame_id="camera_front")
        tf.timestamp.FromNanoseconds(t)
        tf.translation.x, tf.translation.z = 1.5, 1.2
        tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w = 0.0, 0.0, 0.0, 1.0
        w.add_message(c_tf, t, tf.SerializeToString(), t)

        m = CompressedImage(frame_id="camera_front", data=jpeg.tobytes(), format="jpeg")
        m.timestamp.FromNanoseconds(t + 1)
        w.add_message(c_img, t + 1, m.SerializeToString(), t + 1)
        rows = np.zeros((32, 64 * 3 + 8), np.uint8)  # rows padded to `step` bytes, as drivers do
        rows[:, :64 * 3] = raw.reshape(32, -1)
        m = RawImage(frame_id="camera_left", width=64, height=32, encoding="rgb8",
                     step=64 * 3 + 8, data=rows.tobytes())
        m.timestamp.FromNanoseconds(t + 2)
        w.add_message(c_raw, t + 2, m.SerializeToString(), t + 2)
        m = RawImage(frame_id="camera_right", width=64, height=32, encoding="bgr8",
                     step=64 * 3, data=raw[:, :, ::-1].tobytes())
        m.timestamp.FromNanoseconds(t + 3)
        w.add_message(c_bgr, t + 3, m.SerializeToString(), t + 3)
        m = LocationFix(frame_id="gps", latitude=lat, longitude=lon, altitude=alt,
                        position_covariance=[1, 0, 0, 0, 2, 0, 0, 0, 3],
                        position_covariance_type=LocationFix.DIAGONAL_KNOWN)
        m.timestamp.FromNanoseconds(t + 4)
        w.add_message(c_fix, t + 4, m.SerializeToString(), t + 4)
        m = PoseInFrame(frame_id="map")
        m.timestamp.FromNanoseconds(t + 5)
        m.pose.position.x, m.pose.position.y, m.pose.position.z = 10.0, -4.0, 0.5
        (m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z,
         m.pose.orientation.w) = q
        w.add_message(c_pose, t + 5, m.SerializeToString(), t + 5)
        w.finish()
    return {"img": img, "raw": raw, "lla": (lat, lon, alt), "q": q}


def test_reader_reads_foxglove_protobuf(tmp_path, h) -> None:
    path = tmp_path / "foxglove.mcap"
    ref = _foxglove_log(path, h)
    reader = LogReader(path, datum=h.DATUM)
    got = list(reader.messages())
    assert [t for t, _ in got] == ["/tf_static", "/cam/front/jpeg", "/cam/left/raw",
                                   "/cam/right/raw", "/gps", "/pose"]
    recs = dict(got)
    tf = recs["/tf_static"]
    assert isinstance(tf, StaticTransform) and (tf.parent, tf.child) == ("base_link",
                                                                         "camera_front")
    np.testing.assert_array_equal(tf.T_parent_child[:3, 3], [1.5, 0.0, 1.2])
    assert reader.static_transforms()[0].child == "camera_front"

    jpeg = recs["/cam/front/jpeg"]
    assert isinstance(jpeg, CameraFrame) and jpeg.camera == "front" and jpeg.stamp_ns == h.T0 + 1
    assert h.psnr(jpeg.image, ref["img"]) > 30.0
    left, right = recs["/cam/left/raw"], recs["/cam/right/raw"]
    assert (left.camera, right.camera) == ("left", "right")
    np.testing.assert_array_equal(left.image, ref["raw"])  # padded rows handled
    np.testing.assert_array_equal(right.image, ref["raw"])  # BGR turned into RGB

    fix = recs["/gps"]
    assert isinstance(fix, GnssFix) and fix.stamp_ns == h.T0 + 4
    np.testing.assert_array_equal(fix.covariance, np.diag([1.0, 2.0, 3.0]))
    np.testing.assert_allclose(fix.position, geodetic_to_enu(*ref["lla"], h.DATUM), atol=1e-9)

    pose = recs["/pose"]
    assert isinstance(pose, PoseStamped) and pose.frame_id == "map" and pose.covariance is None
    np.testing.assert_array_equal(pose.position, [10.0, -4.0, 0.5])
    np.testing.assert_array_equal(pose.orientation, ref["q"])

    info = reader.summary()
    assert info.topics["/cam/left/raw"].schema_name == "foxglove.RawImage"
    assert info.topics["/cam/left/raw"].message_encoding == "protobuf"
    assert info.complete is None  # not written by us


def test_foxglove_writer_output_is_plain_protobuf_mcap(tmp_path, h) -> None:
    from da4ad.io.errors import InputError
    from da4ad.io.writer import FoxgloveWriter

    path = tmp_path / "viz.mcap"
    q = Rotation.from_euler("z", -0.4).as_quat()
    with FoxgloveWriter(path) as w:
        for i in range(3):
            m = PoseInFrame(frame_id="map")
            m.timestamp.FromNanoseconds(h.T0 + i)
            m.pose.position.x = float(i)
            (m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z,
             m.pose.orientation.w) = q
            w.write("/fused/pose", m, h.T0 + i)
        with pytest.raises(InputError, match="already carries foxglove.PoseInFrame"):
            w.write("/fused/pose", LocationFix(), h.T0)
    # independent check: mcap + protobuf only
    with open(path, "rb") as f:
        items = [(s.name, s.encoding, c.message_encoding, m.log_time, m.data)
                 for s, c, m in make_reader(f).iter_messages()]
    assert [(n, e, me, t) for n, e, me, t, _ in items] == \
        [("foxglove.PoseInFrame", "protobuf", "protobuf", h.T0 + i) for i in range(3)]
    assert PoseInFrame.FromString(items[2][4]).pose.position.x == 2.0
    got = [r for _t, r in LogReader(path).messages()]
    assert [p.position[0] for p in got] == [0.0, 1.0, 2.0]
    assert LogReader(path).summary().complete is True


def test_evo_reads_trajectories_from_our_mcap(full_log, h) -> None:
    """evo's path for ``evo_ape mcap LOG /ref /est``: rosbags' rosbag2 Reader on the bare file."""
    from evo.tools.file_interface import read_bag_trajectory
    from rosbags.rosbag2 import Reader

    with Reader(full_log.path) as bag:
        gt = read_bag_trajectory(bag, h.TOPIC_GT)
        est = read_bag_trajectory(bag, h.TOPIC_POSE)
    want = full_log.records[h.TOPIC_GT]
    assert gt.num_poses == len(want) and est.num_poses == len(full_log.records[h.TOPIC_POSE])
    np.testing.assert_allclose(gt.timestamps, [p.stamp_ns / 1e9 for p in want], rtol=0,
                               atol=1e-6)  # evo keeps float seconds
    np.testing.assert_array_equal(gt.positions_xyz, [p.position for p in want])
    np.testing.assert_array_equal(gt.orientations_quat_wxyz[:, [1, 2, 3, 0]],
                                  [p.orientation for p in want])
