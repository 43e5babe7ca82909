"""The Foxglove-ready output: foxglove.* protobuf messages in their own MCAP file (mixing them
into the ROS 2 file would break rosbags and evo) and a layout JSON that opens a 3-D view of the
trajectories with the covariance ellipse, the camera image and error plots at once."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.Odometry_pb2 import Odometry
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.SpherePrimitive_pb2 import SpherePrimitive
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.timestamp_pb2 import Timestamp

import cv2

from da4ad.io.outputs import AtomicFile, as_atomic, json_text
from da4ad.io.records import CameraFrame, PoseStamped
from da4ad.io.writer import FoxgloveWriter

ODOM = "/fox/odometry"
TRUTH = "/fox/ground_truth"
VISUAL = "/fox/visual_pose"
TF = "/fox/tf"
ELLIPSE = "/fox/covariance"
IMAGE = "/fox/camera/{camera}"


def _stamp(ns: int) -> Timestamp:
    return Timestamp(seconds=int(ns // 1_000_000_000), nanos=int(ns % 1_000_000_000))


def _pose(p: PoseStamped) -> Pose:
    x, y, z = (float(v) for v in p.position)
    qx, qy, qz, qw = (float(v) for v in p.orientation)
    return Pose(position=Vector3(x=x, y=y, z=z), orientation=Quaternion(x=qx, y=qy, z=qz, w=qw))


class FoxgloveOutput:
    """Writes the Foxglove file. Images and the covariance ellipse are decimated to the camera
    rate (ellipse every ``ellipse_every`` fused epochs) to keep the file small."""

    def __init__(self, writer: FoxgloveWriter, enabled: bool = True, images: bool = True,
                 ellipse_every: int = 20) -> None:
        self.w = writer
        self.enabled = enabled
        self.images = images
        self.ellipse_every = ellipse_every
        self._n = 0

    def odometry(self, p: PoseStamped) -> None:
        if not self.enabled:
            return
        ts = _stamp(p.stamp_ns)
        pose = _pose(p)
        cov = [] if p.covariance is None else [float(v) for v in np.asarray(p.covariance).ravel()]
        lin = p.linear_velocity if p.linear_velocity is not None else np.zeros(3)
        msg = Odometry(timestamp=ts, frame_id="map", body_frame_id="base_link", pose=pose,
                       linear_velocity=Vector3(x=float(lin[0]), y=float(lin[1]), z=float(lin[2])),
                       pose_covariance=cov)
        self.w.write(ODOM, msg, p.stamp_ns)
        self.w.write(TF, FrameTransform(timestamp=ts, parent_frame_id="map", child_frame_id="base_link",
                                        translation=pose.position, rotation=pose.orientation), p.stamp_ns)
        self._n += 1
        if p.covariance is not None and self._n % self.ellipse_every == 0:
            self._ellipse(p, ts, pose)

    def _ellipse(self, p: PoseStamped, ts: Timestamp, pose: Pose) -> None:
        """A flat ellipsoid: 3-sigma horizontal axes of the position covariance, 5 cm thick."""
        C = np.asarray(p.covariance)[:2, :2]
        w, V = np.linalg.eigh(C)
        ang = float(np.arctan2(V[1, 1], V[0, 1]))
        q = Quaternion(x=0.0, y=0.0, z=float(np.sin(ang / 2)), w=float(np.cos(ang / 2)))
        size = Vector3(x=float(6 * np.sqrt(max(w[1], 0))), y=float(6 * np.sqrt(max(w[0], 0))), z=0.05)
        sphere = SpherePrimitive(pose=Pose(position=pose.position, orientation=q), size=size,
                                 color=Color(r=0.1, g=0.5, b=1.0, a=0.4))
        ent = SceneEntity(timestamp=ts, frame_id="map", id="fused_3sigma", spheres=[sphere])
        self.w.write(ELLIPSE, SceneUpdate(entities=[ent]), p.stamp_ns)

    def truth(self, p: PoseStamped) -> None:
        if self.enabled:
            self.w.write(TRUTH, PoseInFrame(timestamp=_stamp(p.stamp_ns), frame_id="map", pose=_pose(p)), p.stamp_ns)

    def measurement(self, p: PoseStamped) -> None:
        if self.enabled:
            self.w.write(VISUAL, PoseInFrame(timestamp=_stamp(p.stamp_ns), frame_id="map", pose=_pose(p)), p.stamp_ns)

    def image(self, f: CameraFrame) -> None:
        if not (self.enabled and self.images):
            return
        ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(f.image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 80])
        if ok:
            self.w.write(IMAGE.format(camera=f.camera),
                         CompressedImage(timestamp=_stamp(f.stamp_ns), frame_id=f"camera_{f.camera}",
                                         data=jpg.tobytes(), format="jpeg"), f.stamp_ns)

    def finish(self, layout_path: Path | AtomicFile, cameras: list[str]) -> Path:
        """Write the layout JSON (Foxglove: Layouts > Import from file) through an AtomicFile
        (``layout_path``: the final name or a staged file of the run's OutputSet)."""
        layout = {
            "configById": {
                "3D!fused": {"followTf": "base_link", "topics": {
                    ODOM: {"visible": True}, TRUTH: {"visible": True}, VISUAL: {"visible": True},
                    ELLIPSE: {"visible": True}}, "cameraState": {"distance": 60, "perspective": False}},
                **{f"Image!{c}": {"imageMode": {"imageTopic": IMAGE.format(camera=c)}} for c in cameras},
                "Plot!errors": {"paths": [
                    {"value": f"{ODOM}.pose.position.x", "enabled": True},
                    {"value": f"{TRUTH}.pose.position.x", "enabled": True}], "title": "x: fused vs truth"},
            },
            "layout": {"direction": "row", "first": "3D!fused",
                       "second": {"direction": "column", "first": f"Image!{cameras[0]}" if cameras else "Plot!errors",
                                  "second": "Plot!errors", "splitPercentage": 50},
                       "splitPercentage": 60},
            "globalVariables": {}, "userNodes": {},
        }
        with as_atomic(layout_path, "wb") as target:
            target.write(json_text(layout).encode())
        return target.path
