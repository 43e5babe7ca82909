"""Logs for tests and benches: a short simulated clip, and message-by-message copies of a log
made with the ``mcap`` library (none of this package's reading or writing code, so a copy is an
independent input), each message kept, changed or dropped by an edit.

:func:`rewrite_log` is the one copier: tests/test_replay.py, tests/test_datum_replay.py,
tests/test_profile_pipeline.py, tests/faults/test_images.py and bench/fault_inputs.py build
their damaged, renamed or re-encoded logs with it. :func:`simulated_clip` is the 3 s drive that
tests/conftest.py's ``sim_clip`` fixture simulates once per session.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Collection
from pathlib import Path


@dataclasses.dataclass(frozen=True)
class Message:
    """One message of the source log as an edit sees it (``dataclasses.replace`` makes a changed
    one: another topic, time, payload or schema)."""

    topic: str
    index: int  # its number on its topic in the source, from 0
    log_time: int  # ns
    publish_time: int  # ns
    data: bytes  # the serialized payload (CDR for ROS 2 logs)
    schema: str  # the schema name, e.g. "sensor_msgs/msg/Imu"; "" on a schemaless channel
    schema_encoding: str  # e.g. "ros2msg"
    schema_data: bytes  # the schema text
    message_encoding: str  # e.g. "cdr"


Edit = Callable[[Message], "Message | None"]


def rewrite_log(src: Path, dst: Path, edit: Edit | None = None, *, drop_metadata: Collection[str] = (),
                chunk_size: int = 1 << 20, compression: str = "zstd", metadata_last: bool = False) -> Path:
    """Copy ``src`` to ``dst`` message by message in log-time order; ``edit(message)`` returns the
    message to write (the same, or changed) or None to drop it. Channels keep their metadata,
    messages their sequence numbers. Metadata records named in ``drop_metadata`` are left out;
    the rest keep their place: those before the source's first chunk (the writer's datum) come
    before the messages, the others (the writer's closing ``da4ad.log``) after them, so a cut copy
    loses what a cut original loses. ``metadata_last``: every metadata record after the messages
    (as a tool that copies them last lays a file out). ``chunk_size`` (bytes) and ``compression``
    ("zstd", "lz4" or "none") are the copy's chunking."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    counts: dict[str, int] = {}
    dst.parent.mkdir(parents=True, exist_ok=True)
    with open(src, "rb") as f, open(dst, "wb") as g:
        reader = make_reader(f)
        w = Writer(g, chunk_size=chunk_size, compression=CompressionType[compression.upper()])
        w.start(profile="ros2", library="da4ad tests/log_testkit.py")
        summary = reader.get_summary()
        records = list(reader.iter_metadata())
        offsets = [m.offset for m in summary.metadata_indexes] if summary else []
        if len(offsets) != len(records):  # no metadata index: every record after the messages
            offsets = [math.inf] * len(records)
        first_chunk = min((c.chunk_start_offset for c in summary.chunk_indexes), default=0) if summary else 0
        placed = [(not metadata_last and offset < first_chunk, r) for offset, r in zip(offsets, records)
                  if r.name not in drop_metadata]
        for head, record in placed:
            if head:
                w.add_metadata(record.name, dict(record.metadata))
        schemas: dict[tuple[str, str, bytes], int] = {}
        channels: dict[tuple[int, str, str, int], int] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            k = counts.get(channel.topic, 0)
            counts[channel.topic] = k + 1
            m = Message(channel.topic, k, message.log_time, message.publish_time, message.data,
                        schema.name if schema else "", schema.encoding if schema else "",
                        schema.data if schema else b"", channel.message_encoding)
            out = m if edit is None else edit(m)
            if out is None:
                continue
            schema_key = (out.schema, out.schema_encoding, out.schema_data)
            if out.schema and schema_key not in schemas:
                schemas[schema_key] = w.register_schema(out.schema, out.schema_encoding, out.schema_data)
            sid = schemas[schema_key] if out.schema else 0
            channel_key = (channel.id, out.topic, out.message_encoding, sid)
            if channel_key not in channels:
                channels[channel_key] = w.register_channel(out.topic, out.message_encoding, sid,
                                                           dict(channel.metadata))
            w.add_message(channels[channel_key], out.log_time, out.data, out.publish_time, message.sequence)
        for head, record in placed:
            if not head:
                w.add_metadata(record.name, dict(record.metadata))
        w.finish()
    return dst


def simulated_clip(root: Path, seconds: float = 3.0) -> dict[str, Path]:
    """``seconds`` of the default route (moving from the start: no standstill, 4 m/s^2 launch):
    trial 0 (mapping, with LiDAR) and trial 1 (online), front camera only, under ``root/logs``."""
    from da4ad.sim.config import load_sim_config
    from da4ad.sim.drive import main as simulate

    cfg = load_sim_config(None, {"drive": {"start_still_s": 0.0, "accel_mps2": 4.0}})
    simulate(cfg, root / "logs", [0, 1], ["front"], seconds, progress=False)
    return {"root": root, "mapping": sorted((root / "logs").glob("00_*.mcap"))[0],
            "online": sorted((root / "logs").glob("01_*.mcap"))[0]}
