"""Damaged MCAP logs: a zeroed chunk, flipped bytes, truncation at several places, garbage
between records, a bad length field. Each faulty file is made from a short log written by
LogWriter; what it holds is read with the mcap library alone (independent of our reader).

Without recover: one LogError line naming the file and the byte offset. With recover: every
message of every intact chunk (the undamaged file's messages minus the damaged chunks'), faults
naming the offsets and what was lost; ``da4ad info`` never calls a damaged file complete.
Fuzzing (hypothesis): random flips, cuts and zeroed stretches give nothing but LogError, never
hang, and recover mode keeps every chunk the damage did not touch.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import breakup_chunk

from da4ad import cli
from da4ad.io.errors import Da4adError, LogError
from da4ad.io.loginfo import format_info
from da4ad.io.reader import LogReader
from da4ad.io.records import CameraFrame, CameraInfo, ImuSample, PoseStamped, StaticTransform
from da4ad.io.writer import LogWriter

T0 = 1_700_000_000_000_000_000  # ns
IMU = "/imu/data"
GT = "/ground_truth/odometry"
IMAGE = "/camera/front/image/compressed"
INFO = "/camera/front/camera_info"
TF = "/tf_static"


@dataclass(frozen=True)
class ChunkRow:
    """One chunk as the mcap library sees it: where it is and (topic, log time) of its
    messages in file order."""

    offset: int
    length: int
    messages: tuple[tuple[str, int], ...]

    @property
    def end(self) -> int:
        return self.offset + self.length


@dataclass(frozen=True)
class Log:
    path: Path
    data: bytes = field(repr=False)
    chunks: list[ChunkRow]
    summary_start: int

    def keys(self, rows: list[ChunkRow] | None = None) -> list[tuple[str, int | None]]:
        """What our reader should yield for these chunks, in file order: (topic, stamp)."""
        rows = self.chunks if rows is None else rows
        return [(t, None if t == INFO else ns) for row in rows for t, ns in row.messages]


def camera() -> CameraInfo:
    K = np.array([[40.0, 0.0, 31.5], [0.0, 40.0, 15.5], [0.0, 0.0, 1.0]])
    return CameraInfo("front", 64, 32, K, np.eye(4))


def write_log(path: Path, compression: str = "zstd", seconds: float = 3.0,
              chunk_size: int = 12_000, seed: int = 0) -> Log:
    """IMU 200 Hz, ground truth 100 Hz, 64x32 JPEG images and camera info 10 Hz, one static
    transform; small chunks (a dozen or more)."""
    rng = np.random.default_rng(seed)
    info = camera()
    n = int(seconds * 200)
    with LogWriter(path, chunk_size=chunk_size, compression=compression) as w:
        w.write_tf_static([StaticTransform("base_link", "camera_front", np.eye(4), T0)],
                          stamp_ns=T0)
        for i in range(n):
            t = T0 + i * 5_000_000
            w.write_imu(IMU, ImuSample(t, rng.normal(0, 0.1, 3), rng.normal(0, 1, 3)),
                        1e-6, 1e-4)
            if i % 2 == 0:
                w.write_odometry(GT, PoseStamped(t, rng.normal(0, 9, 3), np.array([0, 0, 0, 1.0]),
                                                 "map", "base_link"))
            if i % 20 == 0:
                w.write_camera_info(INFO, info, t, publish_tf=False)
                img = rng.integers(0, 255, (32, 64, 3), dtype=np.uint8)
                w.write_image(IMAGE, CameraFrame(t, "front", img, info), jpeg_quality=80)
    return Log(path, path.read_bytes(), *_table(path))


def _table(path: Path) -> tuple[list[ChunkRow], int]:
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        topics = {cid: ch.topic for cid, ch in summary.channels.items()}
        rows = []
        for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
            f.seek(ci.chunk_start_offset + 9)
            chunk = Chunk.read(ReadDataStream(f))
            msgs = tuple((topics[r.channel_id], r.log_time)
                         for r in breakup_chunk(chunk, validate_crc=True)
                         if isinstance(r, Message))
            rows.append(ChunkRow(ci.chunk_start_offset, ci.chunk_length, msgs))
        f.seek(-8 - 29 + 1 + 8, 2)  # the footer's summary_start field
        summary_start = int.from_bytes(f.read(8), "little")
    return rows, summary_start


def read_keys(reader: LogReader) -> list[tuple[str, int | None]]:
    return [(topic, getattr(rec, "stamp_ns", None)) for topic, rec in reader.messages()]


def damaged(log: Log, out: Path, edit) -> Path:
    data = bytearray(log.data)
    data = edit(data) or data
    out.write_bytes(bytes(data))
    return out


def zero(a: int, b: int):
    def edit(d: bytearray) -> None:
        d[a:b] = bytes(b - a)
    return edit


def flip(at: int, mask: int = 0x10):
    def edit(d: bytearray) -> None:
        d[at] ^= mask
    return edit


def one_line(err: BaseException, path: Path) -> str:
    text = str(err)
    assert text.startswith(f"{path}: ") and "\n" not in text, text
    return text


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> dict[str, Log]:
    root = tmp_path_factory.mktemp("logs")
    out = {c: write_log(root / f"clean_{c}.mcap", c) for c in ("zstd", "none")}
    for log in out.values():
        assert len(log.chunks) >= 10
        assert [tuple(k) for k in read_keys(LogReader(log.path))] == log.keys()
    return out


# --------------------------------------------------------------------------- zeroed chunks

def test_zeroed_chunk_in_the_middle(logs, tmp_path, capsys) -> None:
    log = logs["zstd"]
    k = len(log.chunks) // 2
    row = log.chunks[k]
    bad = damaged(log, tmp_path / "zeroed.mcap", zero(row.offset, row.end))

    with pytest.raises(LogError) as err:  # before any message: the chunk index shows it
        LogReader(bad)
    text = one_line(err.value, bad)
    assert text.startswith(f"{bad}: corrupt chunk at byte {row.offset}: the chunk index expects "
                           f"a chunk record of {row.length} bytes there, found {row.length} "
                           "zero bytes")

    rec = LogReader(bad, recover=True)
    assert read_keys(rec) == log.keys(log.chunks[:k] + log.chunks[k + 1:])
    (d,) = rec.faults
    lost = collections.Counter(t for t, _ in row.messages)
    assert (d.offset, d.kind, d.chunks, d.messages_lost, d.lost_by_topic) == (
        row.offset, "gap", 1, len(row.messages), dict(lost))
    times = [ns for _, ns in row.messages]
    assert (d.start_ns, d.end_ns, d.span_from) == (min(times), max(times), "index")
    assert d.end == log.chunks[k + 1].offset  # reading resumed at the next chunk
    assert f"skipped bytes {row.offset}..{d.end}" in rec.recovery_note

    info = LogReader(bad, recover=True).summary(verify=True)
    assert info.complete is False and info.message_count == len(log.keys()) - len(row.messages)
    assert info.topics[IMU].message_count == sum(t == IMU for t, _ in log.keys()) - lost[IMU]
    lost_s = (max(times) - min(times)) / 1e9
    assert (f"complete: no (1 damaged chunk at byte {row.offset}, {len(row.messages)} messages "
            f"and ~{lost_s:.1f} s lost)") in format_info(info)

    capsys.readouterr()
    assert cli.main(["info", str(bad)]) == 2
    cap = capsys.readouterr()
    assert cap.out == "" and f"corrupt chunk at byte {row.offset}" in cap.err
    assert cap.err.count("\n") == 1
    assert cli.main(["info", "--recover", str(bad)]) == 1
    assert f"complete: no (1 damaged chunk at byte {row.offset}" in capsys.readouterr().out


def test_two_zeroed_chunks_and_the_first_one(logs, tmp_path) -> None:
    """The first chunk holds the Schema and Channel records: with the summary intact its
    channels are still known, so only the zeroed chunks' messages are lost."""
    log = logs["zstd"]
    lost = [0, 4, 9]
    edits = [zero(log.chunks[i].offset, log.chunks[i].end) for i in lost]
    bad = damaged(log, tmp_path / "zeroed3.mcap", lambda d: [e(d) for e in edits] and None)
    with pytest.raises(LogError, match=f"byte {log.chunks[0].offset}: .*"
                                       r"\(3 damaged chunks in all\)"):
        LogReader(bad)
    rec = LogReader(bad, recover=True)
    assert read_keys(rec) == log.keys([c for i, c in enumerate(log.chunks) if i not in lost])
    assert [d.offset for d in rec.faults] == [log.chunks[i].offset for i in lost]
    assert [d.messages_lost for d in rec.faults] == [len(log.chunks[i].messages) for i in lost]
    info = LogReader(bad, recover=True).summary()
    assert info.complete is False and "3 damaged chunks at bytes" in format_info(info)


def test_zeroed_chunk_in_a_file_without_summary(logs, tmp_path) -> None:
    """Truncated after chunk 8 and chunk 3 zeroed: no index, so the span lost is bounded by
    the intact chunks around it; reading stops at the cut."""
    log = logs["zstd"]
    row, cut_row = log.chunks[3], log.chunks[8]
    cut = cut_row.offset + cut_row.length // 2

    def edit(d: bytearray) -> bytearray:
        d[row.offset:row.end] = bytes(row.length)
        return d[:cut]

    bad = damaged(log, tmp_path / "zeroed_cut.mcap", edit)
    with pytest.raises(LogError) as err:
        LogReader(bad)
    assert one_line(err.value, bad).startswith(f"{bad}: corrupt MCAP at byte {row.offset}: "
                                               "expected a record, found")
    rec = LogReader(bad, recover=True)
    assert read_keys(rec) == log.keys(log.chunks[:3] + log.chunks[4:8])
    gap, end = rec.faults
    assert (gap.kind, gap.offset, gap.end, gap.span_from) == ("gap", row.offset,
                                                              log.chunks[4].offset, "neighbours")
    assert gap.start_ns == max(ns for _, ns in log.chunks[2].messages)
    assert gap.end_ns == min(ns for _, ns in log.chunks[4].messages)
    assert (end.kind, end.offset, end.resumed) == ("truncated", cut_row.offset, False)
    assert rec.recovery_note.endswith(f"stopped at byte {cut_row.offset}: truncated MCAP: the "
                                      f"chunk record at byte {cut_row.offset} needs "
                                      f"{cut_row.length - 9} bytes but the file ends at byte "
                                      f"{cut}")


# --------------------------------------------------------------------------- byte flips

@pytest.mark.parametrize("compression", ["zstd", "none"])
@pytest.mark.parametrize("where", ["data start", "middle", "near the end"])
def test_byte_flip_inside_a_chunk(logs, tmp_path, compression, where) -> None:
    log = logs[compression]
    k = 5
    row = log.chunks[k]
    at = {"data start": row.offset + 9 + 40 + len(compression if compression != "none" else "")
          + 2, "middle": row.offset + row.length // 2, "near the end": row.end - 3}[where]
    bad = damaged(log, tmp_path / "flip.mcap", flip(at))

    reader = LogReader(bad)  # the headers are intact: opening works
    with pytest.raises(LogError) as err:
        list(reader.messages())
    text = one_line(err.value, bad)
    assert text.startswith(f"{bad}: corrupt chunk at byte {row.offset}: chunk ")
    if compression == "none":
        assert "fails its CRC check" in text
    with pytest.raises(LogError, match=f"corrupt chunk at byte {row.offset}: "):
        LogReader(bad).summary(verify=True)
    assert "(chunk CRCs not checked)" in format_info(LogReader(bad).summary())

    rec = LogReader(bad, recover=True)
    assert read_keys(rec) == log.keys(log.chunks[:k] + log.chunks[k + 1:])
    (d,) = rec.faults
    assert (d.offset, d.end, d.kind, d.messages_lost) == (row.offset, row.end, "chunk",
                                                          len(row.messages))
    info = LogReader(bad, recover=True).summary(verify=True)
    assert info.complete is False
    assert f"complete: no (1 damaged chunk at byte {row.offset}" in format_info(info)


def test_flipped_chunk_length_resynchronizes_on_the_next_chunk(logs, tmp_path) -> None:
    log = logs["zstd"]
    row = log.chunks[6]
    bad = damaged(log, tmp_path / "length.mcap", flip(row.offset + 4, 0x01))
    with pytest.raises(LogError, match=f"corrupt chunk at byte {row.offset}: the chunk index "
                                       "expects"):
        LogReader(bad)
    rec = LogReader(bad, recover=True)
    assert read_keys(rec) == log.keys(log.chunks[:6] + log.chunks[7:])
    (d,) = rec.faults
    assert (d.offset, d.end, d.messages_lost) == (row.offset, log.chunks[7].offset,
                                                  len(row.messages))


# --------------------------------------------------------------------------- truncation

@pytest.mark.parametrize("where", ["chunk header", "mid chunk", "chunk boundary", "summary",
                                   "footer", "closing magic"])
def test_truncation(logs, tmp_path, where) -> None:
    log = logs["zstd"]
    k = 7
    row = log.chunks[k]
    size = len(log.data)
    cut = {"chunk header": row.offset + 5, "mid chunk": row.offset + row.length // 2,
           "chunk boundary": row.offset, "summary": log.summary_start + 40,
           "footer": size - 8 - 10, "closing magic": size - 3}[where]
    bad = damaged(log, tmp_path / "cut.mcap", lambda d: d[:cut])
    with pytest.raises(LogError) as err:
        LogReader(bad)
    text = one_line(err.value, bad)
    assert ("unfinished MCAP: the records end cleanly at byte" if where == "chunk boundary"
            else "truncated MCAP") in text

    rec = LogReader(bad, recover=True)
    got = read_keys(rec)
    if cut < log.summary_start:  # every chunk that ends before the cut, nothing after
        assert got == log.keys([c for c in log.chunks if c.end <= cut])
        last = rec.faults[-1]
        assert last.kind == ("unfinished" if where == "chunk boundary" else "truncated")
        assert not last.resumed and last.offset <= cut
        assert rec.recovery_note.startswith(f"kept {len(got)} messages, stopped at byte ")
        assert LogReader(bad, recover=True).summary().complete is False
    else:  # the data section is whole: every message, only the summary or footer is lost
        assert got == log.keys()
        (d,) = rec.faults
        assert d.kind == "summary" and not d.loses_data
        assert rec.recovery_note.endswith("file intact")
        info = LogReader(bad, recover=True).summary()
        assert info.message_count == len(log.keys()) and info.complete is True


# --------------------------------------------------------------------------- garbage

def test_garbage_inserted_between_records(logs, tmp_path) -> None:
    """Bytes inserted before a chunk shift everything after them: the footer no longer finds
    the summary. Recover reads in file order, skips the garbage and keeps every message."""
    log = logs["zstd"]
    row = log.chunks[4]
    junk = np.random.default_rng(3).bytes(1000)
    bad = damaged(log, tmp_path / "inserted.mcap",
                  lambda d: d[:row.offset] + junk + d[row.offset:])
    with pytest.raises(LogError) as err:
        LogReader(bad)
    assert "summary section fails its CRC check" in one_line(err.value, bad)
    rec = LogReader(bad, recover=True)
    assert read_keys(rec) == log.keys()
    gap = [d for d in rec.faults if d.kind == "gap"]
    assert [(d.offset, d.end) for d in gap] == [(row.offset, row.offset + len(junk))]
    assert any(d.kind == "summary" for d in rec.faults)


def test_garbage_over_the_message_indexes(logs, tmp_path) -> None:
    """Random bytes over the message index records between two chunks (nothing shifts): no
    message is lost; the indexed reader never reads those bytes, a verification finds them."""
    log = logs["zstd"]
    a, b = log.chunks[4].end, log.chunks[5].offset
    assert b - a > 20
    junk = np.random.default_rng(4).bytes(b - a)

    def edit(d: bytearray) -> None:
        d[a:b] = junk

    bad = damaged(log, tmp_path / "indexes.mcap", edit)
    assert read_keys(LogReader(bad)) == log.keys()
    with pytest.raises(LogError) as err:
        LogReader(bad).summary(verify=True)
    assert one_line(err.value, bad).startswith(f"{bad}: corrupt MCAP at byte {a}: ")
    rec = LogReader(bad, recover=True)
    assert read_keys(rec) == log.keys()
    (d,) = rec.faults
    assert (d.offset, d.end, d.chunks, d.messages_lost, d.loses_data) == (a, b, 0, 0, False)
    assert rec.recovery_note.endswith("file intact")


# --------------------------------------------------------------------------- fuzzing

@pytest.fixture(scope="module")
def small(tmp_path_factory) -> Log:
    root = tmp_path_factory.mktemp("fuzz")
    return write_log(root / "small.mcap", "zstd", seconds=1.0, chunk_size=4000, seed=1)


def _check(log: Log, bad: Path, hit: tuple[int, int]) -> None:
    """Normal mode: nothing but a one-line LogError. Recover: every chunk outside the damaged
    byte range [hit) is returned whole and nothing that is not in the clean file."""
    try:
        reader = LogReader(bad)
        list(reader.messages())
        reader.summary(verify=True)
    except Da4adError as err:
        assert isinstance(err, LogError)
        one_line(err, bad)
    try:
        rec = LogReader(bad, recover=True)
    except LogError as err:  # only the magic itself
        assert hit[0] < 8, str(err)
        return
    got = read_keys(rec)
    clean = collections.Counter(log.keys())
    assert not collections.Counter(got) - clean  # nothing invented
    untouched = [c for c in log.chunks if c.end <= hit[0] or c.offset >= hit[1]]
    missing = collections.Counter(log.keys(untouched)) - collections.Counter(got)
    assert not missing, (missing, rec.faults)
    assert rec.recovery_note.startswith(f"kept {rec.recovered_messages} messages")
    info = LogReader(bad, recover=True).summary(verify=True)
    assert info.message_count >= rec.recovered_messages
    if len(got) < len(log.keys()):  # messages lost: never called complete
        assert info.complete is not True and rec.faults, format_info(info)


FUZZ = settings(max_examples=60, deadline=3000, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture])


@FUZZ
@given(data=st.data())
def test_fuzz_flips(small, tmp_path, data) -> None:
    at = data.draw(st.integers(0, len(small.data) - 1), "at")
    mask = data.draw(st.integers(1, 255), "mask")
    bad = damaged(small, tmp_path / "fuzz_flip.mcap", flip(at, mask))
    _check(small, bad, (at, at + 1))


@FUZZ
@given(data=st.data())
def test_fuzz_cuts(small, tmp_path, data) -> None:
    cut = data.draw(st.integers(1, len(small.data) - 1), "cut")
    bad = damaged(small, tmp_path / "fuzz_cut.mcap", lambda d: d[:cut])
    _check(small, bad, (cut, len(small.data)))
    if cut < small.summary_start:
        got = read_keys(LogReader(bad, recover=True)) if cut >= 8 else []
        assert got == small.keys([c for c in small.chunks if c.end <= cut])


@FUZZ
@given(data=st.data())
def test_fuzz_zeroed_stretches(small, tmp_path, data) -> None:
    a = data.draw(st.integers(8, len(small.data) - 2), "start")
    b = data.draw(st.integers(a + 1, min(len(small.data), a + len(small.data) // 4)), "end")
    bad = damaged(small, tmp_path / "fuzz_zero.mcap", zero(a, b))
    _check(small, bad, (a, b))
