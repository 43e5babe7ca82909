"""Log writers: ROS 2 profile MCAP (:class:`LogWriter`), Foxglove protobuf MCAP
(:class:`FoxgloveWriter`) and TUM trajectories (:class:`TumWriter`).

Every writer writes through :class:`~da4ad.io.outputs.AtomicFile`: a unique temporary name in
the target folder (``.{name}.{pid}.{token}.partial``), fsync and rename to the final name when
closed (fsync of the folder after it), so a reader never sees a half-written file under the final
name and two writers of one path never share a temporary file. Give a writer a staged file of an
:class:`~da4ad.io.outputs.OutputSet` (``LogWriter(outputs.open("fused.mcap"))``) and the rename
happens with the rest of the set at its commit.

Interruptions. Leaving the ``with`` block by an exception (KeyboardInterrupt from Ctrl-C
included) still finishes the file (summary, indexes, footer), marks it incomplete and renames it:
the result is a valid log holding every message written before the interruption. The exception
then propagates. To make that safe against a Ctrl-C that lands *inside* a write (which could
otherwise leave the MCAP writer's chunk and index out of step), the writers hold the process's
SIGINT guard (:data:`~da4ad.io.outputs.SIGINT_GUARD`, main thread only) while open, which defers
the KeyboardInterrupt until the write in progress has finished; outside a write, Ctrl-C raises at
once as usual. A hard kill (SIGKILL, power loss) leaves only the hidden temporary file, which
``LogReader(..., recover=True)`` salvages. An OS failure (disk full, file too large) is an
OutputError naming the file, and the temporary file is removed: no partial file under the final
name, none left behind.

Every MCAP file we write carries the metadata record ``da4ad.log`` with ``complete`` = ``"true"`` or
``"false"`` (plus ``messages``, when incomplete ``reason``, and what the caller adds with
``close(info=...)``), and ``da4ad.datum`` (lat, lon, h of the ENU origin) when the writer was
given a datum.
"""

from __future__ import annotations

from pathlib import Path
from types import TracebackType
from typing import IO, Any, Callable

import numpy as np
from google.protobuf.message import Message as ProtobufMessage
from mcap.writer import CompressionType, Writer as McapWriter

from . import codec_base as B
from . import ros2_codec as C
from . import schemas as S
from .errors import InputError, LogError, OutputError
from .geodesy import DATUM_METADATA, Datum, enu_to_geodetic
from .outputs import PARTIAL_SUFFIX, SIGINT_GUARD as _GUARD, AtomicFile, as_atomic
from .records import (CameraFrame, CameraInfo, GnssFix, ImuSample, LidarScan, PoseStamped,
                      StaticTransform)

LOG_METADATA = "da4ad.log"
TF_STATIC_TOPIC = "/tf_static"
LIBRARY = "da4ad-fusion io"

Target = str | Path | AtomicFile  # a final path, or a (staged) AtomicFile opened "wb" / "w"


# --------------------------------------------------------------------------- MCAP writers

_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                "none": CompressionType.NONE}


def _open_stream(target: AtomicFile, kind: str) -> IO[Any]:
    """The open stream of ``target``; a staged file reserved without one cannot be written."""
    if target.file is None:
        raise OutputError(f"{kind}: {target.path} has no open stream (staged without a mode)")
    return target.file


class _McapFile:
    """What both MCAP writers share: the atomic temp file, the SIGINT guard, CRCs, the
    ``da4ad.log`` record, finish + rename on close (also when the ``with`` block is left by an
    exception), OS failures as OutputError with the temp file removed."""

    def __init__(self, path: Target, profile: str, chunk_size: int, compression: str,
                 metadata: dict[str, dict[str, str]]) -> None:
        kind = type(self).__name__
        if compression not in _COMPRESSION:
            raise InputError(f"{kind}: compression must be one of {sorted(_COMPRESSION)}, got "
                             f"{compression!r}")
        if chunk_size <= 0:
            raise InputError(f"{kind}: chunk_size must be > 0 bytes, got {chunk_size}")
        self._file = as_atomic(path, "wb")
        self.path = self._file.path
        self.partial_path = self._file.temp_path
        self._stream = _open_stream(self._file, kind)
        self._writer = McapWriter(self._stream, chunk_size=chunk_size,
                                  compression=_COMPRESSION[compression], enable_crcs=True,
                                  enable_data_crcs=True)
        self._closed = False
        self.message_count = 0
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, tuple[int, str]] = {}  # topic -> (channel id, schema name)
        self._guarded = _GUARD.acquire()
        try:
            with _GUARD.critical():
                self._writer.start(profile=profile, library=LIBRARY)
                for name, values in metadata.items():
                    self._writer.add_metadata(name, values)
        except OSError as err:
            raise self._fail(err) from None
        except BaseException:
            self._abandon()
            raise

    def __enter__(self) -> "_McapFile":
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        reason = "" if exc_type is None else exc_type.__name__
        self.close(complete=exc_type is None, reason=reason)

    def close(self, complete: bool = True, reason: str = "", info: dict[str, str] | None = None
              ) -> Path:
        """Write ``da4ad.log`` (``complete``, ``messages``, ``reason`` when incomplete, plus
        ``info``: str -> str), finish the MCAP (summary, footer), fsync and rename to the final
        name (or stage it in its OutputSet). Idempotent; returns the final path."""
        if self._closed:
            return self.path
        record = {"complete": "true" if complete else "false", "messages": str(self.message_count)}
        if not complete:
            record["reason"] = reason or "interrupted"
        for k, v in (info or {}).items():
            if not isinstance(k, str) or not isinstance(v, str):
                raise InputError(f"{self.path}: close info must be str -> str, got "
                                 f"{type(k).__name__} -> {type(v).__name__} for {k!r}")
            record.setdefault(k, v)
        self._closed = True
        try:
            with _GUARD.critical():
                try:
                    self._writer.add_metadata(LOG_METADATA, record)
                    self._writer.finish()
                except OSError as err:
                    raise self._fail(err, "finish") from None
                self._file.commit()
        except BaseException:
            self._file.abort()  # no-op once committed
            raise
        finally:
            self._release()
        return self.path

    def _fail(self, err: OSError, what: str = "write") -> OutputError:
        """After an OS failure: drop the temp file, release; the OutputError to raise."""
        self._closed = True
        self._release()
        return self._file.fail(err, what)

    def _abandon(self) -> None:
        self._closed = True
        self._file.abort()
        self._release()

    def _release(self) -> None:
        if self._guarded:
            self._guarded = False
            _GUARD.release()

    def _check_open(self, what: str) -> None:
        if self._closed:
            raise LogError(f"{self.path}: {what} after the log was closed")

    def _channel(self, topic: str, schema_name: str, schema_encoding: str, message_encoding: str,
                 schema_data: Callable[[], bytes]) -> int:
        """The channel id of ``topic``, registered (with its schema) on first use; a topic
        keeps one schema (another one is an InputError)."""
        entry = self._channels.get(topic)
        if entry is not None:
            if entry[1] != schema_name:
                raise InputError(f"{self.path}: topic {topic} already carries {entry[1]}, "
                                 f"cannot write {schema_name} to it")
            return entry[0]
        if not isinstance(topic, str) or not topic:
            raise InputError(f"{self.path}: topic must be a non-empty string, got {topic!r}")
        schema_id = self._schemas.get(schema_name)
        if schema_id is None:
            schema_id = self._writer.register_schema(schema_name, schema_encoding, schema_data())
            self._schemas[schema_name] = schema_id
        channel_id = self._writer.register_channel(topic, message_encoding, schema_id)
        self._channels[topic] = (channel_id, schema_name)
        return channel_id

    def _add(self, channel_for: Callable[[], int], log_time: int, data: bytes) -> None:
        """Add one encoded message; channel registration and the add are one critical section."""
        with _GUARD.critical():
            try:
                self._writer.add_message(channel_for(), log_time, data, log_time)
            except OSError as err:
                raise self._fail(err) from None
            self.message_count += 1

    def write_metadata(self, name: str, values: dict[str, str]) -> None:
        """An MCAP metadata record (str -> str)."""
        self._check_open(f"metadata {name}")
        if not isinstance(name, str) or not name:
            raise InputError(f"{self.path}: metadata name must be a non-empty string")
        for k, v in values.items():
            if not isinstance(k, str) or not isinstance(v, str):
                raise InputError(f"{self.path}: metadata {name}: values must be str -> str, got "
                                 f"{type(k).__name__} -> {type(v).__name__} for {k!r}")
        with _GUARD.critical():
            try:
                self._writer.add_metadata(name, dict(values))
            except OSError as err:
                raise self._fail(err) from None


class LogWriter(_McapFile):
    """ROS 2 profile MCAP writer: standard ros2msg schemas, CDR messages, zstd chunks, CRCs on
    (chunk, data section and summary).

    Every message's header stamp is also its MCAP log time and publish time (int ns). Topics are
    free; one topic carries one type (writing another type to it is an InputError).

    Args:
        path: the final file name (data goes to a unique hidden temporary name beside it until
            :meth:`close`), or a staged AtomicFile of an OutputSet (``outputs.open(name)``).
        datum: (lat deg, lon deg, h m) of the ENU origin; needed to write GnssFix records whose
            latitude is NaN (their ENU position is converted) and stored as ``da4ad.datum``.
        chunk_size: bytes of uncompressed messages per chunk (the unit recover salvages).
        compression: "zstd" (default), "lz4" or "none".

    Usage::

        with LogWriter("trial0.mcap", datum=(37.0, -122.0, 10.0)) as w:
            w.write_tf_static([...])
            w.write_imu("/imu", sample, gyro_var=1e-6, accel_var=1e-4)
    """

    def __init__(self, path: Target, datum: Datum | tuple[float, float, float] | None = None,
                 *, chunk_size: int = 1 << 20, compression: str = "zstd") -> None:
        self.datum = Datum.coerce(datum)
        self._static_written: dict[tuple[str, str], np.ndarray] = {}
        super().__init__(path, "ros2", chunk_size, compression,
                         {} if self.datum is None else {DATUM_METADATA: self.datum.to_metadata()})

    def __enter__(self) -> "LogWriter":
        return self

    def _write(self, topic: str, typename: str, stamp_ns: int, encode: Callable[[], bytes],
               log_time_ns: int | None = None) -> None:
        self._check_open(f"write to {topic}")
        data = encode()  # encode first: bad input leaves the file untouched
        log_time = stamp_ns if log_time_ns is None else B.check_stamp(log_time_ns, f"{topic} log time")
        self._add(lambda: self._channel(topic, typename, S.SCHEMA_ENCODING_ROS2,
                                        S.MESSAGE_ENCODING_CDR,
                                        lambda: S.ros2_msgdef(typename).encode()),
                  log_time, data)

    # -- typed writes (stamp = header stamp = log time)

    def write_imu(self, topic: str, sample: ImuSample, gyro_var: float, accel_var: float,
                  log_time_ns: int | None = None) -> None:
        """sensor_msgs/Imu; gyro_var (rad/s)^2 and accel_var (m/s^2)^2 fill the diagonal
        covariances; orientation is marked unknown. ``log_time_ns``: the MCAP log time when it
        differs from the header stamp (a recorder's arrival time under a driver's clock step)."""
        self._write(topic, S.IMU, int(sample.stamp_ns),
                    lambda: C.encode_imu(sample, gyro_var, accel_var), log_time_ns)

    def write_image(self, topic: str, frame: CameraFrame, jpeg_quality: int = 90,
                    fmt: str = "jpeg") -> None:
        """sensor_msgs/CompressedImage of an RGB (H, W, 3) uint8 frame: JPEG (default) or PNG
        (lossless). header.frame_id = ``frame.info.frame_id`` or ``camera_<camera>``."""
        self._write(topic, S.COMPRESSED_IMAGE, int(frame.stamp_ns),
                    lambda: C.encode_compressed_image(frame, jpeg_quality, fmt))

    def write_raw_image(self, topic: str, frame: CameraFrame, encoding: str = "rgb8") -> None:
        """sensor_msgs/Image (uncompressed) of an RGB (H, W, 3) uint8 frame in ``encoding`` (rgb8,
        bgr8, mono8, bayer_rggb8 ...: ros2_codec.encode_image). header.frame_id as write_image."""
        self._write(topic, S.IMAGE, int(frame.stamp_ns), lambda: C.encode_image(frame, encoding))

    def write_camera_info(self, topic: str, info: CameraInfo, stamp_ns: int,
                          publish_tf: bool = True) -> None:
        """sensor_msgs/CameraInfo; with ``publish_tf`` also T_body_camera on /tf_static
        (``base_link`` -> ``info.frame_id``) unless that exact transform was written already."""
        self._write(topic, S.CAMERA_INFO, int(stamp_ns),
                    lambda: C.encode_camera_info(info, stamp_ns))
        if publish_tf:
            key = (B.BODY_FRAME, info.frame_id)
            T = np.asarray(info.T_body_camera, dtype=np.float64)
            done = self._static_written.get(key)
            if done is None or not np.array_equal(done, T):
                self.write_tf_static([StaticTransform(B.BODY_FRAME, info.frame_id, T,
                                                      int(stamp_ns))], stamp_ns=int(stamp_ns))

    def write_lidar(self, topic: str, scan: LidarScan) -> None:
        """sensor_msgs/PointCloud2: x, y, z, intensity float32 + ring uint16 per point (and time
        float64, s after the stamp, when the scan has point_time)."""
        self._write(topic, S.POINT_CLOUD2, int(scan.stamp_ns), lambda: C.encode_pointcloud(scan))

    def write_gnss(self, topic: str, fix: GnssFix) -> None:
        """sensor_msgs/NavSatFix. Latitude/longitude/altitude are the record's when finite,
        else converted from its ENU position with the writer's datum (InputError without one).
        The covariance is written as given (ENU m^2) with the record's covariance_type."""
        def encode() -> bytes:
            lat, lon, alt = fix.latitude, fix.longitude, fix.altitude
            if not (np.isfinite(lat) and np.isfinite(lon) and np.isfinite(alt)):
                if self.datum is None:
                    raise InputError(f"write_gnss {topic}: GnssFix has no latitude/longitude "
                                     "and the LogWriter has no datum to convert its ENU "
                                     "position")
                p = B.as_vector(fix.position, 3, f"write_gnss {topic}: GnssFix.position")
                lat, lon, alt = (float(v) for v in enu_to_geodetic(p, self.datum))
            return C.encode_navsatfix(fix, lat, lon, alt)
        self._write(topic, S.NAV_SAT_FIX, int(fix.stamp_ns), encode)

    def write_odometry(self, topic: str, pose: PoseStamped,
                       twist_covariance: np.ndarray | None = None) -> None:
        """nav_msgs/Odometry: pose, 6x6 pose covariance (None -> zeros, "unknown"), twist
        (absent -> zeros) and optional 6x6 twist covariance (see ros2_codec.encode_odometry)."""
        self._write(topic, S.ODOMETRY, int(pose.stamp_ns),
                    lambda: C.encode_odometry(pose, twist_covariance))

    def write_pose_with_covariance(self, topic: str, pose: PoseStamped) -> None:
        """geometry_msgs/PoseWithCovarianceStamped (pose + 6x6 covariance)."""
        self._write(topic, S.POSE_WITH_COVARIANCE_STAMPED, int(pose.stamp_ns),
                    lambda: C.encode_pose_with_covariance(pose))

    def write_diagnostics(self, topic: str, stamp_ns: int, name: str, level: int, message: str,
                          values: dict[str, str], hardware_id: str = "") -> None:
        """diagnostic_msgs/DiagnosticArray with one status (level 0 OK .. 3 STALE)."""
        self._write(topic, S.DIAGNOSTIC_ARRAY, int(stamp_ns),
                    lambda: C.encode_diagnostics(stamp_ns, name, level, message, values,
                                                 hardware_id))

    def write_tf_static(self, transforms: list[StaticTransform], stamp_ns: int | None = None
                        ) -> None:
        """tf2_msgs/TFMessage on /tf_static. Log time: ``stamp_ns``, default the largest
        transform stamp. Each header stamp is its transform's ``stamp_ns``."""
        if not transforms:
            raise InputError(f"{self.path}: write_tf_static needs at least one transform")
        log_time = max(int(t.stamp_ns) for t in transforms) if stamp_ns is None else stamp_ns
        B.check_stamp(log_time, "write_tf_static")
        self._write(TF_STATIC_TOPIC, S.TF_MESSAGE, int(log_time),
                    lambda: C.encode_tf(list(transforms)))
        for t in transforms:
            self._static_written[(t.parent, t.child)] = np.asarray(t.T_parent_child, float)


class FoxgloveWriter(_McapFile):
    """MCAP writer for Foxglove protobuf messages (``foxglove_schemas_protobuf`` classes or any
    generated protobuf message), with the same temp name, CRCs, Ctrl-C and ``da4ad.log``
    behaviour as LogWriter. Keep it a separate file from the ROS 2 log: a protobuf channel in a
    ROS 2 file breaks rosbags and so evo.

    Usage::

        with FoxgloveWriter("fused_foxglove.mcap") as w:
            w.write("/camera/front", compressed_image_pb, stamp_ns)
    """

    def __init__(self, path: Target, *, chunk_size: int = 1 << 20,
                 compression: str = "zstd") -> None:
        super().__init__(path, "", chunk_size, compression, {})

    def __enter__(self) -> "FoxgloveWriter":
        return self

    def write(self, topic: str, message: ProtobufMessage, stamp_ns: int) -> None:
        """One protobuf message at log time ``stamp_ns`` (int ns; set its own timestamp field
        to the same time)."""
        self._check_open(f"write to {topic}")
        if not isinstance(message, ProtobufMessage):
            raise InputError(f"{self.path}: {topic}: expected a protobuf message, got "
                             f"{type(message).__name__}")
        log_time = B.check_stamp(stamp_ns, f"{topic} message")
        data = message.SerializeToString()
        cls = type(message)
        self._add(lambda: self._channel(topic, cls.DESCRIPTOR.full_name, S.ENCODING_PROTOBUF,
                                        S.ENCODING_PROTOBUF,
                                        lambda: S.foxglove_descriptor_set(cls)),
                  log_time, data)


# --------------------------------------------------------------------------- TUM writer

def format_tum_line(stamp_ns: int, position: np.ndarray, orientation: np.ndarray) -> str:
    """``t x y z qx qy qz qw``: t in seconds with exactly 9 decimals (integer arithmetic, no
    float rounding), the rest with 9 decimals (m, unit quaternion x y z w)."""
    stamp = B.check_stamp(stamp_ns, "TUM line")
    p = B.as_vector(position, 3, "TUM position")
    q = B.as_vector(orientation, 4, "TUM orientation")
    nums = " ".join(f"{v:.9f}" for v in (*p, *q))
    return f"{stamp // B.NS}.{stamp % B.NS:09d} {nums}\n"


class TumWriter:
    """Streaming TUM trajectory file for evo: one line per pose, flushed per line, written under
    a unique temporary name and renamed on close (also when the ``with`` block is left by an
    exception or Ctrl-C, as for LogWriter). ``path``: the final name or a staged AtomicFile of an
    OutputSet opened in text mode ``"w"``."""

    def __init__(self, path: Target) -> None:
        self._target = as_atomic(path, "w", encoding="ascii", newline="\n")
        self.path = self._target.path
        self.partial_path = self._target.temp_path
        self._file = _open_stream(self._target, "TumWriter")
        self._closed = False
        self.count = 0
        self._guarded = _GUARD.acquire()

    def __enter__(self) -> "TumWriter":
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def write(self, stamp_ns: int, position: np.ndarray, orientation: np.ndarray) -> None:
        """One pose: position (3,) m, orientation (4,) quaternion (x, y, z, w)."""
        if self._closed:
            raise LogError(f"{self.path}: write after the TUM file was closed")
        line = format_tum_line(stamp_ns, position, orientation)
        with _GUARD.critical():
            try:
                self._file.write(line)
                self._file.flush()
            except OSError as err:
                self._closed = True
                self._release()
                raise self._target.fail(err) from None
            self.count += 1

    def write_pose(self, pose: PoseStamped) -> None:
        """A PoseStamped's position and orientation at its stamp."""
        self.write(pose.stamp_ns, pose.position, pose.orientation)

    def close(self) -> Path:
        """fsync, close and rename to the final name (or stage it); idempotent."""
        if self._closed:
            return self.path
        self._closed = True
        try:
            with _GUARD.critical():
                self._target.commit()
        finally:
            self._release()
        return self.path

    def _release(self) -> None:
        if self._guarded:
            self._guarded = False
            _GUARD.release()


__all__ = ["LogWriter", "FoxgloveWriter", "TumWriter", "Target", "format_tum_line", "LOG_METADATA",
           "TF_STATIC_TOPIC", "PARTIAL_SUFFIX"]
