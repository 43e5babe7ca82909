"""Streaming reader of MCAP logs into typed records.

``LogReader(path).messages(topics, start_ns, end_ns)`` yields ``(topic, record)`` in log-time
order, one chunk (about 1 MiB) in memory at a time, decoding only the topics asked for. Records:
ImuSample, CameraFrame, CameraInfo, LidarScan, GnssFix, PoseStamped, StaticTransform and
:class:`~da4ad.io.codec_base.Diagnostic`, from ROS 2 (ros2msg/cdr) or Foxglove (protobuf)
channels, the decoder chosen by schema name and encoding (see :mod:`da4ad.io.codecs` for the
conventions: header stamps, camera names from ``camera_<name>`` frame ids, twist frames);
``LogReader(path, time_source="log")`` stamps every record with its MCAP log time instead.

The MCAP container is read by the ``mcap`` library (1.6) where the file is indexed: its seeking
reader (``SeekingReader.iter_messages(topics, starting_at, ending_before, log_time_order=True)``,
chunk CRCs validated) selects the chunks a query needs through the summary's chunk index and
merges them by log time; ``iter_metadata`` reads the metadata. Files read in file order (recover
mode, files without a summary or chunk index) go through :class:`~da4ad.io.salvage.RecordWalk`,
which parses the records itself so that it can go on past damage. This module adds what mcap
leaves out: the summary section's CRC check, a check at open that each chunk index points at its
chunk, and the mapping of every mcap, ``struct``, ``zstandard`` or lz4 exception onto one
LogError line naming the file, the byte offset and what was expected there (the diagnosis of
what is damaged, and the record of it, are :mod:`~da4ad.io.salvage`'s). Beside it: the mcap
boundary (:mod:`.mcap_index`: channels, the checked summary), the choice of a decoder per channel
(:mod:`.decode_plan`), what ``summary()`` returns (:mod:`.loginfo`) and TUM files (:mod:`.tum`).

Faults. Empty file, not an MCAP, truncated, unfinished (no footer), corrupt summary, a chunk
index pointing at something that is not its chunk (zeroed, overwritten) -> LogError at open,
before any message; a chunk whose CRC, decompression or records fail -> LogError when the
iteration reaches it (``summary(verify=True)`` reads every chunk first). ``recover=True`` reads
in *file order* (our writer writes in time order, so for our logs that is time order too) and
salvages every intact chunk before and after each damaged region (resynchronizing on the next
chunk that verifies). Every damaged region met is a :class:`~da4ad.io.salvage.Damage` in
``LogReader.faults`` (byte offsets, reason, chunks and messages lost per topic, the log-time span
lost); a pass that reads messages warns of each when it meets it, and ``recovered_messages`` /
``recovery_note`` sum up. A message that does not decode is a LogError naming topic and log
time; in recover mode it is skipped and counted in ``skipped_messages``.
"""

from __future__ import annotations

import logging
import os
import zlib
from dataclasses import replace
from pathlib import Path
from typing import Any, BinaryIO, Callable, Iterable, Iterator

from mcap.data_stream import ReadDataStream
from mcap.reader import FOOTER_SIZE, SeekingReader
from mcap.records import (Channel, Footer, McapRecord, Message, MessageIndex, Metadata, Schema,
                          Statistics)
from mcap.stream_reader import MAGIC_SIZE, read_magic
from mcap.summary import Summary

from . import codec_base as B
from . import codecs as C
from . import salvage as SV
from .errors import Da4adError, LogError, listing
from .decode_plan import channel_decoder, decode_plan, linear_channel, stamped_at
from .geodesy import DATUM_METADATA, Datum
from .loginfo import LogInfo, TopicInfo
from .mcap_index import Chan, Index, IndexedReader, chan_from, one_record
from .records import CameraInfo, DecodeFailure, StaticTransform
from .writer import TF_STATIC_TOPIC

log = logging.getLogger(__name__)

MAGIC = b"\x89MCAP0\r\n"
_COMPRESSIONS = SV.COMPRESSIONS  # mcap 1.6 reads any other name as uncompressed
_TF_DECODERS = C.TF_DECODERS
Damage = SV.Damage
TIME_SOURCES = ("header", "log")  # what a record's stamp_ns is (LogReader's time_source)


# --------------------------------------------------------------------------- the reader

class LogReader:
    """Read an MCAP log as typed records.

    Args:
        path: the .mcap file.
        recover: read damaged or unfinished files in file order, salvaging every intact chunk
            before and after each damaged region (see module docstring); what was lost is in
            ``faults``.
        datum: ENU origin for GnssFix.position; default: the log's ``da4ad.datum`` metadata.
        bad_messages: what a message that does not decode does: "raise" a LogError (default;
            recover mode skips instead), "skip" it (counted in ``skipped_messages``), or
            "report" it as a ``(topic, DecodeFailure)`` pair (counted too), so a replay can mark
            that frame N/A and go on.
        time_source: the time a record carries in ``stamp_ns``: "header" (default) the
            message's header stamp (the log time where the stamp is zero), or "log" the MCAP log
            time of every message (when the recorder's clock is the one to trust: header stamps
            from unsynchronized sensor clocks). Record order is log-time order either way.

    Raises LogError at construction for a missing, empty, non-MCAP, truncated, unfinished or
    corrupt-summary file, or one where a chunk index points at something that is not its chunk
    (zeroed or overwritten); in recover mode only for missing, empty or non-MCAP files.
    """

    def __init__(self, path: str | Path, recover: bool = False, *,
                 datum: Datum | tuple[float, float, float] | None = None,
                 bad_messages: str = "raise", time_source: str = "header") -> None:
        self.path = Path(path)
        self.recover = recover
        if bad_messages not in ("raise", "skip", "report"):
            raise ValueError(f"bad_messages must be 'raise', 'skip' or 'report', got {bad_messages!r}")
        if time_source not in TIME_SOURCES:
            raise ValueError(f"time_source must be 'header' or 'log', got {time_source!r}")
        self.time_source = time_source
        self.bad_messages = "skip" if recover and bad_messages == "raise" else bad_messages
        self._datum_override = Datum.coerce(datum)
        self.recovered_messages = 0
        self.skipped_messages = 0
        self.recovery_note = ""
        self._index: Index | None = None
        self._metadata: dict[str, dict[str, str]] | None = None
        self._static: list[StaticTransform] | None = None
        self._camera_infos: dict[str, CameraInfo] | None = None
        self._damage = SV.FaultLog()
        self._summary_damage: Damage | None = None
        self._warned: set[int] = set()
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
        except LogError:
            if not recover:
                raise  # recover mode reads the data section without the index
            if self._summary_damage is not None:
                self._damage.note([self._summary_damage])
        if self._index is not None:
            self._check_chunk_records(self._index)

    def __enter__(self) -> "LogReader":
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def _open(self) -> BinaryIO:
        try:
            return open(self.path, "rb")
        except OSError as err:
            raise LogError(f"{self.path}: cannot open log ({err.strerror or err})") from None

    def _error(self, where: str) -> LogError:
        hint = "" if self.recover else " (--recover / recover=True salvages the intact chunks)"
        return LogError(f"{self.path}: {where}{hint}")

    # -- faults

    @property
    def faults(self) -> list[Damage]:
        """Every damaged region met so far, by byte offset: at open (an unreadable summary, a
        chunk index pointing at something else), by ``messages()``, ``summary()`` and
        ``verify()``; in normal mode also the damage a LogError was raised for. Each is a
        :class:`~da4ad.io.salvage.Damage` (offset, end, kind, reason, chunks, messages_lost,
        lost_by_topic, start_ns, end_ns, lost_s); ``Damage.as_dict()`` is JSON-ready."""
        return self._damage.faults

    def _warn(self, d: Damage) -> None:
        """A warning (stderr under the CLI) the first time a message-reading pass meets a
        damaged region, so it shows where in the stream the data goes missing."""
        if d.offset in self._warned or not d.loses_data:
            return
        self._warned.add(d.offset)
        where = (f"skipped bytes {d.offset}..{d.end}" if d.resumed
                 else f"stopped at byte {d.offset}")
        log.warning("%s: damaged log: %s: %s", self.path, where, d.describe())

    def _map(self, f: BinaryIO) -> Any:
        try:
            return SV.memory_map(f)
        except (OSError, ValueError) as err:
            raise LogError(f"{self.path}: cannot map the log into memory ({err})") from None

    # -- index

    def _summary_error(self, offset: int, text: str) -> LogError:
        """The LogError for an unreadable summary section (the footer was found), remembered
        as a fault for recover mode."""
        self._summary_damage = Damage(offset, self.size, SV.SUMMARY, f"{text} (the data section "
                                      "is read in file order instead)")
        return self._error(text)

    def _read_index(self) -> Index | None:
        """Footer and summary section (parsed by mcap, CRC-checked here) -> channels, chunk
        index, statistics. None when the file is finished but has no summary (it is then read
        in file order)."""
        footer_at = self.size - MAGIC_SIZE - FOOTER_SIZE
        with self._open() as f:
            footer: McapRecord | None = None
            if footer_at >= MAGIC_SIZE:
                try:
                    f.seek(-MAGIC_SIZE, os.SEEK_END)
                    read_magic(ReadDataStream(f))
                    footer = one_record(f, footer_at)
                except Exception:  # no closing magic or no footer: diagnosed below
                    footer = None
            if not isinstance(footer, Footer):
                why, data_end = self._diagnose_end(f)
                if data_end is not None:  # the data section is whole: only the end is lost
                    self._summary_damage = Damage(data_end, self.size, SV.SUMMARY,
                                                  f"{why} (the data section is read in file "
                                                  "order instead)")
                raise self._error(why)
            if footer.summary_start == 0:
                return None
            if not MAGIC_SIZE <= footer.summary_start <= footer_at:
                raise self._summary_error(footer_at, f"corrupt MCAP footer: summary start "
                                                     f"{footer.summary_start} outside the file")
            if footer.summary_crc != 0:
                # the CRC covers the summary section and the footer up to its crc field
                f.seek(footer.summary_start)
                crc = zlib.crc32(f.read(footer_at + 1 + 8 + 16 - footer.summary_start))
                if crc != footer.summary_crc:
                    raise self._summary_error(footer.summary_start, "corrupt MCAP: the summary "
                                                                    "section fails its CRC check "
                                                                    f"(it starts at byte "
                                                                    f"{footer.summary_start} per "
                                                                    "the footer)")
            try:
                f.seek(0)
                summary = SeekingReader(f).get_summary()
                if summary is None:
                    raise ValueError("the footer names no summary")
                return self._check_summary(summary, footer.summary_start)
            except Exception as err:  # any parse failure of the summary is corruption
                raise self._summary_error(footer.summary_start,
                                          f"corrupt MCAP summary ({SV.why(err)})") from None

    def _check_summary(self, summary: Summary, summary_start: int) -> Index:
        """What mcap takes on trust: schema ids, chunk extents, channel ids, compressions."""
        chans = {cid: chan_from(c, summary.schemas) for cid, c in summary.channels.items()}
        for ci in summary.chunk_indexes:
            where = f"chunk index of the chunk at byte {ci.chunk_start_offset}"
            if ci.chunk_start_offset + ci.chunk_length > summary_start:
                raise ValueError(f"{where} points past the data section")
            if ci.compression not in _COMPRESSIONS:
                raise ValueError(f"{where}: unsupported chunk compression {ci.compression!r}")
            unknown = sorted(set(ci.message_index_offsets) - chans.keys())
            if unknown:
                raise ValueError(f"{where} names unknown channel id(s) {unknown}")
        chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
        view = SV.SummaryView(chunks, summary_start, {c.id: c.topic for c in chans.values()})
        return Index(summary, chans, view)

    def _check_chunk_records(self, index: Index) -> None:
        """At open: the record at each chunk index's offset must be that chunk (its header is
        read, not its data). Normal mode: a LogError naming the first bad one; recover mode:
        faults, and reading in file order salvages the rest."""
        if not index.view.chunks:
            return
        with self._open() as f:
            mm = self._map(f)
            try:
                damages = SV.indexed_chunk_damage(mm, index.view)
            finally:
                mm.close()
        if not damages:
            return
        self._damage.note(damages)
        if not self.recover:
            more = f" ({len(damages)} damaged chunks in all)" if len(damages) > 1 else ""
            raise self._error(damages[0].describe() + more)

    def _diagnose_end(self, f: BinaryIO) -> tuple[str, int | None]:
        """Why the file has no valid footer, and where its data section ends when whole
        (:func:`~da4ad.io.salvage.diagnose_end`)."""
        mm = self._map(f)
        try:
            return SV.diagnose_end(mm, FOOTER_SIZE)
        finally:
            mm.close()

    # -- file-order reading (recover mode, files without a summary or chunk index)

    def _scan(self, wanted_topics: set[str] | None, start_ns: int | None, end_ns: int | None,
              on_channel: Callable[[Chan], object] | None = None, read_messages: bool = True,
              on_metadata: Callable[[Metadata], None] | None = None, resync: bool = False
              ) -> Iterator[tuple[int, Chan, bytes]]:
        """(log time, channel, data) of the wanted messages in [start_ns, end_ns), file order,
        by a RecordWalk. On damage: a LogError naming it, or with ``resync`` the walk goes on
        after it; the damage found goes to ``faults`` either way."""
        schemas: dict[int, Schema] = {}
        index = self._index
        chans: dict[int, Chan] = {} if index is None else dict(index.channels)
        if on_channel is not None:
            for known in chans.values():
                on_channel(known)
        orphans: dict[int, list[int]] = {}  # channel id -> [count, first offset, last offset]
        lo = -1 if start_ns is None else start_ns
        hi = (1 << 64) if end_ns is None else end_ns
        with self._open() as f:
            mm = self._map(f)
            reading = wanted_topics is None or bool(wanted_topics)
            walk = SV.RecordWalk(mm, view=None if index is None else index.view, resync=resync,
                                 read_chunks=read_messages, messages=reading,
                                 on_damage=self._warn if reading and read_messages else None)
            try:
                for pos, rec in walk.records():
                    if type(rec) is Message:
                        ch = chans.get(rec.channel_id)
                        if ch is None:
                            if not resync:
                                raise self._error(f"corrupt MCAP: a message in the record at "
                                                  f"byte {pos} is on unknown channel id "
                                                  f"{rec.channel_id}")
                            entry = orphans.setdefault(rec.channel_id, [0, pos, pos])
                            entry[0] += 1
                            entry[2] = pos
                            continue
                        if ((wanted_topics is None or ch.topic in wanted_topics)
                                and lo <= rec.log_time < hi):
                            yield rec.log_time, ch, rec.data
                    elif type(rec) is Schema:
                        schemas[rec.id] = rec
                    elif type(rec) is Channel and rec.id not in chans:
                        try:
                            ch = chan_from(rec, schemas)
                        except ValueError as err:
                            if not resync:
                                raise self._error(f"corrupt MCAP at byte {pos}: {err}") from None
                            continue  # its messages become orphans
                        chans[rec.id] = ch
                        if on_channel is not None:
                            on_channel(ch)
                    elif type(rec) is Metadata and on_metadata is not None:
                        on_metadata(rec)
            except SV.DamageFound as found:
                self._damage.note([found.damage])
                raise self._error(found.damage.reason) from None
            finally:
                self._damage.note(walk.damages)
                self._damage.read_intact(walk.intact_chunks)
                self._damage.note(Damage(first, last, SV.ORPHANS,
                                  f"{n} messages from byte {first} on are on channel id {cid}, "
                                  "whose Channel record was lost to damage", messages_lost=n,
                                  lost_by_topic={f"channel {cid}": n})
                           for cid, (n, first, last) in orphans.items())
                mm.close()

    # -- indexed, time-ordered iteration

    def _iter_indexed(self, index: Index, chans: dict[int, Chan], start_ns: int | None,
                      end_ns: int | None) -> Iterator[tuple[int, Chan, bytes]]:
        """(log time, channel, data) of the channels ``chans`` in [start_ns, end_ns), by log
        time (ties in file order): mcap's seeking reader, which reads only the chunks that hold
        one of their topics and overlap the window, checks each chunk's CRC, and merges
        overlapping chunks."""
        topics = {ch.topic for ch in chans.values()}
        with self._open() as f:
            try:
                messages = IndexedReader(f, index.summary).iter_messages(
                    topics=topics, starting_at=start_ns, ending_before=end_ns,
                    log_time_order=True)
                for _schema, channel, msg in messages:
                    ch = chans.get(channel.id)
                    if ch is not None:  # another channel on a wanted topic
                        yield msg.log_time, ch, msg.data
            except Exception as err:  # only mcap raises here: the chunk it was reading
                damage = self._chunk_damage(f, index, f.tell(), err)
                self._damage.note([damage])
                raise self._error(damage.reason) from None

    def _chunk_damage(self, f: BinaryIO, index: Index, at: int, err: BaseException) -> Damage:
        """The damage of the chunk mcap's seeking reader failed on at file position ``at``
        (:func:`~da4ad.io.salvage.chunk_damage`)."""
        mm = self._map(f)
        try:
            return SV.chunk_damage(mm, index.view, at, err)
        finally:
            mm.close()

    # -- public API

    def channels(self) -> dict[str, tuple[str, str]]:
        """topic -> (schema name, message encoding), from the summary (recover: a scan)."""
        index = self._index
        if index is not None:
            return {c.topic: (c.schema_name, c.message_encoding) for c in index.channels.values()}
        found: dict[str, tuple[str, str]] = {}
        for _ in self._scan(set(), None, None, on_channel=lambda ch: found.setdefault(
                ch.topic, (ch.schema_name, ch.message_encoding)), resync=True):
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
        index = self._index
        if index is None or not index.summary.chunk_indexes:  # no summary, or no chunks
            return self._messages_linear(wanted_topics, start_ns, end_ns)
        plan = decode_plan(self.path, list(index.channels.values()), wanted_topics)
        ctx = self._context({ch.schema_name for _dec, ch in plan.values()})
        return self._decode_stream(
            self._iter_indexed(index, {cid: ch for cid, (_dec, ch) in plan.items()}, start_ns,
                               end_ns),
            {cid: (dec, True) for cid, (dec, _) in plan.items()}, ctx, counting=False)

    def raw_messages(self, topic: str) -> Iterator[tuple[int, str, bytes]]:
        """``(log time, schema name, message bytes)`` of one topic, undecoded, in the order of
        :meth:`messages`: for inspecting messages of any type (``da4ad profile``). A topic
        missing from the log is a LogError."""
        chans = [ch for ch in self._all_channels() if ch.topic == topic]
        if not chans:
            raise LogError(f"{self.path}: topic {topic} not in the log")
        index = None if self.recover else self._index
        if index is None or not index.summary.chunk_indexes:
            raw = self._scan({topic}, None, None, resync=self.recover)
        else:
            raw = self._iter_indexed(index, {ch.id: ch for ch in chans}, None, None)
        return ((log_time, ch.schema_name, data) for log_time, ch, data in raw)

    def _context(self, schema_names: set[str]) -> B.DecodeContext:
        """A fresh decode context; static transforms and camera infos preloaded when the
        requested channels need them (CameraInfo extrinsics, CameraFrame.info)."""
        ctx = B.DecodeContext(str(self.path), self.datum)
        if schema_names & (C.IMAGE_SCHEMAS | C.CAMERA_INFO_SCHEMAS):
            for tf in self.static_transforms():
                ctx.add_transform(tf)
        if schema_names & C.IMAGE_SCHEMAS:
            ctx.camera_infos.update(self.camera_infos())
        return ctx

    def _decode_stream(self, raw: Iterable[tuple[int, Chan, bytes]],
                       decoders: dict[int, tuple[B.Decoder, bool]], ctx: B.DecodeContext,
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
                if self.bad_messages == "raise":
                    raise C.decode_error(str(self.path), ch.topic, log_time, ch.schema_name,
                                         err) from None
                if emit:
                    self.skipped_messages += 1
                    if self.bad_messages == "report":
                        yield ch.topic, DecodeFailure(log_time, ch.topic, ch.schema_name,
                                                      str(err) or type(err).__name__)
                continue
            if counting and emit:
                self.recovered_messages += 1
            if self.time_source == "log":
                out = (tuple(stamped_at(r, log_time) for r in out) if type(out) is tuple
                       else stamped_at(out, log_time))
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
        decoders: dict[int, tuple[B.Decoder, bool]] = {}
        ctx = B.DecodeContext(str(self.path), self.datum)
        seen: set[str] = set()
        yield from self._decode_stream(
            self._scan(None, start_ns, end_ns, on_channel=lambda ch: linear_channel(
                self.path, ch, wanted_topics, decoders, seen)), decoders, ctx, counting=False)
        if wanted_topics is not None and wanted_topics - seen:
            raise LogError(f"{self.path}: topic(s) {listing(sorted(wanted_topics - seen))} "
                           "not in the log")

    def _messages_recover(self, wanted_topics: set[str] | None, start_ns: int | None,
                          end_ns: int | None) -> Iterator[tuple[str, Any]]:
        self.recovered_messages = 0
        self.skipped_messages = 0
        self.recovery_note = ""
        decoders: dict[int, tuple[B.Decoder, bool]] = {}
        seen_topics: set[str] = set()
        ctx = B.DecodeContext(str(self.path), self.datum)
        yield from self._decode_stream(
            self._scan(None, start_ns, end_ns, on_channel=lambda ch: linear_channel(
                self.path, ch, wanted_topics, decoders, seen_topics), resync=True),
            decoders, ctx, counting=True)
        note = f"kept {self.recovered_messages} messages"
        if self.skipped_messages:
            note += f", skipped {self.skipped_messages} undecodable"
        note += self._damage.loss_note()
        if wanted_topics is not None and wanted_topics - seen_topics:
            note += f"; topics never seen: {', '.join(sorted(wanted_topics - seen_topics))}"
        self.recovery_note = note
        if self._damage.faults or self.skipped_messages:
            lossy = sum(d.loses_data for d in self._damage.faults)
            log.warning("%s: recover: kept %d messages%s%s", self.path, self.recovered_messages,
                        f", skipped {self.skipped_messages} undecodable"
                        if self.skipped_messages else "",
                        f"; {lossy} damaged region(s) (see above)" if lossy else
                        self._damage.loss_note())

    # -- metadata, transforms, cameras

    @property
    def datum(self) -> Datum | None:
        """The ENU origin: the one given, else the log's ``da4ad.datum``, else None."""
        if self._datum_override is not None:
            return self._datum_override
        values = self.metadata().get(DATUM_METADATA)
        return None if values is None else Datum.from_metadata(values, str(self.path))

    @datum.setter
    def datum(self, datum: Datum | None) -> None:
        """Place the GNSS fixes decoded from now on through ``datum`` (None: the log's own again),
        as ``LogReader(datum=...)`` does at construction."""
        self._datum_override = Datum.coerce(datum)

    def metadata(self) -> dict[str, dict[str, str]]:
        """name -> values of every MCAP metadata record (a later record of a name wins)."""
        if self._metadata is not None:
            return dict(self._metadata)
        found: dict[str, dict[str, str]] = {}
        index = self._index
        read = 0
        if index is not None:
            with self._open() as f:
                try:
                    for md in IndexedReader(f, index.summary).iter_metadata():
                        found[md.name] = dict(md.metadata)
                        read += 1
                except Exception as err:  # mcap's McapError, EndOfFile, struct.error, UTF-8
                    if not self.recover:
                        mi = index.summary.metadata_indexes[read]  # mcap reads them in order
                        raise self._error(f"corrupt metadata record {mi.name!r} at byte "
                                          f"{mi.offset} ({SV.why(err)})") from None
                    index = None  # recover: take what a scan finds before the damage
        if index is None:  # no summary, or recover mode with an unreadable one: walk the file
            for _ in self._scan(set(), None, None, read_messages=False,
                                on_metadata=lambda md: found.__setitem__(md.name,
                                                                         dict(md.metadata)),
                                resync=self.recover):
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
        ctx = B.DecodeContext(str(self.path), None)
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

    def _all_channels(self) -> list[Chan]:
        if self._index is not None:
            return list(self._index.channels.values())
        chans: list[Chan] = []
        for _ in self._scan(set(), None, None, on_channel=chans.append, resync=True):
            pass
        return chans

    def _raw_records(self, select: Callable[[Chan], bool],
                     ctx: B.DecodeContext | None = None) -> Iterator[tuple[str, Any]]:
        """Decoded records of the channels ``select`` picks, time-ordered when indexed, in file
        order otherwise (recover mode stops quietly at damage)."""
        ctx = ctx or B.DecodeContext(str(self.path), None)
        index = self._index if not self.recover else None
        if index is not None and not index.summary.chunk_indexes:
            index = None  # an unchunked file: only a scan finds its messages
        decoders: dict[int, tuple[B.Decoder, bool]] = {}
        if index is not None:
            chans = {c.id: c for c in index.channels.values() if select(c)}
            decoders = {cid: (dec, True) for cid, c in chans.items()
                        if (dec := channel_decoder(self.path, c)) is not None}
            raw: Iterable[tuple[int, Chan, bytes]] = self._iter_indexed(
                index, {cid: chans[cid] for cid in decoders}, None, None)
        else:
            def on_channel(ch: Chan) -> None:
                if select(ch) and (dec := channel_decoder(self.path, ch)) is not None:
                    decoders[ch.id] = (dec, True)

            raw = self._scan(None, None, None, on_channel=on_channel, resync=self.recover)
        saved = (self.recovered_messages, self.skipped_messages)
        try:
            yield from self._decode_stream(raw, decoders, ctx, counting=False)
        finally:
            self.recovered_messages, self.skipped_messages = saved

    # -- summary

    def summary(self, verify: bool = False) -> LogInfo:
        """Topics, counts, rates, span, size, metadata: from the summary section (fast), or by a
        scan of the file for files without a summary and in recover mode when the summary is
        unreadable or damage lost data (the counts are then those of the messages that can be
        read). ``faults`` and ``complete`` of the result say what was lost.

        verify: first read every chunk (decompression, size and CRC checks) and check the data
        section's CRC; in normal mode any damage is then a LogError naming the first.
        """
        index = self._index
        stats = None if index is None else index.summary.statistics
        if verify:
            self.verify()
            if self._damage.faults and not self.recover:
                raise self._error(self._damage.text())
        lossy = self._damage.loses_data
        if (index is not None and stats is not None and not lossy
                and (index.summary.chunk_indexes or stats.message_count == 0)):
            try:
                info = self._summary_indexed(index, stats)
            except LogError:
                if not self.recover:
                    raise  # recover: a damaged message index or metadata record -> a scan
            else:
                return replace(info, faults=tuple(self.faults), verified=verify)
        scanned = self._summary_scan(resync=self.recover)
        return replace(scanned, faults=tuple(self.faults), verified=True)

    def verify(self) -> list[Damage]:
        """Read every chunk (decompression, size and CRC checks) and check the data section's
        CRC, without decoding messages; returns ``faults`` (never raises for damage)."""
        for _ in self._scan(set(), None, None, resync=True):
            pass
        return self.faults

    def _summary_indexed(self, index: Index, stats: Statistics) -> LogInfo:
        """The LogInfo from the summary's statistics, channel spans from the message indexes."""
        topics: dict[str, TopicInfo] = {}
        with self._open() as f:
            for ch in index.channels.values():
                count = int(stats.channel_message_counts.get(ch.id, 0))
                first, last = self._channel_span(f, index, ch) if count else (None, None)
                _merge_topic(topics, ch, count, first, last)
        total = int(stats.message_count)
        return LogInfo(self.path, self.size, topics, total,
                       int(stats.message_start_time) if total else None,
                       int(stats.message_end_time) if total else None, self.metadata())

    def _channel_span(self, f: BinaryIO, index: Index, ch: Chan
                      ) -> tuple[int | None, int | None]:
        """First and last log time of a channel from the message indexes of the chunks holding
        it (only the earliest and latest chunks are read)."""
        holders = [ci for ci in index.summary.chunk_indexes if ch.id in ci.message_index_offsets]
        if not holders:  # chunks without message indexes: read the channel's messages
            times = [t for t, _, _ in self._iter_indexed(index, {ch.id: ch}, None, None)]
            return (min(times), max(times)) if times else (None, None)
        first: int | None = None
        for ci in sorted(holders, key=lambda c: c.message_start_time):
            if first is not None and ci.message_start_time > first:
                break
            times = self._index_times(f, ci.message_index_offsets[ch.id], ch.id)
            if times:
                first = min(times) if first is None else min(first, min(times))
        last: int | None = None
        for ci in sorted(holders, key=lambda c: c.message_end_time, reverse=True):
            if last is not None and ci.message_end_time < last:
                break
            times = self._index_times(f, ci.message_index_offsets[ch.id], ch.id)
            if times:
                last = max(times) if last is None else max(last, max(times))
        return first, last

    def _index_times(self, f: BinaryIO, offset: int, cid: int) -> list[int]:
        """Log times of channel ``cid``'s MessageIndex record at ``offset`` (read by mcap)."""
        try:
            rec = one_record(f, offset)
        except Exception as err:  # EndOfFile, struct.error, RecordLengthLimitExceeded
            raise self._error(f"corrupt message index at byte {offset} ({SV.why(err)})") from None
        if not isinstance(rec, MessageIndex) or rec.channel_id != cid:
            raise self._error(f"corrupt message index at byte {offset}: not the message index "
                              f"of channel {cid}")
        return [t for t, _offset in rec.records]

    def _summary_scan(self, resync: bool) -> LogInfo:
        counts: dict[int, list[int]] = {}
        chans: dict[int, Chan] = {}
        metadata: dict[str, dict[str, str]] = {}
        for log_time, ch, _data in self._scan(
                None, None, None, on_channel=lambda c: chans.__setitem__(c.id, c),
                on_metadata=lambda md: metadata.__setitem__(md.name, dict(md.metadata)),
                resync=resync):
            entry = counts.get(ch.id)
            if entry is None:
                counts[ch.id] = [1, log_time, log_time]
            else:
                entry[0] += 1
                entry[1] = min(entry[1], log_time)
                entry[2] = max(entry[2], log_time)
        topics: dict[str, TopicInfo] = {}
        for cid, ch in chans.items():
            n, first, last = counts.get(cid) or (0, None, None)
            _merge_topic(topics, ch, n, first, last)
        total = sum(c[0] for c in counts.values())
        starts = [c[1] for c in counts.values()]
        ends = [c[2] for c in counts.values()]
        intact = not self._damage.loses_data
        note = (f"scanned {total} messages" + (", file intact" if intact else
                                               f"; {len(self._damage.faults)} damaged region(s) listed below")
                if self.recover else "")
        self._metadata = metadata if self._metadata is None else self._metadata
        return LogInfo(self.path, self.size, topics, total, min(starts) if starts else None,
                       max(ends) if ends else None, dict(metadata), note)


def _opt(fn: Callable[[int, int], int], a: int | None, b: int | None) -> int | None:
    return b if a is None else a if b is None else fn(a, b)


def _merge_topic(topics: dict[str, TopicInfo], ch: Chan, count: int, first: int | None,
                 last: int | None) -> None:
    """Add a channel's numbers to its topic (several channels may share one topic)."""
    prev = topics.get(ch.topic)
    if prev is not None:
        count += prev.message_count
        first, last = _opt(min, first, prev.first_ns), _opt(max, last, prev.last_ns)
    topics[ch.topic] = TopicInfo(ch.topic, ch.schema_name, ch.message_encoding, count, first,
                                 last)


__all__ = ["LogReader"]
