"""Logs another tool wrote (issue 19 §4): a tiny simulated drive rewritten by the ``rosbags``
package (tests/foreign_testkit.py: its writer and typestore) with other topic and frame names, an
upside-down IMU, raw bgr8 / bayer_rggb8 images through a plumb_bob lens, float64 LiDAR without
ring. It is a valid rosbag2 MCAP, ``da4ad profile`` writes a profile that needs no edit, the
package reads every topic through it as the simulator's log holds it, and replay runs on it."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parent))
import foreign_testkit as FK  # noqa: E402  (tests/foreign_testkit.py)

from da4ad.cli import main as cli  # noqa: E402
from da4ad.io.geodesy import Datum, geodetic_to_enu  # noqa: E402
from da4ad.io.profile import SensorProfile, load_profile, log_topics  # noqa: E402
from da4ad.io.reader import LogReader  # noqa: E402
from da4ad.io.records import CameraFrame, GnssFix, ImuSample, LidarScan, PoseStamped  # noqa: E402
from da4ad.io.topics import TopicConfig  # noqa: E402

WIDTH, HEIGHT = 256, 144  # the preset's 16:9 plumb_bob lens at a test size
# a short route and a sparse LiDAR keep the world and the clip small
# GNSS at 10 Hz: enough fixes in the clip for build-map to estimate the datum
TINY = {"drive": {"start_still_s": 0.0, "accel_mps2": 4.0}, "route": {"length_m": 400.0},
        "lidar": {"beams": 16, "azimuth_steps": 512}, "gnss": {"rate_hz": 10.0},
        "cameras": [{"name": FK.SIM_CAMERA, "preset": FK.CAMERA_PRESET, "encoding": "png",
                     "width": WIDTH, "height": HEIGHT}]}
DURATION_S = 1.5


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The simulator's mapping trial (lossless plumb_bob camera, GNSS at 1 Hz), converted to a
    bgr8 and a bayer_rggb8 rosbag2, each with the profile `da4ad profile` wrote for it."""
    from da4ad.sim.drive import main as simulate

    root = tmp_path_factory.mktemp("foreign")
    simulate(FK.foreign_sim_config(True, TINY), root / "sim", [0], None, DURATION_S, progress=False)
    src = sorted((root / "sim").glob("00_*.mcap"))[0]
    out: dict[str, Path] = {"root": root, "source": src}
    for enc in FK.FOREIGN_ENCODINGS:
        out[enc] = FK.convert_log(src, root / f"{enc}_bag", enc)
        out[f"{enc}_profile"] = root / f"{enc}.yaml"
        assert cli(["profile", str(out[enc]), "--out", str(out[f"{enc}_profile"])]) == 0
    return out


def _records(log: Path, topics: list[str]) -> dict[str, list]:
    got: dict[str, list] = {t: [] for t in topics}
    with LogReader(log) as reader:
        for topic, rec in reader.messages(topics):
            got[topic].append(rec)
    return got


def test_converted_log_is_a_rosbag2_mcap_rosbags_reads(logs):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    bag = logs["bgr8"].parent
    assert (bag / "metadata.yaml").exists() and "storage_identifier: mcap" in (bag / "metadata.yaml").read_text()
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        assert set(types) == set(FK.FOREIGN_TOPICS.values())
        assert types[FK.FOREIGN_TOPICS["reference"]] == "nav_msgs/msg/Odometry"
        seen: dict[str, object] = {}
        for conn, _t, raw in reader.messages():
            if conn.topic not in seen:
                seen[conn.topic] = reader.deserialize(raw, conn.msgtype)
    image = seen[FK.FOREIGN_TOPICS["image"]]
    assert (image.encoding, image.width, image.height, image.header.frame_id) == \
        ("bgr8", WIDTH, HEIGHT, FK.CAMERA_OPTICAL)
    info = seen[FK.FOREIGN_TOPICS["camera_info"]]
    assert info.distortion_model == "plumb_bob" and info.d[0] == pytest.approx(-0.3)
    cloud = seen[FK.FOREIGN_TOPICS["lidar"]]
    assert [(f.name, f.datatype) for f in cloud.fields] == [("x", 8), ("y", 8), ("z", 8), ("intensity", 7)]
    fix = seen[FK.FOREIGN_TOPICS["gnss"]]
    assert fix.position_covariance_type == 2 and fix.header.frame_id == FK.GNSS_FRAME
    assert seen[FK.FOREIGN_TOPICS["imu"]].header.frame_id == FK.IMU_FRAME
    tf = seen["/tf_static"]
    assert {(t.header.frame_id, t.child_frame_id) for t in tf.transforms} == {
        (FK.BODY, FK.IMU_FRAME), (FK.BODY, FK.GNSS_FRAME), (FK.BODY, FK.LIDAR_FRAME),
        (FK.BODY, FK.CAMERA_MOUNT), (FK.CAMERA_MOUNT, FK.CAMERA_OPTICAL)}
    with LogReader(logs["bgr8"]) as ours:
        assert not [k for k in ours.metadata() if k.startswith("da4ad")], "another tool's log: no da4ad records"


@pytest.mark.parametrize("enc", FK.FOREIGN_ENCODINGS)
def test_profile_names_the_foreign_topics_and_fits_the_log(logs, enc):
    prof = load_profile(logs[f"{enc}_profile"])
    prof.check_against(logs[enc], log_topics(logs[enc]))
    T = FK.FOREIGN_TOPICS
    assert prof.body_frame == FK.BODY and prof.time_source == "header"
    assert (prof.imu.topic, prof.imu.frame_id) == (T["imu"], FK.IMU_FRAME)
    assert (prof.gnss.topic, prof.gnss.antenna_frame) == (T["gnss"], FK.GNSS_FRAME)
    assert (prof.lidar.topic, prof.lidar.frame_id) == (T["lidar"], FK.LIDAR_FRAME)
    cam = prof.camera(FK.SIM_CAMERA)
    assert (cam.image_topic, cam.camera_info_topic, cam.frame_id) == (T["image"], T["camera_info"], FK.CAMERA_OPTICAL)
    assert prof.mapping_pose is not None and prof.mapping_pose.kind == "odometry"
    assert (prof.mapping_pose.topic, prof.mapping_pose.parent_frame, prof.mapping_pose.child_frame) == \
        (T["reference"], FK.WORLD, FK.BODY)
    assert prof.camera_names(log_topics(logs[enc])) == [FK.SIM_CAMERA]
    # no datum metadata: the written profile says where GNSS gets one (gnss.datum left null)
    assert prof.gnss.datum is None
    assert "NOTE: GNSS needs a datum: from the map (build-map estimates it from the reference poses) or set " \
        "gnss.datum" in logs[f"{enc}_profile"].read_text()


@pytest.mark.parametrize("enc", FK.FOREIGN_ENCODINGS)
def test_every_topic_decodes_through_the_profile_as_the_source_holds_it(logs, enc):
    from da4ad.visual_meas.frames import LogSensors

    prof = load_profile(logs[f"{enc}_profile"])
    sim = TopicConfig()
    src = _records(logs["source"], [sim.imu, sim.image.format(camera=FK.SIM_CAMERA), sim.gnss, sim.lidar,
                                    sim.ground_truth])
    T = FK.FOREIGN_TOPICS
    got = _records(logs[enc], [T["imu"], T["image"], T["gnss"], T["lidar"], T["reference"]])

    # images: RGB at the camera's size; bgr8 the source's pixels, Bayer its mosaic sites
    frames_src = [f for f in src[sim.image.format(camera=FK.SIM_CAMERA)] if isinstance(f, CameraFrame)]
    frames = [f for f in got[T["image"]] if isinstance(f, CameraFrame)]
    assert len(frames) == len(frames_src) >= 10
    tile = {(0, 0): 0, (0, 1): 1, (1, 0): 1, (1, 1): 2}  # RGGB
    for a, b in zip(frames_src, frames):
        assert b.stamp_ns == a.stamp_ns and b.image.dtype == np.uint8 and b.image.shape == (HEIGHT, WIDTH, 3)
        if enc == "bgr8":
            np.testing.assert_array_equal(b.image, a.image)
        else:
            for (i, j), c in tile.items():
                inner = (slice(1, -1), slice(1, -1))  # OpenCV's demosaic fills the border tiles
                np.testing.assert_array_equal(b.image[i::2, j::2, c][inner], a.image[i::2, j::2, c][inner])
            assert np.abs(b.image.astype(int) - a.image.astype(int)).mean() < 12.0
    sensors = LogSensors.open(logs[enc], prof)
    info = sensors.camera(FK.SIM_CAMERA).info
    assert (info.width, info.height, info.distortion_model) == (WIDTH, HEIGHT, "plumb_bob")
    src_info = frames_src[0].info
    np.testing.assert_allclose(info.T_body_camera, src_info.T_body_camera, atol=1e-9)  # through the mount chain
    np.testing.assert_allclose(info.K, src_info.K)

    # the IMU: mounted 180 deg about x (tf), its samples the source's seen from imu_link
    T_body_imu = sensors.imu_mount()
    assert T_body_imu is not None
    rot = Rotation.from_matrix(T_body_imu[:3, :3])
    assert np.degrees(rot.magnitude()) == pytest.approx(180.0, abs=1e-6)
    np.testing.assert_allclose(rot.as_rotvec() / rot.magnitude(), [1.0, 0.0, 0.0], atol=1e-9)
    imu_src = [s for s in src[sim.imu] if isinstance(s, ImuSample)]
    imu = [s for s in got[T["imu"]] if isinstance(s, ImuSample)]
    assert len(imu) == len(imu_src) > 100
    R = T_body_imu[:3, :3]
    for a, b in zip(imu_src[::25], imu[::25]):
        assert b.stamp_ns == a.stamp_ns
        np.testing.assert_allclose(R @ b.angular_velocity, a.angular_velocity, atol=1e-12)
        np.testing.assert_allclose(R @ b.linear_acceleration, a.linear_acceleration, atol=1e-12)
    assert np.mean([b.linear_acceleration[2] for b in imu]) < -9.0  # gravity reads downward: upside down

    # GNSS: the fixes with their covariance type; LiDAR: the points in float64 without ring
    fixes = [f for f in got[T["gnss"]] if isinstance(f, GnssFix)]
    assert len(fixes) == len([f for f in src[sim.gnss] if isinstance(f, GnssFix)]) >= 1
    assert all(f.covariance_type == 2 for f in fixes)
    scans_src = [s for s in src[sim.lidar] if isinstance(s, LidarScan)]
    scans = [s for s in got[T["lidar"]] if isinstance(s, LidarScan)]
    assert len(scans) == len(scans_src) >= 1
    for a, b in zip(scans_src, scans):
        np.testing.assert_array_equal(b.points, a.points)
        np.testing.assert_array_equal(b.intensity, a.intensity)
        assert not np.any(b.ring)
    with LogReader(logs["source"]) as reader:
        T_body_lidar = next(t.T_parent_child for t in reader.static_transforms() if t.child == "lidar")
    np.testing.assert_allclose(sensors.lidar_mount(scans[0]), T_body_lidar, atol=1e-12)

    # the reference INS: the mapping poses, as the simulator's ground truth
    poses = sensors.poses("mapping")
    truth = [p for p in src[sim.ground_truth] if isinstance(p, PoseStamped)]
    assert len(poses) == len(truth) > 100
    np.testing.assert_allclose([p.position for p in poses], [p.position for p in truth], atol=1e-9)


@pytest.fixture(scope="module")
def foreign_map(logs: dict[str, Path]) -> Path:
    """build-map on the bgr8 log through its written profile (the log has no datum: estimated)."""
    map_db = logs["root"] / "map.db"
    SensorProfile.model_validate(load_profile(logs["bgr8_profile"]).model_dump())  # as written, no edit
    assert cli(["build-map", str(logs["bgr8"]), "--out", str(map_db), "--profile", str(logs["bgr8_profile"]),
                "--spacing", "1.0", "-q"]) == 0
    return map_db


def _source_datum(logs: dict[str, Path]) -> Datum:
    with LogReader(logs["source"]) as reader:
        datum = reader.datum
    assert datum is not None
    return datum


def test_build_map_estimates_the_datum_of_a_foreign_log(logs, foreign_map):
    """No datum in the log or the profile: build-map fits one to the fixes against the reference
    poses and stores it; it lands where the simulator's datum is, within the fixes' noise and bias."""
    from da4ad.visual_meas.mapdb import MapDB
    from da4ad.visual_meas.mapping import read_report

    with MapDB.open(foreign_map) as db:
        choice = db.datum
    assert choice is not None and choice.source == "estimated"
    est = MapDB.open(foreign_map).meta["datum"]["estimate"]
    assert est["fixes"] >= 10 and est["rms_m"] < 3.0 * est["expected_rms_m"]
    d = geodetic_to_enu(choice.datum.lat0, choice.datum.lon0, choice.datum.h0, _source_datum(logs))
    # the simulator's antenna is above the body origin, the foreign tf puts it at the origin: the
    # estimate takes that height into the datum (the replay places the fixes at the body origin too)
    from da4ad.sim.gnss import GnssConfig

    assert np.hypot(d[0], d[1]) < 1.5 and abs(d[2] - GnssConfig().lever_arm_m[2]) < 3.0
    assert "estimated from" in read_report(foreign_map).text()


def test_gnss_fixes_have_positions_through_the_profile(logs, foreign_map):
    """The foreign log's fixes through the map's datum: where the simulator's own log puts them."""
    from da4ad.source import replay_datum
    from da4ad.visual_meas.frames import LogSensors, open_reader

    prof = load_profile(logs["bgr8_profile"])
    choice = replay_datum(logs["bgr8"], open_reader(logs["bgr8"], prof), prof, foreign_map)
    assert choice.source == "map" and choice.datum is not None
    sensors = LogSensors.open(logs["bgr8"], prof, open_reader(logs["bgr8"], prof, datum=choice.datum))
    fixes = [r for _, r in sensors.reader.messages([FK.FOREIGN_TOPICS["gnss"]]) if isinstance(r, GnssFix)]
    src = [r for r in _records(logs["source"], [TopicConfig().gnss])[TopicConfig().gnss] if isinstance(r, GnssFix)]
    assert fixes and all(np.all(np.isfinite(f.position)) for f in fixes)
    off = np.array([f.position for f in fixes]) - np.array([f.position for f in src])
    np.testing.assert_allclose(off - off.mean(axis=0), 0.0, atol=1e-3)  # one shift: the datum's error
    assert np.hypot(*off.mean(axis=0)[:2]) < 1.5


def test_build_map_and_replay_with_the_written_profile_run_to_the_end(logs, foreign_map, capsys):
    import json

    out = logs["root"] / "replay"
    assert cli(["replay", str(logs["bgr8"]), "--map", str(foreign_map), "--out", str(out), "--profile",
                str(logs["bgr8_profile"]), "-q"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m.get("complete", True) and (out / "fused.mcap").exists() and (out / "report.md").exists()
    assert m["info"]["datum"]["source"] == "map" and "estimated by build-map" in m["info"]["datum"]["note"]
    assert "GNSS datum (map)" in (out / "report.md").read_text()
    g = m["gnss_residual"]  # GNSS fixes in the map frame, beside a fused track
    assert g is not None and g["compared"] >= 5 and np.isfinite(g["horizontal_rms_m"])
    tum = np.loadtxt(out / "fused.tum", ndmin=2)
    assert len(tum) > 10 and np.isfinite(tum).all()
    capsys.readouterr()
