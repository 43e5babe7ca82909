"""A log read through a sensor profile: the packaged profile is the default, and the same drive
with every topic and frame renamed (rewritten message by message with rosbags' typestore) reads
the same through a matching profile: posed frames, the map, the fused trajectory."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer
from rosbags.typesys import Stores, get_typestore

from da4ad.io.errors import LogError
from da4ad.io.profile import SensorProfile, load_profile
from da4ad.io.records import CameraInfo, PoseStamped, StaticTransform
from da4ad.pipeline import load_replay_config
from da4ad.replay import main as replay
from da4ad.visual_meas.frames import LogSensors, network_rectifier, posed_frames
from da4ad.visual_meas.mapping import MappingConfig
from da4ad.visual_meas.mapping import main as build_map

STORE = get_typestore(Stores.ROS2_HUMBLE)
FRAMES = {"base_link": "vehicle", "imu": "imu_link", "camera_front": "cam_front_optical",
          "lidar": "velodyne_top", "map": "world", "gnss": "gps_antenna"}
TOPICS = {"/imu/data": "/sensing/imu", "/camera/front/image/compressed": "/sensing/cam0/compressed",
          "/camera/front/camera_info": "/sensing/cam0/info", "/lidar/points": "/sensing/lidar/top",
          "/gnss/fix": "/sensing/gnss/fix", "/ground_truth/odometry": "/localization/reference",
          "/tf_static": "/tf_static"}
RENAMED_PROFILE = {
    "body_frame": "vehicle",
    "imu": {"topic": "/sensing/imu", "frame_id": "imu_link"},
    "gnss": {"topic": "/sensing/gnss/fix", "required": False},
    "lidar": {"topic": "/sensing/lidar/top", "required": False, "frame_id": "velodyne_top"},
    "cameras": [{"name": "front", "image_topic": "/sensing/cam0/compressed",
                 "camera_info_topic": "/sensing/cam0/info"}],
    "mapping_pose": {"kind": "odometry", "topic": "/localization/reference", "parent_frame": "world",
                     "child_frame": "vehicle"},
    "truth_pose": {"kind": "odometry", "topic": "/localization/reference", "parent_frame": "world",
                   "child_frame": "vehicle"},
}


def _renamed(msg: object) -> object:
    """A rosbags message with every frame id renamed (FRAMES), recursively."""
    if isinstance(msg, list):
        return [_renamed(m) for m in msg]
    if not dataclasses.is_dataclass(msg):
        return msg
    changes = {}
    for f in dataclasses.fields(msg):
        v = getattr(msg, f.name)
        if f.name in ("frame_id", "child_frame_id") and isinstance(v, str):
            changes[f.name] = FRAMES.get(v, v)
        elif dataclasses.is_dataclass(v) or (isinstance(v, list) and v and dataclasses.is_dataclass(v[0])):
            changes[f.name] = _renamed(v)
    return dataclasses.replace(msg, **changes)


def rename_log(src: Path, dst: Path) -> Path:
    """Copy a log with its topics (TOPICS) and frame ids (FRAMES) renamed."""
    with open(src, "rb") as f, open(dst, "wb") as g:
        reader = make_reader(f)
        w = Writer(g)
        w.start(profile="ros2", library="test_profile_pipeline")
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            msg = STORE.deserialize_cdr(message.data, schema.name)
            data = bytes(STORE.serialize_cdr(_renamed(msg), schema.name))
            if schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = w.register_channel(TOPICS.get(channel.topic, channel.topic),
                                                          channel.message_encoding, schemas[schema.id])
            w.add_message(channels[channel.id], message.log_time, data, message.publish_time)
        for record in reader.iter_metadata():
            w.add_metadata(record.name, record.metadata)
        w.finish()
    return dst


@pytest.fixture(scope="module")
def clip(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """3 s of the default route (trial 0 with LiDAR, trial 1), each also renamed."""
    from da4ad.sim.config import load_sim_config
    from da4ad.sim.drive import main as simulate

    root = tmp_path_factory.mktemp("profile_clip")
    cfg = load_sim_config(None, {"drive": {"start_still_s": 0.0, "accel_mps2": 4.0}})
    simulate(cfg, root / "logs", [0, 1], ["front"], 3.0, progress=False)
    mapping = sorted((root / "logs").glob("00_*.mcap"))[0]
    online = sorted((root / "logs").glob("01_*.mcap"))[0]
    return {"root": root, "mapping": mapping, "online": online,
            "mapping_renamed": rename_log(mapping, root / "mapping_renamed.mcap"),
            "online_renamed": rename_log(online, root / "online_renamed.mcap")}


def _profile(**changes: object) -> SensorProfile:
    data = json.loads(json.dumps(RENAMED_PROFILE))
    data.update(changes)
    return SensorProfile.model_validate(data)


def test_the_simulator_camera_keeps_its_intrinsics(clip):
    sensors = LogSensors.open(clip["online"])
    info = sensors.camera("front").info
    rect = network_rectifier(info)
    assert rect.identity and rect.virtual is info


def test_renamed_log_gives_the_same_posed_frames(clip):
    native = list(posed_frames(clip["mapping"], ["front"], spacing_m=1.0, with_lidar=True))
    renamed = list(posed_frames(clip["mapping_renamed"], ["front"], spacing_m=1.0, with_lidar=True,
                                profile=_profile()))
    assert len(native) >= 3 and len(native) == len(renamed)
    for a, b in zip(native, renamed):
        assert a.stamp_ns == b.stamp_ns
        np.testing.assert_array_equal(a.T_world_body, b.T_world_body)
        np.testing.assert_array_equal(a.images["front"], b.images["front"])
        np.testing.assert_allclose(a.cameras["front"].T_body_camera, b.cameras["front"].T_body_camera, atol=1e-12)
        np.testing.assert_allclose(a.lidar_world, b.lidar_world, atol=1e-9)


def test_pose_source_in_another_frame_becomes_the_body_pose(clip):
    """Poses of the LiDAR (child_frame velodyne_top) come back as poses of the body frame."""
    sensors = LogSensors.open(clip["mapping_renamed"], _profile())
    T_bl = sensors.mounting("velodyne_top", "test")
    assert np.linalg.norm(T_bl[:3, 3]) > 0.1  # a real lever arm
    src = sensors.pose_source("mapping").model_copy(update={"child_frame": "velodyne_top"})
    body = sensors.poses("mapping")[5]
    T_wb = np.eye(4)
    from scipy.spatial.transform import Rotation
    T_wb[:3, :3] = Rotation.from_quat(body.orientation).as_matrix()
    T_wb[:3, 3] = body.position
    T_wl = T_wb @ T_bl
    lidar_pose = PoseStamped(body.stamp_ns, T_wl[:3, 3], Rotation.from_matrix(T_wl[:3, :3]).as_quat(),
                             "world", "velodyne_top")
    back = sensors.body_pose(src, lidar_pose)
    np.testing.assert_allclose(back.position, body.position, atol=1e-9)
    assert abs(abs(np.dot(back.orientation, body.orientation)) - 1.0) < 1e-12


def test_tf_chain_pose_source(clip):
    """A pose source of kind tf: world -> vehicle from dynamic /tf samples, through a static edge."""
    sensors = LogSensors.open(clip["online"])
    truth = sensors.poses("truth")[::10]
    sensors.tf.add_static([StaticTransform("odom", "base_link", np.eye(4))])
    dyn = []
    for p in truth:
        T = np.eye(4)
        from scipy.spatial.transform import Rotation
        T[:3, :3] = Rotation.from_quat(p.orientation).as_matrix()
        T[:3, 3] = p.position
        dyn.append(StaticTransform("map", "odom", T, p.stamp_ns))
    sensors.tf.add_dynamic(dyn)
    sensors._dynamic_read = True  # the samples given here stand for the log's /tf
    sensors._tf_stamps = [p.stamp_ns for p in truth]
    src = sensors.profile.model_copy(update={"truth_pose": sensors.profile.truth_pose.model_copy(
        update={"kind": "tf", "topic": None})})
    sensors.profile = src
    sensors.channels = {**sensors.channels, "/tf": ("tf2_msgs/msg/TFMessage", "cdr")}
    got = sensors.poses("truth")
    assert [p.stamp_ns for p in got] == [p.stamp_ns for p in truth]
    np.testing.assert_allclose([p.position for p in got], [p.position for p in truth], atol=1e-9)


def test_missing_tf_frame_is_one_line_naming_the_frames(clip):
    profile = _profile(cameras=[{"name": "front", "image_topic": "/sensing/cam0/compressed",
                                 "camera_info_topic": "/sensing/cam0/info", "frame_id": "cam_nowhere"}])
    sensors = LogSensors.open(clip["online_renamed"], profile)
    with pytest.raises(LogError) as err:
        sensors.check_cameras(["front"])
    text = str(err.value)
    assert "\n" not in text and "vehicle" in text and "cam_nowhere" in text
    assert str(clip["online_renamed"]) in text and "camera 'front'" in text


def test_packaged_profile_equals_no_profile_and_renamed_log_fuses_the_same(clip):
    root = clip["root"]
    conf = MappingConfig(spacing_m=1.0, keypoints_per_scale=16, num_candidates=256, sift=False, max_frames=6)
    map_native = build_map(conf, clip["mapping"], root / "native.db", progress=False)
    map_renamed = build_map(conf, clip["mapping_renamed"], root / "renamed.db", progress=False,
                            profile=_profile())
    from da4ad.visual_meas.mapdb import MapDB
    with MapDB.open(map_native) as a, MapDB.open(map_renamed) as b:
        assert a.frame_ids() == b.frame_ids()
        for i in a.frame_ids():
            fa, fb = a.frame(i), b.frame(i)
            np.testing.assert_array_equal(fa.T_world_body, fb.T_world_body)
            for s in fa.keypoints:
                np.testing.assert_allclose(fa.keypoints[s].points_world, fb.keypoints[s].points_world, atol=1e-9)
    cfg = load_replay_config(None, {"latency": {"mode": "fixed"}, "outputs": {"plots": False, "foxglove": False}})
    runs = {
        "none": (clip["online"], map_native, None),
        "packaged": (clip["online"], map_native, load_profile(None)),
        "renamed": (clip["online_renamed"], map_renamed, _profile()),
    }
    tum, metrics = {}, {}
    for name, (log, map_path, profile) in runs.items():
        m = replay(log, map_path, root / f"out_{name}", cfg, progress=False, profile=profile)
        tum[name] = (root / f"out_{name}" / "fused.tum").read_bytes()
        metrics[name] = json.loads(m.read_text())
    assert len(tum["none"]) > 1000
    assert tum["packaged"] == tum["none"]
    assert tum["renamed"] == tum["none"]
    for name in ("packaged", "renamed"):
        assert metrics[name]["table1"] == metrics["none"]["table1"]
        assert metrics[name]["camera_epochs"] == metrics["none"]["camera_epochs"] > 10


def test_camera_latency_is_taken_off_the_stamps(clip):
    profile = _profile(cameras=[{"name": "front", "image_topic": "/sensing/cam0/compressed",
                                 "camera_info_topic": "/sensing/cam0/info", "latency_s": 0.03}])
    sensors = LogSensors.open(clip["online_renamed"], profile)
    topic, frame = next(iter(sensors.reader.messages(["/sensing/cam0/compressed"])))
    out = sensors.camera_frame("front", frame)
    assert out.stamp_ns == frame.stamp_ns - 30_000_000 and out.camera == "front"
    assert out.info is sensors.camera("front").info and out.info.frame_id == "cam_front_optical"


def test_imu_mounting_and_gnss_lever_arm_from_tf(clip):
    from da4ad.pipeline import load_replay_config, resolve_configs, with_gnss_lever_arm, with_imu_mount

    flip = np.diag([1.0, -1.0, -1.0, 1.0])  # 180 deg about x: an IMU mounted upside down
    flip[:3, 3] = [0.2, 0.0, 0.5]
    profile = _profile(imu={"topic": "/sensing/imu", "frame_id": "imu_flipped"},
                       gnss={"topic": "/sensing/gnss/fix", "antenna_frame": "velodyne_top"})
    sensors = LogSensors.open(clip["online_renamed"], profile)
    sensors.tf.add_static([StaticTransform("vehicle", "imu_flipped", flip)])
    np.testing.assert_allclose(sensors.imu_mount(), flip)
    arm = sensors.gnss_lever_arm()
    np.testing.assert_allclose(arm, sensors.mounting("velodyne_top", "test")[:3, 3])
    fusion, _ = resolve_configs(load_replay_config(None), profile=profile)
    mounted = with_imu_mount(fusion, flip)
    assert mounted.imu.rotation_rpy_deg[0] in (180.0, -180.0) and mounted.imu.lever_arm == (0.2, 0.0, 0.5)
    assert with_gnss_lever_arm(fusion, arm).gnss.lever_arm == tuple(float(v) for v in arm)
    missing = _profile(gnss={"topic": "/sensing/gnss/fix", "antenna_frame": "gps_nowhere"})
    with pytest.raises(LogError, match="vehicle -> gps_nowhere"):
        LogSensors.open(clip["online_renamed"], missing).gnss_lever_arm()


def test_log_time_source_is_refused_in_one_line(clip):
    from da4ad.io.errors import ConfigError

    with pytest.raises(ConfigError, match="time_source: 'log'"):
        LogSensors.open(clip["online_renamed"], _profile(time_source="log"))
