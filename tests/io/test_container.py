"""The container layer on mcap: faults beyond the basic ones in test_faults, index pruning, and
that no exception of mcap, struct, zstandard or lz4 ever leaks past LogReader."""

from __future__ import annotations

import numpy as np
import pytest

from da4ad.io.errors import LogError
from da4ad.io.reader import LogReader

N = 600


def _flip(path, out, offset: int, mask: int = 0x10):
    data = bytearray(path.read_bytes())
    data[offset] ^= mask
    out.write_bytes(bytes(data))
    return out


def test_lz4_chunk_damage_is_named(tmp_path, h) -> None:
    path = tmp_path / "lz4.mcap"
    h.write_imu_log(path, N, compression="lz4")
    table = h.chunk_table(path)
    offset, length, _n = table[3]
    bad = _flip(path, tmp_path / "bad_lz4.mcap", offset + length - 40)
    kept = sum(n for _o, _l, n in table[:3])
    it = LogReader(bad).messages()
    assert len([next(it) for _ in range(kept)]) == kept
    with pytest.raises(LogError) as err:
        next(it)
    assert str(err.value).startswith(f"{bad}: corrupt chunk at byte {offset}: chunk ")
    rec = LogReader(bad, recover=True)  # every chunk but the damaged one is salvaged
    assert len(list(rec.messages())) == rec.recovered_messages == N - _n
    assert rec.recovery_note.startswith(f"kept {N - _n} messages, skipped bytes {offset}.."
                                        f"{offset + length}: corrupt chunk at byte {offset}: "
                                        "chunk ")


def test_queries_read_only_the_chunks_they_need(tmp_path, h) -> None:
    """A damaged chunk outside a query's time window is never read (the index prunes it)."""
    path = tmp_path / "imu.mcap"
    samples = h.write_imu_log(path, N)
    table = h.chunk_table(path)
    k = 6
    offset, length, _n = table[k]
    bad = _flip(path, tmp_path / "bad.mcap", offset + length - 40)
    before = sum(n for _o, _l, n in table[:k])
    reader = LogReader(bad)
    end = samples[before - 1].stamp_ns + 1  # the window ends inside chunk k - 1
    got = [r.stamp_ns for _t, r in reader.messages(h.TOPIC_IMU, samples[5].stamp_ns, end)]
    assert got == [s.stamp_ns for s in samples[5:before]]
    after = sum(n for _o, _l, n in table[:k + 1])
    tail = [r.stamp_ns for _t, r in reader.messages(None, samples[after].stamp_ns)]
    assert tail == [s.stamp_ns for s in samples[after:]]
    with pytest.raises(LogError, match=f"corrupt chunk at byte {offset}: chunk "):
        list(reader.messages(None, samples[before].stamp_ns))


def test_bytes_after_the_closing_magic(tmp_path, h) -> None:
    path = tmp_path / "imu.mcap"
    h.write_imu_log(path, N)
    bad = tmp_path / "trailing.mcap"
    bad.write_bytes(path.read_bytes() + b"\0\0\0")
    footer_at = path.stat().st_size - 8 - 29
    with pytest.raises(LogError, match=f"trailing.mcap: corrupt MCAP: a footer at byte "
                                       f"{footer_at} is not at the end of the file"):
        LogReader(bad)
    rec = LogReader(bad, recover=True)
    assert len(list(rec.messages())) == N and rec.recovery_note.endswith("file intact")


def test_file_cut_inside_a_record_header(tmp_path, h) -> None:
    path = tmp_path / "imu.mcap"
    h.write_imu_log(path, N)
    table = h.chunk_table(path)
    offset = table[2][0]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[:offset + 5])
    with pytest.raises(LogError, match=f"truncated MCAP: the file ends at byte {offset + 5} "
                                       f"inside the record header at byte {offset}"):
        LogReader(cut)
    rec = LogReader(cut, recover=True)
    kept = table[0][2] + table[1][2]
    assert len(list(rec.messages())) == kept
    assert rec.recovery_note.startswith(f"kept {kept} messages, stopped at byte {offset}: "
                                        "truncated")


def test_damage_outside_the_chunks_fails_the_data_section_crc(tmp_path, h) -> None:
    """A flipped byte in a message index (between chunks): every chunk is intact and kept, the
    data-section CRC reports the damage."""
    from mcap.reader import make_reader

    path = tmp_path / "imu.mcap"
    h.write_imu_log(path, N)
    with open(path, "rb") as f:
        first = min(make_reader(f).get_summary().chunk_indexes,
                    key=lambda c: c.chunk_start_offset)
    index_at = next(iter(first.message_index_offsets.values()))
    bad = _flip(path, tmp_path / "index.mcap", index_at + 9 + 6 + 16 + 3)  # an entry's time
    rec = LogReader(bad, recover=True)
    assert len(list(rec.messages())) == N
    assert "the data section fails its CRC check (damage outside the chunks)" in \
        rec.recovery_note


def test_no_library_exception_leaks(tmp_path, h) -> None:
    """Random byte flips and cuts anywhere in a file: opening, reading and summarizing raise
    LogError with one line naming the file, or nothing; recover mode never raises past open."""
    path = tmp_path / "imu.mcap"
    h.write_imu_log(path, 200, chunk_size=2048)
    data = path.read_bytes()
    rng = np.random.default_rng(11)
    cases = [("flip", int(i), int(m)) for i, m in zip(rng.integers(0, len(data), 40),
                                                      rng.integers(1, 256, 40))]
    cases += [("cut", int(i), 0) for i in rng.integers(9, len(data), 15)]
    raised = 0
    for kind, at, mask in cases:
        bad = tmp_path / f"{kind}_{at}_{mask}.mcap"
        if kind == "flip":
            b = bytearray(data)
            b[at] ^= mask
            bad.write_bytes(bytes(b))
        else:
            bad.write_bytes(data[:at])
        try:
            reader = LogReader(bad)
            list(reader.messages())
            reader.summary()
        except LogError as err:
            raised += 1
            assert str(err).startswith(f"{bad}: ") and "\n" not in str(err), str(err)
        try:
            rec = LogReader(bad, recover=True)
        except LogError as err:
            assert str(err).startswith(f"{bad}: ") and "\n" not in str(err), str(err)
            continue
        got = list(rec.messages())
        assert rec.recovered_messages == len(got) <= 200
        assert rec.recovery_note.startswith(f"kept {len(got)} messages")
        assert rec.summary().message_count >= len(got)
    assert raised >= 15  # every cut at least is a LogError
