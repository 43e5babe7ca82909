"""What ``da4ad info`` prints about a log: per-topic counts and spans, completeness, damage
(:meth:`~da4ad.io.reader.LogReader.summary` fills them)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from . import codec_base as B
from . import salvage as SV
from .writer import LOG_METADATA

Damage = SV.Damage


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
        span = (self.last_ns - self.first_ns) / B.NS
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
    faults: tuple[Damage, ...] = ()  # damage found (see LogReader.faults)
    verified: bool = False  # every chunk was read and its CRC checked

    @property
    def duration_s(self) -> float:
        if self.start_ns is None or self.end_ns is None:
            return 0.0
        return (self.end_ns - self.start_ns) / B.NS

    @property
    def writer_complete(self) -> bool | None:
        """From our ``da4ad.log`` metadata: False for an interrupted writer, None if absent."""
        flag = self.metadata.get(LOG_METADATA, {}).get("complete")
        return None if flag is None else flag == "true"

    @property
    def complete(self) -> bool | None:
        """False when damage lost data or the writer was interrupted; else the writer's flag
        (None when the log has no ``da4ad.log`` metadata)."""
        if any(d.loses_data for d in self.faults):
            return False
        return self.writer_complete

    @property
    def damage_summary(self) -> str:
        """What the damage amounts to, in a few words ("" when none lost data)."""
        return SV.damage_summary([d for d in self.faults if d.loses_data])


def format_info(info: LogInfo) -> str:
    """Human-readable summary: file, size, span, completeness, one line per topic, metadata."""
    def t(ns: int | None) -> str:
        return "-" if ns is None else f"{ns / B.NS:.3f}"

    damage = info.damage_summary
    if damage:
        why = "interrupted writer; " if info.writer_complete is False else ""
        complete = f"no ({why}{damage})"
    else:
        complete = {True: "yes", False: "NO (interrupted writer)",
                    None: "unknown (no da4ad.log metadata)"}[info.writer_complete]
    if info.writer_complete is not False:
        complete += (" (chunk CRCs not checked)" if not info.verified
                     else "; every chunk verified" if info.writer_complete is None else "")
    lines = [f"{info.path}",
             f"  size {info.size_bytes / 1e6:.2f} MB, {info.message_count} messages, "
             f"{len(info.topics)} topics, span {info.duration_s:.3f} s "
             f"[{t(info.start_ns)} .. {t(info.end_ns)}], complete: {complete}"]
    if info.recovery_note:
        lines.append(f"  recovered: {info.recovery_note}")
    for d in info.faults:
        lines.append(f"  damage: {d.describe()}")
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
