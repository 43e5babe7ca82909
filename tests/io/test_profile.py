"""Sensor profiles: strict loading, the packaged simulator profile, checks against a log's topics."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from da4ad.io.config import packaged_config
from da4ad.io.errors import ConfigError, InputError
from da4ad.io.profile import SensorProfile, load_profile, log_topics
from da4ad.io.topics import TopicConfig

SIM_TOPICS = {
    "/tf_static": "tf2_msgs/msg/TFMessage",
    "/imu/data": "sensor_msgs/msg/Imu",
    "/gnss/fix": "sensor_msgs/msg/NavSatFix",
    "/camera/front/image/compressed": "sensor_msgs/msg/CompressedImage",
    "/camera/front/camera_info": "sensor_msgs/msg/CameraInfo",
    "/ground_truth/odometry": "nav_msgs/msg/Odometry",
}

FOREIGN = """
body_frame: base_link
time_source: log
tf_static_topic: /tf_static
tf_topic: null
imu: {topic: /sensing/imu/data, frame_id: imu_link}
gnss: {topic: /sensing/gnss/fix, antenna_frame: gnss_link, unknown_covariance_sigma_m: 3.0}
lidar: {topic: null}
cameras:
  - {name: cam0, image_topic: /sensing/cam0/image_raw, camera_info_topic: /sensing/cam0/camera_info,
     latency_s: 0.02}
  - name: cam1
    image_topic: /sensing/cam1/image_raw
    intrinsics: {width: 1280, height: 720, fx: 900.0, fy: 900.0, cx: 640.0, cy: 360.0,
                 distortion_model: equidistant, distortion: [0.1, 0.0, 0.0, 0.0]}
    extrinsics: {xyz_m: [1.5, 0.0, 1.4], rpy_deg: [-90.0, 0.0, -90.0]}
mapping_pose: {kind: odometry, topic: /localization/reference, parent_frame: map, required: true}
truth_pose: null
"""


def _write(tmp_path: Path, text: str, name: str = "profile.yaml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_packaged_profile_is_the_simulators_topics():
    prof = load_profile(None)
    assert prof == load_profile(packaged_config("profiles/sim.yaml")) == SensorProfile()
    sim = TopicConfig()  # the names the simulator writes
    topics = prof.topic_config()
    for key in ("imu", "image", "camera_info", "lidar", "gnss", "ground_truth", "tf_static"):
        assert getattr(topics, key) == getattr(sim, key), key
    assert prof.mapping_pose is not None and prof.mapping_pose.topic == sim.ground_truth
    assert prof.truth_pose == prof.mapping_pose
    cam = prof.camera("front_left")
    assert cam.image_topic == "/camera/front_left/image/compressed"
    assert cam.camera_info_topic == "/camera/front_left/camera_info"
    assert cam.frame_id == "camera_front_left"


def test_foreign_profile_loads_and_resolves(tmp_path):
    prof = load_profile(_write(tmp_path, FOREIGN))
    assert prof.time_source == "log" and prof.lidar.topic is None
    assert prof.camera_names(["/x"]) == ["cam0", "cam1"]
    assert prof.camera("cam0").latency_s == 0.02
    cam1 = prof.camera("cam1")
    assert cam1.intrinsics is not None and cam1.intrinsics.D().shape == (4,)
    T = cam1.extrinsics.matrix()
    # rpy (-90, 0, -90): the optical z axis (forward) along body x, optical x (right) along -y
    assert np.allclose(T[:3, 2], [1, 0, 0], atol=1e-12) and np.allclose(T[:3, 0], [0, -1, 0], atol=1e-12)
    topics = prof.topic_config()
    assert topics.images(["cam0", "cam1"]) == ["/sensing/cam0/image_raw", "/sensing/cam1/image_raw"]
    assert topics.camera_infos(["cam0", "cam1"]) == ["/sensing/cam0/camera_info"]
    with pytest.raises(InputError, match=r"cameras: no camera 'cam9' in the profile \(it names: cam0, cam1\)"):
        prof.camera("cam9")


@pytest.mark.parametrize("text, needle", [
    ("bogus: 1\n", r"profile.yaml: bogus: unknown key"),
    ("imu: {topic: /imu, rate_hz: 200}\n", r"imu.rate_hz: unknown key"),
    ("time_source: stamp\n", r"time_source: Input should be 'header' or 'log'"),
    ("gnss: {unknown_covariance_sigma_m: '5'}\n", r"gnss.unknown_covariance_sigma_m: Value error, expected a sigma in m"),
    ("gnss: {unknown_covariance_sigma_m: -1.0}\n", r"gnss.unknown_covariance_sigma_m.0: Input should be greater than 0"),
    ("gnss: {unknown_covariance_sigma_m: [1.0, 2.0]}\n", r"gnss.unknown_covariance_sigma_m.2: Field required"),
    ("imu: {required: 1}\n", r"imu.required: Input should be a valid boolean"),
    ("mapping_pose: {kind: gps, topic: /x}\n", r"mapping_pose.kind: Input should be"),
    ("mapping_pose: {kind: pose, topic: null}\n", r"mapping_pose: Value error, kind pose needs a topic"),
    ("cameras: [{name: a, image_topic: /a}]\n", r"cameras.0: Value error, give camera_info_topic or intrinsics"),
    ("cameras: [{name: a, image_topic: '/a/{camera}', camera_info_topic: /i}]\n", r"holds '\{camera\}'"),
    ("cameras: [{name: a, image_topic: /a, camera_info_topic: /i}, {name: a, image_topic: /b, "
     "camera_info_topic: /j}]\n", r"camera 'a' listed 2 times"),
    ("cameras: [{name: a, image_topic: /a, intrinsics: {width: 4, height: 4, fx: 1.0, fy: 1.0, cx: 2.0, "
     "cy: 2.0, distortion: [0.1, 0.2]}}]\n", r"plumb_bob takes 5 coefficients, got 2"),
])
def test_profile_strictness_is_one_line_naming_the_key(tmp_path, text, needle):
    with pytest.raises(ConfigError, match=needle) as err:
        load_profile(_write(tmp_path, text))
    assert "\n" not in str(err.value)


def test_check_against_names_key_topic_and_the_logs_topics(tmp_path):
    prof = load_profile(None)
    prof.check_against("sim.mcap", SIM_TOPICS)  # LiDAR (not required) may be absent
    without_imu = {k: v for k, v in SIM_TOPICS.items() if k != "/imu/data"}
    with pytest.raises(InputError) as err:
        prof.check_against("sim.mcap", without_imu)
    text = str(err.value)
    assert text.startswith("sim.mcap: profile imu.topic: topic /imu/data is not in the log (it has: ")
    assert all(t in text for t in without_imu) and "\n" not in text
    with pytest.raises(InputError, match=r"profile cameras.0 \(rear\).image_topic: topic "
                                         r"/camera/rear/image/compressed is not in the log"):
        prof.check_against("sim.mcap", SIM_TOPICS, cameras=["rear"])
    wrong = dict(SIM_TOPICS, **{"/imu/data": "sensor_msgs/msg/Temperature"})
    with pytest.raises(InputError, match=r"profile imu.topic: topic /imu/data carries sensor_msgs/msg/Temperature, "
                                         r"expected sensor_msgs/msg/Imu"):
        prof.check_against("sim.mcap", wrong)
    ros1 = dict(SIM_TOPICS, **{"/imu/data": "sensor_msgs/Imu"})  # pkg/Type names compare as pkg/msg/Type
    prof.check_against("sim.mcap", ros1)
    foreign = load_profile(_write(tmp_path, FOREIGN))
    with pytest.raises(InputError, match=r"profile mapping_pose.topic: topic /localization/reference is not"):
        foreign.check_against("car.mcap", {
            "/tf_static": "tf2_msgs/msg/TFMessage", "/sensing/imu/data": "sensor_msgs/msg/Imu",
            "/sensing/gnss/fix": "sensor_msgs/msg/NavSatFix", "/sensing/cam0/image_raw": "sensor_msgs/msg/Image",
            "/sensing/cam0/camera_info": "sensor_msgs/msg/CameraInfo", "/sensing/cam1/image_raw": "sensor_msgs/msg/Image"})


def test_required_false_lets_a_log_lack_the_topic(tmp_path):
    base = ("mapping_pose: {kind: odometry, topic: /ref, required: %s}\ntruth_pose: null\ncameras: "
            "[{name: a, image_topic: /a, camera_info_topic: /a_info}]\n")
    topics = {"/tf_static": "tf2_msgs/msg/TFMessage", "/imu/data": "sensor_msgs/msg/Imu",
              "/a": "sensor_msgs/msg/Image", "/a_info": "sensor_msgs/msg/CameraInfo"}
    load_profile(_write(tmp_path, base % "false")).check_against("a.mcap", topics)
    with pytest.raises(InputError, match="mapping_pose.topic: topic /ref is not in the log"):
        load_profile(_write(tmp_path, base % "true")).check_against("a.mcap", topics)


def test_fusion_overrides_carry_only_what_the_profile_sets(tmp_path):
    assert SensorProfile().fusion_overrides() == {}
    prof = load_profile(_write(tmp_path, "imu:\n  extrinsics: {xyz_m: [0.1, 0.0, 0.5], rpy_deg: [180.0, 0.0, 0.0]}\n"
                                         "  noise: {gyroscope_noise_density: 1.0e-3}\n"
                                         "gnss: {lever_arm_m: [1.0, 0.0, 1.5], noise: {inflation: 2.0}}\n"))
    assert prof.fusion_overrides() == {
        "imu": {"gyroscope_noise_density": 1.0e-3, "rotation_rpy_deg": [180.0, 0.0, 0.0], "lever_arm": [0.1, 0.0, 0.5]},
        "gnss": {"inflation": 2.0, "lever_arm": [1.0, 0.0, 1.5]}}
    from da4ad.fusion.config import FusionConfig
    from da4ad.io.config import deep_merge, validate
    validate(FusionConfig, deep_merge(FusionConfig().model_dump(mode="json"), prof.fusion_overrides()), "merged")
