"""Reading an MCAP file's records in file order, damaged or not, and naming the damage.

:class:`RecordWalk` walks the data section record by record over a memory map of the file: it
parses every top-level record itself, decompresses each chunk (zstd, lz4 or none), checks that
it decompresses to the size its header states and that its CRC holds, and takes the chunk's
records apart with a bounds check on each. It also computes the data section's CRC and checks it
against the DataEnd record. Whatever fails becomes a :class:`Damage` naming the byte offset and
what was expected there.

Without ``resync`` the first damage raises :class:`DamageFound` (the reader turns it into a
LogError line). With ``resync`` the walk goes on: after a chunk whose header is consistent but
whose data is damaged (CRC, decompression, a bad record inside) it continues at the record that
follows the chunk; after bytes that are no valid record at all (zeroed, overwritten, inserted
garbage, a length field that points past the end) it scans forward for the next chunk record
whose header is consistent and whose data decompresses and passes its CRC (a chunk without a
CRC must also hold only well-formed records with log times inside the chunk's stated span). Only
verified chunks are taken as resynchronization points: the records inside an uncompressed chunk
look like top-level records, and a chunk that failed its CRC must not leak them.

When the reader knows the summary (``SummaryView``), each damage names the indexed chunks it
covers, their log-time span and, from their message indexes, how many messages per topic were
lost; otherwise the span lost is bounded by the intact chunks around the damage.

:func:`check_indexed_chunks` is the cheap check done at open: the record header at each chunk
index's offset must be that chunk (opcode, length, times, sizes, compression), which finds a
zeroed or overwritten chunk without reading any chunk data (:func:`indexed_chunk_damage` turns
its finds into Damage).

Diagnosis for the reader's other paths: :func:`diagnose_end` says why a file has no valid footer
(where its records stop, or what is wrong after an intact data section), :func:`chunk_damage`
names the chunk mcap's seeking reader failed on (:func:`chunk_fault` maps mcap's, zstandard's and
lz4's exceptions onto what is wrong with it). :class:`FaultLog` keeps the damage a reader's
passes meet (one per byte offset) and words it: :func:`damage_summary` in a few words,
``FaultLog.loss_note`` for a recovery note.
"""

from __future__ import annotations

import mmap
import struct
import zlib
from dataclasses import dataclass, field, replace
from io import BytesIO
from typing import Any, BinaryIO, Callable, Iterable, Iterator, Sequence

import lz4.frame
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import UnsupportedCompressionError
from mcap.opcode import Opcode
from mcap.records import Channel, ChunkIndex, McapRecord, Message, Metadata, Schema
from mcap.stream_reader import CRCValidationError

NS = 1_000_000_000
MAGIC_SIZE = 8
COMPRESSIONS = frozenset({"", "zstd", "lz4"})
KNOWN_OPCODES = frozenset(int(op) for op in Opcode)
_HEAD = struct.Struct("<BQ")  # opcode, record length
_U64 = struct.Struct("<Q")
_U32 = struct.Struct("<I")
_CHUNK_FIXED = struct.Struct("<QQQII")  # start, end, uncompressed size, crc, compression length
_CHUNK_MIN = _CHUNK_FIXED.size + 8  # a chunk record's body without compression name and data
_MESSAGE_FIXED = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_MAX_UNCOMPRESSED = 1 << 32  # bytes: a chunk header claiming more is taken for corruption
_MAX_COMPRESSION_NAME = 32  # bytes
_PIECE = 1 << 20  # bytes decompressed at a time (memory stays bounded by the stated size)
_DATA_END_SIZE = 9 + 4  # a DataEnd record: header + data section crc

# Damage kinds
CHUNK = "chunk"  # a chunk record whose data fails (CRC, decompression, a bad record inside)
GAP = "gap"  # bytes that are no valid record (zeroed, overwritten, garbage, a bad length)
TRUNCATED = "truncated"  # the file ends inside a record
UNFINISHED = "unfinished"  # the records end cleanly with no summary or footer
SUMMARY = "summary"  # the summary section or footer is unreadable (the data may be intact)
DATA_CRC = "data-crc"  # the data section fails its CRC although every chunk holds
ORPHANS = "orphans"  # messages whose Channel record was lost in a damaged region
INDEX = "index"  # the record at a chunk index's offset is not that chunk
KINDS = (CHUNK, GAP, TRUNCATED, UNFINISHED, SUMMARY, DATA_CRC, ORPHANS, INDEX)


@dataclass(frozen=True, slots=True)
class Damage:
    """One damaged region of a log, or one kind of loss.

    offset: the first damaged byte (the start of the record that fails).
    end: the first byte read again after it (the file size when reading never resumed).
    kind: one of ``KINDS``.
    reason: one line naming the offset and what was expected there.
    chunks: indexed chunks inside the damaged bytes (0 when no summary is known or none is).
    messages_lost: messages in those chunks per their message indexes (None: unknown).
    lost_by_topic: the same per topic (empty when unknown).
    start_ns, end_ns: log time (ns) of the data lost: the damaged chunks' span from the chunk
        index (``span_from`` "index"), else the end of the last intact chunk before the damage
        and the start of the first after it ("neighbours"); None when unknown.
    """

    offset: int
    end: int
    kind: str
    reason: str
    chunks: int = 0
    messages_lost: int | None = None
    lost_by_topic: dict[str, int] = field(default_factory=dict)
    start_ns: int | None = None
    end_ns: int | None = None
    span_from: str = ""
    resumed: bool = True  # reading went on after it

    @property
    def lost_s(self) -> float | None:
        """Seconds of log time lost (an upper bound with ``span_from`` "neighbours")."""
        if self.start_ns is None or self.end_ns is None:
            return None
        return max(0, self.end_ns - self.start_ns) / NS

    @property
    def loses_data(self) -> bool:
        """False for damage that loses no message: an unreadable summary (the data section is
        read in file order instead), or bytes the summary shows to hold no chunk."""
        return self.kind != SUMMARY and not (self.span_from == "index" and self.chunks == 0
                                             and self.messages_lost == 0)

    def describe(self) -> str:
        """One line: the reason, then what was lost."""
        lost = []
        if self.messages_lost is not None:
            per = ", ".join(f"{t} {n}" for t, n in sorted(self.lost_by_topic.items()))
            lost.append(f"{self.messages_lost} messages lost" + (f" ({per})" if per else ""))
        if self.lost_s is not None:
            lost.append(f"{'up to ' if self.span_from == 'neighbours' else ''}"
                        f"{self.lost_s:.3f} s of log time")
        return self.reason + (f" [{'; '.join(lost)}]" if lost else "")

    def as_dict(self) -> dict[str, Any]:
        """Plain JSON types, for metrics.json."""
        return {"kind": self.kind, "offset": self.offset, "end": self.end,
                "reason": self.reason, "chunks": self.chunks,
                "messages_lost": self.messages_lost, "lost_by_topic": dict(self.lost_by_topic),
                "start_ns": self.start_ns, "end_ns": self.end_ns, "lost_s": self.lost_s,
                "span_from": self.span_from, "resumed": self.resumed}


class DamageFound(Exception):
    """Raised by a walk without resync at the first damage."""

    def __init__(self, damage: Damage) -> None:
        super().__init__(damage.reason)
        self.damage = damage


class ChunkFault(Exception):
    """A chunk's data does not check out; the text says why (without the offset)."""


@dataclass(frozen=True, slots=True)
class SummaryView:
    """What the summary section tells a walk: the chunks it should find, where the data section
    ends (the summary's start), and channel id -> topic."""

    chunks: Sequence[ChunkIndex]
    data_end: int
    topics: dict[int, str]


@dataclass(frozen=True, slots=True)
class ChunkHead:
    """A chunk record's header fields; ``data_at`` / ``data_len`` locate its compressed data."""

    offset: int
    end: int
    start_ns: int
    end_ns: int
    uncompressed_size: int
    crc: int
    compression: str
    data_at: int
    data_len: int


def memory_map(f: BinaryIO) -> mmap.mmap:
    """A read-only map of the whole (non-empty) file."""
    return mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)


def record_header(buf: Any, pos: int) -> tuple[int, int]:
    """(opcode, record length) of the record at ``pos`` (9 bytes must be there)."""
    op, length = _HEAD.unpack_from(buf, pos)
    return op, length


def opcode_name(op: int) -> str:
    try:
        return f"{Opcode(op).name.lower()} record"
    except ValueError:
        return f"record of unknown opcode {op:#04x}"


def chunk_head(buf: Any, pos: int, limit: int) -> ChunkHead | str:
    """The header of the chunk record at ``pos`` (its opcode byte), or why it is not a
    self-consistent chunk header: known compression, a record length that is exactly the
    header plus the data, inside ``limit``, a start time not after the end time."""
    if pos + 9 + _CHUNK_MIN > limit:
        return "the chunk header is cut off"
    op, length = _HEAD.unpack_from(buf, pos)
    if op != Opcode.CHUNK:
        return f"expected a chunk record (opcode 0x06), found opcode {op:#04x}"
    end = pos + 9 + length
    if length < _CHUNK_MIN or end > limit:
        return f"its record length {length} does not fit (the data ends at byte {limit})"
    start_ns, end_ns, usize, crc, name_len = _CHUNK_FIXED.unpack_from(buf, pos + 9)
    if name_len > _MAX_COMPRESSION_NAME or length < _CHUNK_MIN + name_len:
        return f"its compression name length {name_len} is implausible"
    at = pos + 9 + _CHUNK_FIXED.size
    try:
        compression = bytes(buf[at:at + name_len]).decode("ascii")
    except UnicodeDecodeError:
        return "its compression name is not text"
    if compression not in COMPRESSIONS:
        return f"unsupported chunk compression {compression!r}"
    (data_len,) = _U64.unpack_from(buf, at + name_len)
    data_at = at + name_len + 8
    if data_at + data_len != end:
        return (f"its data length {data_len} disagrees with its record length {length}")
    if start_ns > end_ns:
        return f"its message start time {start_ns} is after its end time {end_ns}"
    if usize > _MAX_UNCOMPRESSED:
        return f"its uncompressed size {usize} bytes is implausible"
    return ChunkHead(pos, end, start_ns, end_ns, usize, crc, compression, data_at, data_len)


def _decompress(head: ChunkHead, data: Any) -> bytes:
    """The chunk's records as bytes; ChunkFault unless they are exactly the stated size."""
    want = head.uncompressed_size
    try:
        if head.compression == "zstd" and zstandard.frame_content_size(data) == want:
            # the frame states the size the chunk header does (at most _MAX_UNCOMPRESSED):
            # one allocation of that size, one call
            out = zstandard.ZstdDecompressor().decompress(data, max_output_size=want)
        elif head.compression == "zstd":  # no or another stated size: bounded pieces
            parts: list[bytes] = []
            got = 0
            with zstandard.ZstdDecompressor().stream_reader(data) as r:
                while got <= want:
                    piece = r.read(_PIECE)
                    if not piece:
                        break
                    parts.append(piece)
                    got += len(piece)
            out = b"".join(parts)
        elif head.compression == "lz4":
            dec = lz4.frame.LZ4FrameDecompressor()
            out = dec.decompress(data, max_length=want + 1)
            if not dec.eof and len(out) <= want:
                raise ChunkFault(f"chunk does not decompress (the lz4 frame is cut off after "
                                 f"{len(out)} bytes)")
        else:
            out = bytes(data)
    except ChunkFault:
        raise
    except Exception as err:  # zstandard.ZstdError, lz4's RuntimeError
        text = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise ChunkFault(f"chunk does not decompress ({text})") from None
    if len(out) != want:
        raise ChunkFault(f"chunk decompresses to {len(out)} bytes, its header says {want}")
    if head.crc != 0:
        crc = zlib.crc32(out)
        if crc != head.crc:
            raise ChunkFault(f"chunk fails its CRC check (stored {head.crc:#010x}, computed "
                             f"{crc:#010x})")
    return out


def _parse(cls: type[Schema] | type[Channel] | type[Metadata], body: bytes) -> McapRecord:
    return cls.read(ReadDataStream(BytesIO(body)))


def decode_chunk(buf: Any, head: ChunkHead, strict_times: bool = False,
                 messages: bool = True) -> list[McapRecord]:
    """Schema, Channel and Message records of a chunk, its data checked (size, CRC) and each
    record's length checked against what is left; ChunkFault when anything fails.
    strict_times: every message's log time must lie in the chunk's stated span (the extra
    evidence a chunk without CRC needs to be trusted as a resynchronization point).
    messages: False checks the message records but leaves them out of the result."""
    with memoryview(buf)[head.data_at:head.data_at + head.data_len] as data:  # no copy
        out = _decompress(head, data)
    records: list[McapRecord] = []
    p, n = 0, len(out)
    while p < n:
        if p + 9 > n:
            raise ChunkFault(f"chunk holds a bad record (a record header cut off at byte {p} "
                             "of its data)")
        op, length = _HEAD.unpack_from(out, p)
        body_at, end = p + 9, p + 9 + length
        if end > n:
            raise ChunkFault(f"chunk holds a bad record (a {opcode_name(op)} at byte {p} of "
                             f"its data claims {length} bytes, {n - body_at} are left)")
        try:
            if op == Opcode.MESSAGE:
                if length < _MESSAGE_FIXED.size:
                    raise ValueError(f"a message record of {length} bytes")
                cid, seq, log_time, pub_time = _MESSAGE_FIXED.unpack_from(out, body_at)
                if strict_times and not head.start_ns <= log_time <= head.end_ns:
                    raise ValueError(f"log time {log_time} outside the chunk's span")
                if messages:
                    records.append(Message(cid, log_time,
                                           out[body_at + _MESSAGE_FIXED.size:end], pub_time,
                                           seq))
            elif op == Opcode.SCHEMA:
                records.append(_parse(Schema, out[body_at:end]))
            elif op == Opcode.CHANNEL:
                records.append(_parse(Channel, out[body_at:end]))
        except Exception as err:  # EndOfFile, struct.error, bad UTF-8, the checks above
            text = str(err).splitlines()[0] if str(err) else type(err).__name__
            raise ChunkFault(f"chunk holds a bad record ({opcode_name(op)} at byte {p} of its "
                             f"data: {text})") from None
        p = end
    return records


def count_messages(buf: Any, ci: ChunkIndex, topics: dict[int, str]) -> dict[str, int] | None:
    """topic -> messages in the chunk per its message index records; None when one of them is
    unreadable."""
    counts: dict[str, int] = {}
    size = len(buf)
    for cid, off in ci.message_index_offsets.items():
        if off + 9 + 6 > size:
            return None
        op, length = _HEAD.unpack_from(buf, off)
        if op != Opcode.MESSAGE_INDEX or off + 9 + length > size:
            return None
        (channel,) = struct.unpack_from("<H", buf, off + 9)
        (records_len,) = _U32.unpack_from(buf, off + 11)
        if channel != cid or records_len % 16 or 6 + records_len > length:
            return None
        topic = topics.get(cid, f"channel {cid}")
        counts[topic] = counts.get(topic, 0) + records_len // 16
    return counts


def check_indexed_chunks(buf: Any, view: SummaryView) -> list[tuple[ChunkIndex, str]]:
    """(chunk index, what is wrong) for every chunk whose record is not where and what the
    summary's chunk index says: the chunk's header is read, not its data."""
    bad: list[tuple[ChunkIndex, str]] = []
    for ci in view.chunks:
        pos = ci.chunk_start_offset
        head = chunk_head(buf, pos, view.data_end)
        expect = (f"the chunk index expects a chunk record of {ci.chunk_length} bytes there")
        if isinstance(head, str):
            zeros = zero_run(buf, pos, min(pos + ci.chunk_length, view.data_end))
            found = f"found {zeros} zero bytes" if zeros >= 9 else head
            bad.append((ci, f"corrupt chunk at byte {pos}: {expect}, {found}"))
            continue
        diffs = [(name, got, want) for name, got, want in (
            ("record length", head.end - pos, ci.chunk_length),
            ("message start time", head.start_ns, ci.message_start_time),
            ("message end time", head.end_ns, ci.message_end_time),
            ("uncompressed size", head.uncompressed_size, ci.uncompressed_size),
            ("compressed size", head.data_len, ci.compressed_size),
            ("compression", head.compression, ci.compression)) if got != want]
        if diffs:
            name, got, want = diffs[0]
            bad.append((ci, f"corrupt chunk at byte {pos}: its {name} is {got!r}, the chunk "
                            f"index says {want!r}"))
    return bad


def zero_run(buf: Any, pos: int, stop: int) -> int:
    """How many zero bytes start at ``pos`` (looking no further than ``stop``)."""
    stop = min(stop, pos + (64 << 20))
    seg = bytes(buf[pos:stop])
    return len(seg) - len(seg.lstrip(b"\0"))


class RecordWalk:
    """One pass over the data section in file order (see the module docstring).

    Args:
        buf: the whole file (a memory map).
        path: the file's name, for the reasons.
        view: the summary, when it is intact; the walk then stops at the summary's start.
        resync: go on after damage (recover mode) instead of raising DamageFound.
        read_chunks: decompress and take chunks apart (False: skip them by their length).
        messages: yield the Message records (False: chunks are still checked whole).
        on_damage: called with each damage as it is met (with resync; its neighbour span may
            be completed later in ``damages``).

    ``damages`` holds what was found; ``records()`` yields ``(offset, record)`` for Schema,
    Channel, Message and Metadata records (``offset`` is the chunk's for records inside one).
    """

    def __init__(self, buf: Any, *, view: SummaryView | None = None, resync: bool = False,
                 read_chunks: bool = True, messages: bool = True,
                 on_damage: Callable[[Damage], None] | None = None) -> None:
        self.buf = buf
        self.size = len(buf)
        self.view = view
        self.limit = self.size if view is None else min(view.data_end, self.size)
        self.resync = resync
        self.read_chunks = read_chunks
        self.messages = messages
        self.on_damage = on_damage
        self.damages: list[Damage] = []
        self.data_end_reached = False
        self.end = MAGIC_SIZE  # where the walk stopped (after the DataEnd record, if met)
        self.intact_chunks: set[int] = set()  # offsets of the chunks read and found intact
        self._last_ns: int | None = None  # end time of the last intact chunk (or message)
        self._pending: list[int] = []  # damages waiting for the next intact log time
        self._verified: tuple[int, list[McapRecord]] | None = None  # a resync's decoded chunk

    # -- damage bookkeeping

    def lost(self, kind: str, pos: int, end: int, reason: str) -> Damage:
        """A Damage for bytes [pos, end), with what the summary says was in them."""
        d = Damage(pos, end, kind, reason, resumed=kind not in (TRUNCATED, UNFINISHED)
                   and end < self.limit)
        if self.view is not None and kind not in (SUMMARY, DATA_CRC):
            inside = [ci for ci in self.view.chunks if pos <= ci.chunk_start_offset < end]
            counts: dict[str, int] | None = {}
            for ci in inside:
                got = count_messages(self.buf, ci, self.view.topics)
                if got is None or counts is None:
                    counts = None
                    continue
                for topic, n in got.items():
                    counts[topic] = counts.get(topic, 0) + n
            d = replace(d, chunks=len(inside),
                        messages_lost=None if counts is None else sum(counts.values()),
                        lost_by_topic=counts or {}, span_from="index")
            if inside:
                d = replace(d, start_ns=min(ci.message_start_time for ci in inside),
                            end_ns=max(ci.message_end_time for ci in inside))
        return d

    def _record(self, d: Damage) -> None:
        if not self.resync:
            raise DamageFound(d)
        if d.span_from != "index" and d.kind not in (SUMMARY, DATA_CRC):
            d = replace(d, start_ns=self._last_ns, span_from="neighbours")
            self._pending.append(len(self.damages))
        self.damages.append(d)
        if self.on_damage is not None:
            self.on_damage(d)

    def _intact(self, first_ns: int, last_ns: int) -> None:
        """Log times read intact: they close the span of the damage before them."""
        for i in self._pending:
            self.damages[i] = replace(self.damages[i], end_ns=first_ns)
        self._pending.clear()
        self._last_ns = last_ns if self._last_ns is None else max(self._last_ns, last_ns)

    def _finish(self) -> None:
        for i in self._pending:  # nothing intact after it: the end of the loss is unknown
            self.damages[i] = replace(self.damages[i], start_ns=None, span_from="")
        self._pending.clear()

    # -- resynchronization

    def _verified_chunk(self, pos: int) -> list[McapRecord] | None:
        head = chunk_head(self.buf, pos, self.limit)
        if isinstance(head, str):
            return None
        try:
            return decode_chunk(self.buf, head, strict_times=head.crc == 0)
        except ChunkFault:
            return None

    def _next_chunk(self, start: int) -> int | None:
        """The offset of the next verified chunk at or after ``start``; else the DataEnd record
        at the summary's start when the summary is known; else None."""
        buf, limit = self.buf, self.limit
        self._verified = None
        i = start
        while True:
            i = buf.find(b"\x06", i, max(i, limit - 9 - _CHUNK_MIN))
            if i < 0:
                break
            (length,) = _U64.unpack_from(buf, i + 1)
            if length >= _CHUNK_MIN and i + 9 + length <= limit:
                records = self._verified_chunk(i)
                if records is not None:
                    self._verified = (i, records)
                    return i
            i += 1
        if self.view is not None:
            at = limit - _DATA_END_SIZE
            if at >= start and _HEAD.unpack_from(buf, at) == (Opcode.DATA_END, 4):
                return at
        return None

    def _plausible(self, pos: int) -> bool:
        """Whether a record could start at ``pos`` (a known opcode whose length fits), or the
        data section ends there."""
        if pos == self.limit:
            return True
        if pos + 9 > self.limit:
            return False
        op, length = _HEAD.unpack_from(self.buf, pos)
        return (op in KNOWN_OPCODES or op >= 0x80) and pos + 9 + length <= self.limit

    def _skip(self, kind: str, pos: int, what: str) -> int | None:
        """Record bytes from ``pos`` that are no valid record and find where to go on."""
        if not self.resync:
            self._record(self.lost(kind, pos, self.limit, what))  # raises
        resume = self._next_chunk(pos + 1)
        stop = self.limit if resume is None else resume
        tail = (f"; reading resumed at the {'chunk' if self._verified else 'data end'} at byte "
                f"{resume}" if resume is not None else "; no intact chunk after it")
        self._record(self.lost(kind, pos, stop, what + tail))
        return resume

    def _gap_reason(self, pos: int, op: int, length: int) -> str:
        zeros = zero_run(self.buf, pos, self.limit)
        if zeros >= 9:
            return f"corrupt MCAP at byte {pos}: expected a record, found {zeros} zero bytes"
        return (f"corrupt MCAP at byte {pos}: expected a record, found a {opcode_name(op)} of "
                f"{length} bytes")

    # -- the walk

    def records(self) -> Iterator[tuple[int, McapRecord]]:
        buf, size, limit = self.buf, self.size, self.limit
        pos = MAGIC_SIZE
        crc: int | None = zlib.crc32(buf[:MAGIC_SIZE])  # None once damage was met
        try:
            while True:
                if pos >= limit:
                    if self.view is None:
                        self._record(self.lost(
                            UNFINISHED, pos, size, f"unfinished MCAP: the records end cleanly at "
                            f"byte {pos} with no summary or footer (unfinished writer)"))
                    return
                if limit - pos < 9:
                    self._record(self.lost(
                        TRUNCATED, pos, size, f"truncated MCAP: the file ends at byte {size} "
                        f"inside the record header at byte {pos}"))
                    return
                op, length = _HEAD.unpack_from(buf, pos)
                end = pos + 9 + length
                if op not in KNOWN_OPCODES and op < 0x80:
                    resume = self._skip(GAP, pos, self._gap_reason(pos, op, length))
                elif end > limit:
                    if end > size and (not self.resync or self._next_chunk(pos + 1) is None):
                        self._record(self.lost(
                            TRUNCATED, pos, size, f"truncated MCAP: the {opcode_name(op)} at "
                            f"byte {pos} needs {length} bytes but the file ends at byte {size}"))
                        return
                    resume = self._skip(GAP, pos, f"corrupt MCAP at byte {pos}: the "
                                                  f"{opcode_name(op)} there claims {length} "
                                                  f"bytes, past the end of the data at byte "
                                                  f"{limit}")
                else:
                    resume = None
                    if op == Opcode.CHUNK:
                        head = chunk_head(buf, pos, limit)
                        if isinstance(head, str):
                            resume = self._skip(GAP, pos, f"corrupt chunk at byte {pos}: {head}")
                        else:
                            records: list[McapRecord] | None = None
                            if not self.read_chunks:
                                pass
                            elif self._verified is not None and self._verified[0] == pos:
                                records = self._verified[1]
                                if not self.messages:
                                    records = [r for r in records if not isinstance(r, Message)]
                            else:
                                try:
                                    records = decode_chunk(buf, head,
                                                           messages=self.messages)
                                except ChunkFault as err:
                                    what = f"corrupt chunk at byte {pos}: {err}"
                                    if not self._plausible(end):
                                        resume = self._skip(CHUNK, pos, what)
                                    else:
                                        self._record(self.lost(CHUNK, pos, end, what))
                                        resume, crc = end, None
                            self._verified = None
                            if resume is None:
                                if records is not None:
                                    self.intact_chunks.add(pos)
                                    for rec in records:
                                        yield pos, rec
                                if head.start_ns or head.end_ns:
                                    self._intact(head.start_ns, head.end_ns)
                    elif op == Opcode.DATA_END:
                        self.data_end_reached = True
                        self.end = end
                        if crc is not None and length >= 4:
                            (stored,) = _U32.unpack_from(buf, pos + 9)
                            if stored != 0 and stored != crc:
                                d = self.lost(DATA_CRC, pos, end, f"corrupt MCAP: the data "
                                              f"section fails its CRC check (damage outside the "
                                              f"chunks): stored {stored:#010x}, computed "
                                              f"{crc:#010x}")
                                if self.view is not None and all(
                                        ci.chunk_start_offset in self.intact_chunks
                                        for ci in self.view.chunks):  # no indexed chunk lost
                                    d = replace(d, messages_lost=0, span_from="index")
                                self._record(d)
                        return
                    elif op == Opcode.FOOTER:
                        return
                    elif op in (Opcode.MESSAGE, Opcode.SCHEMA, Opcode.CHANNEL, Opcode.METADATA):
                        body = bytes(buf[pos + 9:end])
                        try:
                            if op == Opcode.MESSAGE:
                                cid, seq, log_time, pub_time = _MESSAGE_FIXED.unpack_from(body)
                                rec = Message(cid, log_time,
                                              body[_MESSAGE_FIXED.size:], pub_time, seq)
                            else:
                                rec = _parse({Opcode.SCHEMA: Schema, Opcode.CHANNEL: Channel,
                                              Opcode.METADATA: Metadata}[Opcode(op)], body)
                        except Exception as err:  # EndOfFile, struct.error, bad UTF-8
                            text = str(err).splitlines()[0] if str(err) else type(err).__name__
                            resume = self._skip(GAP, pos, f"corrupt MCAP: bad {opcode_name(op)}"
                                                          f" at byte {pos} ({text})")
                        else:
                            yield pos, rec
                            if isinstance(rec, Message):
                                self._intact(rec.log_time, rec.log_time)
                    if resume is None:
                        if crc is not None:
                            with memoryview(buf)[pos:end] as record:
                                crc = zlib.crc32(record, crc)
                        pos = end
                        continue
                if resume is None:
                    return
                if resume != end:
                    crc = None
                pos = resume
        finally:
            self._finish()


__all__ = ["Damage", "DamageFound", "SummaryView", "RecordWalk", "check_indexed_chunks",
           "count_messages", "decode_chunk", "chunk_head", "memory_map", "KINDS"]


# --------------------------------------------------------------------------- diagnosis

def why(err: BaseException) -> str:
    """An exception as a short text (mcap's EndOfFile carries no message)."""
    text = str(err).splitlines()[0] if str(err) else ""
    return text or type(err).__name__


def chunk_fault(err: BaseException) -> str:
    """What is wrong with a chunk mcap failed to read (the CRC, the decompression or a record)."""
    if isinstance(err, CRCValidationError):
        return (f"chunk fails its CRC check (stored {err.expected:#010x}, computed "
                f"{err.actual:#010x})")
    # lz4.frame raises RuntimeError on bad input
    if isinstance(err, (zstandard.ZstdError, RuntimeError, UnsupportedCompressionError)):
        return f"chunk does not decompress ({why(err)})"
    if isinstance(err, KeyError):  # the seeking reader looks each message's channel up
        return f"chunk holds a message on channel id {err.args[0]}, unknown to the summary"
    return f"chunk holds a bad record ({why(err)})"  # struct.error, EndOfFile, bad UTF-8


def indexed_chunk_damage(buf: Any, view: SummaryView) -> list[Damage]:
    """The check at open (:func:`check_indexed_chunks`) as damage: one INDEX Damage, with what
    the summary says it held, per chunk index whose offset does not hold that chunk."""
    bad = check_indexed_chunks(buf, view)
    if not bad:
        return []
    walk = RecordWalk(buf, view=view, resync=True)
    return [walk.lost(INDEX, ci.chunk_start_offset, ci.chunk_start_offset + ci.chunk_length, why)
            for ci, why in bad]


def chunk_damage(buf: Any, view: SummaryView, at: int, err: BaseException) -> Damage:
    """The damage of a chunk mcap's seeking reader failed on with ``err``. mcap reads a chunk
    whole before taking it apart, so the file position ``at`` lies inside or at the end of the
    chunk at fault."""
    walk = RecordWalk(buf, view=view, resync=True)
    for ci in view.chunks:
        start, end = ci.chunk_start_offset, ci.chunk_start_offset + ci.chunk_length
        if start < at <= end:
            return walk.lost(CHUNK, start, end, f"corrupt chunk at byte {start}: "
                                                f"{chunk_fault(err)}")
    return walk.lost(GAP, at, at, f"corrupt MCAP data near byte {at} ({why(err)})")


def diagnose_end(buf: Any, footer_size: int) -> tuple[str, int | None]:
    """Why a file has no valid footer: where a walk of its records stops (an error path: it
    reads the file once, without decompressing chunks); and where the data section ends when it
    is whole (the damage is then after it). ``footer_size``: a Footer record's bytes."""
    walk = RecordWalk(buf, read_chunks=False)
    try:
        for _ in walk.records():
            pass
    except DamageFound as found:
        return found.damage.reason, None
    return _after_data_end(buf, walk.end, footer_size), walk.end


def _after_data_end(buf: Any, pos: int, footer_size: int) -> str:
    """The data section ended cleanly at ``pos``: what is wrong with the summary and footer
    after it."""
    size = len(buf)
    footer_at: int | None = None
    while pos < size:
        if size - pos < 9:
            return (f"truncated MCAP: the file ends at byte {size} inside the record "
                    f"header at byte {pos} (after the data section)")
        op, length = record_header(buf, pos)
        if pos + 9 + length > size:
            return (f"truncated MCAP: the {opcode_name(op)} at byte {pos} needs {length} "
                    f"bytes but the file ends at byte {size}")
        if op == 0x02:  # footer
            footer_at = pos
            break
        pos += 9 + length
    if footer_at is None:
        return f"truncated MCAP: the summary section ends at byte {size} without a footer"
    if footer_at + footer_size + MAGIC_SIZE > size:
        return (f"truncated MCAP: the file ends at byte {size} inside the closing magic "
                f"after the footer at byte {footer_at}")
    if footer_at + footer_size + MAGIC_SIZE != size:
        return f"corrupt MCAP: a footer at byte {footer_at} is not at the end of the file"
    return "corrupt MCAP: the footer is not followed by the closing magic"


# --------------------------------------------------------------------------- what was lost

def damage_summary(faults: list[Damage]) -> str:
    """e.g. "1 damaged chunk at byte 1324646, ~2.7 s lost"; "" for no faults."""
    if not faults:
        return ""
    parts = []
    chunks = [d for d in faults if d.kind in (CHUNK, INDEX)
              or (d.kind == GAP and d.chunks)]
    n_chunks = sum(max(1, d.chunks) for d in chunks)
    others = [d for d in faults if d not in chunks]
    at = ", ".join(str(d.offset) for d in chunks[:3]) + (", ..." if len(chunks) > 3 else "")
    if chunks:
        parts.append(f"{n_chunks} damaged chunk{'s' * (n_chunks > 1)} at "
                     f"byte{'s' * (len(chunks) > 1)} {at}")
    for d in others[:2]:
        parts.append({TRUNCATED: f"truncated at byte {d.offset}",
                      UNFINISHED: f"unfinished writer, records end at byte {d.offset}",
                      GAP: f"unreadable bytes {d.offset}..{d.end}",
                      DATA_CRC: "data section CRC mismatch outside the chunks",
                      ORPHANS: f"{d.messages_lost} messages on lost channels"
                      }.get(d.kind, f"{d.kind} damage at byte {d.offset}"))
    if len(others) > 2:
        parts.append(f"{len(others) - 2} more damaged regions")
    lost_s = [d.lost_s for d in faults if d.lost_s is not None]
    lost_n = [d.messages_lost for d in faults if d.messages_lost is not None]
    lost = [f"{sum(lost_n)} messages"] * bool(lost_n) + [f"~{sum(lost_s):.1f} s"] * bool(lost_s)
    if lost:
        parts.append(" and ".join(lost) + " lost")
    return ", ".join(parts)


class FaultLog:
    """The damage a reader's passes met, one Damage per byte offset."""

    def __init__(self) -> None:
        self._by_offset: dict[int, Damage] = {}

    @property
    def faults(self) -> list[Damage]:
        """Every damaged region, by byte offset."""
        return [self._by_offset[k] for k in sorted(self._by_offset)]

    @property
    def loses_data(self) -> bool:
        return any(d.loses_data for d in self._by_offset.values())

    def note(self, damages: Iterable[Damage]) -> None:
        """Keep damage found by a pass; one per offset (a later find of a walk that read the
        chunks replaces the open-time check's, which saw only the headers)."""
        for d in damages:
            old = self._by_offset.get(d.offset)
            if old is None or old.kind in (INDEX, SUMMARY) or d.kind == old.kind:
                self._by_offset[d.offset] = d

    def read_intact(self, intact: set[int]) -> None:
        """A chunk whose header disagrees with its chunk index but whose data a walk read
        intact (size and CRC hold) lost nothing: its fault says so."""
        for off, d in list(self._by_offset.items()):
            if d.kind == INDEX and off in intact and d.loses_data:
                self._by_offset[off] = replace(
                    d, reason=f"{d.reason}; its data is intact and was read", chunks=0,
                    messages_lost=0, lost_by_topic={}, start_ns=None, end_ns=None)

    def loss_note(self) -> str:
        """The damage part of a recovery note: ", file intact", or each region skipped and
        where reading stopped, with what was lost."""
        note = ""
        lossless = [d for d in self.faults if not d.loses_data]
        lossy = [d for d in self.faults if d.loses_data]
        for d in lossless:
            note += f", {d.reason}" if d.kind == SUMMARY else f", harmless damage: {d.describe()}"
        for d in lossy:
            if d.kind in (DATA_CRC, ORPHANS):
                note += f", {d.describe()}"
            else:
                note += (f", skipped bytes {d.offset}..{d.end}: " if d.resumed
                         else f", stopped at byte {d.offset}: ") + d.describe()
        return note + ("" if lossy else ", file intact")

    def text(self) -> str:
        """The first fault, one line, and how many there are."""
        faults = self.faults
        more = f" ({len(faults)} damaged regions in all)" if len(faults) > 1 else ""
        return faults[0].describe() + more
