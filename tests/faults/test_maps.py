"""Faulty maps: odd characters in the path, a missing file, flipped bytes and zeroed stretches.
Every outcome is either the map's exact content or a one-line MapError naming the file; never an
sqlite3 exception, never a file created by opening."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import numpy as np
import pytest

from da4ad.io.errors import MapError
from da4ad.io.records import CameraInfo
from da4ad.visual_meas.baseline import SiftBaseline, SiftMapFrame
from da4ad.visual_meas.mapdb import MapDB, MapKeypoints, sqlite_uri

DIM = 8
SCALES = (2, 4, 8)


def camera(name: str = "front") -> CameraInfo:
    K = np.array([[96.0, 0.0, 63.5], [0.0, 96.0, 31.5], [0.0, 0.0, 1.0]])
    T = np.eye(4)
    T[:3, :3] = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    T[:3, 3] = [1.5, 0.0, 1.4]
    return CameraInfo(name, 128, 64, K, T)


def make_map(path: Path, frames: int = 40, keypoints: int = 96, seed: int = 0, label: str = "",
             sift: bool = False) -> Path:
    """A map of ``frames`` frames 3 m apart along x, each with keypoints at three scales."""
    rng = np.random.default_rng(seed)
    with MapDB.create(path, {"label": label}) as db:
        for i in range(frames):
            T = np.eye(4)
            T[:3, 3] = [3.0 * i, 0.1 * i, 0.0]
            kps = {s: MapKeypoints(rng.normal(size=(keypoints, 3)) * 5 + T[:3, 3],
                                   rng.normal(size=(keypoints, DIM)).astype(np.float32),
                                   rng.uniform(size=keypoints).astype(np.float32)) for s in SCALES}
            db.add_frame(1000 + i, T, [camera()], kps)
    if sift:
        base = SiftBaseline()
        for i in range(frames):
            base.add(SiftMapFrame(i + 1, np.array([3.0 * i, 0.1 * i, 0.0]),
                                  rng.normal(size=(20, 3)).astype(np.float32),
                                  rng.integers(0, 255, (20, 128), dtype=np.uint8)))
        base.save(path)
    return path


def read_everything(path: Path) -> dict:
    """Everything a localizer reads from a map: meta, every frame, nearest-frame queries, stats."""
    out: dict = {}
    with MapDB.open(path) as db:
        out["meta"] = db.meta
        out["len"] = len(db)
        for fid in db.frame_ids():
            f = db.frame(fid)
            out[fid] = (f.stamp_ns, f.T_world_body.tobytes(), [(c.name, c.width, c.height, c.K.tobytes())
                                                                for c in f.cameras],
                        {s: (k.points_world.tobytes(), k.descriptors.tobytes(), k.weights.tobytes())
                         for s, k in f.keypoints.items()})
        out["nearest"] = [[f.id for f in db.nearest_frames(x, 0.0, k=3)] for x in np.linspace(-5, 125, 14)]
        out["stats"] = db.stats().frames
    return out


def one_line_map_error(fn, *args) -> str:
    with pytest.raises(MapError) as info:
        fn(*args)
    msg = str(info.value)
    assert "\n" not in msg, msg
    return msg


@pytest.fixture(scope="module")
def clean(tmp_path_factory) -> tuple[Path, dict]:
    path = make_map(tmp_path_factory.mktemp("maps") / "clean.db", sift=True)
    return path, read_everything(path)


def test_percent_in_the_path_opens_exactly_that_file(tmp_path):
    make_map(tmp_path / "mapA.db", frames=3, label="A")
    make_map(tmp_path / "map%41.db", frames=3, label="percent")
    with MapDB.open(tmp_path / "map%41.db") as db:
        assert db.meta["label"] == "percent"
    assert SiftBaseline is not None


@pytest.mark.parametrize("name", ["map#1.db", "map?mode=rwc.db", "a b&c=d;é.db"])
def test_uri_characters_open_that_file_read_only(tmp_path, name):
    path = make_map(tmp_path / name, frames=3, label=name)
    before = sorted(p.name for p in tmp_path.iterdir())
    with MapDB.open(path) as db:
        assert db.meta["label"] == name and len(db) == 3
        with pytest.raises(sqlite3.OperationalError, match="readonly"):  # SQLite itself refuses writes
            db._con.execute("INSERT INTO meta (key, value) VALUES ('x', '1')")
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # nothing created (no "map" file)
    assert sqlite_uri(path).startswith("file:///") and "#" not in sqlite_uri(path)


def test_missing_map_is_one_line_and_creates_nothing(tmp_path):
    for name in ["missing.db", "map#1.db", "map%41.db"]:
        msg = one_line_map_error(MapDB.open, tmp_path / name)
        assert str(tmp_path / name) in msg and "not found" in msg
        assert "no such map file" in one_line_map_error(SiftBaseline.load, tmp_path / name)
    assert list(tmp_path.iterdir()) == []


def test_not_a_map(tmp_path):
    con = sqlite3.connect(tmp_path / "other.db")
    con.execute("CREATE TABLE t (a)")
    con.close()
    assert "other.db: not a DA4AD map database" in one_line_map_error(MapDB.open, tmp_path / "other.db")
    path = make_map(tmp_path / "partial.db", frames=2)
    con = sqlite3.connect(path)
    con.execute("DROP TABLE keypoints")
    con.close()
    assert "table keypoints missing" in one_line_map_error(MapDB.open, path)


def detected_or_same(bad: Path, expected: dict) -> None:
    """Reading a damaged map either fails with a one-line MapError naming it, or returns exactly
    the clean map's content."""
    try:
        got = read_everything(bad)
    except MapError as err:
        assert str(bad) in str(err) and "\n" not in str(err)
        return
    assert got == expected


def _damaged(clean: Path, dst: Path, edit) -> Path:
    data = bytearray(clean.read_bytes())
    edit(data)
    dst.write_bytes(bytes(data))
    return dst


@pytest.mark.parametrize("seed", range(12))
def test_flipped_bytes_are_detected_or_harmless(clean, tmp_path, seed):
    """300 bytes flipped at random positions: a one-line MapError naming the file, or (flips in
    unused space) exactly the clean map's content; never silently different data."""
    path, expected = clean
    rng = np.random.default_rng(seed)

    def flip(data: bytearray) -> None:
        for i in rng.choice(len(data), 300, replace=False):
            data[i] ^= int(rng.integers(1, 256))

    bad = _damaged(path, tmp_path / "flipped.db", flip)
    detected_or_same(bad, expected)


@pytest.mark.parametrize("start_frac, length", [(0.5, 8192), (0.3, 1000), (0.7, 4096), (0.05, 4096)])
def test_zeroed_stretch_is_detected(clean, tmp_path, start_frac, length):
    path, _ = clean
    size = path.stat().st_size

    def zero(data: bytearray) -> None:
        start = int(start_frac * size)
        data[start:start + length] = bytes(length)

    bad = _damaged(path, tmp_path / "zeroed.db", zero)
    msg = one_line_map_error(read_everything, bad)
    assert str(bad) in msg and "damaged" in msg


def test_flip_inside_a_descriptor_blob_is_caught_by_the_frame_checksum(clean, tmp_path):
    """A flip SQLite cannot see (inside a blob's bytes) changes a descriptor: the frame's CRC."""
    path, _ = clean
    with MapDB.open(path) as db:
        blob = db._con.execute("SELECT descriptors FROM keypoints WHERE frame_id = 7 AND scale = 4").fetchone()[0]
    data = path.read_bytes()
    at = data.index(blob[:64]) + 10
    bad = _damaged(path, tmp_path / "blob.db", lambda d: d.__setitem__(at, d[at] ^ 0x10))
    with MapDB.open(bad) as db:  # the file's structure is intact
        db.frame(6)
        msg = one_line_map_error(db.frame, 7)
    assert "blob.db: frame 7: content checksum mismatch" in msg


@pytest.mark.parametrize("seed", range(6))
def test_sift_baseline_on_a_damaged_map(clean, tmp_path, seed):
    path, _ = clean
    rng = np.random.default_rng(100 + seed)

    def flip(data: bytearray) -> None:
        for i in rng.choice(len(data), 300, replace=False):
            data[i] ^= 0xFF

    bad = _damaged(path, tmp_path / "sift.db", flip)
    try:
        base = SiftBaseline.load(bad)
    except MapError as err:
        assert str(bad) in str(err) and "\n" not in str(err)
        return
    assert len(base.frames) == 40


def test_maps_written_before_checksums_still_open(tmp_path):
    path = make_map(tmp_path / "old.db", frames=3)
    con = sqlite3.connect(path)
    con.execute("DROP TABLE frame_checksums")
    con.close()
    with MapDB.open(path) as db:
        assert len(db.frame(1).keypoints) == 3


@pytest.mark.parametrize("seed", range(40))
def test_one_flipped_byte_is_detected_or_harmless(clean, tmp_path, seed):
    """One flip is the hardest case for SQLite's own checks (a value inside a record changes, the
    structure stays valid): the frame checksum must catch every flip that changes what is read."""
    path, expected = clean
    rng = np.random.default_rng(1000 + seed)
    at = int(rng.integers(0, path.stat().st_size))
    bad = _damaged(path, tmp_path / "one.db", lambda d: d.__setitem__(at, d[at] ^ int(rng.integers(1, 256))))
    detected_or_same(bad, expected)
