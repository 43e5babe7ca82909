"""sensor_msgs/PointCloud2 payloads <-> LidarScan arrays, for any field layout.

Reading takes what a LiDAR driver may write:
- ``x``, ``y``, ``z``: float32 or float64 (any other type is an error: integer coordinates carry a
  driver-specific scale);
- ``intensity`` (optional, any numeric type) -> float32, zeros when absent;
- ``ring`` (optional, any integer type holding 0..65535) -> uint16, zeros when absent;
- per-point time (optional) under the first of :data:`TIME_FIELDS` present, any numeric type,
  returned as float64 seconds relative to the header stamp. Integer fields are nanoseconds after
  the stamp (as Ouster's ``t`` and Livox's ``offset_time``); float fields are read in seconds if that
  puts every point within :data:`MAX_SWEEP_S` of the stamp, either as relative seconds
  (Velodyne's ``time``) or absolute ones (Hesai and Robosense ``timestamp``), the reading closer
  to the stamp winning; else in nanoseconds, relative or absolute (Livox ``timestamp``), the same
  way; none fitting is an error;
- organized clouds (height > 1) are flattened row by row, and points with a non-finite
  coordinate (the holes of an organized cloud) are dropped with their attributes;
- ``is_bigendian``, ``point_step`` and ``row_step`` padding are honoured.

Writing uses one layout: x, y, z, intensity float32, ring uint16, plus ``time`` float64
(relative seconds) when the scan has per-point time.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

# sensor_msgs/PointField datatype -> numpy type code
POINTFIELD_TYPES: dict[int, str] = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4",
                                    7: "f4", 8: "f8"}
POINTFIELD_NAMES: dict[int, str] = {1: "INT8", 2: "UINT8", 3: "INT16", 4: "UINT16", 5: "INT32",
                                    6: "UINT32", 7: "FLOAT32", 8: "FLOAT64"}
TIME_FIELDS: tuple[str, ...] = ("t", "time", "timestamp", "time_stamp", "offset_time")
MAX_SWEEP_S = 2.0  # s: per-point times further than this from the header stamp are not a sweep's
_FLOAT = (7, 8)


@dataclass(frozen=True, slots=True)
class Field:
    """One sensor_msgs/PointField: name, byte offset in the point, datatype code, count."""

    name: str
    offset: int
    datatype: int
    count: int = 1


@dataclass(frozen=True, slots=True)
class CloudArrays:
    """What a LidarScan holds, decoded: points (N, 3) float32, intensity (N,) float32,
    ring (N,) uint16, point_time (N,) float64 s relative to the stamp or None."""

    points: np.ndarray
    intensity: np.ndarray
    ring: np.ndarray
    point_time: np.ndarray | None


def _relative_times(values: np.ndarray, datatype: int, stamp_ns: int, name: str) -> np.ndarray:
    v = values.astype(np.float64)
    if not np.all(np.isfinite(v)):
        raise ValueError(f"PointCloud2 time field {name!r} holds non-finite values")
    if v.size == 0:
        return v
    # groups of readings, tried in order; within a group the one closest to the stamp wins
    groups: list[list[tuple[str, np.ndarray]]] = [[("nanoseconds after the stamp", v * 1e-9)]]
    if datatype in _FLOAT:
        groups = [[("seconds after the stamp", v), ("absolute seconds", v - stamp_ns * 1e-9)],
                  [("nanoseconds after the stamp", v * 1e-9),
                   ("absolute nanoseconds", (v - float(stamp_ns)) * 1e-9)]]
    for group in groups:
        fits = [(float(np.max(np.abs(rel))), rel) for _what, rel in group
                if float(np.max(np.abs(rel))) <= MAX_SWEEP_S]
        if fits:
            return min(fits, key=lambda f: f[0])[1]
    tried = ", ".join(what for group in groups for what, _rel in group)
    raise ValueError(f"PointCloud2 time field {name!r} ({POINTFIELD_NAMES[datatype]}, values "
                     f"{float(v.min()):.6g} .. {float(v.max()):.6g}) is within {MAX_SWEEP_S} s "
                     f"of the stamp ({stamp_ns} ns) read as none of: {tried}")


def decode_cloud(fields: Sequence[Field], data: Any, width: int, height: int, point_step: int,
                 row_step: int, is_bigendian: bool, stamp_ns: int) -> CloudArrays:
    """The arrays of a PointCloud2 payload (see the module docstring); ValueError, one line,
    for a layout that cannot be read."""
    endian = ">" if is_bigendian else "<"
    step, w, h, rstep = int(point_step), int(width), int(height), int(row_step)
    by_name: dict[str, Field] = {}
    for f in fields:
        by_name.setdefault(f.name, f)
    have = sorted(by_name)
    for axis in ("x", "y", "z"):
        if axis not in by_name:
            raise ValueError(f"PointCloud2 lacks field {axis!r} (has {have})")
        if by_name[axis].datatype not in _FLOAT:
            raise ValueError(f"PointCloud2 field {axis!r} must be FLOAT32 or FLOAT64, got "
                             f"{POINTFIELD_NAMES.get(by_name[axis].datatype, by_name[axis].datatype)}")
    time_name = next((n for n in TIME_FIELDS if n in by_name), None)
    wanted = ["x", "y", "z"] + [n for n in ("intensity", "ring") if n in by_name]
    wanted += [time_name] if time_name else []
    names, formats, offsets = [], [], []
    for name in wanted:
        f = by_name[name]
        if f.datatype not in POINTFIELD_TYPES:
            raise ValueError(f"PointCloud2 field {name!r} has unknown datatype {f.datatype}")
        code = POINTFIELD_TYPES[f.datatype]
        size = np.dtype(code).itemsize
        if f.offset < 0 or f.offset + size > step:
            raise ValueError(f"PointCloud2 field {name!r} at offset {f.offset} ({size} bytes) "
                             f"does not fit a point of {step} bytes")
        names.append(name)
        formats.append(endian + code)  # a field with count > 1: its first element
        offsets.append(int(f.offset))
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": step})
    raw = np.frombuffer(data, np.uint8) if not isinstance(data, np.ndarray) else data.reshape(-1)
    if rstep < w * step:
        raise ValueError(f"PointCloud2 row_step {rstep} bytes is shorter than {w} points of "
                         f"{step} bytes")
    if raw.size < h * rstep:
        raise ValueError(f"PointCloud2 data has {raw.size} bytes, expected {h} rows of "
                         f"{rstep} bytes with {w} points of {step} bytes")
    rows = raw[:h * rstep].reshape(h, rstep)[:, :w * step]
    cloud = np.ascontiguousarray(rows).reshape(-1).view(dtype)
    xyz = np.stack([cloud["x"], cloud["y"], cloud["z"]], axis=1).astype(np.float64)
    keep = np.all(np.isfinite(xyz), axis=1)
    cloud = cloud[keep]
    n = int(cloud.shape[0])
    points = xyz[keep].astype(np.float32)
    intensity = (cloud["intensity"].astype(np.float32) if "intensity" in names
                 else np.zeros(n, np.float32))
    if "ring" in names:
        if by_name["ring"].datatype in _FLOAT:
            raise ValueError(f"PointCloud2 field 'ring' must be an integer type, got "
                             f"{POINTFIELD_NAMES[by_name['ring'].datatype]}")
        ring_raw = cloud["ring"].astype(np.int64)
        if n and (ring_raw.min() < 0 or ring_raw.max() > 65535):
            raise ValueError(f"PointCloud2 field 'ring' holds {int(ring_raw.min())} .. "
                             f"{int(ring_raw.max())}, expected 0 .. 65535")
        ring = ring_raw.astype(np.uint16)
    else:
        ring = np.zeros(n, np.uint16)
    point_time = (_relative_times(cloud[time_name], by_name[time_name].datatype, stamp_ns,
                                  time_name) if time_name else None)
    return CloudArrays(points, intensity, ring, point_time)


def cloud_layout(with_time: bool) -> tuple[np.dtype, list[Field]]:
    """The layout we write: x, y, z, intensity float32, ring uint16 (18 bytes per point), plus
    time float64 relative seconds (26 bytes) when ``with_time``."""
    names = ["x", "y", "z", "intensity", "ring"]
    formats = ["<f4", "<f4", "<f4", "<f4", "<u2"]
    offsets = [0, 4, 8, 12, 16]
    types = [7, 7, 7, 7, 4]
    if with_time:
        names.append("time")
        formats.append("<f8")
        offsets.append(18)
        types.append(8)
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets,
                      "itemsize": 26 if with_time else 18})
    return dtype, [Field(n, o, t) for n, o, t in zip(names, offsets, types)]
