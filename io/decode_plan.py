"""Which decoder reads each channel of a log (by schema name and encoding, :mod:`.codecs`), the
errors for topics that are missing or cannot be decoded, and the log-time stamping of records
(:class:`~da4ad.io.reader.LogReader`'s ``time_source="log"``)."""

from __future__ import annotations

import logging
from dataclasses import replace
from pathlib import Path
from typing import Any

from . import codec_base as B
from . import codecs as C
from .errors import LogError, SchemaError, listing
from .mcap_index import Chan
from .writer import TF_STATIC_TOPIC

log = logging.getLogger("da4ad.io.reader")  # the reader's warnings, under the reader's name


def decode_plan(path: Path, chans: list[Chan], wanted_topics: set[str] | None
                ) -> dict[int, tuple[B.Decoder, Chan]]:
    """channel id -> (decoder, channel) for the requested topics; raises for missing topics
    and unknown schemas on requested topics."""
    by_topic: dict[str, list[Chan]] = {}
    for ch in chans:
        by_topic.setdefault(ch.topic, []).append(ch)
    if wanted_topics is not None:
        missing = sorted(wanted_topics - by_topic.keys())
        if missing:
            raise LogError(f"{path}: topic(s) {listing(missing)} not in the log "
                           f"(it has: {listing(sorted(by_topic)) or 'none'})")
    plan: dict[int, tuple[B.Decoder, Chan]] = {}
    skipped = []
    for ch in chans:
        if wanted_topics is not None and ch.topic not in wanted_topics:
            continue
        dec = channel_decoder(path, ch)
        if dec is None:
            if wanted_topics is not None:
                raise schema_error(path, ch)
            skipped.append(f"{ch.topic} ({ch.schema_name or 'no schema'})")
            continue
        plan[ch.id] = (dec, ch)
    if skipped:
        log.warning("%s: not decoding topics with unknown schemas: %s", path,
                    ", ".join(skipped))
    return plan


def channel_decoder(path: Path, ch: Chan) -> B.Decoder | None:
    return C.decoder_for(ch.topic, ch.schema_name, ch.schema_encoding, ch.message_encoding,
                         ch.schema_data, str(path))


def schema_error(path: Path, ch: Chan) -> SchemaError:
    return SchemaError(f"{path}: topic {ch.topic}: unknown schema "
                       f"{ch.schema_name or '(none)'!r} (schema encoding "
                       f"{ch.schema_encoding or '-'}, message encoding "
                       f"{ch.message_encoding or '-'}); cannot decode it")


def linear_channel(path: Path, ch: Chan, wanted_topics: set[str] | None,
                   decoders: dict[int, tuple[B.Decoder, bool]], seen: set[str]) -> None:
    """Register a channel met by a linear scan. Static transforms and camera infos are
    always decoded (not emitted unless asked for): a linear scan has no index to preload
    them, and our writer puts them before the images."""
    seen.add(ch.topic)
    emit = wanted_topics is None or ch.topic in wanted_topics
    context = ((ch.topic == TF_STATIC_TOPIC and ch.schema_name in C.TRANSFORM_SCHEMAS)
               or ch.schema_name in C.CAMERA_INFO_SCHEMAS)
    if not emit and not context:
        return
    dec = channel_decoder(path, ch)
    if dec is None:
        if emit and wanted_topics is not None:
            raise schema_error(path, ch)
        if emit:
            log.warning("%s: not decoding topic %s with unknown schema %r", path,
                        ch.topic, ch.schema_name)
        return
    decoders[ch.id] = (dec, emit)


def stamped_at(record: Any, log_time: int) -> Any:
    """``record`` stamped with the message's log time (records without a stamp unchanged)."""
    if getattr(record, "stamp_ns", log_time) == log_time:
        return record
    return replace(record, stamp_ns=int(log_time))
