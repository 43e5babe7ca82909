"""A log read through a sensor profile: the packaged profile is the default, and the same drive
with every topic and frame renamed (rewritten message by message with rosbags' typestore) reads
the same through a matching profile: posed frames, the map, the fused trajectory."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from da4ad.io.errors import LogError
from da4ad.io.profile import SensorProfile, load_profile
from da4ad.io.records import CameraInfo, PoseStamped, StaticTransform
from da4ad.replay_config import load_replay_config
from da4ad.replay import main as replay
from da4ad.visual_meas.config import MappingConfig
from da4ad.visual_meas.frames import LogSensors, network_rectifier, posed_frames
from da4ad.visual_meas.mapping import main as build_map
from log_testkit import Message, rewrite_log  # tests/log_testkit.py (importable: tests/conftest.py)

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


Edit = Callable[[str, str, int, Any], tuple[str, int, Any]]


def rewrite_typed(src: Path, dst: Path, edit: Edit) -> Path:
    """Copy a log message by message (tests/log_testkit.py) through rosbags' typestore:
    ``edit(schema, topic, log_time, message) -> (topic, log_time, message)``."""
    def typed(m: Message) -> Message:
        topic, t, msg = edit(m.schema, m.topic, m.log_time, STORE.deserialize_cdr(m.data, m.schema))
        return dataclasses.replace(m, topic=topic, log_time=t, publish_time=t,
                                   data=bytes(STORE.serialize_cdr(msg, m.schema)))
    return rewrite_log(src, dst, typed)


def rename_log(src: Path, dst: Path) -> Path:
    """Copy a log with its topics (TOPICS) and frame ids (FRAMES) renamed."""
    return rewrite_typed(src, dst, lambda _schema, topic, t, msg: (TOPICS.get(topic, topic), t, _renamed(msg)))


@pytest.fixture(scope="module")
def clip(sim_clip: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The session's 3 s clip (trial 0 with LiDAR, trial 1; tests/conftest.py), each also renamed."""
    root = tmp_path_factory.mktemp("profile_clip")
    return {"root": root, "mapping": sim_clip["mapping"], "online": sim_clip["online"],
            "mapping_renamed": rename_log(sim_clip["mapping"], root / "mapping_renamed.mcap"),
            "online_renamed": rename_log(sim_clip["online"], root / "online_renamed.mcap")}


MAP_CONF = MappingConfig(spacing_m=1.0, keypoints_per_scale=16, num_candidates=256, sift=False, max_frames=6)
FAST = {"outputs": {"plots": False, "foxglove": False}}


@pytest.fixture(scope="module")
def native_map(clip: dict[str, Path]) -> Path:
    return build_map(MAP_CONF, clip["mapping"], clip["root"] / "native.db", progress=False)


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


def test_packaged_profile_equals_no_profile_and_renamed_log_fuses_the_same(clip, native_map):
    root = clip["root"]
    map_native = native_map
    map_renamed = build_map(MAP_CONF, clip["mapping_renamed"], root / "renamed.db", progress=False,
                            profile=_profile())
    from da4ad.visual_meas.mapdb import MapDB
    with MapDB.open(map_native) as a, MapDB.open(map_renamed) as b:
        assert a.frame_ids() == b.frame_ids()
        for i in a.frame_ids():
            fa, fb = a.frame(i), b.frame(i)
            np.testing.assert_array_equal(fa.T_world_body, fb.T_world_body)
            for s in fa.keypoints:
                np.testing.assert_allclose(fa.keypoints[s].points_world, fb.keypoints[s].points_world, atol=1e-9)
    cfg = load_replay_config(None, {"latency": {"mode": "fixed"}, **FAST})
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
    from da4ad.pipeline import resolve_configs, with_gnss_lever_arm, with_imu_mount
    from da4ad.replay_config import load_replay_config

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


OFFSET_NS = 150_000_000  # a recorder that stamps headers this long before it logs the message


def _header_ns(msg: Any) -> int | None:
    """The header stamp (ns) of a rosbags message (a TFMessage's first transform's), or None."""
    head = getattr(msg, "header", None)
    if head is None and getattr(msg, "transforms", None):
        head = msg.transforms[0].header
    return None if head is None else int(head.stamp.sec) * 1_000_000_000 + int(head.stamp.nanosec)


def _shift_headers(msg: Any, by_ns: int) -> Any:
    """A rosbags message with every header stamp (recursively) moved by ``by_ns``."""
    if isinstance(msg, list):
        return [_shift_headers(m, by_ns) for m in msg]
    if not dataclasses.is_dataclass(msg):
        return msg
    changes = {}
    for f in dataclasses.fields(msg):
        v = getattr(msg, f.name)
        if f.name == "stamp" and hasattr(v, "nanosec"):
            t = int(v.sec) * 1_000_000_000 + int(v.nanosec) + by_ns
            changes[f.name] = dataclasses.replace(v, sec=t // 1_000_000_000, nanosec=t % 1_000_000_000)
        elif dataclasses.is_dataclass(v) or (isinstance(v, list) and v and dataclasses.is_dataclass(v[0])):
            changes[f.name] = _shift_headers(v, by_ns)
    return dataclasses.replace(msg, **changes)


def _at_header(offset_ns: int) -> Edit:
    """Log time := the header stamp; then the header stamps moved by ``offset_ns``."""
    def edit(_schema: str, topic: str, t: int, msg: Any) -> tuple[str, int, Any]:
        stamp = _header_ns(msg)
        t = t if not stamp else stamp
        return topic, t, _shift_headers(msg, offset_ns) if offset_ns else msg
    return edit


def test_log_time_source_replays_a_log_whose_headers_carry_a_recorder_offset(clip, native_map):
    """The same drive twice: log time = header stamp, and header stamps OFFSET_NS before the log
    time. With time_source: log the second replays byte for byte as the first does with header
    stamps; its header stamps themselves are off by the offset."""
    root = clip["root"]
    same = rewrite_typed(clip["online"], root / "at_header.mcap", _at_header(0))
    early = rewrite_typed(clip["online"], root / "early_headers.mcap", _at_header(-OFFSET_NS))
    by_log = load_profile(None).model_copy(update={"time_source": "log"})
    from da4ad.io.reader import LogReader
    header = [r.stamp_ns for _, r in LogReader(early).messages(["/imu/data"])][:5]
    logged = [r.stamp_ns for _, r in LogReader(early, time_source="log").messages(["/imu/data"])][:5]
    assert [a - b for a, b in zip(logged, header)] == [OFFSET_NS] * 5
    cfg = load_replay_config(None, FAST)
    replay(same, native_map, root / "out_header", cfg, progress=False)
    replay(early, native_map, root / "out_log", cfg, progress=False, profile=by_log)
    a, b = ((root / d / "fused.tum").read_bytes() for d in ("out_header", "out_log"))
    assert len(a) > 1000 and a == b
    frames = list(posed_frames(early, ["front"], profile=by_log, poses="truth"))
    assert frames and [f.stamp_ns for f in frames] == [f.stamp_ns for f in posed_frames(same, ["front"], poses="truth")]


def test_a_reader_of_another_time_source_is_refused(clip):
    from da4ad.io.reader import LogReader

    with pytest.raises(ValueError, match="time_source"):
        LogSensors.open(clip["online"], load_profile(None).model_copy(update={"time_source": "log"}),
                        LogReader(clip["online"]))


def test_replay_is_reproducible_by_default(clip, native_map):
    """Default latency (mode fixed): two replays of the same clip give the same bytes."""
    root = clip["root"]
    cfg = load_replay_config(None, FAST)
    assert cfg.latency.mode == "fixed"
    outs = [replay(clip["online"], native_map, root / f"again_{k}", cfg, progress=False) for k in range(2)]
    a, b = ((o.parent / "fused.tum").read_bytes() for o in outs)
    assert len(a) > 1000 and a == b
    info = json.loads(outs[0].read_text())["info"]
    assert info["latency_mode"] == "fixed" and info["latency_source"] in ("weights", "default")


def _odd_frames(grey: int, png: int) -> Edit:
    """Frame ``grey`` of the front camera made grey (still JPEG), frame ``png`` re-encoded PNG."""
    import cv2

    seen = {"n": 0}

    def edit(schema: str, topic: str, t: int, msg: Any) -> tuple[str, int, Any]:
        if schema != "sensor_msgs/msg/CompressedImage":
            return topic, t, msg
        k = seen["n"]
        seen["n"] += 1
        if k not in (grey, png):
            return topic, t, msg
        bgr = cv2.imdecode(np.asarray(msg.data, np.uint8), cv2.IMREAD_COLOR)
        if k == grey:
            bgr = cv2.cvtColor(cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY), cv2.COLOR_GRAY2BGR)
        ext, fmt = (".jpg", msg.format) if k == grey else (".png", "png")
        data = np.frombuffer(cv2.imencode(ext, bgr)[1].tobytes(), np.uint8)
        return topic, t, dataclasses.replace(msg, data=data, format=fmt)
    return edit


def test_localize_and_replay_reject_the_same_grey_and_png_frames(clip, native_map):
    """One image check for both paths: a grey frame and a PNG frame in a colour JPEG stream are
    N/A with the same reason in `da4ad localize` and in a replay."""
    import csv

    from da4ad.visual_meas.evaluate import localize_log

    root = clip["root"]
    odd = rewrite_typed(clip["online"], root / "odd_frames.mcap", _odd_frames(grey=5, png=9))
    summary = json.loads(localize_log(odd, native_map, root / "loc_odd", ["front"], progress=False).read_text())
    rows = list(csv.DictReader(open(root / "loc_odd" / "localize.csv")))
    metrics = replay(odd, native_map, root / "out_odd", load_replay_config(None, FAST), progress=False)
    replayed = list(csv.DictReader(open(metrics.parent / "measurements.csv")))
    reasons = {"front: grey image, the camera's stream is colour", "front: encoding 'png', the camera's stream is 'jpeg'"}

    def mismatched(table: list[dict[str, str]]) -> dict[str, str]:
        return {r["stamp_ns"]: r["reason"] for r in table if r["reason"].startswith("image does not match")}

    for table in (rows, replayed):
        got = mismatched(table)
        assert {g[len("image does not match its camera ("):-1] for g in got.values()} == reasons
    assert mismatched(rows) == mismatched(replayed)
    assert summary["na_reasons"]["image does not match its camera"] == 2
    assert json.loads(metrics.read_text())["faults"]["image_mismatches"] == 2


def test_training_cache_reads_a_renamed_log_through_its_profile(clip):
    """The dataset's readers take the profile: the renamed mapping log gives the same route
    stamps as the native one; a profile other than the simulator's changes the cache's
    fingerprint, the packaged one does not."""
    from da4ad.visual_meas.config import DataConfig
    from da4ad.visual_meas.dataset import RouteCoordinate, TrialLog, _fingerprint, first_stamp_at
    from da4ad.visual_meas.frames import ground_truth_track

    route = RouteCoordinate(ground_truth_track(clip["mapping"], kind="mapping"))
    s = 0.5 * route.length_m
    native = first_stamp_at(clip["mapping"], route, s, kind="mapping")
    renamed = first_stamp_at(clip["mapping_renamed"], route, s, profile=_profile(), kind="mapping")
    assert native is not None and native == renamed
    trials, conf = [TrialLog(0, "mapping", "noon", clip["mapping"])], DataConfig()
    assert _fingerprint(conf, trials) == _fingerprint(conf, trials, profile=load_profile(None))
    assert _fingerprint(conf, trials) != _fingerprint(conf, trials, profile=_profile())
