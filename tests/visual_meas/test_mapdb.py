"""Map database: round trip, nearest-frame queries (R-tree and B-tree fallback), version and
file errors, size report."""

import math
import sqlite3
from pathlib import Path

import numpy as np
import pytest

from da4ad.io.errors import InputError, MapError
from da4ad.visual_meas.mapdb import SCHEMA_VERSION, MapDB, MapKeypoints, rtree_available
from vm_synthetic import camera, pose


def _keypoints(rng: np.random.Generator, T: np.ndarray, n_cams: int, per_scale=(64, 48, 32)) -> dict:
    out = {}
    for s, n in zip((8, 4, 2), per_scale):
        out[s] = MapKeypoints(rng.uniform(-30, 30, (n, 3)) + T[:3, 3], rng.normal(size=(n, 8)).astype(np.float32),
                              rng.uniform(size=n).astype(np.float32), rng.integers(0, n_cams, n))
    return out


def _grid_map(path: Path, use_rtree: bool | None = None, spacing: float = 3.0) -> list[tuple[int, np.ndarray]]:
    rng = np.random.default_rng(0)
    frames = []
    with MapDB.create(path, {"route_length_m": 300.0}, use_rtree=use_rtree) as db:
        for i in range(100):
            yaw = 0.0 if i % 2 == 0 else math.pi  # two driving directions
            T = pose(spacing * (i % 50), 10.0 * (i // 50), 0.2, yaw)
            frames.append((db.add_frame(i * 100_000_000, T, [camera()], _keypoints(rng, T, 1, (8, 8, 8))), T))
    return frames


def test_rtree_is_available_here() -> None:
    assert rtree_available()


def test_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    cams = [camera("front"), camera("left", 60.0)]
    T = pose(1.0e4, -2.5e3, 12.0, 0.4, 0.01, -0.02)  # large ENU coordinates on purpose
    kps = _keypoints(rng, T, 2)
    with MapDB.create(tmp_path / "m.db", {"route_length_m": 1500.0, "weights": "lfe-v1"}) as db:
        fid = db.add_frame(123_456_789_012, T, cams, kps)
        fid2 = db.add_frame(223_456_789_012, pose(1.0e4 + 3, -2.5e3, 12.0, 0.4), cams, _keypoints(rng, T, 2))
    with MapDB.open(tmp_path / "m.db") as db:
        assert len(db) == 2 and db.frame_ids() == [fid, fid2]
        assert db.meta["weights"] == "lfe-v1" and db.meta["descriptor_dim"] == 8
        f = db.frame(fid)
        assert db._con.execute("SELECT count(*) FROM cameras").fetchone()[0] == 2  # stored once each
    assert f.stamp_ns == 123_456_789_012
    np.testing.assert_array_equal(f.T_world_body, T)
    assert [c.name for c in f.cameras] == ["front", "left"]
    for a, b in zip(f.cameras, cams):
        np.testing.assert_array_equal(a.K, b.K)
        np.testing.assert_array_equal(a.T_body_camera, b.T_body_camera)
        assert (a.width, a.height, a.frame_id) == (b.width, b.height, b.frame_id)
    assert sorted(f.keypoints) == [2, 4, 8]
    for s, kp in kps.items():
        got = f.keypoints[s]
        order = np.argsort(kp.camera_index, kind="stable")  # stored grouped by camera
        np.testing.assert_array_equal(got.camera_index, kp.camera_index[order])
        # float32 offsets from the frame position: sub-millimetre even 10 km from the datum
        np.testing.assert_allclose(got.points_world, kp.points_world[order], atol=5e-6, rtol=0)
        np.testing.assert_allclose(got.descriptors, kp.descriptors[order], atol=2e-3, rtol=1e-3)  # float16
        np.testing.assert_allclose(got.weights, kp.weights[order], atol=5e-4)
        assert got.descriptors.dtype == np.float32 and got.points_world.dtype == np.float64


def test_nearest_frames_match_brute_force(tmp_path: Path) -> None:
    frames = _grid_map(tmp_path / "m.db")
    pos = np.array([T[:2, 3] for _, T in frames])
    ids = np.array([fid for fid, _ in frames])
    yaws = np.array([math.atan2(T[1, 0], T[0, 0]) for _, T in frames])
    rng = np.random.default_rng(2)
    with MapDB.open(tmp_path / "m.db") as db:
        assert db.stats().spatial_index == "rtree"
        for _ in range(20):
            q = rng.uniform([-5, -5], [155, 15])
            d = np.linalg.norm(pos - q, axis=1)
            got = db.nearest_frames(*q, k=3, max_distance_m=8.0)
            want = [i for i in ids[np.lexsort((ids, d))] if d[ids == i][0] <= 8.0][:3]
            assert [f.id for f in got] == want
            assert all(f.distance_m == pytest.approx(d[ids == f.id][0]) for f in got)
            # heading filter: only frames driving east (yaw 0) within 30 deg
            east = db.nearest_frames(*q, k=2, max_distance_m=8.0, yaw=0.2, max_yaw_diff_rad=math.radians(30))
            assert all(abs(yaws[ids == f.id][0]) < 1e-9 for f in east)
        assert db.nearest_frames(1000.0, 1000.0, max_distance_m=50.0) == []
        assert len(db.nearest_frames(1000.0, 1000.0, max_distance_m=None)) == 1  # no limit: a full scan
        # the search is one statement that uses the R-tree's index
        plan = " ".join(str(r) for r in db._con.execute(
            "EXPLAIN QUERY PLAN SELECT id FROM frames_rtree WHERE max_x >= ? AND min_x <= ? AND max_y >= ? "
            "AND min_y <= ?", (0, 1, 0, 1)))
        assert "VIRTUAL TABLE INDEX" in plan


def test_btree_fallback_gives_the_same_answers(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _grid_map(tmp_path / "r.db")
    import da4ad.visual_meas.mapdb as mapdb

    monkeypatch.setattr(mapdb, "rtree_available", lambda: False)  # as on a SQLite without R-tree
    with pytest.warns(RuntimeWarning, match="no R-tree module"):
        _grid_map(tmp_path / "b.db")
    rng = np.random.default_rng(3)
    with MapDB.open(tmp_path / "r.db") as r, MapDB.open(tmp_path / "b.db") as b:
        assert b.stats().spatial_index == "btree"
        for _ in range(10):
            q = rng.uniform([-5, -5], [155, 15])
            assert [f.id for f in r.nearest_frames(*q, k=4)] == [f.id for f in b.nearest_frames(*q, k=4)]


def test_version_mismatch_and_bad_files(tmp_path: Path) -> None:
    path = tmp_path / "old.db"
    MapDB.create(path).close()
    con = sqlite3.connect(path)
    with con:
        con.execute("UPDATE schema_version SET version = ?", (SCHEMA_VERSION + 98,))
    con.close()
    with pytest.raises(MapError, match=rf"old\.db: map schema version {SCHEMA_VERSION + 98}, this code reads "
                                       rf"version {SCHEMA_VERSION}"):
        MapDB.open(path)
    junk = tmp_path / "junk.db"
    junk.write_bytes(b"not sqlite at all" * 100)
    with pytest.raises(MapError, match="junk.db: not a DA4AD map"):
        MapDB.open(junk)
    with pytest.raises(MapError, match="not found"):
        MapDB.open(tmp_path / "missing.db")
    with pytest.raises(MapError, match="already exists"):
        MapDB.create(path)


def test_write_errors(tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    T = pose(0, 0, 0, 0)
    with MapDB.create(tmp_path / "m.db") as db:
        db.add_frame(0, T, [camera()], _keypoints(rng, T, 1))
        bad = MapKeypoints(np.zeros((3, 3)), np.zeros((3, 16), np.float32), np.zeros(3, np.float32))
        with pytest.raises(InputError, match="descriptor dimension 16"):
            db.add_frame(1, T, [camera()], {8: bad})
        with pytest.raises(InputError, match="camera_index"):
            db.add_frame(1, T, [camera()], {8: MapKeypoints(np.zeros((2, 3)), np.zeros((2, 8), np.float32),
                                                            np.zeros(2, np.float32), np.array([0, 1]))})
        with pytest.raises(InputError, match="T_world_body"):
            db.add_frame(1, np.eye(3), [camera()], {})
    with MapDB.open(tmp_path / "m.db") as db:
        with pytest.raises(MapError, match="read-only"):
            db.add_frame(2, T, [camera()], {})
        with pytest.raises(MapError, match="no map frame with id 99"):
            db.frame(99)


def test_size_report(tmp_path: Path) -> None:
    """333 frames (one every 3 m over 1 km), 128 keypoints at each of 3 scales, one camera."""
    rng = np.random.default_rng(5)
    path = tmp_path / "km.db"
    with MapDB.create(path) as db:
        for i in range(334):
            T = pose(3.0 * i, 0.0, 0.0, 0.0)
            db.add_frame(i, T, [camera()], _keypoints(rng, T, 1, (128, 128, 128)))
    with MapDB.open(path) as db:
        st = db.stats()
    assert st.frames == 334 and st.keypoints_per_scale == {2: 334 * 128, 4: 334 * 128, 8: 334 * 128}
    assert st.route_length_m == pytest.approx(999.0)  # path length of the frames in stamp order
    assert st.bytes_total == path.stat().st_size
    # 30 bytes per keypoint: 3 x float32 point + 8 x float16 descriptor + float16 weight
    assert st.bytes_keypoints == 334 * 3 * 128 * 30
    assert st.bytes_total < 1.15 * st.bytes_keypoints  # SQLite's overhead stays small
    assert st.mb_per_km == pytest.approx(st.bytes_total / 1e6 / 0.999)
    assert st.mb_per_km < 5.0
