"""Every record type through LogWriter -> LogReader, exact where the encoding is exact."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from da4ad.io import schemas as S
from da4ad.io.errors import InputError, LogError
from da4ad.io.geodesy import Datum, enu_to_geodetic, geodetic_to_enu
from da4ad.io.loginfo import format_info
from da4ad.io.reader import LogReader
from da4ad.io.records import (CameraFrame, GnssFix, ImuSample, LidarScan, PoseStamped,
                              StaticTransform, CameraInfo)
from da4ad.io.codec_base import Diagnostic
from da4ad.io.writer import LogWriter


def by_topic(reader: LogReader, **kw) -> dict[str, list]:
    out: dict[str, list] = {}
    for topic, rec in reader.messages(**kw):
        out.setdefault(topic, []).append(rec)
    return out


def test_schema_texts_parse_and_match_the_standard() -> None:
    for typename in S.ROS2_TYPES:
        text = S.ros2_msgdef(typename)
        assert S.schema_matches_standard(typename, text)
    # a changed field type is a different layout
    bad = S.ros2_msgdef(S.IMU).replace("float64[9] orientation_covariance",
                                       "float32[9] orientation_covariance")
    assert not S.schema_matches_standard(S.IMU, bad)
    assert not S.schema_matches_standard(S.IMU, "garbage ==== text")


def test_every_record_type_round_trips(full_log, h) -> None:
    got = by_topic(LogReader(full_log.path))
    want = full_log.records
    assert set(got) == set(want) | {"/tf_static"}

    for a, b in zip(got[h.TOPIC_IMU], want[h.TOPIC_IMU], strict=True):
        assert isinstance(a, ImuSample)
        assert a.stamp_ns == b.stamp_ns and a.frame_id == b.frame_id
        np.testing.assert_array_equal(a.angular_velocity, b.angular_velocity)
        np.testing.assert_array_equal(a.linear_acceleration, b.linear_acceleration)

    for a, b in zip(got[h.TOPIC_GT], want[h.TOPIC_GT], strict=True):
        assert (a.stamp_ns, a.frame_id, a.child_frame_id) == (b.stamp_ns, "map", "base_link")
        np.testing.assert_array_equal(a.position, b.position)
        np.testing.assert_array_equal(a.orientation, b.orientation)
        np.testing.assert_array_equal(a.covariance, b.covariance)
        np.testing.assert_array_equal(a.angular_velocity, b.angular_velocity)
        # linear velocity goes world -> body (ROS) -> world: one rotation each way
        np.testing.assert_allclose(a.linear_velocity, b.linear_velocity, rtol=0, atol=1e-12)

    for a, b in zip(got[h.TOPIC_POSE], want[h.TOPIC_POSE], strict=True):
        assert a.stamp_ns == b.stamp_ns and a.frame_id == "map"
        np.testing.assert_array_equal(a.position, b.position)
        np.testing.assert_array_equal(a.orientation, b.orientation)
        np.testing.assert_array_equal(a.covariance, b.covariance)
        assert a.linear_velocity is None and a.angular_velocity is None

    for a, b in zip(got[h.TOPIC_LIDAR], want[h.TOPIC_LIDAR], strict=True):
        assert isinstance(a, LidarScan) and a.stamp_ns == b.stamp_ns and a.frame_id == "lidar"
        assert a.points.dtype == np.float32 and a.ring.dtype == np.uint16
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.intensity, b.intensity)
        np.testing.assert_array_equal(a.ring, b.ring)

    for a, b in zip(got[h.TOPIC_INFO], want[h.TOPIC_INFO], strict=True):
        assert (a.name, a.width, a.height, a.frame_id) == ("front", 64, 32, "camera_front")
        np.testing.assert_array_equal(a.K, b.K)
        np.testing.assert_array_equal(a.distortion, b.distortion)
        np.testing.assert_allclose(a.T_body_camera, b.T_body_camera, rtol=0, atol=1e-12)

    for a, b in zip(got[h.TOPIC_IMAGE], want[h.TOPIC_IMAGE], strict=True):
        assert isinstance(a, CameraFrame) and a.stamp_ns == b.stamp_ns and a.camera == "front"
        assert a.image.shape == (32, 64, 3) and a.image.dtype == np.uint8
        assert h.psnr(a.image, b.image) > 30.0  # JPEG is lossy; colour order must be RGB
        assert a.info is not None and a.info.name == "front"
        np.testing.assert_allclose(a.info.T_body_camera, full_log.info.T_body_camera, atol=1e-12)

    for a, b in zip(got[h.TOPIC_DIAG], want[h.TOPIC_DIAG], strict=True):
        assert a == Diagnostic(b[0], b[1], b[2], b[3], b[4])

    for a, b in zip(got[h.TOPIC_GNSS], want[h.TOPIC_GNSS], strict=True):
        assert isinstance(a, GnssFix) and a.stamp_ns == b.stamp_ns and a.status == 0
        # ENU -> lat/lon/alt (writer) -> ENU (reader): pymap3d round trip, far below 1 um
        np.testing.assert_allclose(a.position, b.position, rtol=0, atol=1e-6)
        np.testing.assert_array_equal(a.covariance, b.covariance)
        lat, lon, alt = enu_to_geodetic(b.position, h.DATUM)
        assert (a.latitude, a.longitude, a.altitude) == (float(lat), float(lon), float(alt))

    tfs = {(t.parent, t.child): t for t in got["/tf_static"]}
    assert set(tfs) == {("base_link", "lidar"), ("base_link", "camera_front")}
    np.testing.assert_allclose(tfs[("base_link", "lidar")].T_parent_child,
                               full_log.extra_static.T_parent_child, atol=1e-12)


def test_log_time_order_and_filters(full_log, h) -> None:
    reader = LogReader(full_log.path)
    stamps = [getattr(rec, "stamp_ns", None) for _t, rec in reader.messages(
        [h.TOPIC_IMU, h.TOPIC_GT, h.TOPIC_LIDAR])]
    assert stamps == sorted(stamps) and len(stamps) == 50 + 25 + 3

    only_imu = list(reader.messages(h.TOPIC_IMU))
    assert {t for t, _ in only_imu} == {h.TOPIC_IMU} and len(only_imu) == 50

    t_start = h.T0 + 10 * 5_000_000
    t_end = h.T0 + 20 * 5_000_000  # exclusive
    window = [r.stamp_ns for _t, r in reader.messages([h.TOPIC_IMU], t_start, t_end)]
    assert window == [h.T0 + i * 5_000_000 for i in range(10, 20)]
    assert list(reader.messages([h.TOPIC_IMU], start_ns=h.T0 + 10**12)) == []

    with pytest.raises(LogError, match=r"topic\(s\) /nope not in the log"):
        reader.messages(["/nope"])
    with pytest.raises(LogError, match="ends .* before it starts"):
        reader.messages(None, t_end, t_start)


def test_overlapping_chunks_merge_by_log_time(tmp_path, h) -> None:
    """Two topics written with stamps that go back in time across chunks still come out
    sorted (ties in file order)."""
    path = tmp_path / "overlap.mcap"
    stamps_a = [h.T0 + i * 1000 for i in range(300)]
    stamps_b = [h.T0 + 500 + i * 1000 for i in range(300)]
    with LogWriter(path, chunk_size=2048) as w:
        for t in stamps_a:  # all of A first, then all of B: chunks overlap in time
            w.write_imu("/a", ImuSample(t, np.zeros(3), np.zeros(3)), 0.0, 0.0)
        for t in stamps_b:
            w.write_imu("/b", ImuSample(t, np.ones(3), np.ones(3)), 0.0, 0.0)
    got = [(r.stamp_ns, t) for t, r in LogReader(path).messages()]
    assert [s for s, _ in got] == sorted(stamps_a + stamps_b)
    assert len(h.chunk_table(path)) > 4


def test_summary_and_info_text(full_log, h) -> None:
    info = LogReader(full_log.path).summary()
    assert info.topics[h.TOPIC_IMU].message_count == 50
    assert info.topics[h.TOPIC_IMU].schema_name == S.IMU
    assert info.topics[h.TOPIC_IMU].message_encoding == "cdr"
    assert info.topics[h.TOPIC_IMU].first_ns == h.T0
    assert info.topics[h.TOPIC_IMU].last_ns == h.T0 + 49 * 5_000_000
    assert info.topics[h.TOPIC_IMU].rate_hz == pytest.approx(200.0, rel=1e-12)
    assert info.topics[h.TOPIC_GT].rate_hz == pytest.approx(100.0, rel=1e-12)
    assert info.topics["/tf_static"].message_count == 2  # the lidar tf and the camera's
    assert info.message_count == sum(t.message_count for t in info.topics.values())
    assert info.start_ns == h.T0 and info.end_ns == h.T0 + 49 * 5_000_000
    assert info.size_bytes == full_log.path.stat().st_size
    assert info.complete is True
    assert info.metadata["da4ad.trial"] == {"name": "test", "seed": "0"}
    assert Datum.from_metadata(info.metadata["da4ad.datum"], "x") == h.DATUM
    text = format_info(info)
    assert h.TOPIC_IMU in text and "200.00" in text and "complete: yes" in text
    assert "sensor_msgs/msg/CompressedImage" in text


def test_static_transforms_and_camera_infos(full_log, h) -> None:
    reader = LogReader(full_log.path)
    tfs = {(t.parent, t.child): t for t in reader.static_transforms()}
    np.testing.assert_allclose(tfs[("base_link", "camera_front")].T_parent_child,
                               full_log.info.T_body_camera, atol=1e-12)
    infos = reader.camera_infos()
    assert list(infos) == ["front"]
    np.testing.assert_allclose(infos["front"].T_body_camera, full_log.info.T_body_camera,
                               atol=1e-12)
    # images alone still get their CameraInfo (preloaded from the camera_info topic)
    frames = [r for _t, r in reader.messages([h.TOPIC_IMAGE])]
    assert frames and all(f.info is not None and f.info.K[0, 0] == 40.0 for f in frames)


def test_png_images_are_lossless(tmp_path, h) -> None:
    path = tmp_path / "png.mcap"
    rng = np.random.default_rng(3)
    img = rng.integers(0, 256, (32, 64, 3), dtype=np.uint8)  # noise: only lossless survives
    with LogWriter(path) as w:
        w.write_image("/camera/left/image/compressed", CameraFrame(h.T0, "left", img), fmt="png")
    (topic, frame), = LogReader(path).messages()
    assert frame.camera == "left" and frame.info is None
    np.testing.assert_array_equal(frame.image, img)


def test_gnss_keeps_given_lat_lon_and_uses_datum(tmp_path, h) -> None:
    path = tmp_path / "gnss.mcap"
    lat, lon, alt = 37.4229, -122.0831, 20.0
    with LogWriter(path, datum=h.DATUM) as w:
        w.write_gnss("/gnss", GnssFix(h.T0, np.full(3, np.nan), np.eye(3), lat, lon, alt, 2))
    (_t, fix), = LogReader(path).messages()
    assert (fix.latitude, fix.longitude, fix.altitude, fix.status) == (lat, lon, alt, 2)
    np.testing.assert_allclose(fix.position, geodetic_to_enu(lat, lon, alt, h.DATUM), atol=1e-9)
    # about 111 m north and 88 m east of the datum
    assert 100 < fix.position[1] < 120 and 80 < fix.position[0] < 95
    # another datum given to the reader moves the ENU position
    other = Datum(37.4229, -122.0831, 20.0)
    (_t, fix2), = LogReader(path, datum=other).messages()
    np.testing.assert_allclose(fix2.position, np.zeros(3), atol=1e-6)


def test_gnss_without_datum_is_an_input_error(tmp_path, h) -> None:
    with LogWriter(tmp_path / "g.mcap") as w:
        with pytest.raises(InputError, match="no datum"):
            w.write_gnss("/gnss", GnssFix(h.T0, np.zeros(3), np.eye(3)))


def test_odometry_without_twist_or_covariance(tmp_path, h) -> None:
    path = tmp_path / "odom.mcap"
    q = Rotation.from_euler("z", 1.0).as_quat()
    with LogWriter(path) as w:
        w.write_odometry("/odom", PoseStamped(h.T0, np.array([1.0, 2.0, 3.0]), q, "odom", "car"))
        twist_cov = np.diag([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
        w.write_odometry("/odom", PoseStamped(h.T0 + 1, np.zeros(3), q,
                                              linear_velocity=np.array([1.0, 0.0, 0.0])),
                         twist_covariance=twist_cov)
    (_, a), (_, b) = LogReader(path).messages()
    assert (a.frame_id, a.child_frame_id, a.covariance) == ("odom", "car", None)
    np.testing.assert_array_equal(a.linear_velocity, np.zeros(3))
    np.testing.assert_allclose(b.linear_velocity, [1.0, 0.0, 0.0], atol=1e-15)


def test_writer_rejects_bad_records(tmp_path, h) -> None:
    with LogWriter(tmp_path / "bad.mcap") as w:
        with pytest.raises(InputError, match="angular_velocity: expected 3 values"):
            w.write_imu("/imu", ImuSample(h.T0, np.zeros(4), np.zeros(3)), 0.0, 0.0)
        with pytest.raises(InputError, match="stamp_ns must be in"):
            w.write_imu("/imu", ImuSample(-1, np.zeros(3), np.zeros(3)), 0.0, 0.0)
        with pytest.raises(InputError, match="unit quaternion"):
            w.write_odometry("/odom", PoseStamped(h.T0, np.zeros(3), np.array([0, 0, 0, 2.0])))
        with pytest.raises(InputError, match=r"\(H, W, 3\) uint8"):
            w.write_image("/img", CameraFrame(h.T0, "front", np.zeros((4, 4), np.uint8)))
        with pytest.raises(InputError, match="rigid"):
            w.write_tf_static([StaticTransform("a", "b", np.ones((4, 4)))])
        with pytest.raises(InputError, match="level must be"):
            w.write_diagnostics("/diag", h.T0, "x", 7, "", {})
        with pytest.raises(InputError, match="plumb_bob takes 5 coefficients"):
            w.write_camera_info("/ci", CameraInfo("c", 4, 4, np.eye(3), np.eye(4),
                                                  np.zeros(3)), h.T0)
        w.write_imu("/imu", ImuSample(h.T0, np.zeros(3), np.zeros(3)), 0.0, 0.0)
        with pytest.raises(InputError, match="already carries sensor_msgs/msg/Imu"):
            w.write_pose_with_covariance("/imu", PoseStamped(h.T0, np.zeros(3),
                                                             np.array([0, 0, 0, 1.0])))
    # the rejected writes left the file valid, holding the one good message
    assert [t for t, _ in LogReader(tmp_path / "bad.mcap").messages()] == ["/imu"]


def test_nan_values_are_data_not_errors(tmp_path, h) -> None:
    path = tmp_path / "nan.mcap"
    with LogWriter(path) as w:
        w.write_imu("/imu", ImuSample(h.T0, np.array([np.nan, 0, 0]), np.full(3, np.inf)),
                    1e-6, 1e-4)
    (_t, s), = LogReader(path).messages()
    assert np.isnan(s.angular_velocity[0]) and np.all(np.isinf(s.linear_acceleration))


def test_camera_info_without_tf_gets_nan_extrinsics(tmp_path, h, caplog) -> None:
    path = tmp_path / "notf.mcap"
    with LogWriter(path) as w:
        w.write_camera_info("/ci", h.camera_info("rear"), h.T0, publish_tf=False)
    (_t, info), = LogReader(path).messages()
    assert info.name == "rear" and np.all(np.isnan(info.T_body_camera))
    assert "no static transform base_link -> camera_rear" in caplog.text


@pytest.mark.parametrize("chunked", [True, False])
def test_files_without_summary_are_read_by_a_scan(tmp_path, h, chunked) -> None:
    """Other writers may leave out the summary (or chunking): read in file order by a scan."""
    from mcap.writer import IndexType, Writer

    from da4ad.io.ros2_codec import encode_imu
    path = tmp_path / "nosummary.mcap"
    with open(path, "wb") as f:
        w = Writer(f, use_chunking=chunked, index_types=IndexType.NONE, repeat_schemas=False,
                   repeat_channels=False, use_statistics=False, use_summary_offsets=False)
        w.start(profile="ros2", library="test")
        w.add_metadata("da4ad.datum", h.DATUM.to_metadata())
        sid = w.register_schema(S.IMU, "ros2msg", S.ros2_msgdef(S.IMU).encode())
        cid = w.register_channel("/imu", "cdr", sid)
        for i in range(20):
            w.add_message(cid, h.T0 + i, encode_imu(ImuSample(h.T0 + i, np.full(3, i),
                                                              np.zeros(3)), 0.0, 0.0), h.T0 + i)
        w.finish()
    reader = LogReader(path)
    got = [r for _t, r in reader.messages("/imu", start_ns=h.T0 + 5)]
    assert [r.stamp_ns for r in got] == [h.T0 + i for i in range(5, 20)]
    assert got[0].angular_velocity.tolist() == [5.0, 5.0, 5.0]
    info = reader.summary()
    assert info.topics["/imu"].message_count == 20 and info.start_ns == h.T0
    assert reader.datum == h.DATUM
    with pytest.raises(LogError, match="/nope not in the log"):
        list(reader.messages("/nope"))


@pytest.mark.parametrize("compression", ["lz4", "none"])
def test_other_chunk_compressions(tmp_path, h, compression) -> None:
    path = tmp_path / f"{compression}.mcap"
    samples = h.write_imu_log(path, 300, compression=compression)
    got = [r for _t, r in LogReader(path).messages()]
    assert [r.stamp_ns for r in got] == [s.stamp_ns for s in samples]
    np.testing.assert_array_equal(got[-1].linear_acceleration, samples[-1].linear_acceleration)


@pytest.mark.parametrize("frame", ["", "i", "imu", "imu_link", "imu_link_x", "a" * 17])
def test_fast_cdr_paths_agree_with_rosbags(frame) -> None:
    """The struct encoders/decoders of Imu and Odometry against rosbags' generated CDR, for
    frame ids of every alignment."""
    from da4ad.io import ros2_codec as C
    from da4ad.io.codec_base import DecodeContext

    store = S.typestore()
    ctx = DecodeContext("test")
    rng = np.random.default_rng(len(frame))
    s = ImuSample(1_234_567_890_123, rng.normal(size=3), rng.normal(size=3), frame)
    raw = C.encode_imu(s, 0.5, 0.25)
    ref = store.deserialize_cdr(raw, S.IMU)
    assert ref.header.frame_id == frame and ref.header.stamp.nanosec == 567_890_123
    assert [ref.angular_velocity.x, ref.angular_velocity.y, ref.angular_velocity.z] == \
        s.angular_velocity.tolist()
    assert raw == bytes(store.serialize_cdr(ref, S.IMU))  # byte-identical to rosbags
    back = C.decode_imu(raw, 0, ctx)
    assert back.frame_id == frame and back.stamp_ns == s.stamp_ns
    np.testing.assert_array_equal(back.linear_acceleration, s.linear_acceleration)

    q = Rotation.from_euler("xyz", rng.normal(size=3)).as_quat()
    pose = PoseStamped(s.stamp_ns, rng.normal(size=3), q, frame or "map", frame[::-1],
                       rng.normal(size=3), rng.normal(size=3), np.diag(rng.uniform(1, 2, 6)))
    raw = C.encode_odometry(pose, np.diag(rng.uniform(1, 2, 6)))
    ref = store.deserialize_cdr(raw, S.ODOMETRY)
    assert (ref.header.frame_id, ref.child_frame_id) == (pose.frame_id, pose.child_frame_id)
    assert raw == bytes(store.serialize_cdr(ref, S.ODOMETRY))
    back = C.decode_odometry(raw, 0, ctx)
    assert (back.frame_id, back.child_frame_id) == (pose.frame_id, pose.child_frame_id)
    np.testing.assert_array_equal(back.position, pose.position)
    np.testing.assert_array_equal(back.covariance, pose.covariance)
    np.testing.assert_allclose(back.linear_velocity, pose.linear_velocity, atol=1e-12)
    # big-endian CDR (legal, rare) takes the rosbags path and gives the same records
    big = bytes(store.serialize_cdr(ref, S.ODOMETRY, little_endian=False))
    assert big[:2] == b"\x00\x00"
    slow = C.decode_odometry(big, 0, ctx)
    np.testing.assert_array_equal(slow.position, back.position)
    np.testing.assert_array_equal(slow.covariance, back.covariance)
    np.testing.assert_array_equal(slow.linear_velocity, back.linear_velocity)
    big_imu = bytes(store.serialize_cdr(store.deserialize_cdr(C.encode_imu(s, 0.5, 0.25), S.IMU),
                                        S.IMU, little_endian=False))
    np.testing.assert_array_equal(C.decode_imu(big_imu, 0, ctx).angular_velocity,
                                  s.angular_velocity)


def test_quat_rotate_matches_scipy() -> None:
    from da4ad.io.codec_base import quat_rotate

    rng = np.random.default_rng(2)
    rots = Rotation.random(200, random_state=3)
    for q, v in zip(rots.as_quat(), rng.normal(size=(200, 3))):
        r = Rotation.from_quat(q)
        np.testing.assert_allclose(quat_rotate(q, v), r.apply(v), rtol=0, atol=1e-14)
        np.testing.assert_allclose(quat_rotate(q, v, inverse=True), r.inv().apply(v), rtol=0,
                                   atol=1e-14)
        np.testing.assert_allclose(quat_rotate(3.0 * q, v), r.apply(v), atol=1e-14)
    np.testing.assert_array_equal(quat_rotate(np.zeros(4), [1.0, 2.0, 3.0]), [1.0, 2.0, 3.0])


def test_empty_lidar_scan_round_trips(tmp_path, h) -> None:
    path = tmp_path / "empty_scan.mcap"
    with LogWriter(path) as w:
        w.write_lidar("/l", LidarScan(h.T0, np.zeros((0, 3), np.float32), np.zeros(0, np.float32),
                                      np.zeros(0, np.uint16)))
    (_t, scan), = LogReader(path).messages()
    assert scan.points.shape == (0, 3) and scan.intensity.shape == (0,) and scan.ring.size == 0
