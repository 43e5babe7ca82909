"""Damaged, unfinished and hostile files; interrupted writers; recover mode."""

from __future__ import annotations

import logging
import os
import shutil
import signal

import numpy as np
import pytest
from mcap.writer import Writer

from da4ad.io import schemas as S
from da4ad.io.errors import LogError, SchemaError
from da4ad.io.loginfo import format_info
from da4ad.io.reader import LogReader
from da4ad.io.records import DecodeFailure, ImuSample
from da4ad.io.ros2_codec import encode_imu
from da4ad.io.writer import LogWriter

N = 600  # IMU messages in ~4 KiB chunks: about 12 chunks


def imu_file(tmp_path, h, compression: str = "zstd"):
    path = tmp_path / f"imu_{compression}.mcap"
    samples = h.write_imu_log(path, N, compression=compression)
    table = h.chunk_table(path)
    assert len(table) >= 8 and sum(n for _o, _l, n in table) == N
    return path, samples, table


def test_empty_file(tmp_path) -> None:
    path = tmp_path / "empty.mcap"
    path.write_bytes(b"")
    for recover in (False, True):
        with pytest.raises(LogError, match=r"empty\.mcap: empty file \(0 bytes\), not an MCAP"):
            LogReader(path, recover=recover)


def test_not_an_mcap(tmp_path) -> None:
    path = tmp_path / "notes.mcap"
    path.write_text("t x y z qx qy qz qw\n" * 10)
    with pytest.raises(LogError, match=r"notes\.mcap: not an MCAP file \(starts with b't x y z"):
        LogReader(path, recover=True)


def test_missing_file(tmp_path) -> None:
    with pytest.raises(LogError, match="nothere.mcap: cannot open log"):
        LogReader(tmp_path / "nothere.mcap")


def test_truncated_file(tmp_path, h, caplog) -> None:
    path, samples, table = imu_file(tmp_path, h)
    k = 5
    offset, length, _n = table[k]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[:offset + length // 2])
    with pytest.raises(LogError) as err:
        LogReader(cut)
    msg = str(err.value)
    assert msg.startswith(f"{cut}: truncated MCAP: the chunk record at byte {offset} needs")
    assert "recover=True" in msg and "\n" not in msg

    reader = LogReader(cut, recover=True)
    with caplog.at_level(logging.WARNING):
        got = [rec for _t, rec in reader.messages()]
    kept = sum(n for _o, _l, n in table[:k])
    assert reader.recovered_messages == len(got) == kept
    assert [r.stamp_ns for r in got] == [s.stamp_ns for s in samples[:kept]]
    np.testing.assert_array_equal(got[-1].angular_velocity, samples[kept - 1].angular_velocity)
    assert reader.recovery_note.startswith(f"kept {kept} messages, stopped at byte {offset}: "
                                           "truncated")
    assert "recover: kept" in caplog.text
    info = reader.summary()  # the summary is gone: a scan
    assert info.message_count == kept and info.topics[h.TOPIC_IMU].message_count == kept
    assert info.recovery_note == f"scanned {kept} messages; 1 damaged region(s) listed below"
    assert info.complete is False and [(d.kind, d.offset, d.resumed) for d in info.faults] == [
        ("truncated", offset, False)]


@pytest.mark.parametrize("compression", ["zstd", "none"])
def test_bit_flipped_chunk(tmp_path, h, compression) -> None:
    path, samples, table = imu_file(tmp_path, h, compression)
    k = 4
    offset, length, _n = table[k]
    data = bytearray(path.read_bytes())
    data[offset + length - 40] ^= 0x10  # inside the chunk's (compressed) records
    bad = tmp_path / "flipped.mcap"
    bad.write_bytes(bytes(data))

    kept = sum(n for _o, _l, n in table[:k])
    reader = LogReader(bad)  # the summary is intact: opening works
    it = reader.messages()
    got = [next(it) for _ in range(kept)]  # everything before the damaged chunk
    with pytest.raises(LogError) as err:
        next(it)
    assert str(err.value).startswith(f"{bad}: corrupt chunk at byte {offset}: chunk ")
    if compression == "none":  # only the CRC can see a flipped bit in plain data
        assert "fails its CRC check" in str(err.value)
    assert len(got) == kept

    rec = LogReader(bad, recover=True)  # every other chunk is salvaged
    salvaged = [r.stamp_ns for _t, r in rec.messages()]
    lost = {s.stamp_ns for s in samples[kept:kept + _n]}
    assert salvaged == [s.stamp_ns for s in samples if s.stamp_ns not in lost]
    assert rec.recovered_messages == N - _n
    assert f"skipped bytes {offset}..{offset + length}: corrupt chunk at byte {offset}" in \
        rec.recovery_note
    assert [(d.offset, d.end, d.kind, d.messages_lost) for d in rec.faults] == [
        (offset, offset + length, "chunk", _n)]


def test_bit_flipped_summary(tmp_path, h) -> None:
    path, samples, _table = imu_file(tmp_path, h)
    data = bytearray(path.read_bytes())
    data[-60] ^= 0x01  # inside the summary section, before the footer
    bad = tmp_path / "summary.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(LogError, match="summary section fails its CRC check"):
        LogReader(bad)
    rec = LogReader(bad, recover=True)
    assert len(list(rec.messages())) == N  # the data section is intact
    summary_at = rec.faults[0].offset
    assert rec.recovery_note == (f"kept {N} messages, corrupt MCAP: the summary section fails "
                                 f"its CRC check (it starts at byte {summary_at} per the footer) "
                                 "(the data section is read in file order instead), file intact")
    assert [d.kind for d in rec.faults] == ["summary"] and not rec.faults[0].loses_data


def test_unfinished_file_and_recover(tmp_path, h) -> None:
    """A writer killed before finish() (no summary, no footer): the .partial file."""
    path = tmp_path / "run.mcap"
    copy = tmp_path / "killed.mcap"
    w = LogWriter(path, chunk_size=4096)
    for i in range(N):
        w.write_imu(h.TOPIC_IMU, ImuSample(h.T0 + i * 5_000_000, np.zeros(3), np.ones(3)),
                    0.0, 0.0)
    w._stream.flush()
    shutil.copy(w.partial_path, copy)  # what a SIGKILL at this point leaves on disk
    w.close()
    with pytest.raises(LogError) as err:
        LogReader(copy)
    assert str(err.value).startswith(f"{copy}: unfinished MCAP: the records end cleanly at byte "
                                     f"{copy.stat().st_size} with no summary or footer")
    size = copy.stat().st_size
    expected = sum(n for o, ln, n in h.chunk_table(path) if o + ln <= size)
    assert 0 < expected < N
    rec = LogReader(copy, recover=True)
    got = [r.stamp_ns for _t, r in rec.messages()]
    assert got == [h.T0 + i * 5_000_000 for i in range(expected)]
    assert "unfinished writer" in rec.recovery_note


def test_recover_on_an_intact_file_keeps_everything(full_log, h) -> None:
    normal = [(t, getattr(r, "stamp_ns", None)) for t, r in LogReader(full_log.path).messages()]
    rec = LogReader(full_log.path, recover=True)
    salvaged = [(t, getattr(r, "stamp_ns", None)) for t, r in rec.messages()]
    assert sorted(salvaged, key=str) == sorted(normal, key=str)
    assert rec.recovery_note.endswith("file intact")
    frames = [r for t, r in LogReader(full_log.path, recover=True).messages([h.TOPIC_IMAGE])]
    assert frames and all(f.info is not None for f in frames)  # infos met in the stream


def _file_with_channels(path, h, channels: list[tuple[str, str, str, bytes]]) -> None:
    """channels: (topic, schema name, schema text, one message payload)."""
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="test")
        for i, (topic, name, text, payload) in enumerate(channels):
            sid = w.register_schema(name, "ros2msg", text.encode())
            cid = w.register_channel(topic, "cdr", sid)
            w.add_message(cid, h.T0 + i, payload, h.T0 + i)
        w.finish()


def good_imu(h, i: int = 0) -> bytes:
    return encode_imu(ImuSample(h.T0 + i, np.zeros(3), np.ones(3)), 0.0, 0.0)


def test_garbage_message_is_a_log_error_or_skipped(tmp_path, h) -> None:
    path = tmp_path / "garbage.mcap"
    rng = np.random.default_rng(5)
    imu = S.ros2_msgdef(S.IMU)
    _file_with_channels(path, h, [("/imu", S.IMU, imu, good_imu(h)),
                                  ("/imu2", S.IMU, imu, rng.bytes(37)),
                                  ("/imu3", S.IMU, imu, good_imu(h, 2))])
    it = LogReader(path).messages()
    assert next(it)[0] == "/imu"
    with pytest.raises(LogError) as err:
        next(it)
    assert str(err.value).startswith(f"{path}: /imu2 at log time {h.T0 + 1} ns: cannot decode "
                                     "sensor_msgs/msg/Imu message: ")
    rec = LogReader(path, recover=True)
    assert [t for t, _ in rec.messages()] == ["/imu", "/imu3"]
    assert rec.skipped_messages == 1 and "skipped 1 undecodable" in rec.recovery_note


def test_unknown_and_mismatched_schemas(tmp_path, h, caplog) -> None:
    path = tmp_path / "schemas.mcap"
    imu = S.ros2_msgdef(S.IMU)
    odd = imu.replace("float64[9] orientation_covariance", "float32[9] orientation_covariance")
    _file_with_channels(path, h, [("/imu", S.IMU, imu, good_imu(h)),
                                  ("/thing", "my_pkg/msg/Thing", "int32 a\n", b"\0\1\0\0" * 2),
                                  ("/odd_imu", S.IMU, odd, good_imu(h, 2))])
    reader = LogReader(path)
    with pytest.raises(SchemaError, match=r"topic /thing: unknown schema 'my_pkg/msg/Thing'"):
        reader.messages(["/imu", "/thing"])
    with pytest.raises(SchemaError, match=r"topic /odd_imu: schema sensor_msgs/msg/Imu differs "
                                          "from the standard ROS 2 definition"):
        reader.messages(["/odd_imu"])
    assert [t for t, _ in reader.messages(["/imu"])] == ["/imu"]  # others not decoded
    with pytest.raises(SchemaError, match="/odd_imu"):
        reader.messages()  # all topics: a standard name with another layout is never skipped


def test_unknown_schema_skipped_with_warning_when_reading_everything(tmp_path, h,
                                                                     caplog) -> None:
    path = tmp_path / "unknown.mcap"
    _file_with_channels(path, h, [("/imu", S.IMU, S.ros2_msgdef(S.IMU), good_imu(h)),
                                  ("/thing", "my_pkg/msg/Thing", "int32 a\n", b"\0\1\0\0" * 2)])
    with caplog.at_level(logging.WARNING):
        assert [t for t, _ in LogReader(path).messages()] == ["/imu"]
    assert "not decoding topics with unknown schemas: /thing (my_pkg/msg/Thing)" in caplog.text


def test_keyboard_interrupt_leaves_a_valid_final_file(tmp_path, h) -> None:
    path = tmp_path / "interrupted.mcap"
    with pytest.raises(KeyboardInterrupt):
        with LogWriter(path, chunk_size=4096) as w:
            for i in range(300):
                w.write_imu(h.TOPIC_IMU, ImuSample(h.T0 + i, np.zeros(3), np.ones(3)), 0.0, 0.0)
            raise KeyboardInterrupt
    assert path.exists() and not w.partial_path.exists()
    reader = LogReader(path)  # finished: summary, footer, indexes
    assert [r.stamp_ns for _t, r in reader.messages()] == [h.T0 + i for i in range(300)]
    info = reader.summary()
    assert info.complete is False
    assert info.metadata["da4ad.log"] == {"complete": "false", "messages": "300",
                                          "reason": "KeyboardInterrupt"}


def test_sigint_during_a_write_is_deferred_until_it_is_done(tmp_path, h) -> None:
    """A real SIGINT landing inside a write: the message is completed, then Ctrl-C acts."""
    path = tmp_path / "sigint.mcap"
    before = signal.getsignal(signal.SIGINT)
    done = []
    with pytest.raises(KeyboardInterrupt):
        with LogWriter(path) as w:
            w.write_imu(h.TOPIC_IMU, ImuSample(h.T0, np.zeros(3), np.ones(3)), 0.0, 0.0)
            real_add = w._writer.add_message

            def add_with_sigint(*args, **kwargs):
                os.kill(os.getpid(), signal.SIGINT)  # arrives mid-write
                for _ in range(1000):  # Python runs the handler at the next bytecode checks
                    pass
                real_add(*args, **kwargs)
                done.append(True)

            w._writer.add_message = add_with_sigint
            w.write_imu(h.TOPIC_IMU, ImuSample(h.T0 + 1, np.zeros(3), np.ones(3)), 0.0, 0.0)
            w._writer.add_message = real_add
            w.write_imu(h.TOPIC_IMU, ImuSample(h.T0 + 2, np.zeros(3), np.ones(3)), 0.0, 0.0)
    assert done == [True]
    assert signal.getsignal(signal.SIGINT) is before  # handler restored
    stamps = [r.stamp_ns for _t, r in LogReader(path).messages()]
    assert stamps == [h.T0, h.T0 + 1]  # the interrupted write completed; nothing after it


def test_other_exceptions_finish_the_file_too(tmp_path, h) -> None:
    path = tmp_path / "error.mcap"
    with pytest.raises(RuntimeError, match="boom"):
        with LogWriter(path) as w:
            w.write_imu(h.TOPIC_IMU, ImuSample(h.T0, np.zeros(3), np.ones(3)), 0.0, 0.0)
            raise RuntimeError("boom")
    info = LogReader(path).summary()
    assert info.message_count == 1 and info.metadata["da4ad.log"]["reason"] == "RuntimeError"
    with pytest.raises(LogError, match="after the log was closed"):
        w.write_imu(h.TOPIC_IMU, ImuSample(h.T0, np.zeros(3), np.ones(3)), 0.0, 0.0)


def test_bad_messages_can_be_reported_and_the_stream_goes_on(tmp_path, h) -> None:
    path = tmp_path / "garbage_report.mcap"
    rng = np.random.default_rng(6)
    imu = S.ros2_msgdef(S.IMU)
    _file_with_channels(path, h, [("/imu", S.IMU, imu, good_imu(h)),
                                  ("/imu2", S.IMU, imu, rng.bytes(37)),
                                  ("/imu3", S.IMU, imu, good_imu(h, 2))])
    reader = LogReader(path, bad_messages="report")
    out = list(reader.messages())
    assert [t for t, _ in out] == ["/imu", "/imu2", "/imu3"]
    failure = out[1][1]
    assert isinstance(failure, DecodeFailure)
    assert failure.stamp_ns == h.T0 + 1 and failure.topic == "/imu2" and failure.reason
    assert reader.skipped_messages == 1
    skipping = LogReader(path, bad_messages="skip")
    assert [t for t, _ in skipping.messages()] == ["/imu", "/imu3"]
    with pytest.raises(ValueError, match="bad_messages"):
        LogReader(path, bad_messages="ignore")


# --------------------------------------------------------------------------- the faults API

def test_damage_records_are_json_ready_one_line_and_name_what_was_lost(tmp_path, h) -> None:
    import json

    path, samples, table = imu_file(tmp_path, h)
    offset, length, n = table[5]
    data = bytearray(path.read_bytes())
    data[offset:offset + length] = bytes(length)
    bad = tmp_path / "zeroed.mcap"
    bad.write_bytes(bytes(data))
    rec = LogReader(bad, recover=True)
    assert len(list(rec.messages())) == N - n
    (d,) = rec.faults
    before = sum(k for _o, _l, k in table[:5])
    first, last = samples[before].stamp_ns, samples[before + n - 1].stamp_ns
    assert (d.start_ns, d.end_ns, d.lost_s) == (first, last, (last - first) / 1e9)
    assert d.lost_by_topic == {h.TOPIC_IMU: n} and d.messages_lost == n and d.loses_data
    assert json.loads(json.dumps(d.as_dict())) == d.as_dict()
    assert d.as_dict()["offset"] == offset and d.as_dict()["kind"] == "gap"
    assert "\n" not in d.describe() and d.describe().startswith(d.reason)
    assert f"{n} messages lost ({h.TOPIC_IMU} {n})" in d.describe()


def test_a_log_error_leaves_its_damage_in_faults(tmp_path, h) -> None:
    """Normal mode: the damage a LogError was raised for is in ``faults`` too (what a replay
    that stops on it puts in its metrics)."""
    path, _samples, table = imu_file(tmp_path, h)
    offset, length, n = table[3]
    data = bytearray(path.read_bytes())
    data[offset + length // 2] ^= 0x04
    bad = tmp_path / "flip.mcap"
    bad.write_bytes(bytes(data))
    reader = LogReader(bad)
    assert reader.faults == []
    with pytest.raises(LogError, match=f"corrupt chunk at byte {offset}: "):
        list(reader.messages())
    (d,) = reader.faults
    assert (d.kind, d.offset, d.end, d.messages_lost) == ("chunk", offset, offset + length, n)


def test_verify_on_an_intact_file(tmp_path, h) -> None:
    path, _samples, _table = imu_file(tmp_path, h)
    reader = LogReader(path)
    assert reader.verify() == []
    info = reader.summary(verify=True)
    assert info.verified and info.complete is True and info.faults == ()
    assert "complete: yes\n" in format_info(info) + "\n"
    assert "complete: yes (chunk CRCs not checked)" in format_info(LogReader(path).summary())


def test_a_chunk_header_that_disagrees_with_its_index(tmp_path, h) -> None:
    """A flipped bit in a chunk header's start time: the data (CRC) is intact. Normal mode
    refuses the file at open; recover keeps every message and calls the damage harmless."""
    path, _samples, table = imu_file(tmp_path, h)
    offset = table[4][0]
    data = bytearray(path.read_bytes())
    data[offset + 9 + 2] ^= 0x01  # message_start_time, third byte
    bad = tmp_path / "header.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(LogError, match=f"corrupt chunk at byte {offset}: its message start time "
                                       r"is \d+, the chunk index says \d+"):
        LogReader(bad)
    rec = LogReader(bad, recover=True)
    assert len(list(rec.messages())) == N
    index, data_crc = rec.faults  # the header is outside the chunk CRC, inside the data CRC
    assert index.kind == "index" and index.reason.endswith("intact and was read")
    assert data_crc.kind == "data-crc" and data_crc.messages_lost == 0
    assert not index.loses_data and not data_crc.loses_data
    assert rec.recovery_note.endswith("file intact")


def test_resync_on_chunks_without_crc(tmp_path, h) -> None:
    """A writer without CRCs: after a destroyed chunk header the next chunk is trusted only
    because its records are well formed and their log times lie in its stated span."""
    path = tmp_path / "nocrc.mcap"
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=2048, enable_crcs=False)
        w.start(profile="ros2", library="test")
        sid = w.register_schema(S.IMU, "ros2msg", S.ros2_msgdef(S.IMU).encode())
        cid = w.register_channel(h.TOPIC_IMU, "cdr", sid)
        for i in range(300):
            w.add_message(cid, h.T0 + i * 5_000_000, good_imu(h, i * 5_000_000),
                          h.T0 + i * 5_000_000)
        w.finish()
    table = h.chunk_table(path)
    offset, _length, n = table[4]
    data = bytearray(path.read_bytes())
    data[offset:offset + 9] = b"\xff" * 9  # opcode and length gone
    bad = tmp_path / "nocrc_bad.mcap"
    bad.write_bytes(bytes(data))
    rec = LogReader(bad, recover=True)
    assert len(list(rec.messages())) == 300 - n
    (d,) = rec.faults
    assert (d.offset, d.end, d.messages_lost) == (offset, table[5][0], n)
