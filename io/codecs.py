"""The decoder registry: which function decodes a channel, chosen by its schema name and
encodings (never by topic name), across the ROS 2 and Foxglove codecs."""

from __future__ import annotations

from . import schemas as S
from .codec_base import Decoder
from .errors import LogError, SchemaError
from .foxglove_codec import (FOXGLOVE_DECODERS, decode_fox_frame_transform,
                             decode_fox_frame_transforms)
from .ros2_codec import ROS2_DECODERS, decode_tf


IMAGE_SCHEMAS = frozenset({S.COMPRESSED_IMAGE, S.IMAGE, S.FOXGLOVE_COMPRESSED_IMAGE,
                           S.FOXGLOVE_RAW_IMAGE})
CAMERA_INFO_SCHEMAS = frozenset({S.CAMERA_INFO})
TRANSFORM_SCHEMAS = frozenset({S.TF_MESSAGE, S.FOXGLOVE_FRAME_TRANSFORM,
                               S.FOXGLOVE_FRAME_TRANSFORMS})
TF_DECODERS: tuple[Decoder, ...] = (decode_tf, decode_fox_frame_transform,
                                     decode_fox_frame_transforms)


def decoder_for(topic: str, schema_name: str, schema_encoding: str, message_encoding: str,
                schema_data: bytes, source: str) -> Decoder | None:
    """The decoder for a channel, None when we do not know its schema.

    A ros2msg schema whose text differs in layout from the standard definition of its type is
    a SchemaError (decoding it with the standard layout would give wrong numbers).
    """
    if message_encoding == S.MESSAGE_ENCODING_CDR and schema_encoding == S.SCHEMA_ENCODING_ROS2:
        decoder = ROS2_DECODERS.get(schema_name)
        if decoder is None:
            return None
        try:
            text = schema_data.decode("utf-8")
        except UnicodeDecodeError:
            text = ""
        if not S.schema_matches_standard(schema_name, text):
            raise SchemaError(f"{source}: topic {topic}: schema {schema_name} differs from the "
                              "standard ROS 2 definition; cannot decode it")
        return decoder
    if message_encoding == S.ENCODING_PROTOBUF and schema_encoding == S.ENCODING_PROTOBUF:
        return FOXGLOVE_DECODERS.get(schema_name)
    return None


def decode_error(source: str, topic: str, log_time: int, schema_name: str,
                 err: BaseException) -> LogError:
    """The one-line LogError for a message that does not decode."""
    reason = str(err).splitlines()[0] if str(err) else type(err).__name__
    return LogError(f"{source}: {topic} at log time {log_time} ns: cannot decode {schema_name} "
                    f"message: {reason}")
