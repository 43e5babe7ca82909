"""Map tiles: a long mapping drive (or several drives) built as square tiles in parallel and
merged into one map database equal to the one :func:`.mapping.main` builds in one pass.

Three steps (``da4ad batch build-map LOGS --out DIR --tile-size M`` runs them, one task per
tile on Ray or a process pool; each step is a plain function here):

1. :func:`plan_map`: the map frames of every drive, chosen by the sequential code itself
   (:func:`.mapping.map_frames`: a frame every ``spacing_m`` of travel with a LiDAR scan near
   it). This choice is the one piece of cross-frame state of build-map (each frame depends on
   the last frame kept), so it is made once, in drive order, and each frame gets its index in
   the sequential map. It reads every drive once (no network).
2. :func:`assign_tiles` and :func:`build_tile`: each frame belongs to exactly one tile, the
   square ``(floor(x / M), floor(y / M))`` of its position in the map frame (a frame on a border
   belongs to the tile east / north of it). A tile task reads its drives only in windows of
   ``WINDOW_MARGIN_NS`` around its frames' stamps (inside the mapping window of ``start_s`` /
   ``end_s``), takes the camera images and the LiDAR scan of each planned stamp through the
   same reader as the sequential build (:func:`.mapping.posed_map_frames` without spacing), and
   runs the same per-frame code (z-buffer, LFE, AKS, SIFT: :func:`.mapping.write_map`) with the
   frame's sequential index as its keypoint seed. Nothing else carries from frame to frame:
   visibility, keypoint selection and SIFT features are per frame.
3. :func:`merge_tiles`: the tiles' frames copied in sequential order into one new database
   (:meth:`.mapdb.MapDB.copy_frame`: rows and blobs byte for byte, so frame ids, camera ids
   and checksums come out as in the sequential map), the SIFT table likewise, the R-tree filled
   as the frames go in, the meta of the sequential build (fingerprint, logs, weights, datum,
   config, route length) plus ``tiles``; written through a temporary file and renamed. A set of
   tiles that does not hold every planned frame exactly once is refused (MapError) and no map
   is written.

So the merged map holds the sequential map's frames, keypoints, descriptors, weights, cameras,
checksums and SIFT features byte for byte (:func:`map_differences` compares every table), when
the tiles run the network as the sequential build does (same device, same number of CPU
threads: a different thread count may change the network's float sums in their last bits).
Meta values that describe the run differ: ``wall_s`` and ``tiles``; ``da4ad_bytes`` (the file's
pages before the SIFT table) is measured on the merged file.

Several drives: their frames in the order the logs are given, indices running on across them;
the spacing restarts with each drive and the route length is the sum of the drives'. Their
datums must agree (the map has one frame).
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import time
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from da4ad.io.errors import InputError, MapError
from da4ad.io.outputs import atomic_path, remove_stale_temps
from da4ad.io.profile import SensorProfile
from da4ad.io.topics import TopicConfig

from .baseline import SiftBaseline
from .config import MappingConfig
from .frames import LogSensors
from .mapdb import SQL_ERRORS, MapDB, connect
from .mapping import (MapInputFrame, drives_datum, map_frames, map_input_frame, map_meta, map_read_window,
                      posed_map_frames, route_length, write_map)
from .network import default_weights_path, file_sha256, load_network, resolve_device

log = logging.getLogger(__name__)

TileId = tuple[int, int]
WINDOW_MARGIN_NS = 2_000_000_000  # ns of log read before and after each planned frame's stamp
TILE_META = "tile"  # meta key of a tile database: its name, and its frames' sequential indices
META_RUN_KEYS = ("wall_s", "tiles")  # meta that describes the run, not the map


@dataclass(frozen=True)
class PlannedFrame:
    """One map frame of the plan: its index in the sequential map, its drive (position in the
    list of logs), its stamp and its position (map frame, m)."""

    index: int
    drive: int
    stamp_ns: int
    x: float
    y: float


@dataclass
class MapPlan:
    """The map frames of the drives (in sequential order) and the map's datum (``DatumChoice.as_dict``)."""

    logs: list[str]
    frames: list[PlannedFrame]
    datum: dict[str, Any] | None

    def as_dict(self) -> dict[str, Any]:
        return {"logs": self.logs, "frames": [list(asdict(f).values()) for f in self.frames], "datum": self.datum}

    @staticmethod
    def from_dict(d: dict[str, Any]) -> "MapPlan":
        return MapPlan(list(d["logs"]), [PlannedFrame(int(i), int(dr), int(s), float(x), float(y))
                                         for i, dr, s, x, y in d["frames"]], d.get("datum"))


# ---- the plan and the tiles ------------------------------------------------------------------

def plan_map(conf: MappingConfig, logs: Sequence[str | Path], topics: TopicConfig = TopicConfig(),
             profile: SensorProfile | None = None) -> MapPlan:
    """The sequential build's map frames of ``logs`` (module docstring, step 1) and their datum."""
    frames: list[PlannedFrame] = []
    sensors: list[LogSensors] = []
    for drive, path in enumerate(map(Path, logs)):
        if not path.is_file():
            raise InputError(f"{path}: mapping log not found")
        s = LogSensors.open(path, profile, topics=topics)
        sensors.append(s)
        for pf in map_frames(conf, path, topics, s):
            frames.append(PlannedFrame(len(frames), drive, int(pf.stamp_ns), float(pf.T_world_body[0, 3]),
                                       float(pf.T_world_body[1, 3])))
    if not frames:
        raise MapError(f"{', '.join(map(str, logs))}: no map frame (no images of cameras {conf.cameras} with a "
                       f"LiDAR scan nearby)")
    choice = drives_datum(sensors)
    return MapPlan([str(Path(p).resolve()) for p in logs], frames,
                   choice.as_dict() if choice.datum is not None else None)


def tile_of(x: float, y: float, size_m: float) -> TileId:
    """The tile (east index, north index) holding position (x, y) m: floor(x / size), floor(y / size)."""
    if not size_m > 0 or not math.isfinite(size_m):
        raise InputError(f"tile size must be a positive number of metres, got {size_m}")
    return math.floor(x / size_m), math.floor(y / size_m)


def tile_name(tile: TileId) -> str:
    return f"tile_e{tile[0]:+05d}_n{tile[1]:+05d}"


def assign_tiles(frames: Sequence[PlannedFrame], size_m: float) -> dict[TileId, list[PlannedFrame]]:
    """Each frame in exactly one tile (:func:`tile_of`); tiles in (east, north) order, each
    tile's frames in sequential order."""
    tiles: dict[TileId, list[PlannedFrame]] = {}
    for f in sorted(frames, key=lambda f: f.index):
        tiles.setdefault(tile_of(f.x, f.y, size_m), []).append(f)
    return dict(sorted(tiles.items()))


def _windows(stamps: Sequence[int], lo: int | None, hi: int | None) -> list[tuple[int, int]]:
    """[start, end) ns windows of log around sorted ``stamps`` (merged where they overlap), cut
    to the mapping window [lo, hi) (None: unbounded)."""
    out: list[tuple[int, int]] = []
    for s in stamps:
        a, b = s - WINDOW_MARGIN_NS, s + WINDOW_MARGIN_NS + 1
        a, b = a if lo is None else max(a, lo), b if hi is None else min(b, hi)
        if out and a <= out[-1][1]:
            out[-1] = (out[-1][0], max(out[-1][1], b))
        else:
            out.append((a, b))
    return out


def tile_inputs(conf: MappingConfig, logs: Sequence[str | Path], frames: Sequence[PlannedFrame], name: str,
                topics: TopicConfig = TopicConfig(), profile: SensorProfile | None = None
                ) -> Iterator[MapInputFrame]:
    """The tile's map frames, read from its drives in windows around their stamps (module
    docstring, step 2), each carrying its sequential index. MapError when a planned frame is
    not found (the log changed since the plan)."""
    by_drive: dict[int, dict[int, PlannedFrame]] = {}
    for f in frames:
        by_drive.setdefault(f.drive, {})[f.stamp_ns] = f
    for drive, wanted in sorted(by_drive.items()):
        path = Path(logs[drive])
        sensors = LogSensors.open(path, profile, topics=topics)
        lo, hi = map_read_window(conf, sensors)
        done: set[int] = set()
        for a, b in _windows(sorted(wanted), lo, hi):
            for pf in posed_map_frames(conf, path, topics, sensors, 0.0, a, b):
                planned = wanted.get(int(pf.stamp_ns))
                if planned is not None and planned.stamp_ns not in done:
                    done.add(planned.stamp_ns)
                    yield map_input_frame(pf, conf, planned.index, drive)
        missing = sorted(set(wanted) - done)
        if missing:
            raise MapError(f"{path}: {name}: {len(missing)} planned map frame(s) not found (first at stamp "
                           f"{missing[0]} ns); the log differs from the one planned")


def build_tile(conf: MappingConfig, logs: Sequence[str | Path], frames: Sequence[PlannedFrame], out: str | Path,
               name: str, weights: str | Path | None = None, topics: TopicConfig = TopicConfig(),
               profile: SensorProfile | None = None, progress: bool = False) -> Path:
    """The tile's frames into the map database ``out`` (written atomically), with meta ``tile``
    naming the tile and its frames' sequential indices in the order written. The network runs
    with ``conf.num_threads`` torch CPU threads, as ``da4ad build-map`` runs it."""
    if not frames:
        raise InputError(f"{name}: a tile without frames")
    import torch

    weights = Path(weights) if weights is not None else default_weights_path()
    lfe, _, _ = load_network(weights)
    order: list[int] = []

    def inputs() -> Iterator[MapInputFrame]:
        for fr in tile_inputs(conf, logs, frames, name, topics, profile):
            assert fr.index is not None
            order.append(fr.index)
            yield fr

    meta = {"weights_sha256": file_sha256(weights), "weights": weights.name}
    threads = torch.get_num_threads()
    torch.set_num_threads(conf.num_threads)  # the sequential build's (``da4ad build-map`` applies them)
    try:
        return write_map(inputs(), conf, out, lfe, resolve_device(conf.device), meta, progress, source=name,
                         extra_meta=lambda: {TILE_META: {"name": name, "frames": order}})
    finally:
        torch.set_num_threads(threads)


# ---- merging --------------------------------------------------------------------------------------

def merge_tiles(plan: MapPlan, tiles: Sequence[str | Path], out: str | Path, conf: MappingConfig,
                weights: str | Path | None = None, profile: SensorProfile | None = None,
                run: dict[str, Any] | None = None) -> Path:
    """One map database at ``out`` from tile databases that together hold every planned frame
    exactly once (module docstring, step 3); MapError naming what is missing or doubled
    otherwise, and nothing written. ``run``: what meta ``tiles`` records of the build (tile
    size, count, key); its ``wall_s`` becomes the map's."""
    t0 = time.perf_counter()
    out = Path(out)
    weights = Path(weights) if weights is not None else default_weights_path()
    where: dict[int, tuple[int, int]] = {}  # sequential index -> (tile, frame id in it)
    dbs: list[MapDB] = []
    try:
        for k, path in enumerate(map(Path, tiles)):
            db = MapDB.open(path)
            dbs.append(db)
            meta = db.meta
            tile = meta.get(TILE_META)
            if not meta.get("complete") or not isinstance(tile, dict) or not isinstance(tile.get("frames"), list):
                raise MapError(f"{path}: not a complete map tile (meta {TILE_META} missing)")
            ids = db.frame_ids()
            if len(ids) != len(tile["frames"]):
                raise MapError(f"{path}: {len(ids)} frames, its meta lists {len(tile['frames'])}")
            for fid, index in zip(sorted(ids), tile["frames"]):
                if index in where:
                    raise MapError(f"{path}: map frame {index} is also in {tiles[where[index][0]]}")
                where[int(index)] = (k, fid)
        expected = {f.index for f in plan.frames}
        missing, extra = sorted(expected - set(where)), sorted(set(where) - expected)
        if missing or extra:
            raise MapError(f"{out}: the tiles do not hold the planned frames: {len(missing)} missing"
                           f"{f' (first {missing[0]})' if missing else ''}, {len(extra)} not planned; no map written")
        first = dbs[0].meta
        for db in dbs[1:]:
            for key in ("config", "descriptor_dim", "scales", "weights_sha256"):
                if db.meta.get(key) != first.get(key):
                    raise MapError(f"{db.path}: meta {key} differs from {dbs[0].path}'s (tiles of different builds)")
        if first.get("config") != conf.model_dump(mode="json"):
            raise MapError(f"{dbs[0].path}: built with another mapping config than the merge's")
        if first.get("weights_sha256") != file_sha256(weights):
            raise MapError(f"{dbs[0].path}: built with other weights than {weights}")
        meta = {**map_meta(conf, plan.logs, weights, first["weights_sha256"], profile, plan.datum),
                "config": first["config"], "complete": False, "descriptor_dim": first["descriptor_dim"],
                "scales": first["scales"]}
        out.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_temps(out)
        drives = {f.index: f.drive for f in plan.frames}
        with atomic_path(out) as tmp:
            _merge_into(tmp, dbs, where, drives, meta, conf, bool(first.get("sift")), run, t0)
    finally:
        for db in dbs:
            db.close()
    return out


def _merge_into(tmp: Path, dbs: Sequence[MapDB], where: dict[int, tuple[int, int]], drives: dict[int, int],
                meta: dict[str, Any], conf: MappingConfig, sift: bool, run: dict[str, Any] | None,
                t0: float) -> None:
    xy: list[tuple[int, np.ndarray]] = []
    sift_rows: list[tuple[int, int, int]] = []  # (tile, frame id there, frame id here)
    with MapDB.create(tmp, meta) as db:
        for index in sorted(where):
            k, fid = where[index]
            new = db.copy_frame(dbs[k], fid)
            sift_rows.append((k, fid, new))
            xy.append((drives[index], db.frame(new).T_world_body[:2, 3]))
        db.set_meta("route_length_m", route_length(xy, conf.spacing_m))
        db.commit()
        db.set_meta("da4ad_bytes", db.stats().bytes_total)
        db.set_meta("sift", sift)
        db.set_meta("wall_s", float((run or {}).get("wall_s", time.perf_counter() - t0)))
        db.set_meta("tiles", {k: v for k, v in (run or {}).items() if k != "wall_s"})
    if sift:
        merged = SiftBaseline({"max_map_features": conf.sift_features})
        loaded = {k: {f.frame_id: f for f in SiftBaseline.load(dbs[k].path).frames} for k in {r[0] for r in sift_rows}}
        for k, fid, new in sift_rows:
            f = loaded[k].get(fid)
            if f is None:
                raise MapError(f"{dbs[k].path}: no SIFT features of frame {fid}")
            merged.add(replace(f, frame_id=new))
        merged.save(tmp)
    with MapDB.open(tmp, writable=True) as db:
        db.set_meta("complete", True)


# ---- comparing maps ---------------------------------------------------------------------------------

def map_differences(a: str | Path, b: str | Path, ignore_meta: Sequence[str] = META_RUN_KEYS,
                    limit: int = 10) -> list[str]:
    """What differs between two map files: every table (rows compared value for value, blobs
    byte for byte; R-tree internals through its rows), meta but ``ignore_meta``. [] when equal."""
    out: list[str] = []
    con_a, con_b = connect(a), connect(b)
    try:
        ta, tb = _tables(con_a, a), _tables(con_b, b)
        if set(ta) != set(tb):
            out.append(f"tables: {sorted(set(ta) ^ set(tb))} in one map only")
        for t in sorted(set(ta) & set(tb)):
            ra, rb = _table_rows(con_a, t, ta[t], a), _table_rows(con_b, t, tb[t], b)
            if t == "meta":
                ma = {k: json.loads(v) for k, v in ra if k not in ignore_meta}
                mb = {k: json.loads(v) for k, v in rb if k not in ignore_meta}
                out += [f"meta {k}: {ma.get(k)!r} != {mb.get(k)!r}" for k in sorted(set(ma) | set(mb))
                        if ma.get(k) != mb.get(k)]
            elif ra != rb:
                diff = [i for i, (x, y) in enumerate(zip(ra, rb)) if x != y]
                out.append(f"table {t}: {len(ra)} / {len(rb)} rows" + (f", first difference at row {diff[0]}" if diff else ""))
    finally:
        con_a.close()
        con_b.close()
    return out[:limit]


def _tables(con: Any, path: str | Path) -> dict[str, int]:
    """table -> column count (R-tree shadow tables left out: their rows are the R-tree's)."""
    try:
        names = [r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type = 'table'")]
        return {n: len(con.execute(f"PRAGMA table_info({n})").fetchall()) for n in names
                if not n.startswith("frames_rtree_") and not n.startswith("sqlite_")}
    except SQL_ERRORS as err:
        raise MapError(f"{path}: not a readable map ({err})") from None


def _table_rows(con: Any, table: str, columns: int, path: str | Path) -> list[tuple]:
    order = ", ".join(str(i + 1) for i in range(min(columns, 3)))
    try:
        return con.execute(f"SELECT * FROM {table} ORDER BY {order}").fetchall()
    except SQL_ERRORS as err:
        raise MapError(f"{path}: map file damaged ({err}) reading {table}") from None


def plan_key(plan_inputs: dict[str, Any]) -> str:
    """SHA-256 of JSON-able inputs (sorted keys)."""
    return hashlib.sha256(json.dumps(plan_inputs, sort_keys=True).encode()).hexdigest()
