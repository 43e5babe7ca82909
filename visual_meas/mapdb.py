"""The DA4AD map database: map frames (pose, cameras) and their keypoints per scale (3-D world
points, float16 descriptors, attention weights) in one SQLite file, with an R-tree on frame
position so that the map frame nearest to a predicted pose is one indexed query.

Schema (version :data:`SCHEMA_VERSION`)::

    schema_version(version)                           one row
    meta(key PRIMARY KEY, value)                      JSON values (route length, scales, datum, ...)
    cameras(id, name, width, height, K, T_body_camera, distortion, frame_id)
                                                      K 9 / T 16 / distortion n float64 blobs;
                                                      identical cameras are stored once
    frames(id, stamp_ns, x, y, z, yaw, cos_yaw, sin_yaw, pose)
                                                      pose: T_world_body, 16 float64 (row major)
    frame_cameras(frame_id, camera_id, position)      the frame's cameras, in order
    keypoints(frame_id, scale, camera_id, count, points, descriptors, weights)
                                                      one row per frame, scale and camera:
                                                      points (count, 3) float32 = world point
                                                      minus the frame's position (world axes;
                                                      precision independent of map extent),
                                                      descriptors (count, D) float16,
                                                      weights (count,) float16
    frames_rtree(id, min_x, max_x, min_y, max_y)      SQLite R-tree (a point box per frame)
    frame_checksums(frame_id, crc32)                  CRC-32 of everything a frame read returns
                                                      (its row, cameras and keypoint rows)

Opening checks the file before anything is read from it: a read-only SQLite URI built from the
resolved path (``Path.as_uri``, so ``%``, ``#`` or ``?`` in a file name are that file's name and
never URI syntax), the schema version, every table and column of the schema, and SQLite's
``PRAGMA integrity_check`` (page structure: zeroed or garbled pages; indexes against their
tables), and the R-tree against the frames' positions. Page contents SQLite cannot judge (a flipped bit inside a descriptor blob) are caught by the frame's CRC when the frame is
read. Any damage, and any SQLite error while reading, is a one-line MapError naming the file.
Maps written before the checksum table existed still open (their frames are read unchecked).

:meth:`MapDB.copy_frame` appends another map's frame unchanged (rows and blobs byte for byte):
the merge of map tiles (visual_meas.tiles) is built on it.

Without SQLite's R-tree module the map still works: a B-tree index on frames(x, y) answers the
same box query, and a RuntimeWarning says so.

All SQL is parameterized. Blobs are little-endian numpy buffers (no pickle anywhere).
"""

from __future__ import annotations

import json
import math
import sqlite3
import struct
import warnings
import zlib
from collections.abc import Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from da4ad.core.so3 import yaw_of
from da4ad.io.datum import DatumChoice
from da4ad.io.errors import InputError, MapError
from da4ad.io.records import CameraInfo

SCHEMA_VERSION = 1
DATUM_META = "datum"  # meta key: the map frame's datum (DatumChoice.as_dict), absent in older maps
# Measured on 333 frames x 3 scales x 128 keypoints: 4 KiB pages give a file 10.6 % larger than
# its keypoint blobs; 8, 16, 32 and 64 KiB pages were no better (12-32 %).
PAGE_SIZE = 4096

_SCHEMA = (
    "CREATE TABLE schema_version (version INTEGER NOT NULL)",
    "CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)",
    "CREATE TABLE cameras (id INTEGER PRIMARY KEY, name TEXT NOT NULL, width INTEGER NOT NULL, "
    "height INTEGER NOT NULL, K BLOB NOT NULL, T_body_camera BLOB NOT NULL, distortion BLOB NOT NULL, "
    "frame_id TEXT NOT NULL)",
    "CREATE TABLE frames (id INTEGER PRIMARY KEY, stamp_ns INTEGER NOT NULL, x REAL NOT NULL, "
    "y REAL NOT NULL, z REAL NOT NULL, yaw REAL NOT NULL, cos_yaw REAL NOT NULL, sin_yaw REAL NOT NULL, "
    "pose BLOB NOT NULL)",
    "CREATE INDEX frames_xy ON frames (x, y)",
    "CREATE TABLE frame_cameras (frame_id INTEGER NOT NULL, camera_id INTEGER NOT NULL, "
    "position INTEGER NOT NULL, PRIMARY KEY (frame_id, position))",
    "CREATE TABLE keypoints (frame_id INTEGER NOT NULL, scale INTEGER NOT NULL, camera_id INTEGER NOT NULL, "
    "count INTEGER NOT NULL, points BLOB NOT NULL, descriptors BLOB NOT NULL, weights BLOB NOT NULL)",
    "CREATE UNIQUE INDEX keypoints_frame ON keypoints (frame_id, scale, camera_id)",
    "CREATE TABLE frame_checksums (frame_id INTEGER PRIMARY KEY, crc32 INTEGER NOT NULL)",
)
_RTREE_SCHEMA = "CREATE VIRTUAL TABLE frames_rtree USING rtree(id, min_x, max_x, min_y, max_y)"
_OPTIONAL_TABLES = frozenset({"frame_checksums"})  # absent from maps written before it existed
# What reading a damaged file can raise: SQLite's errors, and a text value that is no longer UTF-8
SQL_ERRORS = (sqlite3.DatabaseError, UnicodeDecodeError)


def sqlite_uri(path: str | Path, mode: str = "ro") -> str:
    """The SQLite URI of a file path: absolute, percent-encoded (``map%41.db`` and ``map#1.db``
    name those files), with ``mode`` ro (read-only), rw or rwc (create)."""
    if mode not in ("ro", "rw", "rwc"):
        raise ValueError(f"sqlite_uri: mode must be ro, rw or rwc, got {mode!r}")
    return f"{Path(path).resolve().as_uri()}?mode={mode}"


def connect(path: str | Path, mode: str = "ro") -> sqlite3.Connection:
    """An SQLite connection to the file at ``path`` through :func:`sqlite_uri` (mode ro never
    creates a file); MapError naming the path when SQLite cannot open it."""
    try:
        return sqlite3.connect(sqlite_uri(path, mode), uri=True)
    except sqlite3.Error as err:
        raise MapError(f"{path}: cannot open map ({err})") from None


def check_integrity(con: sqlite3.Connection, path: str | Path) -> None:
    """SQLite's ``PRAGMA integrity_check`` (every page's structure, and every index against its
    table); MapError naming the file and SQLite's first complaint when the file is damaged."""
    try:
        rows = con.execute("PRAGMA integrity_check(5)").fetchall()
    except SQL_ERRORS as err:
        raise MapError(f"{path}: map file damaged ({err})") from None
    if [r[0] for r in rows] != ["ok"]:
        first = str(rows[0][0]).splitlines()[0] if rows else "no result"
        raise MapError(f"{path}: map file damaged (SQLite integrity_check: {first}"
                       f"{f'; +{len(rows) - 1} more' if len(rows) > 1 else ''})")


def _expected_columns() -> dict[str, list[str]]:
    """table -> column names of the schema this code writes (from an in-memory copy)."""
    con = sqlite3.connect(":memory:")
    try:
        for stmt in _SCHEMA:
            con.execute(stmt)
        tables = [r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type = 'table'")]
        return {t: [r[1] for r in con.execute(f"PRAGMA table_info({t})")] for t in tables}
    finally:
        con.close()


_COLUMNS = _expected_columns()


def _crc(values: Iterable[object]) -> int:
    """CRC-32 of a sequence of SQLite values, each tagged with its type (a damaged record
    header that turns a blob into text changes the sum)."""
    crc = 0
    for v in values:
        if v is None:
            part = b"n"
        elif isinstance(v, bool) or isinstance(v, int):
            part = b"i" + struct.pack("<q", int(v))
        elif isinstance(v, float):
            part = b"f" + struct.pack("<d", v)
        elif isinstance(v, str):
            b = v.encode("utf-8", "surrogatepass")
            part = b"s" + struct.pack("<Q", len(b)) + b
        elif isinstance(v, (bytes, bytearray, memoryview)):
            b = bytes(v)
            part = b"b" + struct.pack("<Q", len(b)) + b
        else:
            part = b"?" + repr(v).encode()
        crc = zlib.crc32(part, crc)
    return crc


def rtree_available() -> bool:
    """Whether this Python's SQLite has the R-tree module."""
    con = sqlite3.connect(":memory:")
    try:
        con.execute("CREATE VIRTUAL TABLE t USING rtree(id, a, b)")
        return True
    except sqlite3.OperationalError:
        return False
    finally:
        con.close()


def _warn_no_rtree(path: Path) -> None:
    warnings.warn(f"{path}: SQLite has no R-tree module here; nearest-frame queries fall back to "
                  "a B-tree index on frames(x, y) (slower on large maps)", RuntimeWarning, stacklevel=3)


@dataclass(frozen=True)
class MapKeypoints:
    """Keypoints of one scale of one map frame (all its cameras together).

    points_world (N, 3) float64 m world ENU; descriptors (N, D) float32 (stored float16);
    weights (N,) float32 attention in [0, 1] (stored float16); camera_index (N,) int64 index into
    the frame's cameras (all 0 for one camera).
    """

    points_world: np.ndarray
    descriptors: np.ndarray
    weights: np.ndarray
    camera_index: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    def __post_init__(self) -> None:
        n = np.asarray(self.points_world).shape[0]
        if self.camera_index.size == 0 and n:
            object.__setattr__(self, "camera_index", np.zeros(n, dtype=np.int64))

    def __len__(self) -> int:
        return int(np.asarray(self.points_world).shape[0])


@dataclass(frozen=True)
class MapFrame:
    """One map frame: id, stamp_ns, T_world_body (4, 4), cameras (in order), keypoints {scale:
    MapKeypoints}, and distance_m, the horizontal distance to the queried position (nan when the
    frame was loaded by id)."""

    id: int
    stamp_ns: int
    T_world_body: np.ndarray
    cameras: tuple[CameraInfo, ...]
    keypoints: dict[int, MapKeypoints]
    distance_m: float = float("nan")


@dataclass(frozen=True)
class MapStats:
    """Size report. bytes_total: the file; bytes_keypoints: keypoint blobs alone; route_length_m:
    given, from meta, or the frames' path length in stamp order; mb_per_km: bytes_total / 1e6 per
    km of route (nan without a route)."""

    frames: int
    keypoints_per_scale: dict[int, int]
    bytes_total: int
    bytes_keypoints: int
    route_length_m: float
    mb_per_km: float
    bytes_per_frame: float
    spatial_index: str


class MapDB:
    """A map database file. Create with :meth:`create`, open with :meth:`open`; use as a context
    manager (commits and closes on exit). Writes are committed by :meth:`commit` or on close."""

    def __init__(self, con: sqlite3.Connection, path: Path, rtree: bool, writable: bool) -> None:
        self._con = con
        self.path = path
        self._rtree = rtree
        self._writable = writable
        self._dim: int | None = None
        self._camera_ids: dict[tuple, int] = {}
        self._has_checksums: bool | None = None

    # ---- opening ---------------------------------------------------------------------------

    @classmethod
    def create(cls, path: str | Path, meta: Mapping[str, Any] | None = None, overwrite: bool = False,
               use_rtree: bool | None = None) -> "MapDB":
        """A new, empty map at path. meta: JSON-serializable facts stored with the map (e.g.
        {"route_length_m": 1234.5, "weights": "..."}). use_rtree=None uses the R-tree when
        SQLite has it (False forces the B-tree fallback)."""
        path = Path(path)
        if path.exists():
            if not overwrite:
                raise MapError(f"{path}: map already exists (pass overwrite=True to replace it)")
            path.unlink()
        rtree = rtree_available() if use_rtree is None else bool(use_rtree)
        if use_rtree is None and not rtree:
            _warn_no_rtree(path)
        try:
            con = sqlite3.connect(sqlite_uri(path, "rwc"), uri=True)
        except sqlite3.Error as err:
            raise MapError(f"{path}: cannot create map ({err})") from None
        con.execute(f"PRAGMA page_size = {PAGE_SIZE}")
        with con:
            for stmt in _SCHEMA:
                con.execute(stmt)
            if rtree:
                con.execute(_RTREE_SCHEMA)
            con.execute("INSERT INTO schema_version (version) VALUES (?)", (SCHEMA_VERSION,))
            meta = dict(meta or {})
            meta.setdefault("spatial_index", "rtree" if rtree else "btree")
            for key, value in meta.items():
                try:
                    text = json.dumps(value)
                except TypeError:
                    raise InputError(f"{path}: meta {key!r} is not JSON-serializable") from None
                con.execute("INSERT INTO meta (key, value) VALUES (?, ?)", (str(key), text))
        db = cls(con, path, rtree, writable=True)
        if "descriptor_dim" in meta:
            db._dim = int(meta["descriptor_dim"])
        return db

    @classmethod
    def open(cls, path: str | Path, writable: bool = False) -> "MapDB":
        """Open an existing map (read-only unless writable). MapError when the file is missing,
        not a map, of another schema version, or damaged (see the module docstring)."""
        path = Path(path)
        if not path.is_file():
            raise MapError(f"{path}: map file not found")
        con = connect(path, "rw" if writable else "ro")
        try:
            rtree = cls._check_file(con, path)
            db = cls(con, path, rtree, writable)
            dim = db.meta.get("descriptor_dim")
            if dim is not None and (not isinstance(dim, int) or isinstance(dim, bool) or dim < 1):
                raise MapError(f"{path}: meta descriptor_dim must be a positive integer, got {dim!r}")
            db._dim = dim
        except BaseException:
            con.close()
            raise
        return db

    @staticmethod
    def _check_file(con: sqlite3.Connection, path: Path) -> bool:
        """The checks on open (version, schema, page structure); returns whether the R-tree is usable."""
        try:
            tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
            if "schema_version" not in tables:
                raise MapError(f"{path}: not a DA4AD map database (no schema_version table)")
            row = con.execute("SELECT version FROM schema_version").fetchone()
        except SQL_ERRORS as err:
            raise MapError(f"{path}: not a DA4AD map database, or damaged ({err})") from None
        if row is None:
            raise MapError(f"{path}: schema_version table is empty")
        if not isinstance(row[0], int) or row[0] != SCHEMA_VERSION:
            raise MapError(f"{path}: map schema version {row[0]!r}, this code reads version {SCHEMA_VERSION}")
        try:
            for table, columns in _COLUMNS.items():
                if table not in tables:
                    if table in _OPTIONAL_TABLES:
                        continue
                    raise MapError(f"{path}: not a complete DA4AD map (table {table} missing)")
                have = [r[1] for r in con.execute(f"PRAGMA table_info({table})")]
                if have != columns:
                    raise MapError(f"{path}: table {table} has columns {have}, expected {columns}")
        except SQL_ERRORS as err:
            raise MapError(f"{path}: map file damaged ({err})") from None
        check_integrity(con, path)
        if "frames_rtree" not in tables:  # a map built without the R-tree (use_rtree=False): B-tree
            return False
        try:
            con.execute("SELECT id FROM frames_rtree LIMIT 1").fetchall()
        except sqlite3.OperationalError as err:
            if rtree_available():  # the module is there: the table's definition is damaged
                raise MapError(f"{path}: map file damaged ({err})") from None
            _warn_no_rtree(path)  # built with the R-tree, read where SQLite lacks it
            return False
        except SQL_ERRORS as err:
            raise MapError(f"{path}: map file damaged ({err})") from None
        try:  # the R-tree's own structure, and one box around each frame's position
            check = con.execute("SELECT rtreecheck('frames_rtree')").fetchone()[0]
            n_frames = con.execute("SELECT count(*) FROM frames").fetchone()[0]
            n_boxes = con.execute("SELECT count(*) FROM frames_rtree").fetchone()[0]
            n_match = con.execute(
                "SELECT count(*) FROM frames f JOIN frames_rtree r ON r.id = f.id WHERE r.min_x <= f.x "
                "AND r.max_x >= f.x AND r.min_y <= f.y AND r.max_y >= f.y").fetchone()[0]
        except SQL_ERRORS as err:
            raise MapError(f"{path}: map file damaged ({err})") from None
        if check != "ok":
            raise MapError(f"{path}: map file damaged (R-tree: {str(check).splitlines()[0]})")
        if not n_frames == n_boxes == n_match:
            raise MapError(f"{path}: map file damaged (the R-tree holds {n_boxes} boxes, {n_match} of them "
                           f"around the positions of the {n_frames} frames)")
        return True

    def __enter__(self) -> "MapDB":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def commit(self) -> None:
        """Commit pending writes."""
        with self._writing("commit"):
            self._con.commit()

    def close(self) -> None:
        """Commit (when writable) and close."""
        if self._con is not None:
            con, self._con = self._con, None  # type: ignore[assignment]
            try:
                if self._writable:
                    with self._writing("commit"):
                        con.commit()
            finally:
                con.close()

    @contextmanager
    def _writing(self, what: str) -> Iterator[None]:
        """SQLite errors of a write (disk full, a read-only file) as MapError naming the file."""
        try:
            yield
        except sqlite3.Error as err:
            raise MapError(f"{self.path}: cannot write map ({what}: {err})") from None

    # ---- writing ---------------------------------------------------------------------------

    def set_meta(self, key: str, value: Any) -> None:
        """Store or replace one meta value (JSON-serializable)."""
        self._need_writable()
        with self._writing(f"meta {key!r}"):
            self._con.execute("INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)", (key, json.dumps(value)))

    def add_frame(self, stamp_ns: int, T_world_body: np.ndarray, cameras: Sequence[CameraInfo],
                  keypoints: Mapping[int, MapKeypoints]) -> int:
        """Add one map frame; returns its id. T_world_body (4, 4); cameras: the frame's cameras
        (keypoints' camera_index refers to this order); keypoints {scale: MapKeypoints}."""
        self._need_writable()
        with self._writing("add_frame"):
            return self._add_frame(stamp_ns, T_world_body, cameras, keypoints)

    def _add_frame(self, stamp_ns: int, T_world_body: np.ndarray, cameras: Sequence[CameraInfo],
                   keypoints: Mapping[int, MapKeypoints]) -> int:
        T = np.asarray(T_world_body, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise InputError(f"{self.path}: add_frame: T_world_body must be a finite (4, 4), got {T.shape}")
        if not cameras:
            raise InputError(f"{self.path}: add_frame: at least one camera needed")
        x, y, z = (float(v) for v in T[:3, 3])
        yaw = float(yaw_of(T[:3, :3]))
        cam_ids = [self._camera_id(c) for c in cameras]
        fid = self._insert_frame((int(stamp_ns), x, y, z, yaw, math.cos(yaw), math.sin(yaw),
                                  T.astype("<f8").tobytes()), cam_ids)
        origin = T[:3, 3]
        rows = []
        for scale, kp in keypoints.items():
            pts, des, w, ci = self._check_keypoints(int(scale), kp, len(cameras))
            for c in range(len(cameras)):
                sel = ci == c
                if not np.any(sel):
                    continue
                rows.append((fid, int(scale), cam_ids[c], int(sel.sum()),
                             (pts[sel] - origin).astype("<f4").tobytes(),
                             des[sel].astype("<f2").tobytes(), w[sel].astype("<f2").tobytes()))
        self._insert_keypoints(rows)
        self._insert_checksum(fid)
        return fid

    def copy_frame(self, src: "MapDB", frame_id: int) -> int:
        """Append frame ``frame_id`` of the map ``src`` unchanged: its row (stamp, position,
        yaw, pose) and its keypoint blobs byte for byte, its keypoint rows in the order they were
        written, its cameras (an identical camera already here is reused, as :meth:`add_frame`
        does). The frame's checksum is verified in ``src`` and computed here. Returns its id here."""
        self._need_writable()
        fid = int(frame_id)
        row, cams, _ = src._checked_rows(fid)
        kp_rows = src._rows("SELECT scale, camera_id, count, points, descriptors, weights FROM keypoints "
                            "WHERE frame_id = ? ORDER BY rowid", (fid,), f"the keypoints of frame {fid}")
        dim = src._dim
        with self._writing("copy_frame"):
            if kp_rows and (dim is None or (self._dim is not None and dim != self._dim)):
                raise InputError(f"{src.path}: frame {fid}: descriptor dimension {dim}, {self.path} holds {self._dim}")
            if kp_rows and self._dim is None:
                self._dim = dim
                self.set_meta("descriptor_dim", dim)
            ids = {int(c[0]): self._camera_id_of(tuple(c[1:])) for c in cams}
            new = self._insert_frame(tuple(row), [ids[int(c[0])] for c in cams])
            self._insert_keypoints([(new, scale, ids[int(cid)], n, pts, des, w) for scale, cid, n, pts, des, w in kp_rows])
            self._insert_checksum(new)
        return new

    # the inserts of add_frame and copy_frame
    def _insert_frame(self, row: tuple, cam_ids: Sequence[int]) -> int:
        """The frames row (stamp_ns, x, y, z, yaw, cos_yaw, sin_yaw, pose), its R-tree box and
        its cameras in order; returns its id."""
        cur = self._con.execute(
            "INSERT INTO frames (stamp_ns, x, y, z, yaw, cos_yaw, sin_yaw, pose) VALUES (?, ?, ?, ?, ?, ?, ?, ?)", row)
        fid = cur.lastrowid
        assert fid is not None  # an INSERT sets it
        x, y = row[1], row[2]
        if self._rtree:
            self._con.execute("INSERT INTO frames_rtree (id, min_x, max_x, min_y, max_y) VALUES (?, ?, ?, ?, ?)",
                              (fid, x, x, y, y))
        self._con.executemany("INSERT INTO frame_cameras (frame_id, camera_id, position) VALUES (?, ?, ?)",
                              [(fid, cid, i) for i, cid in enumerate(cam_ids)])
        return fid

    def _insert_keypoints(self, rows: Sequence[tuple]) -> None:
        self._con.executemany("INSERT INTO keypoints (frame_id, scale, camera_id, count, points, descriptors, "
                              "weights) VALUES (?, ?, ?, ?, ?, ?, ?)", rows)

    def _insert_checksum(self, fid: int) -> None:
        if not self._checksummed:  # a map written before checksums, opened writable: kept as it was
            return
        frame_row = self._rows("SELECT stamp_ns, x, y, z, yaw, cos_yaw, sin_yaw, pose FROM frames WHERE id = ?",
                               (fid,))[0]
        self._con.execute("INSERT INTO frame_checksums (frame_id, crc32) VALUES (?, ?)",
                          (fid, self._frame_crc(frame_row, self._camera_rows(fid), self._keypoint_rows(fid))))

    # the rows a frame read returns, in a fixed order, and their checksum
    def _camera_rows(self, fid: int) -> list[tuple]:
        return self._rows(
            "SELECT c.id, c.name, c.width, c.height, c.K, c.T_body_camera, c.distortion, c.frame_id FROM "
            "frame_cameras fc JOIN cameras c ON c.id = fc.camera_id WHERE fc.frame_id = ? ORDER BY fc.position",
            (fid,), f"the cameras of frame {fid}")

    def _keypoint_rows(self, fid: int) -> list[tuple]:
        return self._rows("SELECT scale, camera_id, count, points, descriptors, weights FROM keypoints "
                          "WHERE frame_id = ? ORDER BY scale, camera_id", (fid,), f"the keypoints of frame {fid}")

    @staticmethod
    def _frame_crc(frame_row: tuple, cameras: list[tuple], keypoints: list[tuple]) -> int:
        return _crc([*frame_row, len(cameras), *(v for r in cameras for v in r),
                     len(keypoints), *(v for r in keypoints for v in r)])

    def _check_keypoints(self, scale: int, kp: MapKeypoints, n_cams: int
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        pts = np.asarray(kp.points_world, dtype=np.float64)
        des = np.asarray(kp.descriptors, dtype=np.float32)
        w = np.asarray(kp.weights, dtype=np.float32).reshape(-1)
        ci = np.asarray(kp.camera_index, dtype=np.int64).reshape(-1)
        n = pts.shape[0]
        where = f"{self.path}: add_frame: keypoints at scale {scale}"
        if pts.shape != (n, 3) or des.ndim != 2 or des.shape[0] != n or w.shape != (n,) or ci.shape != (n,):
            raise InputError(f"{where}: points (N, 3), descriptors (N, D), weights (N,), camera_index (N,) "
                             f"expected, got {pts.shape}, {des.shape}, {w.shape}, {ci.shape}")
        if not (np.all(np.isfinite(pts)) and np.all(np.isfinite(des)) and np.all(np.isfinite(w))):
            raise InputError(f"{where}: non-finite values")
        if n and (ci.min() < 0 or ci.max() >= n_cams):
            raise InputError(f"{where}: camera_index outside 0..{n_cams - 1}")
        if self._dim is None:
            self._dim = int(des.shape[1])
            self.set_meta("descriptor_dim", self._dim)
        elif des.shape[1] != self._dim:
            raise InputError(f"{where}: descriptor dimension {des.shape[1]}, the map holds {self._dim}")
        return pts, des, w, ci

    def _camera_id(self, cam: CameraInfo) -> int:
        blobs = (np.asarray(cam.K, dtype="<f8").tobytes(), np.asarray(cam.T_body_camera, dtype="<f8").tobytes(),
                 np.asarray(cam.distortion, dtype="<f8").tobytes())
        return self._camera_id_of((cam.name, int(cam.width), int(cam.height), *blobs, cam.frame_id))

    def _camera_id_of(self, key: tuple) -> int:
        """The id of the camera row (name, width, height, K, T_body_camera, distortion, frame_id),
        inserted when no identical row exists."""
        if key not in self._camera_ids:
            row = self._con.execute(
                "SELECT id FROM cameras WHERE name = ? AND width = ? AND height = ? AND K = ? AND "
                "T_body_camera = ? AND distortion = ? AND frame_id = ?", key).fetchone()
            if row is None:
                row = (self._con.execute("INSERT INTO cameras (name, width, height, K, T_body_camera, distortion, "
                                         "frame_id) VALUES (?, ?, ?, ?, ?, ?, ?)", key).lastrowid,)
            self._camera_ids[key] = int(row[0])
        return self._camera_ids[key]

    def _need_writable(self) -> None:
        if not self._writable:
            raise MapError(f"{self.path}: map opened read-only")

    def _rows(self, sql: str, args: Sequence[object] = (), what: str = "") -> list[tuple]:
        """All rows of a query; an SQLite error (a damaged page met while reading) is a MapError."""
        try:
            return self._con.execute(sql, tuple(args)).fetchall()
        except SQL_ERRORS as err:
            raise MapError(f"{self.path}: map file damaged ({err}){' reading ' + what if what else ''}") from None

    # ---- reading ---------------------------------------------------------------------------

    @property
    def meta(self) -> dict[str, Any]:
        """All meta values (decoded JSON)."""
        out: dict[str, Any] = {}
        for key, value in self._rows("SELECT key, value FROM meta", what="meta"):
            try:
                out[str(key)] = json.loads(value)
            except (TypeError, ValueError):
                raise MapError(f"{self.path}: meta {key!r} is not valid JSON (map damaged?)") from None
        return out

    @property
    def datum(self) -> DatumChoice | None:
        """The geodetic origin of the map frame build-map stored (meta ``datum``: lat, lon, h and
        where it came from), or None (a map without GNSS, or built before maps held one)."""
        values = self.meta.get(DATUM_META)
        if values is None:
            return None
        try:
            return DatumChoice.from_dict(values, str(self.path))
        except InputError as err:
            raise MapError(str(err)) from None

    def __len__(self) -> int:
        return int(self._rows("SELECT count(*) FROM frames", what="frames")[0][0])

    def frame_ids(self) -> list[int]:
        """All frame ids in stamp order."""
        return [int(r[0]) for r in self._rows("SELECT id FROM frames ORDER BY stamp_ns, id", what="frames")]

    def nearest_frames(self, x: float, y: float, k: int = 1, max_distance_m: float | None = 10.0,
                       yaw: float | None = None, max_yaw_diff_rad: float | None = None) -> list[MapFrame]:
        """The k frames nearest to (x, y) (world ENU m) within max_distance_m (None: no limit, a
        full scan), nearest first; with yaw and max_yaw_diff_rad only frames whose heading is
        within that wrapped angle of yaw. One indexed query selects them (R-tree box, or the
        B-tree fallback); an empty list when none qualifies."""
        where: list[str] = []
        args: list[float] = []
        if max_distance_m is not None:
            r = float(max_distance_m)
            box = (x - r, x + r, y - r, y + r)
            if self._rtree:
                where.append("f.id IN (SELECT id FROM frames_rtree WHERE max_x >= ? AND min_x <= ? "
                             "AND max_y >= ? AND min_y <= ?)")
            else:
                where.append("f.x >= ? AND f.x <= ? AND f.y >= ? AND f.y <= ?")
            args += box
            where.append("(f.x - ?) * (f.x - ?) + (f.y - ?) * (f.y - ?) <= ?")
            args += [x, x, y, y, r * r]
        if yaw is not None and max_yaw_diff_rad is not None:
            # cos(yaw_f - yaw) >= cos(max): a wrapped angle test in plain arithmetic
            where.append("f.cos_yaw * ? + f.sin_yaw * ? >= ?")
            args += [math.cos(yaw), math.sin(yaw), math.cos(max_yaw_diff_rad)]
        sql = ("SELECT f.id, (f.x - ?) * (f.x - ?) + (f.y - ?) * (f.y - ?) AS d2 FROM frames f"
               + (" WHERE " + " AND ".join(where) if where else "") + " ORDER BY d2, f.id LIMIT ?")
        rows = self._rows(sql, [x, x, y, y, *args, int(k)], "the nearest frames")
        return [self.frame(int(fid), distance_m=math.sqrt(max(d2, 0.0))) for fid, d2 in rows]

    def frame(self, frame_id: int, distance_m: float = float("nan")) -> MapFrame:
        """One frame by id, with its cameras and keypoints. MapError when absent or corrupt
        (its checksum disagrees, or a value has the wrong type or size)."""
        fid = int(frame_id)
        row, cams, kp_rows = self._checked_rows(fid)
        try:
            return self._decode_frame(fid, row, cams, kp_rows, distance_m)
        except (TypeError, ValueError) as err:  # an unchecked map with a damaged value
            raise MapError(f"{self.path}: frame {fid}: malformed values ({err})") from None

    def _checked_rows(self, fid: int) -> tuple[tuple, list[tuple], list[tuple]]:
        """A frame's row, camera rows and keypoint rows (the order of its checksum), checked
        against its stored checksum; MapError when absent or corrupt."""
        found = self._rows("SELECT stamp_ns, x, y, z, yaw, cos_yaw, sin_yaw, pose FROM frames WHERE id = ?",
                           (fid,), f"frame {fid}")
        if not found:
            raise MapError(f"{self.path}: no map frame with id {fid}")
        row = found[0]
        cams = self._camera_rows(fid)
        kp_rows = self._keypoint_rows(fid)
        if self._checksummed:
            stored = self._rows("SELECT crc32 FROM frame_checksums WHERE frame_id = ?", (fid,),
                                f"the checksum of frame {fid}")
            if not stored:
                raise MapError(f"{self.path}: frame {fid} has no checksum (map damaged or edited)")
            if stored[0][0] != self._frame_crc(row, cams, kp_rows):
                raise MapError(f"{self.path}: frame {fid}: content checksum mismatch (map file damaged)")
        return row, cams, kp_rows

    @property
    def _checksummed(self) -> bool:
        if self._has_checksums is None:
            self._has_checksums = bool(self._rows(
                "SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = 'frame_checksums'"))
        return self._has_checksums

    def _decode_frame(self, frame_id: int, row: tuple, cams: list[tuple], kp_rows: list[tuple],
                      distance_m: float) -> MapFrame:
        T = self._array(row[7], "<f8", (4, 4), f"frames.pose of frame {frame_id}")
        cam_pos = {int(c[0]): i for i, c in enumerate(cams)}
        cameras = tuple(CameraInfo(str(name), int(w), int(h), self._array(K, "<f8", (3, 3), "cameras.K"),
                                   self._array(Tb, "<f8", (4, 4), "cameras.T_body_camera"),
                                   self._array(dist, "<f8", None, "cameras.distortion"), str(fr))
                        for _, name, w, h, K, Tb, dist, fr in cams)
        parts: dict[int, list[tuple]] = {}
        for scale, cid, n, pts, des, w in kp_rows:
            where = f"keypoints of frame {frame_id} scale {scale}"
            if cid not in cam_pos:
                raise MapError(f"{self.path}: {where}: camera {cid} not among the frame's cameras")
            if self._dim is None:
                raise MapError(f"{self.path}: meta descriptor_dim missing but frame {frame_id} has keypoints")
            p = self._array(pts, "<f4", (n, 3), where + " points").astype(np.float64) + T[:3, 3]
            d = self._array(des, "<f2", (n, self._dim), where + " descriptors").astype(np.float32)
            ww = self._array(w, "<f2", (n,), where + " weights").astype(np.float32)
            parts.setdefault(int(scale), []).append((p, d, ww, np.full(n, cam_pos[cid], dtype=np.int64)))
        keypoints = {s: MapKeypoints(*(np.concatenate(a) for a in zip(*rows))) for s, rows in parts.items()}
        return MapFrame(int(frame_id), int(row[0]), T, cameras, keypoints, distance_m)

    def _array(self, blob: object, dtype: str, shape: tuple[int, ...] | None, what: str) -> np.ndarray:
        """A blob as an array of ``shape`` (None: 1-D, any length); MapError when it is not one."""
        size = np.dtype(dtype).itemsize
        if not isinstance(blob, bytes) or len(blob) % size:
            raise MapError(f"{self.path}: {what}: not a blob of {dtype} values (map damaged?)")
        a = np.frombuffer(blob, dtype=dtype)
        if shape is None:
            return a.copy()
        if a.size != int(np.prod(shape)):
            raise MapError(f"{self.path}: {what}: {a.size} values, expected {int(np.prod(shape))}")
        return a.reshape(shape).copy()

    def stats(self, route_length_m: float | None = None) -> MapStats:
        """The size report: bytes in total and per km of route (see :class:`MapStats`)."""
        frames = len(self)
        per_scale = {int(s): int(n) for s, n in self._rows(
            "SELECT scale, sum(count) FROM keypoints GROUP BY scale ORDER BY scale", what="keypoints")}
        kp_bytes = int(self._rows(
            "SELECT coalesce(sum(length(points) + length(descriptors) + length(weights)), 0) FROM keypoints",
            what="keypoints")[0][0])
        page_count = int(self._rows("PRAGMA page_count")[0][0])
        page_size = int(self._rows("PRAGMA page_size")[0][0])
        total = page_count * page_size
        if route_length_m is None:
            route_length_m = self.meta.get("route_length_m")
        if route_length_m is None:
            xy = np.array(self._rows("SELECT x, y FROM frames ORDER BY stamp_ns, id", what="frames"), dtype=float)
            route_length_m = float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum()) if len(xy) > 1 else 0.0
        route_length_m = float(route_length_m)
        mb_per_km = total / 1e6 / (route_length_m / 1000.0) if route_length_m > 0 else float("nan")
        return MapStats(frames, per_scale, total, kp_bytes, route_length_m, mb_per_km,
                        total / frames if frames else float("nan"), "rtree" if self._rtree else "btree")
