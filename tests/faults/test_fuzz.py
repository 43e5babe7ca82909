"""Property-based fuzzing of the config loader and the map opener: whatever bytes they are
given, they return a value or raise the project's own error (ConfigError, MapError) with a
one-line message, and they never hang (each example has a deadline)."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from da4ad.io.config import StrictModel, load_config, read_yaml
from da4ad.io.errors import ConfigError, MapError
from da4ad.replay_config import ReplayConfig
from da4ad.visual_meas.mapdb import MapDB, MapKeypoints

from da4ad.io.records import CameraInfo

FUZZ = settings(max_examples=80, deadline=3000, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


class Small(StrictModel):
    name: str = "x"
    gain: float = 1.0
    cameras: list[str] = ["front"]


def _write(tmp: Path, data: bytes) -> Path:
    path = tmp / "fuzz.yaml"
    path.write_bytes(data)
    return path


def _config_outcome(path: Path) -> None:
    """Load ``path`` every way a config is loaded; only ConfigError may come out, on one line."""
    for load in (lambda: read_yaml(path), lambda: load_config(Small, path),
                 lambda: load_config(ReplayConfig, path, allow_empty=True)):
        try:
            load()
        except ConfigError as err:
            assert str(path) in str(err) and "\n" not in str(err), str(err)


# YAML's punctuation, so that random text reaches anchors, aliases, flow and block collections,
# tags, merges and odd scalars, not only plain strings
YAML_ALPHABET = list("&*[]{}:,-?|>!'\"#%@`<=~ \n\t") + list("abcxyz019._") + ["\u00e9", "\x00", "\ufeff"]
YAML_TOKENS = ["&a ", "&b ", "*a", "*b", "<<: ", "[", "]", "{", "}", ": ", ", ", "\n", "  ", "- ", "!!str ",
               "!!binary ", "!!python/object:os.system ", "cameras: ", "gain: ", "name: ", "2026-13-45",
               "1e400", ".nan", "9" * 30, "? ", "---\n", "...\n", "'", '"', "|\n", "#", "&c [*a, *a, *a]"]


@FUZZ
@given(st.binary(max_size=400))
def test_config_loader_on_random_bytes(tmp_path, data):
    _config_outcome(_write(tmp_path, data))


@FUZZ
@given(st.text(alphabet=st.sampled_from(YAML_ALPHABET), max_size=300))
def test_config_loader_on_random_yaml_characters(tmp_path, text):
    _config_outcome(_write(tmp_path, text.encode("utf-8", "surrogatepass")))


@FUZZ
@given(st.lists(st.sampled_from(YAML_TOKENS), max_size=60))
def test_config_loader_on_yaml_token_soup(tmp_path, tokens):
    _config_outcome(_write(tmp_path, "".join(tokens).encode()))


@FUZZ
@given(st.integers(1, 12), st.integers(1, 12), st.booleans())
def test_alias_bombs_of_any_shape_are_refused_quickly(tmp_path, levels, fanout, mapping):
    """Nested aliases, as sequences or mappings: a document that stands for more values than the
    limit is a ConfigError; a small one loads."""
    lines = ["l0: &l0 [x]"]
    for i in range(1, levels + 1):
        items = [f"*l{i - 1}"] * fanout
        body = "{" + ", ".join(f"k{j}: {a}" for j, a in enumerate(items)) + "}" if mapping else "[" + ", ".join(items) + "]"
        lines.append(f"l{i}: &l{i} {body}")
    path = _write(tmp_path, ("\n".join(lines) + "\n").encode())
    expanded = sum(fanout ** i for i in range(levels + 1))  # lists of lists: at least this many values
    try:
        read_yaml(path)
        assert expanded <= 300_000  # loaded only when the expansion is modest
    except ConfigError as err:
        assert "alias bomb" in str(err) and expanded > 10_000


# ---- the map opener ------------------------------------------------------------------------------

def _camera() -> CameraInfo:
    K = np.array([[96.0, 0.0, 63.5], [0.0, 96.0, 31.5], [0.0, 0.0, 1.0]])
    T = np.eye(4)
    T[:3, :3] = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    return CameraInfo("front", 128, 64, K, T)


def _read_all(path: Path) -> list:
    with MapDB.open(path) as db:
        out: list = [db.meta, len(db)]
        for fid in db.frame_ids():
            f = db.frame(fid)
            out.append((f.T_world_body.tobytes(), {s: (k.points_world.tobytes(), k.descriptors.tobytes(),
                                                       k.weights.tobytes()) for s, k in f.keypoints.items()}))
        out.append([f.id for f in db.nearest_frames(10.0, 0.0, k=4)])
        out.append(db.stats().frames)
    return out


@pytest.fixture(scope="module")
def small_map(tmp_path_factory) -> tuple[bytes, list]:
    path = tmp_path_factory.mktemp("fuzzmap") / "m.db"
    rng = np.random.default_rng(7)
    with MapDB.create(path, {"label": "fuzz"}) as db:
        for i in range(8):
            T = np.eye(4)
            T[:3, 3] = [3.0 * i, 0.0, 0.0]
            db.add_frame(i, T, [_camera()], {s: MapKeypoints(rng.normal(size=(24, 3)) + T[:3, 3],
                                                             rng.normal(size=(24, 8)).astype(np.float32),
                                                             rng.uniform(size=24).astype(np.float32))
                                             for s in (2, 4, 8)})
    return path.read_bytes(), _read_all(path)


def _map_outcome(path: Path, expected: list | None) -> None:
    try:
        got = _read_all(path)
    except MapError as err:
        assert str(path) in str(err) and "\n" not in str(err), str(err)
        return
    if expected is not None:
        assert got == expected  # opened: then exactly the map's content, never silently other data


damage = st.one_of(
    st.tuples(st.just("flip"), st.lists(st.tuples(st.integers(0, 10**9), st.integers(1, 255)), min_size=1, max_size=40)),
    # the first pages: the schema (sqlite_master), meta, cameras: text values a flip makes invalid UTF-8
    st.tuples(st.just("flip"), st.lists(st.tuples(st.integers(0, 3 * 4096), st.integers(1, 255)), min_size=1, max_size=8)),
    st.tuples(st.just("zero"), st.tuples(st.integers(0, 10**9), st.integers(1, 20000))),
    st.tuples(st.just("cut"), st.integers(0, 10**9)),
    # inside a stored text (a table name, a camera name, a meta key or value): invalid UTF-8
    st.tuples(st.just("text"), st.tuples(st.integers(0, 10**6), st.sampled_from([0x80, 0xC3, 0xFF]))),
)
TEXTS = [b"front", b"camera_front", b"label", b"fuzz", b"descriptor_dim", b"spatial_index", b"keypoints",
         b"frames", b"meta", b"cameras"]


def _find_all(data: bytes, needle: bytes) -> list[int]:
    out, i = [], data.find(needle)
    while i >= 0:
        out.append(i + len(needle) // 2)
        i = data.find(needle, i + 1)
    return out


@FUZZ
@given(damage)
def test_map_opener_on_damaged_maps(tmp_path, small_map, change):
    clean, expected = small_map
    data = bytearray(clean)
    kind, what = change
    if kind == "flip":
        for at, mask in what:
            data[at % len(data)] ^= mask
    elif kind == "text":
        spots = [i for t in TEXTS for i in _find_all(clean, t)]
        data[spots[what[0] % len(spots)]] = what[1]
    elif kind == "zero":
        start = what[0] % len(data)
        data[start:start + what[1]] = bytes(len(data[start:start + what[1]]))
    else:
        data = data[:what % len(data)]
    path = tmp_path / "damaged.db"
    path.write_bytes(bytes(data))
    _map_outcome(path, expected)


@FUZZ
@given(st.binary(max_size=3000), st.booleans())
def test_map_opener_on_random_files(tmp_path, data, sqlite_header):
    path = tmp_path / "random.db"
    path.write_bytes((b"SQLite format 3\x00" if sqlite_header else b"") + data)
    _map_outcome(path, None)


@FUZZ
@given(st.lists(st.sampled_from(["DROP TABLE keypoints", "DROP TABLE frame_checksums", "DELETE FROM schema_version",
                                 "UPDATE schema_version SET version = 'x'", "UPDATE meta SET value = '{'",
                                 "UPDATE meta SET value = '3.5' WHERE key = 'descriptor_dim'",
                                 "UPDATE keypoints SET points = x'00'", "UPDATE keypoints SET count = 'n'",
                                 "UPDATE frames SET pose = 5", "UPDATE cameras SET K = NULL",
                                 "DELETE FROM frame_cameras", "UPDATE frame_checksums SET crc32 = crc32 + 1",
                                 "ALTER TABLE frames ADD COLUMN extra", "DELETE FROM frames_rtree"]),
                min_size=1, max_size=3))
def test_map_opener_on_edited_maps(tmp_path, small_map, statements):
    """Valid SQLite files that are not the map any more (edited by hand or another tool)."""
    path = tmp_path / "edited.db"
    path.write_bytes(small_map[0])
    con = sqlite3.connect(path)
    for sql in statements:
        try:
            con.execute(sql)
        except sqlite3.Error:
            pass  # e.g. a table dropped by an earlier statement
    con.commit()
    con.close()
    _map_outcome(path, None)
