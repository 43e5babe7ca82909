"""Foxglove protobuf messages -> typed records (read only)."""

from __future__ import annotations

from typing import Any

import numpy as np

from . import schemas as S
from .codec_base import (BODY_FRAME, NS, DecodeContext, Decoder, camera_frame,
                         decode_image_bytes, gnss_record, stamp_or_log_time, transform_matrix)
from .images import raw_to_rgb
from .records import CameraFrame, GnssFix, PoseStamped, StaticTransform


def _fox_stamp(ts: Any, log_time: int) -> int:
    return stamp_or_log_time(ts.seconds, ts.nanos, log_time)


def _fox_parse(data: bytes, name: str) -> Any:
    msg = S.FOXGLOVE_TYPES[name]()
    msg.ParseFromString(data)
    return msg


def decode_fox_compressed_image(data: bytes, log_time: int, ctx: DecodeContext) -> CameraFrame:
    msg = _fox_parse(data, S.FOXGLOVE_COMPRESSED_IMAGE)
    image = decode_image_bytes(msg.data, "foxglove.CompressedImage")
    return camera_frame(_fox_stamp(msg.timestamp, log_time), msg.frame_id, image, ctx,
                         str(msg.format))


def decode_fox_raw_image(data: bytes, log_time: int, ctx: DecodeContext) -> CameraFrame:
    """foxglove.RawImage -> RGB (H, W, 3); the encodings of :mod:`da4ad.io.images`
    (little-endian: the message has no byte-order field)."""
    msg = _fox_parse(data, S.FOXGLOVE_RAW_IMAGE)
    image = raw_to_rgb(msg.data, msg.width, msg.height, msg.step, str(msg.encoding))
    return camera_frame(_fox_stamp(msg.timestamp, log_time), msg.frame_id, image, ctx,
                        str(msg.encoding))


def decode_fox_location_fix(data: bytes, log_time: int, ctx: DecodeContext) -> GnssFix:
    msg = _fox_parse(data, S.FOXGLOVE_LOCATION_FIX)
    cov = list(msg.position_covariance)
    cov_type = int(msg.position_covariance_type) if len(cov) == 9 else 0
    # foxglove.LocationFix has no fix status: a message is a fix (0)
    return gnss_record(_fox_stamp(msg.timestamp, log_time), msg.frame_id, msg.latitude,
                        msg.longitude, msg.altitude, cov if len(cov) == 9 else np.zeros(9),
                        cov_type, 0, ctx)


def decode_fox_pose_in_frame(data: bytes, log_time: int, ctx: DecodeContext) -> PoseStamped:
    msg = _fox_parse(data, S.FOXGLOVE_POSE_IN_FRAME)
    p, q = msg.pose.position, msg.pose.orientation
    return PoseStamped(_fox_stamp(msg.timestamp, log_time), np.array([p.x, p.y, p.z]),
                       np.array([q.x, q.y, q.z, q.w]), msg.frame_id, BODY_FRAME)


def _fox_transform(msg: Any) -> StaticTransform:
    t, r = msg.translation, msg.rotation
    T = transform_matrix(np.array([t.x, t.y, t.z]), np.array([r.x, r.y, r.z, r.w]))
    return StaticTransform(msg.parent_frame_id, msg.child_frame_id, T,
                           int(msg.timestamp.seconds) * NS + int(msg.timestamp.nanos))


def decode_fox_frame_transform(data: bytes, log_time: int,
                               ctx: DecodeContext) -> tuple[StaticTransform, ...]:
    return (_fox_transform(_fox_parse(data, S.FOXGLOVE_FRAME_TRANSFORM)),)


def decode_fox_frame_transforms(data: bytes, log_time: int,
                                ctx: DecodeContext) -> tuple[StaticTransform, ...]:
    msg = _fox_parse(data, S.FOXGLOVE_FRAME_TRANSFORMS)
    return tuple(_fox_transform(t) for t in msg.transforms)


FOXGLOVE_DECODERS: dict[str, Decoder] = {
    S.FOXGLOVE_COMPRESSED_IMAGE: decode_fox_compressed_image,
    S.FOXGLOVE_RAW_IMAGE: decode_fox_raw_image,
    S.FOXGLOVE_LOCATION_FIX: decode_fox_location_fix,
    S.FOXGLOVE_POSE_IN_FRAME: decode_fox_pose_in_frame,
    S.FOXGLOVE_FRAME_TRANSFORM: decode_fox_frame_transform,
    S.FOXGLOVE_FRAME_TRANSFORMS: decode_fox_frame_transforms,
}
