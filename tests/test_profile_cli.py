"""``da4ad profile`` and ``--profile``: on a tiny simulated log and on a foreign log written by
rosbags (its own MCAP writer and typestore) with other topic and frame names."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from da4ad.cli import main as cli
from da4ad.io.profile import load_profile, log_topics

T0 = 1_700_000_000_000_000_000
IMU_TOPIC = "/sensing/imu/imu_data"
GNSS_TOPIC = "/sensing/gnss/ublox/nav_sat_fix"
IMAGE_TOPIC = "/sensing/camera/front/image_raw"
INFO_TOPIC = "/sensing/camera/front/camera_info"
LIDAR_TOPIC = "/sensing/lidar/top/pointcloud"
REFERENCE = "/localization/reference"
OTHER_POSE = "/localization/kinematic_state"


@pytest.fixture(scope="module")
def sim_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """0.3 s of the mapping trial with two cameras."""
    from da4ad.sim.config import load_sim_config
    from da4ad.sim.drive import main as simulate

    root = tmp_path_factory.mktemp("sim")
    cfg = load_sim_config(None, {"drive": {"start_still_s": 0.0, "accel_mps2": 4.0}})
    simulate(cfg, root, [0], ["front", "front_left"], 0.3, progress=False)
    return sorted(root.glob("00_*.mcap"))[0]


def _header(ts, stamp_ns: int, frame: str):
    Time = ts.types["builtin_interfaces/msg/Time"]
    Header = ts.types["std_msgs/msg/Header"]
    return Header(stamp=Time(sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000), frame_id=frame)


def _transform(ts, stamp_ns: int, parent: str, child: str, xyz, quat):
    G = ts.types
    return G["geometry_msgs/msg/TransformStamped"](
        header=_header(ts, stamp_ns, parent), child_frame_id=child,
        transform=G["geometry_msgs/msg/Transform"](
            translation=G["geometry_msgs/msg/Vector3"](x=xyz[0], y=xyz[1], z=xyz[2]),
            rotation=G["geometry_msgs/msg/Quaternion"](x=quat[0], y=quat[1], z=quat[2], w=quat[3])))


def _odometry(ts, stamp_ns: int, x: float):
    G = ts.types
    pose = G["geometry_msgs/msg/PoseWithCovariance"](
        pose=G["geometry_msgs/msg/Pose"](position=G["geometry_msgs/msg/Point"](x=x, y=0.0, z=0.0),
                                         orientation=G["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)),
        covariance=np.zeros(36))
    twist = G["geometry_msgs/msg/TwistWithCovariance"](
        twist=G["geometry_msgs/msg/Twist"](linear=G["geometry_msgs/msg/Vector3"](x=5.0, y=0.0, z=0.0),
                                           angular=G["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)),
        covariance=np.zeros(36))
    return G["nav_msgs/msg/Odometry"](header=_header(ts, stamp_ns, "map"), child_frame_id="base_link",
                                      pose=pose, twist=twist)


def write_foreign_log(folder: Path) -> Path:
    """A rosbag2 MCAP (rosbags' writer and typestore) of 1 s: raw bgr8 images with a plumb_bob
    CameraInfo, an IMU mounted rotated 180 deg about x, 1 Hz GNSS, LiDAR with float64 fields and no
    ring, two Odometry topics (the reference and another) and a dynamic odom -> base_link."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    G = ts.types
    msgs: list[tuple[int, str, str, object]] = []
    flip = Rotation.from_euler("x", 180, degrees=True).as_quat()
    optical = Rotation.from_matrix([[0, 0, 1], [-1, 0, 0], [0, -1, 0]]).as_quat()
    msgs.append((T0, "/tf_static", "tf2_msgs/msg/TFMessage", G["tf2_msgs/msg/TFMessage"](transforms=[
        _transform(ts, T0, "base_link", "imu_link", (0.1, 0.0, 0.5), flip),
        _transform(ts, T0, "base_link", "cam_front_optical", (1.5, 0.0, 1.4), optical),
        _transform(ts, T0, "base_link", "gnss_antenna", (0.0, 0.0, 1.8), (0, 0, 0, 1)),
        _transform(ts, T0, "base_link", "lidar_top", (0.0, 0.0, 2.0), (0, 0, 0, 1))])))
    for i in range(100):  # IMU 100 Hz
        t = T0 + i * 10_000_000
        msgs.append((t, IMU_TOPIC, "sensor_msgs/msg/Imu", G["sensor_msgs/msg/Imu"](
            header=_header(ts, t, "imu_link"), orientation=G["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
            orientation_covariance=np.full(9, -1.0),
            angular_velocity=G["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0), angular_velocity_covariance=np.zeros(9),
            linear_acceleration=G["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=-9.81),
            linear_acceleration_covariance=np.zeros(9))))
    for i in range(50):  # two Odometry topics, 50 Hz; /tf odom -> base_link
        t = T0 + i * 20_000_000
        msgs.append((t, REFERENCE, "nav_msgs/msg/Odometry", _odometry(ts, t, 0.1 * i)))
        msgs.append((t, OTHER_POSE, "nav_msgs/msg/Odometry", _odometry(ts, t, 0.1 * i + 0.01)))
        msgs.append((t, "/tf", "tf2_msgs/msg/TFMessage", G["tf2_msgs/msg/TFMessage"](transforms=[
            _transform(ts, t, "odom", "base_link", (0.1 * i, 0.0, 0.0), (0, 0, 0, 1))])))
    for i in range(10):  # camera, LiDAR 10 Hz
        t = T0 + i * 100_000_000
        img = np.random.default_rng(i).integers(0, 255, (32, 64, 3), dtype=np.uint8)
        msgs.append((t, IMAGE_TOPIC, "sensor_msgs/msg/Image", G["sensor_msgs/msg/Image"](
            header=_header(ts, t, "cam_front_optical"), height=32, width=64, encoding="bgr8", is_bigendian=0,
            step=64 * 3, data=img.reshape(-1))))
        msgs.append((t, INFO_TOPIC, "sensor_msgs/msg/CameraInfo", G["sensor_msgs/msg/CameraInfo"](
            header=_header(ts, t, "cam_front_optical"), height=32, width=64, distortion_model="plumb_bob",
            d=np.array([-0.3, 0.1, 0.0, 0.0, 0.0]), k=np.array([40.0, 0, 32, 0, 40.0, 16, 0, 0, 1]),
            r=np.eye(3).reshape(-1), p=np.array([40.0, 0, 32, 0, 0, 40.0, 16, 0, 0, 0, 1, 0]),
            binning_x=0, binning_y=0, roi=G["sensor_msgs/msg/RegionOfInterest"](
                x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))))
        pts = np.random.default_rng(100 + i).normal(0, 10, (20, 3)).astype(np.float64)
        fields = [G["sensor_msgs/msg/PointField"](name=n, offset=8 * k, datatype=8, count=1)
                  for k, n in enumerate("xyz")]
        msgs.append((t, LIDAR_TOPIC, "sensor_msgs/msg/PointCloud2", G["sensor_msgs/msg/PointCloud2"](
            header=_header(ts, t, "lidar_top"), height=1, width=20, fields=fields, is_bigendian=False,
            point_step=24, row_step=24 * 20, data=np.frombuffer(pts.tobytes(), np.uint8),
            is_dense=True)))
    status = G["sensor_msgs/msg/NavSatStatus"](status=0, service=1)
    msgs.append((T0 + 500_000_000, GNSS_TOPIC, "sensor_msgs/msg/NavSatFix", G["sensor_msgs/msg/NavSatFix"](
        header=_header(ts, T0 + 500_000_000, "gnss_antenna"), status=status, latitude=48.1, longitude=11.5,
        altitude=520.0, position_covariance=np.diag([4.0, 4.0, 9.0]).reshape(-1), position_covariance_type=2)))
    msgs.sort(key=lambda m: m[0])
    bag = folder / "foreign_bag"
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conns = {}
        for t, topic, typename, msg in msgs:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, typename, typestore=ts)
            writer.write(conns[topic], t, ts.serialize_cdr(msg, typename))
    return next(bag.glob("*.mcap"))


@pytest.fixture(scope="module")
def foreign_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_foreign_log(tmp_path_factory.mktemp("foreign"))


def test_packaged_profile_passes_a_simulated_log(sim_log):
    prof = load_profile(None)
    topics = log_topics(sim_log)
    prof.check_against(sim_log, topics)
    assert prof.camera_names(topics) == ["front", "front_left"]


def test_profile_of_a_simulated_log_is_the_packaged_one(sim_log, tmp_path, capsys):
    out = tmp_path / "sim_profile.yaml"
    assert cli(["profile", str(sim_log), "--out", str(out)]) == 0
    assert f"profile: {out}" in capsys.readouterr().out
    got, sim = load_profile(out), load_profile(None)
    topics = log_topics(sim_log)
    got.check_against(sim_log, topics)
    assert got.camera_names(topics) == sim.camera_names(topics) == ["front", "front_left"]
    for name in ("front", "front_left"):
        assert got.camera(name) == sim.camera(name)
    # the one difference: a GNSS topic found in the log is required (the simulator's may be off)
    assert got.gnss.required and not sim.gnss.required
    same = {"cameras", "gnss"}
    assert got.model_dump(exclude=same) == sim.model_dump(exclude=same)
    assert got.gnss.model_dump(exclude={"required"}) == sim.gnss.model_dump(exclude={"required"})
    assert not list(tmp_path.glob(".*tmp*")), "no temporary file left"


def test_profile_of_a_foreign_log_finds_its_topics(foreign_log, tmp_path, capsys):
    out = tmp_path / "car.yaml"
    assert cli(["profile", str(foreign_log), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "bgr8" in printed and "plumb_bob" in printed and "x(float64)" in printed
    text = out.read_text()
    assert "NOTE: 2 pose topics" in text and "truth_pose is the mapping reference" in text
    prof = load_profile(out)
    prof.check_against(foreign_log, log_topics(foreign_log))
    assert prof.body_frame == "base_link" and prof.time_source == "header"
    assert (prof.imu.topic, prof.imu.frame_id) == (IMU_TOPIC, "imu_link")
    assert (prof.gnss.topic, prof.gnss.antenna_frame, prof.gnss.required) == (GNSS_TOPIC, "gnss_antenna", True)
    assert (prof.lidar.topic, prof.lidar.frame_id) == (LIDAR_TOPIC, "lidar_top")
    assert [c.name for c in prof.cameras] == ["front"]
    cam = prof.camera("front")
    assert (cam.image_topic, cam.camera_info_topic, cam.frame_id) == (IMAGE_TOPIC, INFO_TOPIC, "cam_front_optical")
    assert prof.mapping_pose is not None and prof.mapping_pose.topic == REFERENCE  # named like a reference
    assert (prof.mapping_pose.kind, prof.mapping_pose.parent_frame, prof.mapping_pose.child_frame) == \
        ("odometry", "map", "base_link")
    assert prof.truth_pose == prof.mapping_pose
    assert prof.topic_config().images(["front"]) == [IMAGE_TOPIC]
    # the written profile is what --profile takes
    assert cli(["info", str(foreign_log), "--profile", str(out)]) == 0
    assert "every topic it names is in the log" in capsys.readouterr().out


def _sqlite_file(path: Path) -> Path:
    """An SQLite file: the CLI checks a map's first bytes before any stage, so a spy or a
    profile check needs a map argument that passes that check."""
    with sqlite3.connect(path) as db:
        db.execute("CREATE TABLE t (x)")
    return path


def test_a_profile_that_does_not_fit_is_one_line_before_any_output(foreign_log, sim_log, tmp_path, capsys):
    out_dir = tmp_path / "replay_out"
    # the simulator's profile on the foreign log: the IMU topic is missing
    sim_profile = tmp_path / "sim.yaml"
    sim_profile.write_text("imu: {topic: /imu/data}\n")
    assert cli(["replay", str(foreign_log), "--out", str(out_dir), "--profile", str(sim_profile)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"da4ad: error: {foreign_log}: profile imu.topic: topic /imu/data is not in the log "
                          f"(it has: ") and IMU_TOPIC in err and "\n" not in err
    assert not out_dir.exists()
    bad = tmp_path / "bad.yaml"
    bad.write_text("imu: {topic: /imu/data, rate: 100}\n")
    assert cli(["build-map", str(sim_log), "--out", str(tmp_path / "m.db"), "--profile", str(bad)]) == 2
    assert capsys.readouterr().err.strip() == f"da4ad: error: {bad}: imu.rate: unknown key"
    assert cli(["localize", str(sim_log), "--map", str(_sqlite_file(tmp_path / "m0.db")), "--out", str(out_dir),
                "--profile", str(tmp_path / "none.yaml")]) == 2
    assert "none.yaml: no such file (--profile)" in capsys.readouterr().err
    assert not out_dir.exists() and not (tmp_path / "m.db").exists()


def test_profile_refuses_a_missing_log_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "p.yaml"
    assert cli(["profile", str(tmp_path / "missing.mcap"), "--out", str(out)]) == 2
    assert "missing.mcap: no such file (LOG)" in capsys.readouterr().err
    assert not out.exists()


def test_profile_reaches_the_library_calls(sim_log, tmp_path, monkeypatch):
    """--profile goes to the library as the SensorProfile object (profile=) where the function
    takes one, as its topic names (topics=) where it takes those."""
    import da4ad.replay
    import da4ad.visual_meas.evaluate
    import da4ad.visual_meas.mapping

    seen: dict[str, dict] = {}

    class Stop(Exception):
        pass

    def spy(name):
        def call(*args, **kwargs):
            seen[name] = kwargs
            raise Stop
        return call

    monkeypatch.setattr(da4ad.visual_meas.mapping, "main", spy("build-map"))
    monkeypatch.setattr(da4ad.replay, "main", spy("replay"))
    monkeypatch.setattr(da4ad.visual_meas.evaluate, "localize_log", spy("localize"))
    prof_path = tmp_path / "renamed.yaml"
    prof_path.write_text("gnss: {topic: /gnss/fix, required: true}\n")
    expected = load_profile(prof_path)
    runs = {"build-map": ["build-map", str(sim_log), "--out", str(tmp_path / "m.db")],
            "replay": ["replay", str(sim_log), "--out", str(tmp_path / "r")],
            "localize": ["localize", str(sim_log), "--map", str(_sqlite_file(tmp_path / "l.db")), "--out",
                         str(tmp_path / "l")]}
    for name, argv in runs.items():
        with pytest.raises(Stop):
            cli([*argv, "--profile", str(prof_path)])
        got = seen[name]
        assert got.get("profile") == expected or (name == "localize" and got.get("topics") == expected.topic_config())
        with pytest.raises(Stop):
            cli(argv)  # without --profile: the library's default
        assert "profile" not in seen[name] and "topics" not in seen[name]
