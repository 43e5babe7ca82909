"""Streaming reader of MCAP logs into typed records.

``LogReader(path).messages(topics, start_ns, end_ns)`` yields ``(topic, record)`` in log-time
order, one chunk (about 1 MiB) in memory at a time, decoding only the topics asked for. Records:
ImuSample, CameraFrame, CameraInfo, LidarScan, GnssFix, PoseStamped, StaticTransform and
:class:`~da4ad.io.ros_convert.Diagnostic`, from ROS 2 (ros2msg/cdr) or Foxglove (protobuf)
channels, the decoder chosen by schema name and encoding (see :mod:`da4ad.io.ros_convert` for the
conventions: header stamps, camera names from ``camera_<name>`` frame ids, twist frames).

The MCAP container is parsed here with ``struct`` over whole chunks (mcap's record classes for
the rare records): the summary's chunk index selects the chunks a query needs (topics, time
window), chunks are merged by log time, every chunk's CRC is checked. This is several times faster
than mcap's per-record reader, and it lets every fault be reported as one LogError line naming
the file, the byte offset and what is wrong, never a raw struct.error or ZstdError.

Faults. Empty file, not an MCAP, truncated, unfinished (no footer), corrupt summary or chunk (CRC,
decompression, bad record) -> LogError at open or when the iteration reaches the damage.
``recover=True`` reads in *file order* without the index (our writer writes in time order, so for
our logs that is time order too), keeps every complete chunk whose CRC holds, stops at the first
damage, and reports ``recovered_messages`` / ``recovery_note`` (also as a logging warning). A
message that does not decode is a LogError naming topic and log time; in recover mode it is
skipped and counted in ``skipped_messages``.
"""

from __future__ import annotations

import heapq
import io as _stdio
import logging
import os
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import lz4.frame
import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import (Channel, Chunk, ChunkIndex, DataEnd, Metadata, MetadataIndex, Schema,
                          Statistics)

from . import ros_convert as C
from .errors import Da4adError, LogError, SchemaError
from .geodesy import DATUM_METADATA, Datum
from .records import CameraInfo, StaticTransform
from .writer import LOG_METADATA, TF_STATIC_TOPIC

log = logging.getLogger(__name__)

MAGIC = b"\x89MCAP0\r\n"
_FOOTER_RECORD = 1 + 8 + 20  # opcode, length, summary_start, summary_offset_start, summary_crc
_REC_HEAD = struct.Struct("<BQ")
_MSG_HEAD = struct.Struct("<BQHIQQ")  # opcode, length, channel, sequence, log time, publish time
_FOOTER = struct.Struct("<BQQQI")
_VALID_OPCODES = frozenset(int(op) for op in Opcode)

RawMessage = tuple[int, int, bytes]  # (log time ns, channel id, CDR/protobuf bytes)
_TF_DECODERS = (C.decode_tf, C.decode_fox_frame_transform, C.decode_fox_frame_transforms)


class _Damage(Exception):
    """Internal: the container is damaged at ``offset``; ``reason`` says how."""

    def __init__(self, offset: int, reason: str) -> None:
        super().__init__(reason)
        self.offset = offset
        self.reason = reason


@dataclass(frozen=True, slots=True)
class _Chan:
    id: int
    topic: str
    message_encoding: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes


@dataclass(frozen=True, slots=True)
class _ChunkRef:
    offset: int
    length: int
    start_time: int
    end_time: int
    index_offsets: dict[int, int]  # channel id -> offset of its MessageIndex record


@dataclass(slots=True)
class _Index:
    channels: dict[int, _Chan]
    chunks: list[_ChunkRef]
    statistics: Statistics | None
    metadata_offsets: list[tuple[int, int, str]]  # (offset, length, name)


@dataclass(frozen=True, slots=True)
class TopicInfo:
    """One topic: schema name, message encoding, count, first/last log time (ns)."""

    topic: str
    schema_name: str
    message_encoding: str
    message_count: int
    first_ns: int | None
    last_ns: int | None

    @property
    def rate_hz(self) -> float:
        """Mean rate (count - 1) / span; 0.0 with fewer than two messages or a zero span."""
        if self.message_count < 2 or self.first_ns is None or self.last_ns is None:
            return 0.0
        span = (self.last_ns - self.first_ns) / C.NS
        return (self.message_count - 1) / span if span > 0 else 0.0


@dataclass(frozen=True, slots=True)
class LogInfo:
    """What ``da4ad info`` prints. Times are log times in ns; size in bytes."""

    path: Path
    size_bytes: int
    topics: dict[str, TopicInfo]
    message_count: int
    start_ns: int | None
    end_ns: int | None
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    recovery_note: str = ""

    @property
    def duration_s(self) -> float:
        if self.start_ns is None or self.end_ns is None:
            return 0.0
        return (self.end_ns - self.start_ns) / C.NS

    @property
    def complete(self) -> bool | None:
        """From our ``da4ad.log`` metadata: False for an interrupted writer, None if absent."""
        flag = self.metadata.get(LOG_METADATA, {}).get("complete")
        return None if flag is None else flag == "true"


def format_info(info: LogInfo) -> str:
    """Human-readable summary: file, size, span, completeness, one line per topic, metadata."""
    def t(ns: int | None) -> str:
        return "-" if ns is None else f"{ns / C.NS:.3f}"

    complete = {True: "yes", False: "NO (interrupted writer)", None: "unknown"}[info.complete]
    lines = [f"{info.path}",
             f"  size {info.size_bytes / 1e6:.2f} MB, {info.message_count} messages, "
             f"{len(info.topics)} topics, span {info.duration_s:.3f} s "
             f"[{t(info.start_ns)} .. {t(info.end_ns)}], complete: {complete}"]
    if info.recovery_note:
        lines.append(f"  recovered: {info.recovery_note}")
    width = max([len(tp) for tp in info.topics] + [5])
    swidth = max([len(ti.schema_name) for ti in info.topics.values()] + [6])
    lines.append(f"  {'topic':<{width}}  {'schema':<{swidth}}  {'enc':<8}  {'count':>8}  "
                 f"{'rate Hz':>8}  {'first s':>16}  {'last s':>16}")
    for tp in sorted(info.topics):
        ti = info.topics[tp]
        lines.append(f"  {tp:<{width}}  {ti.schema_name:<{swidth}}  {ti.message_encoding:<8}  "
                     f"{ti.message_count:>8}  {ti.rate_hz:>8.2f}  {t(ti.first_ns):>16}  "
                     f"{t(ti.last_ns):>16}")
    for name in sorted(info.metadata):
        values = ", ".join(f"{k}={v}" for k, v in sorted(info.metadata[name].items()))
        lines.append(f"  metadata {name}: {values}")
    return "\n".join(lines)


# --------------------------------------------------------------------------- container parsing

def _parse(cls: Any, body: bytes) -> Any:
    """An mcap record class read from its body bytes."""
    return cls.read(ReadDataStream(_stdio.BytesIO(body)))


def _chan_from(channel: Channel, schemas: dict[int, Schema]) -> _Chan:
    schema = schemas.get(channel.schema_id)
    if channel.schema_id != 0 and schema is None:
        raise ValueError(f"channel {channel.topic} refers to unknown schema id "
                         f"{channel.schema_id}")
    return _Chan(channel.id, channel.topic, channel.message_encoding,
                 schema.name if schema else "", schema.encoding if schema else "",
                 bytes(schema.data) if schema else b"")


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    if compression == "zstd":
        out = zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    elif compression == "lz4":
        out = lz4.frame.decompress(data)
    elif compression == "":
        out = data
    else:
        raise ValueError(f"unsupported chunk compression {compression!r}")
    if len(out) != size:
        raise ValueError(f"chunk decompresses to {len(out)} bytes, its header says {size}")
    return out


def _chunk_records(offset: int, body: bytes, wanted: set[int] | None,
                   start_ns: int | None, end_ns: int | None,
                   on_schema: Callable[[Schema], None] | None = None,
                   on_channel: Callable[[Channel], None] | None = None) -> list[RawMessage]:
    """Decompress and CRC-check one chunk body (the record at ``offset``), return its messages
    (filtered by channel id and [start_ns, end_ns)). Raises _Damage."""
    try:
        chunk = _parse(Chunk, body)
        data = _decompress(chunk.compression, chunk.data, chunk.uncompressed_size)
    except Exception as err:  # zstd, lz4 (RuntimeError), mcap EndOfFile, struct: all damage
        raise _Damage(offset, f"chunk does not decompress ({err or type(err).__name__})") from None
    if chunk.uncompressed_crc != 0:
        crc = zlib.crc32(data)
        if crc != chunk.uncompressed_crc:
            raise _Damage(offset, f"chunk fails its CRC check (stored {chunk.uncompressed_crc:#010x}"
                                  f", computed {crc:#010x})")
    out: list[RawMessage] = []
    pos, total = 0, len(data)
    unpack = _MSG_HEAD.unpack_from
    lo = -1 if start_ns is None else start_ns
    hi = (1 << 64) if end_ns is None else end_ns
    try:
        while pos < total:
            op, length = _REC_HEAD.unpack_from(data, pos)
            end = pos + 9 + length
            if end > total:
                raise ValueError(f"record at chunk byte {pos} overruns the chunk")
            if op == Opcode.MESSAGE:
                _, _, cid, _seq, log_time, _pub = unpack(data, pos)
                if (wanted is None or cid in wanted) and lo <= log_time < hi:
                    out.append((log_time, cid, data[pos + 31:end]))
            elif op == Opcode.SCHEMA and on_schema is not None:
                on_schema(_parse(Schema, data[pos + 9:end]))
            elif op == Opcode.CHANNEL and on_channel is not None:
                on_channel(_parse(Channel, data[pos + 9:end]))
            pos = end
    except Da4adError:  # a callback's SchemaError is not damage
        raise
    except Exception as err:  # struct, ValueError, mcap EndOfFile, bad UTF-8: all damage
        raise _Damage(offset, f"bad record inside the chunk ({err or type(err).__name__})"
                      ) from None
    return out


def _read_exact(f: Any, offset: int, n: int) -> bytes:
    f.seek(offset)
    data = f.read(n)
    if len(data) != n:
        raise _Damage(offset, f"needs {n} bytes but the file ends at byte {offset + len(data)}")
    return data


# --------------------------------------------------------------------------- the reader

class LogReader:
    """Read an MCAP log as typed records.

    Args:
        path: the .mcap file.
        recover: read damaged or unfinished files in file order, keeping every complete,
            CRC-valid chunk up to the first damage (see module docstring).
        datum: ENU origin for GnssFix.position; default: the log's ``da4ad.datum`` metadata.

    Raises LogError at construction for a missing, empty, non-MCAP, truncated, unfinished or
    corrupt-summary file (in recover mode only for missing, empty or non-MCAP files).
    """

    def __init__(self, path: str | Path, recover: bool = False, *,
                 datum: Datum | tuple[float, float, float] | None = None) -> None:
        self.path = Path(path)
        self.recover = recover
        self._datum_override = Datum.coerce(datum)
        self.recovered_messages = 0
        self.skipped_messages = 0
        self.recovery_note = ""
        self._index: _Index | None = None
        self._index_error: LogError | None = None
        self._metadata: dict[str, dict[str, str]] | None = None
        self._static: list[StaticTransform] | None = None
        self._camera_infos: dict[str, CameraInfo] | None = None
        try:
            self.size = self.path.stat().st_size
        except OSError as err:
            raise LogError(f"{self.path}: cannot open log ({err.strerror or err})") from None
        if self.size == 0:
            raise LogError(f"{self.path}: empty file (0 bytes), not an MCAP log")
        with self._open() as f:
            head = f.read(len(MAGIC))
        if head != MAGIC:
            raise LogError(f"{self.path}: not an MCAP file (starts with {head[:8]!r}, expected "
                           "the MCAP magic)")
        try:
            self._index = self._read_index()
        except LogError as err:
            if not recover:
                raise
            self._index_error = err

    def __enter__(self) -> "LogReader":
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def _open(self) -> Any:
        try:
            return open(self.path, "rb")
        except OSError as err:
            raise LogError(f"{self.path}: cannot open log ({err.strerror or err})") from None

    def _error(self, where: str) -> LogError:
        hint = "" if self.recover else " (open with recover=True to salvage complete chunks)"
        return LogError(f"{self.path}: {where}{hint}")

    # -- index

    def _read_index(self) -> _Index | None:
        """Footer + summary section -> channels, chunk index, statistics. None when the file is
        finished but has no summary (it is then read linearly)."""
        size = self.size
        with self._open() as f:
            if size < len(MAGIC) * 2 + _FOOTER_RECORD:
                raise self._error(f"truncated MCAP: only {size} bytes")
            f.seek(size - len(MAGIC) - _FOOTER_RECORD)
            tail = f.read(_FOOTER_RECORD + len(MAGIC))
            op, length, summary_start, _summary_offset_start, summary_crc = _FOOTER.unpack_from(
                tail, 0)
            if tail[-len(MAGIC):] != MAGIC or op != Opcode.FOOTER or length != 20:
                raise self._error(self._diagnose_end(f))
            if summary_start == 0:
                return None
            footer_at = size - len(MAGIC) - _FOOTER_RECORD
            if not len(MAGIC) <= summary_start <= footer_at:
                raise self._error(f"corrupt MCAP footer: summary start {summary_start} outside "
                                  "the file")
            f.seek(summary_start)
            summary = f.read(footer_at - summary_start)
            if summary_crc != 0:
                crc = zlib.crc32(tail[:1 + 8 + 16], zlib.crc32(summary))
                if crc != summary_crc:
                    raise self._error("corrupt MCAP: the summary section fails its CRC check")
            try:
                return self._parse_summary(summary)
            except Exception as err:  # any parse failure of the summary is corruption
                raise self._error(f"corrupt MCAP summary ({err or type(err).__name__})") from None

    def _parse_summary(self, summary: bytes) -> _Index:
        schemas: dict[int, Schema] = {}
        channels: list[Channel] = []
        chunks: list[_ChunkRef] = []
        stats: Statistics | None = None
        metadata: list[tuple[int, int, str]] = []
        pos = 0
        while pos < len(summary):
            op, length = _REC_HEAD.unpack_from(summary, pos)
            body = summary[pos + 9:pos + 9 + length]
            if len(body) != length:
                raise ValueError(f"summary record at byte {pos} overruns the section")
            if op == Opcode.SCHEMA:
                s = _parse(Schema, body)
                schemas[s.id] = s
            elif op == Opcode.CHANNEL:
                channels.append(_parse(Channel, body))
            elif op == Opcode.CHUNK_INDEX:
                ci: ChunkIndex = _parse(ChunkIndex, body)
                chunks.append(_ChunkRef(ci.chunk_start_offset, ci.chunk_length,
                                        ci.message_start_time, ci.message_end_time,
                                        dict(ci.message_index_offsets)))
            elif op == Opcode.STATISTICS:
                stats = _parse(Statistics, body)
            elif op == Opcode.METADATA_INDEX:
                mi: MetadataIndex = _parse(MetadataIndex, body)
                metadata.append((mi.offset, mi.length, mi.name))
            pos += 9 + length
        chans = {c.id: _chan_from(c, schemas) for c in channels}
        for ref in chunks:
            if ref.offset + ref.length > self.size:
                raise ValueError(f"chunk index points past the end of the file ({ref.offset})")
        return _Index(chans, chunks, stats, metadata)

    def _diagnose_end(self, f: Any) -> str:
        """Why the file has no footer: walk the top-level records to where they stop."""
        pos = len(MAGIC)
        while True:
            f.seek(pos)
            head = f.read(9)
            if len(head) == 0:
                return (f"unfinished MCAP: the records end cleanly at byte {pos} with no summary "
                        "or footer (the writer never finished)")
            if len(head) < 9:
                return (f"truncated MCAP: the file ends at byte {self.size} inside the record "
                        f"header at byte {pos}")
            op, length = _REC_HEAD.unpack(head)
            if op not in _VALID_OPCODES:
                return f"corrupt MCAP: invalid record opcode {op:#04x} at byte {pos}"
            if pos + 9 + length > self.size:
                name = Opcode(op).name.lower()
                return (f"truncated MCAP: the {name} record at byte {pos} needs {length} bytes "
                        f"but the file ends at byte {self.size}")
            if op == Opcode.FOOTER:
                return f"corrupt MCAP: a footer at byte {pos} is not at the end of the file"
            pos += 9 + length

    def _require_index(self) -> _Index | None:
        if self._index_error is not None:
            raise self._index_error
        return self._index

    # -- linear scan (recover mode, files without a summary)

    def _scan(self, wanted_topics: set[str] | None, start_ns: int | None, end_ns: int | None,
              on_channel: Callable[[_Chan], None] | None = None, read_messages: bool = True,
              on_metadata: Callable[[Metadata], None] | None = None,
              on_damage: Callable[[_Damage], None] | None = None
              ) -> Iterator[tuple[int, _Chan, bytes]]:
        """Top-level records in file order. Yields (log time, channel, data) of wanted messages
        chunk by chunk, a chunk only after its CRC held. On damage: calls ``on_damage`` and stops
        (recover) or raises LogError."""
        schemas: dict[int, Schema] = {}
        chans: dict[int, _Chan] = {}
        lo = -1 if start_ns is None else start_ns
        hi = (1 << 64) if end_ns is None else end_ns

        def add_schema(s: Schema) -> None:
            schemas[s.id] = s

        def add_channel(c: Channel) -> None:
            if c.id not in chans:
                ch = _chan_from(c, schemas)
                chans[c.id] = ch
                if on_channel is not None:
                    on_channel(ch)

        def take(cid: int) -> bool:
            ch = chans.get(cid)
            if ch is None:
                raise ValueError(f"message on unknown channel id {cid}")
            return wanted_topics is None or ch.topic in wanted_topics

        with self._open() as f:
            pos = len(MAGIC)
            f.seek(pos)
            crc = zlib.crc32(MAGIC)
            try:
                while True:
                    head = f.read(9)
                    if len(head) == 0:
                        raise _Damage(pos, "the file ends without a data-end record "
                                           "(unfinished writer)")
                    if len(head) < 9:
                        raise _Damage(pos, f"truncated: the file ends at byte {self.size}")
                    op, length = _REC_HEAD.unpack(head)
                    if op not in _VALID_OPCODES:
                        raise _Damage(pos, f"invalid record opcode {op:#04x}")
                    if pos + 9 + length > self.size:
                        raise _Damage(pos, f"truncated: the {Opcode(op).name.lower()} record "
                                           f"needs {length} bytes but the file ends at byte "
                                           f"{self.size}")
                    if op == Opcode.CHUNK and not read_messages:
                        f.seek(length, os.SEEK_CUR)
                        crc = None  # a skipped body cannot be checked
                        pos += 9 + length
                        continue
                    body = f.read(length)
                    if op == Opcode.DATA_END:
                        end = _parse(DataEnd, body)
                        if crc is not None and end.data_section_crc not in (0, crc):
                            raise _Damage(pos, "the data section fails its CRC check (damage "
                                               "outside the chunks)")
                        return
                    if crc is not None:
                        crc = zlib.crc32(body, zlib.crc32(head, crc))
                    try:
                        if op == Opcode.SCHEMA:
                            add_schema(_parse(Schema, body))
                        elif op == Opcode.CHANNEL:
                            add_channel(_parse(Channel, body))
                        elif op == Opcode.METADATA and on_metadata is not None:
                            on_metadata(_parse(Metadata, body))
                        elif op == Opcode.MESSAGE and read_messages:
                            cid, _seq, log_time = struct.unpack_from("<HIQ", body, 0)
                            if take(cid) and lo <= log_time < hi:
                                yield log_time, chans[cid], body[22:]
                        elif op == Opcode.FOOTER:
                            return
                    except (_Damage, Da4adError):
                        raise
                    except Exception as err:  # any parse failure of a record body is damage
                        raise _Damage(pos, f"bad {Opcode(op).name.lower()} record "
                                           f"({err or type(err).__name__})") from None
                    if op == Opcode.CHUNK:
                        msgs = _chunk_records(pos, body, None, start_ns, end_ns,
                                              add_schema, add_channel)
                        for log_time, cid, data in msgs:
                            try:
                                keep = take(cid)
                            except ValueError as err:
                                raise _Damage(pos, str(err)) from None
                            if keep:
                                yield log_time, chans[cid], data
                    pos += 9 + length
            except _Damage as dmg:
                if on_damage is None:
                    raise self._error(f"damaged at byte {dmg.offset}: {dmg.reason}") from None
                on_damage(dmg)

    # -- indexed, time-ordered iteration

    def _iter_indexed(self, index: _Index, wanted: set[int], start_ns: int | None,
                      end_ns: int | None) -> Iterator[tuple[int, int, bytes]]:
        """Messages of the ``wanted`` channels in [start_ns, end_ns), merged by log time (ties in
        file order). Only chunks that hold a wanted channel and overlap the window are read."""
        refs = []
        for ref in index.chunks:
            if start_ns is not None and ref.end_time < start_ns:
                continue
            if end_ns is not None and ref.start_time >= end_ns:
                continue
            if ref.index_offsets and not (wanted & ref.index_offsets.keys()):
                continue
            refs.append(ref)
        refs.sort(key=lambda r: (r.start_time, r.offset))
        heap: list[tuple[int, int, int, bytes]] = []
        seq = 0
        i = 0
        with self._open() as f:
            while i < len(refs) or heap:
                if i < len(refs) and (not heap or refs[i].start_time <= heap[0][0]):
                    ref = refs[i]
                    i += 1
                    try:
                        body = _read_exact(f, ref.offset, ref.length)
                        op, length = _REC_HEAD.unpack_from(body, 0)
                        if op != Opcode.CHUNK or length != ref.length - 9:
                            raise _Damage(ref.offset, "the chunk index points at no chunk")
                        msgs = _chunk_records(ref.offset, body[9:], wanted, start_ns, end_ns)
                    except _Damage as dmg:
                        raise self._error(f"corrupt chunk at byte {dmg.offset}: "
                                          f"{dmg.reason}") from None
                    if not msgs:
                        continue
                    ordered = all(msgs[k][0] <= msgs[k + 1][0] for k in range(len(msgs) - 1))
                    if (not heap and ordered
                            and (i == len(refs) or refs[i].start_time > msgs[-1][0])):
                        yield from msgs  # the common case: chunks do not overlap in time
                        continue
                    for log_time, cid, data in msgs:
                        heapq.heappush(heap, (log_time, seq, cid, data))
                        seq += 1
                    continue
                log_time, _, cid, data = heapq.heappop(heap)
                yield log_time, cid, data

    # -- public API

    def channels(self) -> dict[str, tuple[str, str]]:
        """topic -> (schema name, message encoding), from the summary (recover: a scan)."""
        index = self._index
        if index is not None:
            return {c.topic: (c.schema_name, c.message_encoding) for c in index.channels.values()}
        found: dict[str, tuple[str, str]] = {}
        for _ in self._scan(set(), None, None, on_channel=lambda ch: found.setdefault(
                ch.topic, (ch.schema_name, ch.message_encoding)), on_damage=lambda d: None):
            pass
        return found

    def messages(self, topics: Iterable[str] | str | None = None, start_ns: int | None = None,
                 end_ns: int | None = None) -> Iterator[tuple[str, Any]]:
        """``(topic, record)`` pairs for log times in [start_ns, end_ns) ns, in log-time order
        (ties in file order). In file order instead: recover mode, and files without a chunk
        index (no summary, or messages outside chunks); our writer writes in time order, so for
        our logs the two orders agree.

        topics: the topics to decode (a str for one); None means every topic whose schema we
        decode (others are skipped with one logging warning naming them). A requested topic
        missing from the log is a LogError; one with a schema we cannot decode a SchemaError.
        Messages carrying several items (TFMessage, DiagnosticArray) give one record each.
        """
        wanted_topics = {topics} if isinstance(topics, str) else (
            None if topics is None else set(topics))
        if start_ns is not None and end_ns is not None and end_ns < start_ns:
            raise LogError(f"{self.path}: time window ends ({end_ns}) before it starts "
                           f"({start_ns})")
        if self.recover:
            return self._messages_recover(wanted_topics, start_ns, end_ns)
        index = self._require_index()
        if index is None or not index.chunks:  # no summary, or messages outside chunks
            return self._messages_linear(wanted_topics, start_ns, end_ns)
        plan = self._plan(list(index.channels.values()), wanted_topics)
        ctx = self._context({plan_ch[1].schema_name for plan_ch in plan.values()})
        return self._decode_stream(
            ((t, plan[cid][1], data) for t, cid, data in
             self._iter_indexed(index, set(plan), start_ns, end_ns)),
            {cid: (dec, True) for cid, (dec, _) in plan.items()}, ctx, counting=False)

    def _plan(self, chans: list[_Chan], wanted_topics: set[str] | None
              ) -> dict[int, tuple[C.Decoder, _Chan]]:
        """channel id -> (decoder, channel) for the requested topics; raises for missing topics
        and unknown schemas on requested topics."""
        by_topic: dict[str, list[_Chan]] = {}
        for ch in chans:
            by_topic.setdefault(ch.topic, []).append(ch)
        if wanted_topics is not None:
            missing = sorted(wanted_topics - by_topic.keys())
            if missing:
                raise LogError(f"{self.path}: topic(s) {', '.join(missing)} not in the log "
                               f"(it has: {', '.join(sorted(by_topic)) or 'none'})")
        plan: dict[int, tuple[C.Decoder, _Chan]] = {}
        skipped = []
        for ch in chans:
            if wanted_topics is not None and ch.topic not in wanted_topics:
                continue
            dec = self._decoder(ch)
            if dec is None:
                if wanted_topics is not None:
                    raise self._schema_error(ch)
                skipped.append(f"{ch.topic} ({ch.schema_name or 'no schema'})")
                continue
            plan[ch.id] = (dec, ch)
        if skipped:
            log.warning("%s: not decoding topics with unknown schemas: %s", self.path,
                        ", ".join(skipped))
        return plan

    def _decoder(self, ch: _Chan) -> C.Decoder | None:
        return C.decoder_for(ch.topic, ch.schema_name, ch.schema_encoding, ch.message_encoding,
                             ch.schema_data, str(self.path))

    def _schema_error(self, ch: _Chan) -> SchemaError:
        return SchemaError(f"{self.path}: topic {ch.topic}: unknown schema "
                           f"{ch.schema_name or '(none)'!r} (schema encoding "
                           f"{ch.schema_encoding or '-'}, message encoding "
                           f"{ch.message_encoding or '-'}); cannot decode it")

    def _context(self, schema_names: set[str]) -> C.DecodeContext:
        """A fresh decode context; static transforms and camera infos preloaded when the
        requested channels need them (CameraInfo extrinsics, CameraFrame.info)."""
        ctx = C.DecodeContext(str(self.path), self.datum)
        if schema_names & (C.IMAGE_SCHEMAS | C.CAMERA_INFO_SCHEMAS):
            for tf in self.static_transforms():
                ctx.add_transform(tf)
        if schema_names & C.IMAGE_SCHEMAS:
            ctx.camera_infos.update(self.camera_infos())
        return ctx

    def _decode_stream(self, raw: Iterable[tuple[int, _Chan, bytes]],
                       decoders: dict[int, tuple[C.Decoder, bool]], ctx: C.DecodeContext,
                       counting: bool) -> Iterator[tuple[str, Any]]:
        """Decode raw messages into (topic, record); decode errors -> LogError (recover: skip).

        decoders: channel id -> (decoder, emit); channels with emit False are decoded only to
        update ``ctx`` (transforms, camera infos). The dict may grow while iterating (linear
        scans discover channels as they go)."""
        for log_time, ch, data in raw:
            entry = decoders.get(ch.id)
            if entry is None:
                continue
            dec, emit = entry
            try:
                out = dec(data, log_time, ctx)
            except Da4adError:
                raise
            except Exception as err:  # untrusted bytes: any decoder failure is this message's
                if self.recover:
                    if emit:
                        self.skipped_messages += 1
                    continue
                raise C.decode_error(str(self.path), ch.topic, log_time, ch.schema_name,
                                     err) from None
            if counting and emit:
                self.recovered_messages += 1
            if type(out) is tuple:
                if dec in _TF_DECODERS:
                    for item in out:
                        ctx.add_transform(item)
                if emit:
                    for item in out:
                        yield ch.topic, item
            elif emit:
                yield ch.topic, out

    def _messages_linear(self, wanted_topics: set[str] | None, start_ns: int | None,
                         end_ns: int | None) -> Iterator[tuple[str, Any]]:
        """A finished file without a summary: file order, channels resolved as they appear."""
        decoders: dict[int, tuple[C.Decoder, bool]] = {}
        ctx = C.DecodeContext(str(self.path), self.datum)
        seen: set[str] = set()
        yield from self._decode_stream(
            self._scan(None, start_ns, end_ns, on_channel=lambda ch: self._linear_channel(
                ch, wanted_topics, decoders, seen)), decoders, ctx, counting=False)
        if wanted_topics is not None and wanted_topics - seen:
            raise LogError(f"{self.path}: topic(s) {', '.join(sorted(wanted_topics - seen))} "
                           "not in the log")

    def _linear_channel(self, ch: _Chan, wanted_topics: set[str] | None,
                        decoders: dict[int, tuple[C.Decoder, bool]], seen: set[str]) -> None:
        """Register a channel met by a linear scan. Static transforms and camera infos are
        always decoded (not emitted unless asked for): a linear scan has no index to preload
        them, and our writer puts them before the images."""
        seen.add(ch.topic)
        emit = wanted_topics is None or ch.topic in wanted_topics
        context = ((ch.topic == TF_STATIC_TOPIC and ch.schema_name in C.TRANSFORM_SCHEMAS)
                   or ch.schema_name in C.CAMERA_INFO_SCHEMAS)
        if not emit and not context:
            return
        dec = self._decoder(ch)
        if dec is None:
            if emit and wanted_topics is not None:
                raise self._schema_error(ch)
            if emit:
                log.warning("%s: not decoding topic %s with unknown schema %r", self.path,
                            ch.topic, ch.schema_name)
            return
        decoders[ch.id] = (dec, emit)

    def _messages_recover(self, wanted_topics: set[str] | None, start_ns: int | None,
                          end_ns: int | None) -> Iterator[tuple[str, Any]]:
        self.recovered_messages = 0
        self.skipped_messages = 0
        self.recovery_note = ""
        decoders: dict[int, tuple[C.Decoder, bool]] = {}
        seen_topics: set[str] = set()
        damage: list[_Damage] = []
        ctx = C.DecodeContext(str(self.path), self.datum)
        yield from self._decode_stream(
            self._scan(None, start_ns, end_ns, on_channel=lambda ch: self._linear_channel(
                ch, wanted_topics, decoders, seen_topics), on_damage=damage.append),
            decoders, ctx, counting=True)
        note = f"kept {self.recovered_messages} messages"
        if self.skipped_messages:
            note += f", skipped {self.skipped_messages} undecodable"
        if damage:
            note += f", stopped at byte {damage[0].offset}: {damage[0].reason}"
        else:
            note += ", file intact"
        if wanted_topics is not None and wanted_topics - seen_topics:
            note += f"; topics never seen: {', '.join(sorted(wanted_topics - seen_topics))}"
        self.recovery_note = note
        if damage or self.skipped_messages:
            log.warning("%s: recover: %s", self.path, note)

    # -- metadata, transforms, cameras

    @property
    def datum(self) -> Datum | None:
        """The ENU origin: the one given, else the log's ``da4ad.datum``, else None."""
        if self._datum_override is not None:
            return self._datum_override
        values = self.metadata().get(DATUM_METADATA)
        return None if values is None else Datum.from_metadata(values, str(self.path))

    def metadata(self) -> dict[str, dict[str, str]]:
        """name -> values of every MCAP metadata record (a later record of a name wins)."""
        if self._metadata is not None:
            return dict(self._metadata)
        found: dict[str, dict[str, str]] = {}
        index = self._index
        if index is not None:
            with self._open() as f:
                for offset, length, name in index.metadata_offsets:
                    try:
                        body = _read_exact(f, offset, length)
                        op, _ = _REC_HEAD.unpack_from(body, 0)
                        if op != Opcode.METADATA:
                            raise _Damage(offset, "metadata index points at no metadata record")
                        md = _parse(Metadata, body[9:])
                    except _Damage as dmg:
                        raise self._error(f"corrupt metadata {name!r} at byte {dmg.offset}: "
                                          f"{dmg.reason}") from None
                    except Exception as err:
                        raise self._error(f"corrupt metadata {name!r} at byte {offset} "
                                          f"({err or type(err).__name__})") from None
                    found[md.name] = dict(md.metadata)
        else:  # no summary, or recover mode with an unreadable one: walk the file
            if not self.recover:
                self._require_index()
            for _ in self._scan(set(), None, None, read_messages=False,
                                on_metadata=lambda md: found.__setitem__(md.name,
                                                                         dict(md.metadata)),
                                on_damage=(lambda d: None) if self.recover else None):
                pass
        self._metadata = found
        return dict(found)

    def static_transforms(self) -> list[StaticTransform]:
        """Every transform on /tf_static (TFMessage or Foxglove FrameTransform(s)), the latest
        per (parent, child) pair, in first-seen order."""
        if self._static is not None:
            return list(self._static)
        out: dict[tuple[str, str], StaticTransform] = {}
        for _topic, rec in self._raw_records(lambda ch: ch.topic == TF_STATIC_TOPIC
                                             and ch.schema_name in C.TRANSFORM_SCHEMAS):
            out[(rec.parent, rec.child)] = rec
        self._static = list(out.values())
        return list(self._static)

    def camera_infos(self) -> dict[str, CameraInfo]:
        """camera name -> its first CameraInfo (T_body_camera from /tf_static)."""
        if self._camera_infos is not None:
            return dict(self._camera_infos)
        ctx = C.DecodeContext(str(self.path), None)
        for tf in self.static_transforms():
            ctx.add_transform(tf)
        infos: dict[str, CameraInfo] = {}
        select = lambda ch: ch.schema_name in C.CAMERA_INFO_SCHEMAS  # noqa: E731
        n_channels = len({ch.topic for ch in self._all_channels() if select(ch)})
        seen_topics: set[str] = set()
        for topic, rec in self._raw_records(select, ctx):
            if topic in seen_topics:
                continue
            seen_topics.add(topic)
            infos.setdefault(rec.name, rec)
            if len(seen_topics) == n_channels:
                break
        self._camera_infos = infos
        return dict(infos)

    def _all_channels(self) -> list[_Chan]:
        if self._index is not None:
            return list(self._index.channels.values())
        chans: list[_Chan] = []
        for _ in self._scan(set(), None, None, on_channel=chans.append,
                            on_damage=lambda d: None):
            pass
        return chans

    def _raw_records(self, select: Callable[[_Chan], bool],
                     ctx: C.DecodeContext | None = None) -> Iterator[tuple[str, Any]]:
        """Decoded records of the channels ``select`` picks, time-ordered when indexed, in file
        order otherwise (recover mode stops quietly at damage)."""
        ctx = ctx or C.DecodeContext(str(self.path), None)
        index = self._index if not self.recover else None
        if index is not None and not index.chunks:
            index = None  # an unchunked file: only a scan finds its messages
        decoders: dict[int, tuple[C.Decoder, bool]] = {}
        if index is not None:
            chans = {c.id: c for c in index.channels.values() if select(c)}
            decoders = {cid: (dec, True) for cid, c in chans.items()
                        if (dec := self._decoder(c)) is not None}
            raw: Iterable[tuple[int, _Chan, bytes]] = (
                (t, chans[cid], d) for t, cid, d in
                self._iter_indexed(index, set(decoders), None, None))
        else:
            if not self.recover:
                self._require_index()

            def on_channel(ch: _Chan) -> None:
                if select(ch) and (dec := self._decoder(ch)) is not None:
                    decoders[ch.id] = (dec, True)

            raw = self._scan(None, None, None, on_channel=on_channel,
                             on_damage=(lambda d: None) if self.recover else None)
        saved = (self.recovered_messages, self.skipped_messages)
        try:
            yield from self._decode_stream(raw, decoders, ctx, counting=False)
        finally:
            self.recovered_messages, self.skipped_messages = saved

    # -- summary

    def summary(self) -> LogInfo:
        """Topics, counts, rates, span, size, metadata: from the summary section (fast), or by a
        scan of the file in recover mode (when the summary is unreadable) and for files without
        a summary."""
        index = self._index
        if (index is not None and index.statistics is not None
                and (index.chunks or index.statistics.message_count == 0)):
            return self._summary_indexed(index, index.statistics)
        if index is None and not self.recover:
            self._require_index()
        return self._summary_scan()

    def _summary_indexed(self, index: _Index, stats: Statistics) -> LogInfo:
        topics: dict[str, TopicInfo] = {}
        with self._open() as f:
            for ch in index.channels.values():
                count = int(stats.channel_message_counts.get(ch.id, 0))
                first, last = self._channel_span(f, index, ch.id) if count else (None, None)
                _merge_topic(topics, ch, count, first, last)
        total = int(stats.message_count)
        return LogInfo(self.path, self.size, topics, total,
                       int(stats.message_start_time) if total else None,
                       int(stats.message_end_time) if total else None, self.metadata())

    def _channel_span(self, f: Any, index: _Index, cid: int) -> tuple[int | None, int | None]:
        """First and last log time of a channel from the message indexes of the chunks holding
        it (only the earliest and latest chunks are read)."""
        holders = [r for r in index.chunks if cid in r.index_offsets]
        if not holders:
            return self._channel_span_by_reading(f, index, cid)
        first: int | None = None
        for ref in sorted(holders, key=lambda r: r.start_time):
            if first is not None and ref.start_time > first:
                break
            times = self._index_times(f, ref, cid)
            if times.size:
                first = int(times.min()) if first is None else min(first, int(times.min()))
        last: int | None = None
        for ref in sorted(holders, key=lambda r: r.end_time, reverse=True):
            if last is not None and ref.end_time < last:
                break
            times = self._index_times(f, ref, cid)
            if times.size:
                last = int(times.max()) if last is None else max(last, int(times.max()))
        return first, last

    def _index_times(self, f: Any, ref: _ChunkRef, cid: int) -> np.ndarray:
        offset = ref.index_offsets[cid]
        try:
            head = _read_exact(f, offset, 9 + 6)
            op, length, ch, nbytes = struct.unpack("<BQHI", head)
            if op != Opcode.MESSAGE_INDEX or ch != cid or nbytes % 16 or nbytes + 6 != length:
                raise _Damage(offset, "bad message index record")
            entries = np.frombuffer(_read_exact(f, offset + 15, nbytes), "<u8").reshape(-1, 2)
        except _Damage as dmg:
            raise self._error(f"corrupt message index at byte {dmg.offset}: {dmg.reason}"
                              ) from None
        return entries[:, 0]

    def _channel_span_by_reading(self, f: Any, index: _Index, cid: int
                                 ) -> tuple[int | None, int | None]:
        times = [t for t, _, _ in self._iter_indexed(index, {cid}, None, None)]
        return (min(times), max(times)) if times else (None, None)

    def _summary_scan(self) -> LogInfo:
        counts: dict[int, list[int]] = {}
        chans: dict[int, _Chan] = {}
        damage: list[_Damage] = []
        metadata: dict[str, dict[str, str]] = {}
        for log_time, ch, _data in self._scan(
                None, None, None, on_channel=lambda c: chans.__setitem__(c.id, c),
                on_metadata=lambda md: metadata.__setitem__(md.name, dict(md.metadata)),
                on_damage=damage.append if self.recover else None):
            entry = counts.get(ch.id)
            if entry is None:
                counts[ch.id] = [1, log_time, log_time]
            else:
                entry[0] += 1
                entry[1] = min(entry[1], log_time)
                entry[2] = max(entry[2], log_time)
        topics: dict[str, TopicInfo] = {}
        for cid, ch in chans.items():
            n, first, last = counts.get(cid, [0, None, None])
            _merge_topic(topics, ch, n, first, last)
        total = sum(c[0] for c in counts.values())
        starts = [c[1] for c in counts.values()]
        ends = [c[2] for c in counts.values()]
        note = ""
        if self.recover:
            note = f"scanned {total} messages" + (
                f", stopped at byte {damage[0].offset}: {damage[0].reason}" if damage
                else ", file intact")
        self._metadata = metadata if self._metadata is None else self._metadata
        return LogInfo(self.path, self.size, topics, total, min(starts) if starts else None,
                       max(ends) if ends else None, dict(metadata), note)


def _opt(fn: Callable[[int, int], int], a: int | None, b: int | None) -> int | None:
    return b if a is None else a if b is None else fn(a, b)


def _merge_topic(topics: dict[str, TopicInfo], ch: _Chan, count: int, first: int | None,
                 last: int | None) -> None:
    """Add a channel's numbers to its topic (several channels may share one topic)."""
    prev = topics.get(ch.topic)
    if prev is not None:
        count += prev.message_count
        first, last = _opt(min, first, prev.first_ns), _opt(max, last, prev.last_ns)
    topics[ch.topic] = TopicInfo(ch.topic, ch.schema_name, ch.message_encoding, count, first,
                                 last)


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Parse a TUM file: (stamps (N,) int64 ns, positions (N, 3) m, quaternions (N, 4) x y z w).

    Stamps are parsed from the decimal text exactly (no float rounding of the seconds)."""
    path = Path(path)
    stamps, rows = [], []
    try:
        text = path.read_text(encoding="ascii")
    except (OSError, UnicodeDecodeError) as err:
        raise LogError(f"{path}: cannot read TUM file ({err})") from None
    for lineno, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) != 8:
            raise LogError(f"{path}:{lineno}: expected 8 columns 't x y z qx qy qz qw', "
                           f"got {len(parts)}")
        try:
            sec, _, frac = parts[0].partition(".")
            frac = (frac + "000000000")[:9]
            stamps.append(int(sec) * C.NS + int(frac))
            rows.append([float(v) for v in parts[1:]])
        except ValueError:
            raise LogError(f"{path}:{lineno}: not a number in {line!r}") from None
    arr = np.array(rows, dtype=np.float64).reshape(-1, 7)
    return np.array(stamps, dtype=np.int64), arr[:, :3], arr[:, 3:]


__all__ = ["LogReader", "LogInfo", "TopicInfo", "format_info", "read_tum"]
