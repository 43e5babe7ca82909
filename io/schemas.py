"""Schema names and texts for the messages our logs carry.

ROS 2 (``ros2msg`` schema encoding, ``cdr`` message encoding): the schema text of a type is the
concatenated ``.msg`` definitions that ``mcap_ros2`` and ROS 2 tools expect (the top-level
definition, then each dependency after a line of 80 ``=`` and a ``MSG: pkg/Type`` line). The texts
are generated once from rosbags' ROS 2 Humble type store, so they match the standard messages
field for field (the definitions of these types are identical in later ROS 2 distributions).

Foxglove (``protobuf`` schema and message encoding): the schema data is a serialized
``google.protobuf.FileDescriptorSet`` holding the message's file and every file it imports, built
from the ``foxglove-schemas-protobuf`` package.
"""

from __future__ import annotations

from functools import cache
from typing import Any

from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage as FoxCompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform as FoxFrameTransform
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms as FoxFrameTransforms
from foxglove_schemas_protobuf.LocationFix_pb2 import LocationFix as FoxLocationFix
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame as FoxPoseInFrame
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage as FoxRawImage
from google.protobuf.descriptor import FileDescriptor
from google.protobuf.descriptor_pb2 import FileDescriptorSet
from google.protobuf.message import Message as ProtobufMessage
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from .errors import SchemaError

# Encodings as MCAP names them (mcap.well_known).
SCHEMA_ENCODING_ROS2 = "ros2msg"
MESSAGE_ENCODING_CDR = "cdr"
ENCODING_PROTOBUF = "protobuf"

# The ROS 2 types we write and read.
IMU = "sensor_msgs/msg/Imu"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
IMAGE = "sensor_msgs/msg/Image"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
POINT_CLOUD2 = "sensor_msgs/msg/PointCloud2"
NAV_SAT_FIX = "sensor_msgs/msg/NavSatFix"
ODOMETRY = "nav_msgs/msg/Odometry"
POSE_WITH_COVARIANCE_STAMPED = "geometry_msgs/msg/PoseWithCovarianceStamped"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
DIAGNOSTIC_ARRAY = "diagnostic_msgs/msg/DiagnosticArray"

ROS2_TYPES: tuple[str, ...] = (IMU, COMPRESSED_IMAGE, IMAGE, CAMERA_INFO, POINT_CLOUD2,
                               NAV_SAT_FIX, ODOMETRY, POSE_WITH_COVARIANCE_STAMPED, POSE_STAMPED,
                               TF_MESSAGE, DIAGNOSTIC_ARRAY)

# The Foxglove protobuf schemas the reader decodes, by schema name.
FOXGLOVE_COMPRESSED_IMAGE = "foxglove.CompressedImage"
FOXGLOVE_RAW_IMAGE = "foxglove.RawImage"
FOXGLOVE_LOCATION_FIX = "foxglove.LocationFix"
FOXGLOVE_POSE_IN_FRAME = "foxglove.PoseInFrame"
FOXGLOVE_FRAME_TRANSFORM = "foxglove.FrameTransform"
FOXGLOVE_FRAME_TRANSFORMS = "foxglove.FrameTransforms"

FOXGLOVE_TYPES: dict[str, type[ProtobufMessage]] = {
    FOXGLOVE_COMPRESSED_IMAGE: FoxCompressedImage,
    FOXGLOVE_RAW_IMAGE: FoxRawImage,
    FOXGLOVE_LOCATION_FIX: FoxLocationFix,
    FOXGLOVE_POSE_IN_FRAME: FoxPoseInFrame,
    FOXGLOVE_FRAME_TRANSFORM: FoxFrameTransform,
    FOXGLOVE_FRAME_TRANSFORMS: FoxFrameTransforms,
}


@cache
def typestore() -> Typestore:
    """rosbags' ROS 2 Humble type store: message classes and the CDR (de)serializers."""
    return get_typestore(Stores.ROS2_HUMBLE)


@cache
def ros2_msgdef(typename: str) -> str:
    """The ``ros2msg`` schema text of a ROS 2 type, e.g. ``ros2_msgdef("sensor_msgs/msg/Imu")``.

    Raises SchemaError for a type the type store does not know.
    """
    store = typestore()
    if typename not in store.fielddefs:
        raise SchemaError(f"{typename}: not a ROS 2 Humble message type")
    text, _md5 = store.generate_msgdef(typename, ros_version=2)
    return text


def _field_layout(fielddefs: dict[str, Any], typename: str) -> Any:
    """The recursive field layout (names and types, constants left out) of ``typename``.

    Two definitions with the same layout have the same CDR encoding; constants and comments
    do not change the wire format.
    """
    _consts, fields = fielddefs[typename]
    out = []
    for name, (node, detail) in fields:
        out.append((name, node.name, _detail_layout(fielddefs, detail)))
    return tuple(out)


def _detail_layout(fielddefs: dict[str, Any], detail: Any) -> Any:
    if isinstance(detail, str):  # a nested message type name
        return _field_layout(fielddefs, detail) if detail in fielddefs else detail
    if isinstance(detail, tuple):
        return tuple(_detail_layout(fielddefs, d) for d in detail)
    if hasattr(detail, "name"):  # a Nodetype inside an array/sequence element
        return detail.name
    return detail


@cache
def standard_layout(typename: str) -> Any:
    """Field layout of the standard definition of ``typename`` (see :func:`_field_layout`)."""
    return _field_layout(typestore().fielddefs, typename)


def schema_matches_standard(typename: str, schema_text: str) -> bool:
    """True when ``schema_text`` (a ros2msg text found in a log) encodes exactly like the
    standard definition of ``typename``: same fields, same types, same nesting."""
    try:
        parsed = get_types_from_msg(schema_text, typename)
    except Exception:  # rosbags raises its own parser errors on malformed text
        return False
    if typename not in parsed:
        return False
    fielddefs = dict(typestore().fielddefs)
    fielddefs.update(parsed)  # the log's own dependencies win over the store's
    try:
        return _field_layout(fielddefs, typename) == standard_layout(typename)
    except KeyError:  # a dependency the text names but does not define
        return False


def foxglove_descriptor_set(message_class: type[ProtobufMessage]) -> bytes:
    """Serialized FileDescriptorSet for a protobuf message class: its file and all imports,
    dependencies first. This is the schema data MCAP's protobuf profile expects."""
    fds = FileDescriptorSet()
    seen: set[str] = set()

    def add(fd: FileDescriptor) -> None:
        if fd.name in seen:
            return
        seen.add(fd.name)
        for dep in fd.dependencies:
            add(dep)
        fd.CopyToProto(fds.file.add())

    add(message_class.DESCRIPTOR.file)
    return fds.SerializeToString()
