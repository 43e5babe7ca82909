"""The mcap boundary of :class:`~da4ad.io.reader.LogReader`: channels with their schemas resolved,
the checked summary section, mcap's seeking reader over it, and one record read at an offset."""

from __future__ import annotations

from dataclasses import dataclass
from typing import BinaryIO

from mcap.reader import SeekingReader
from mcap.records import Channel, McapRecord, Schema
from mcap.stream_reader import StreamReader
from mcap.summary import Summary

from . import salvage as SV


@dataclass(frozen=True, slots=True)
class Chan:
    """A channel with its schema resolved: what choosing a decoder needs."""

    id: int
    topic: str
    message_encoding: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes


@dataclass(slots=True)
class Index:
    """The summary section as mcap parsed it, checked, with the channels resolved."""

    summary: Summary
    channels: dict[int, Chan]
    view: SV.SummaryView


class IndexedReader(SeekingReader):
    """mcap's seeking reader over the summary read and checked once at open (mcap would re-read
    it for every query, and never checks the summary CRC)."""

    def __init__(self, stream: BinaryIO, summary: Summary) -> None:
        super().__init__(stream, validate_crcs=True)
        self._checked = summary

    def get_summary(self) -> Summary:
        return self._checked


def chan_from(channel: Channel, schemas: dict[int, Schema]) -> Chan:
    schema = schemas.get(channel.schema_id)
    if channel.schema_id != 0 and schema is None:
        raise ValueError(f"channel {channel.topic} refers to unknown schema id "
                         f"{channel.schema_id}")
    return Chan(channel.id, channel.topic, channel.message_encoding,
                 schema.name if schema else "", schema.encoding if schema else "",
                 bytes(schema.data) if schema else b"")


def one_record(f: BinaryIO, offset: int) -> McapRecord | None:
    """The first record mcap's StreamReader yields from byte ``offset`` on (it skips record
    types it does not know, so callers check the type)."""
    f.seek(offset)
    return next(StreamReader(f, skip_magic=True).records, None)
