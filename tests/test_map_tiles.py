"""Map tiles (visual_meas.tiles, da4ad batch build-map): the tile assignment is a partition, the
merged map equals the sequentially built one table for table and byte for byte (one drive and
two), it opens and localizes as the sequential one does, and a failing tile is retried or
reported without a merged map from an incomplete set."""

from __future__ import annotations

import math
import shutil
import sqlite3
from pathlib import Path

import numpy as np
import pytest
import torch

from da4ad.io.errors import InputError, MapError
from da4ad.visual_meas.config import MappingConfig
from da4ad.visual_meas.mapdb import MapDB, check_integrity
from da4ad.visual_meas.mapping import main as build_map
from da4ad.visual_meas.tiles import (WINDOW_MARGIN_NS, PlannedFrame, _windows, assign_tiles, build_tile,
                                     map_differences, merge_tiles, plan_map, tile_name, tile_of)

# small and quick: a frame every 1.5 m of the 3 s clip (about 12 frames over some 18 m)
CONF = MappingConfig(spacing_m=1.5, keypoints_per_scale=24, num_candidates=256, sift_features=60)
TILE_M = 5.0


@pytest.fixture(scope="module")
def clip(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """3 s of trial 0 (mapping, LiDAR) and trial 1 (online), the sequential map of trial 0, and
    the sequential map of two drives (trial 0 and a copy of it under another name)."""
    from da4ad.sim.config import load_sim_config
    from da4ad.sim.drive import main as simulate

    root = tmp_path_factory.mktemp("tiles")
    cfg = load_sim_config(None, {"drive": {"start_still_s": 0.0, "accel_mps2": 4.0}})
    simulate(cfg, root / "logs", [0, 1], ["front"], 3.0, progress=False)
    mapping = sorted((root / "logs").glob("00_*.mcap"))[0]
    second = root / "second_drive.mcap"
    shutil.copy(mapping, second)
    threads = torch.get_num_threads()
    torch.set_num_threads(CONF.num_threads)  # as da4ad build-map runs the network
    try:
        seq = build_map(CONF, mapping, root / "seq.db", progress=False)
        seq2 = build_map(CONF, [mapping, second], root / "seq2.db", progress=False)
    finally:
        torch.set_num_threads(threads)
    return {"root": root, "mapping": mapping, "second": second, "seq": seq, "seq2": seq2,
            "online": sorted((root / "logs").glob("01_*.mcap"))[0]}


def _tiled(clip: dict[str, Path], logs: list[Path], out: Path) -> tuple[Path, dict]:
    plan = plan_map(CONF, logs)
    tiles = assign_tiles(plan.frames, TILE_M)
    paths = [build_tile(CONF, plan.logs, frames, out.parent / f"{tile_name(t)}.db", tile_name(t))
             for t, frames in tiles.items()]
    return merge_tiles(plan, paths, out, CONF, run={"tile_size_m": TILE_M}), tiles


def test_tile_assignment_is_a_partition() -> None:
    rng = np.random.default_rng(3)
    xy = np.concatenate([rng.uniform(-60, 60, (300, 2)),
                         np.array([[0.0, 0.0], [5.0, -5.0], [-5.0, 10.0], [-1e-12, 4.999999], [25.0, 25.0]])])
    frames = [PlannedFrame(i, i % 2, 1000 * i, float(x), float(y)) for i, (x, y) in enumerate(xy)]
    tiles = assign_tiles(frames[::-1], TILE_M)
    members = [f.index for fs in tiles.values() for f in fs]
    assert sorted(members) == list(range(len(frames)))  # every frame, each once
    for (i, j), fs in tiles.items():
        assert [f.index for f in fs] == sorted(f.index for f in fs)  # sequential order in a tile
        for f in fs:
            assert i * TILE_M <= f.x < (i + 1) * TILE_M and j * TILE_M <= f.y < (j + 1) * TILE_M
    assert tile_of(5.0, -5.0, TILE_M) == (1, -1) and tile_of(-1e-12, 4.999999, TILE_M) == (-1, 0)
    assert tile_name((3, -12)) == "tile_e+0003_n-0012"
    with pytest.raises(InputError, match="tile size"):
        tile_of(0.0, 0.0, 0.0)
    # the read windows: merged where they overlap, cut to the mapping window
    m = WINDOW_MARGIN_NS
    assert _windows([10 * m, 11 * m, 20 * m], None, None) == [(9 * m, 12 * m + 1), (19 * m, 21 * m + 1)]
    assert _windows([10 * m], 10 * m, 10 * m + 5) == [(10 * m, 10 * m + 5)]


def test_merged_map_equals_the_sequential_one(clip, tmp_path) -> None:
    merged, tiles = _tiled(clip, [clip["mapping"]], tmp_path / "merged.db")
    assert len(tiles) >= 3  # the clip crosses several tiles
    assert map_differences(clip["seq"], merged) == []  # every table, value for value, blobs byte for byte
    # only the run's own meta differs
    assert set(map_differences(clip["seq"], merged, ignore_meta=())) <= {
        f"meta wall_s: {MapDB.open(clip['seq']).meta['wall_s']!r} != {MapDB.open(merged).meta['wall_s']!r}",
        f"meta tiles: None != {MapDB.open(merged).meta['tiles']!r}"}
    with MapDB.open(clip["seq"]) as a, MapDB.open(merged) as b:  # opening checks schema, pages, R-tree
        assert a.frame_ids() == b.frame_ids() and len(a) >= 6
        for fid in a.frame_ids():
            fa, fb = a.frame(fid), b.frame(fid)  # each frame's CRC checked on read
            assert fa.stamp_ns == fb.stamp_ns and np.array_equal(fa.T_world_body, fb.T_world_body)
            assert sorted(fa.keypoints) == sorted(fb.keypoints)
            for s in fa.keypoints:
                for field in ("points_world", "descriptors", "weights", "camera_index"):
                    assert np.array_equal(getattr(fa.keypoints[s], field), getattr(fb.keypoints[s], field))
        assert [f.id for f in a.nearest_frames(8.0, -2.0, k=3)] == [f.id for f in b.nearest_frames(8.0, -2.0, k=3)]
        assert b.meta["tiles"] == {"tile_size_m": TILE_M} and b.meta["fingerprint"] == a.meta["fingerprint"]
    con = sqlite3.connect(merged)
    try:
        check_integrity(con, merged)
    finally:
        con.close()
    # the same localization against both maps
    from da4ad.visual_meas.frames import posed_frames
    from da4ad.visual_meas.localizer import Localizer

    # one frame mid-clip
    frames = [pf for k, pf in enumerate(posed_frames(clip["online"], ["front"], poses="truth")) if k == 15]
    assert frames
    la, lb = Localizer(clip["seq"]), Localizer(merged)
    shift = np.eye(4)
    shift[:3, 3] = [0.4, -0.3, 0.0]
    for pf in frames:
        ma, mb = (loc.localize(pf.camera_frames(), pf.T_world_body @ shift) for loc in (la, lb))
        assert ma.available == mb.available and ma.reason == mb.reason
        assert np.array_equal(ma.offset, mb.offset) and np.array_equal(ma.covariance, mb.covariance)


def test_two_drives_merge_to_the_sequential_map_of_both(clip, tmp_path) -> None:
    merged, tiles = _tiled(clip, [clip["mapping"], clip["second"]], tmp_path / "merged2.db")
    assert map_differences(clip["seq2"], merged) == []
    drives = {f.drive for fs in tiles.values() for f in fs}
    assert drives == {0, 1} and any(len({f.drive for f in fs}) == 2 for fs in tiles.values())
    with MapDB.open(clip["seq"]) as one, MapDB.open(merged) as both:
        assert len(both) == 2 * len(one)
        assert both.meta["mapping_logs"] == [clip["mapping"].name, clip["second"].name]
        assert math.isclose(both.meta["route_length_m"], 2 * one.meta["route_length_m"], rel_tol=1e-12)
        # the second drive's frames take their own keypoint seeds (their index in the map)
        n = len(one)
        assert not np.array_equal(both.frame(1).keypoints[8].points_world, both.frame(n + 1).keypoints[8].points_world)


def test_an_incomplete_set_of_tiles_is_refused(clip, tmp_path) -> None:
    plan = plan_map(CONF, [clip["mapping"]])
    tiles = list(assign_tiles(plan.frames, TILE_M).items())
    paths = [build_tile(CONF, plan.logs, frames, tmp_path / f"{tile_name(t)}.db", tile_name(t))
             for t, frames in tiles[:2]]
    with pytest.raises(MapError, match="missing"):
        merge_tiles(plan, paths, tmp_path / "merged.db", CONF)
    with pytest.raises(MapError, match="also in"):
        merge_tiles(plan, [paths[0], paths[0], paths[1]], tmp_path / "merged.db", CONF)
    assert not (tmp_path / "merged.db").exists() and not list(tmp_path.glob(".merged.db*"))


def test_batch_build_map_reports_a_failing_tile_then_retries_it(clip, tmp_path, monkeypatch) -> None:
    from da4ad.batch import FAULT_ENV, MAP_DB, BatchOptions, run_batch

    config = tmp_path / "mapping.yaml"
    config.write_text("".join(f"{k}: {v}\n" for k, v in CONF.model_dump(exclude_defaults=True).items()))
    victim = tile_name(next(iter(assign_tiles(plan_map(CONF, [clip["mapping"]]).frames, TILE_M))))
    monkeypatch.setenv(FAULT_ENV, f"fail_once:{victim}")
    out = tmp_path / "fleet"
    opts = BatchOptions("build-map", out, config=config, workers=1, use_ray=False, progress=False,
                        tile_size_m=TILE_M, max_retries=0)
    lines: list[str] = []
    data = run_batch([clip["mapping"]], opts, say=lines.append)
    status = {e["log"]: e["status"] for e in data["logs"]}
    assert status[victim] == "failed" and sum(s == "done" for s in status.values()) == len(status) - 1
    assert data["map"]["status"] == "failed" and "no map written" in data["map"]["error"]
    assert not (out / MAP_DB).exists() and any(victim in line and "injected failure" in line for line in lines)
    # the rerun builds only the failed tile (its first attempt fails again, the retry completes)
    data = run_batch([clip["mapping"]], BatchOptions("build-map", out, config=config, workers=1, use_ray=False,
                                                     progress=False, tile_size_m=TILE_M, max_retries=1))
    entries = {e["log"]: e for e in data["logs"]}
    assert entries[victim]["status"] == "done" and entries[victim]["attempts"] == 2
    assert all(e["status"] == "skipped" for name, e in entries.items() if name != victim)
    assert data["map"]["status"] == "merged"
    assert map_differences(clip["seq"], out / MAP_DB) == []


def test_cli_build_map_errors_are_one_line(clip, tmp_path, capsys) -> None:
    from da4ad.cli import main

    args = ["batch", "build-map", str(clip["mapping"]), "--out", str(tmp_path / "o"), "--no-ray"]
    assert main([*args, "--map", str(clip["seq"])]) == 2
    assert capsys.readouterr().err.strip() == "da4ad: error: batch build-map takes no --map: it writes map.db into --out"
    with pytest.raises(SystemExit):
        main([*args, "--tile-size", "-5"])
    assert "--tile-size" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
