"""The Foxglove-ready output: foxglove.* protobuf messages in their own MCAP file (mixing them
into the ROS 2 file would break rosbags and evo) and a layout JSON that opens a 3-D view of the
trajectories with the covariance ellipse, the camera image and error plots at once.

Frames: ``map`` (world ENU) -> ``base_link`` (the fused pose, every epoch) -> each camera's
frame (``camera_front`` ...: the CameraInfo's frame_id, from its T_body_camera, written once
per camera with its first image), so the images sit in the 3-D view's transform tree. The
errors the layout plots are ``da4ad.PoseError`` messages on ``/fox/errors``: the fused pose
against the ground truth interpolated at the fused epoch, in the truth's body frame, with the
fused 3-sigma bounds; written when the file is finished (a log without ground truth has none).
"""

from __future__ import annotations

from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation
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
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory, timestamp_pb2
from google.protobuf.message import Message
from google.protobuf.timestamp_pb2 import Timestamp

import cv2

from da4ad.io.outputs import AtomicFile, as_atomic, json_text
from da4ad.io.poses import PoseTrack
from da4ad.io.records import CameraFrame, CameraInfo, PoseStamped
from da4ad.io.writer import FoxgloveWriter
from da4ad.core.metrics import body_frame_errors
from da4ad.core.so3 import yaw_of

ODOM = "/fox/odometry"
TRUTH = "/fox/ground_truth"
VISUAL = "/fox/visual_pose"
TF = "/fox/tf"
ELLIPSE = "/fox/covariance"
IMAGE = "/fox/camera/{camera}"
ERRORS = "/fox/errors"
ERROR_EVERY = 4  # fused epochs per /fox/errors message (the IMU rate / 4)
ERROR_FIELDS = ("longitudinal_m", "lateral_m", "horizontal_m", "yaw_deg",
                "sigma3_longitudinal_m", "sigma3_lateral_m", "sigma3_yaw_deg")


@cache
def pose_error_class() -> type[Message]:
    """The ``da4ad.PoseError`` protobuf message (a timestamp and the ERROR_FIELDS as doubles),
    built in a private descriptor pool on first use."""
    pool = descriptor_pool.DescriptorPool()
    ts = descriptor_pb2.FileDescriptorProto()
    timestamp_pb2.DESCRIPTOR.CopyToProto(ts)
    pool.Add(ts)
    f = descriptor_pb2.FileDescriptorProto(name="da4ad/PoseError.proto", package="da4ad", syntax="proto3",
                                           dependency=[ts.name])
    m = f.message_type.add(name="PoseError")
    m.field.add(name="timestamp", number=1, type=descriptor_pb2.FieldDescriptorProto.TYPE_MESSAGE,
                type_name=".google.protobuf.Timestamp", label=descriptor_pb2.FieldDescriptorProto.LABEL_OPTIONAL)
    for k, name in enumerate(ERROR_FIELDS, start=2):
        m.field.add(name=name, number=k, type=descriptor_pb2.FieldDescriptorProto.TYPE_DOUBLE,
                    label=descriptor_pb2.FieldDescriptorProto.LABEL_OPTIONAL)
    pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName("da4ad.PoseError"))


def _stamp(ns: int) -> Timestamp:
    return Timestamp(seconds=int(ns // 1_000_000_000), nanos=int(ns % 1_000_000_000))


def _transform(ts: Timestamp, parent: str, child: str, T: np.ndarray) -> FrameTransform:
    """FrameTransform of T_parent_child (4, 4)."""
    qx, qy, qz, qw = (float(v) for v in Rotation.from_matrix(T[:3, :3]).as_quat())
    x, y, z = (float(v) for v in T[:3, 3])
    return FrameTransform(timestamp=ts, parent_frame_id=parent, child_frame_id=child,
                          translation=Vector3(x=x, y=y, z=z), rotation=Quaternion(x=qx, y=qy, z=qz, w=qw))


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
        self._camera_frames: set[str] = set()
        self._fused: list[tuple[int, np.ndarray, np.ndarray, np.ndarray | None]] = []
        self._truth: list[PoseStamped] = []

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
        self._fused.append((p.stamp_ns, np.asarray(p.position, float), np.asarray(p.orientation, float),
                            None if p.covariance is None else np.asarray(p.covariance, float)))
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
            self._truth.append(p)
            self.w.write(TRUTH, PoseInFrame(timestamp=_stamp(p.stamp_ns), frame_id="map", pose=_pose(p)), p.stamp_ns)

    def measurement(self, p: PoseStamped) -> None:
        if self.enabled:
            self.w.write(VISUAL, PoseInFrame(timestamp=_stamp(p.stamp_ns), frame_id="map", pose=_pose(p)), p.stamp_ns)

    def camera(self, info: CameraInfo, stamp_ns: int) -> None:
        """The transform base_link -> the camera's frame (its T_body_camera), once per frame id."""
        if not self.enabled or info.frame_id in self._camera_frames:
            return
        self._camera_frames.add(info.frame_id)
        self.w.write(TF, _transform(_stamp(stamp_ns), "base_link", info.frame_id,
                                    np.asarray(info.T_body_camera, float)), stamp_ns)

    def image(self, f: CameraFrame) -> None:
        if f.info is not None:
            self.camera(f.info, f.stamp_ns)
        if not (self.enabled and self.images):
            return
        frame_id = f.info.frame_id if f.info is not None else f"camera_{f.camera}"
        ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(f.image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 80])
        if ok:
            self.w.write(IMAGE.format(camera=f.camera),
                         CompressedImage(timestamp=_stamp(f.stamp_ns), frame_id=frame_id,
                                         data=jpg.tobytes(), format="jpeg"), f.stamp_ns)

    def errors(self) -> int:
        """Write ``/fox/errors`` (every ERROR_EVERY-th fused epoch inside the truth's span);
        returns how many messages."""
        if not self.enabled or len(self._truth) < 2 or not self._fused:
            return 0
        track = PoseTrack.from_poses(self._truth)
        stamps = np.array([f[0] for f in self._fused], np.int64)
        pick = np.flatnonzero(track.covers(stamps))[::ERROR_EVERY]
        if not len(pick):
            return 0
        tp, tr = track.interpolate(stamps[pick])
        Rt = tr.as_matrix()
        truth3 = np.column_stack([tp[:, :2], yaw_of(Rt)])
        Rf = Rotation.from_quat(np.array([self._fused[i][2] for i in pick])).as_matrix()
        est3 = np.column_stack([np.array([self._fused[i][1][:2] for i in pick]), yaw_of(Rf)])
        err = body_frame_errors(est3, truth3)
        cls = pose_error_class()
        for row, i, yaw in zip(err, pick, truth3[:, 2]):
            stamp, cov = self._fused[i][0], self._fused[i][3]
            values: dict[str, Any] = {"longitudinal_m": float(row[0]), "lateral_m": float(row[1]),
                                      "horizontal_m": float(np.hypot(row[0], row[1])),
                                      "yaw_deg": float(np.degrees(row[2]))}
            if cov is not None:
                c, s_ = np.cos(yaw), np.sin(yaw)
                R = np.array([[c, s_], [-s_, c]])  # world -> truth body
                Pb = R @ cov[:2, :2] @ R.T
                values.update(sigma3_longitudinal_m=float(3 * np.sqrt(max(Pb[0, 0], 0.0))),
                              sigma3_lateral_m=float(3 * np.sqrt(max(Pb[1, 1], 0.0))),
                              sigma3_yaw_deg=float(np.degrees(3 * np.sqrt(max(cov[5, 5], 0.0)))))
            msg = cls(**values)
            msg.timestamp.seconds, msg.timestamp.nanos = divmod(int(stamp), 1_000_000_000)
            self.w.write(ERRORS, msg, stamp)
        return len(pick)

    def finish(self, layout_path: Path | AtomicFile, cameras: list[str]) -> Path:
        """Write ``/fox/errors`` (:meth:`errors`) and the layout JSON (Foxglove: Layouts > Import
        from file) through an AtomicFile (``layout_path``: the final name or a staged file of the
        run's OutputSet)."""
        self.errors()
        layout = {
            "configById": {
                "3D!fused": {"followTf": "base_link", "topics": {
                    ODOM: {"visible": True}, TRUTH: {"visible": True}, VISUAL: {"visible": True},
                    ELLIPSE: {"visible": True}}, "cameraState": {"distance": 60, "perspective": False}},
                **{f"Image!{c}": {"imageMode": {"imageTopic": IMAGE.format(camera=c)}} for c in cameras},
                "Plot!errors": {"title": "fused error vs truth [m] (truth body frame)", "paths": [
                    {"value": f"{ERRORS}.longitudinal_m", "enabled": True, "label": "longitudinal"},
                    {"value": f"{ERRORS}.lateral_m", "enabled": True, "label": "lateral"},
                    {"value": f"{ERRORS}.sigma3_lateral_m", "enabled": True, "label": "lateral 3σ"}]},
                "Plot!yaw_error": {"title": "fused yaw error vs truth [deg]", "paths": [
                    {"value": f"{ERRORS}.yaw_deg", "enabled": True, "label": "yaw"},
                    {"value": f"{ERRORS}.sigma3_yaw_deg", "enabled": True, "label": "yaw 3σ"}]},
            },
            "layout": {"direction": "row", "first": "3D!fused",
                       "second": {"direction": "column",
                                  "first": f"Image!{cameras[0]}" if cameras else "Plot!yaw_error",
                                  "second": {"direction": "column", "first": "Plot!errors",
                                             "second": "Plot!yaw_error", "splitPercentage": 50},
                                  "splitPercentage": 40},
                       "splitPercentage": 60},
            "globalVariables": {}, "userNodes": {},
        }
        with as_atomic(layout_path, "wb") as target:
            target.write(json_text(layout).encode())
        return target.path
