"""Images against their camera: a frame whose size is not its camera_info's, or whose encoding
or colour differs from its camera's stream, is a counted fault and is skipped (never localized
with intrinsics for another image); a log without camera_info or /tf_static is a one-line error
naming the log and the topic, before any output exists."""

from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
from rosbags.typesys import Stores, get_typestore

from da4ad import cli
from da4ad.replay_config import load_replay_config
from da4ad.replay import main as replay
from log_testkit import rewrite_log  # tests/log_testkit.py (importable: tests/conftest.py)

IMAGE = "/camera/front/image/compressed"
TYPE = "sensor_msgs/msg/CompressedImage"
STORE = get_typestore(Stores.ROS2_HUMBLE)


def reencoded(data: bytes, change) -> bytes:
    """A CompressedImage (CDR) with its picture changed: ``change(bgr) -> (format, encoded bytes)``."""
    msg = STORE.deserialize_cdr(data, TYPE)
    bgr = cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_COLOR)
    fmt, buf = change(bgr)
    new = STORE.types[TYPE](header=msg.header, format=fmt, data=np.frombuffer(buf, np.uint8).copy())
    return bytes(STORE.serialize_cdr(new, TYPE))


def jpeg(img: np.ndarray) -> bytes:
    return cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()


CHANGES = {
    5: ("image 640x480, camera_info 384x192", lambda bgr: ("jpeg", jpeg(cv2.resize(bgr, (640, 480))))),
    10: ("grey image, the camera's stream is colour",
         lambda bgr: ("jpeg", jpeg(cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)))),  # a one-channel JPEG
    15: ("encoding 'png', the camera's stream is 'jpeg'", lambda bgr: ("png", cv2.imencode(".png", bgr)[1].tobytes())),
}


def test_mismatched_images_are_counted_and_skipped(input_clip, tmp_path):
    faulty = tmp_path / "faulty.mcap"
    rewrite_log(input_clip["online"], faulty,
                lambda m: dataclasses.replace(m, data=reencoded(m.data, CHANGES[m.index][1]))
                if m.topic == IMAGE and m.index in CHANGES else m)
    metrics = json.loads(replay(faulty, input_clip["map"], tmp_path / "out", load_replay_config(),
                                progress=False).read_text())
    faults = metrics["faults"]
    assert faults["image_mismatches"] == len(CHANGES)
    assert faults["na_reasons"]["image does not match its camera"] == len(CHANGES)
    with open(tmp_path / "out" / "measurements.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    flagged = [r for r in rows if r["reason"].startswith("image does not match its camera")]
    assert [r["available"] for r in flagged] == ["0"] * len(CHANGES)  # skipped, never localized
    for (_, (needle, _)), row in zip(sorted(CHANGES.items()), flagged):
        assert f"front: {needle}" in row["reason"], row["reason"]
    assert len(rows) >= 25 and metrics["camera_epochs"] == len(rows)


def _cli_error(args: list[str], capsys) -> tuple[int, list[str]]:
    rc = cli.main(args)
    return rc, [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]


def test_missing_camera_info_or_tf_static_names_log_and_topic(input_clip, tmp_path, capsys):
    for topic in ("/camera/front/camera_info", "/tf_static"):
        log = tmp_path / f"no_{topic.strip('/').replace('/', '_')}.mcap"
        rewrite_log(input_clip["online"], log, lambda m, drop=topic: None if m.topic == drop else m)
        out = tmp_path / "out"
        for command in ("replay", "localize"):
            rc, err = _cli_error([command, str(log), "--map", str(input_clip["map"]), "--out", str(out), "-q"],
                                 capsys)
            assert rc == 2 and len(err) == 1, err
            assert err[0].startswith(f"da4ad: error: {log}: topic {topic} ") and "not in the log" in err[0]
            assert not out.exists()


def test_the_localizer_refuses_an_image_of_another_size(input_clip):
    """Any Localizer user (localize, evaluate, visualize, a host stack): a frame whose image is not
    its camera_info's size is N/A with the reason, never matched with those intrinsics."""
    from da4ad.io.reader import LogReader
    from da4ad.io.records import CameraFrame
    from da4ad.visual_meas.localizer import Localizer

    frame = next(rec for _, rec in LogReader(input_clip["online"]).messages([IMAGE]))
    truth = next(rec for _, rec in LogReader(input_clip["online"]).messages(["/ground_truth/odometry"]))
    prior = np.eye(4)
    prior[:3, 3] = truth.position
    with Localizer(input_clip["map"]) as loc:
        big = CameraFrame(frame.stamp_ns, frame.camera, cv2.resize(frame.image, (640, 480)), frame.info)
        m = loc.localize([big], prior)
        assert not m.available
        assert m.reason == "unusable image: front: image 640x480 does not match its camera_info (384x192)"
        assert loc.localize([frame], prior).reason != m.reason  # the true-size frame passes the check
