"""Training pairs for DA4AD: an online image of trials 1..n and the nearest map image of trial 0.

Two parts:

- :func:`build_cache` reads the simulated logs ONCE into a cache folder: map frames of trial 0
  every ``map_spacing_m`` (images, ground-truth poses and the visible LiDAR candidates of each
  camera, z-buffered like map building), online frames of the other trials every
  ``online_spacing_m`` (images and ground-truth poses), all as ``.npy`` files read back by
  memory mapping, so that epochs never touch MCAP or JPEG again. A cache with the same
  fingerprint is kept.
- :class:`PairSampler` draws pair ``i`` from ``numpy.random.default_rng([seed, i])`` alone, so a
  resumed run sees exactly the pairs an uninterrupted run would: an online frame, a truth offset
  drawn within the coarse search range (prior = truth composed with the inverse offset), the map
  frame nearest to the PRIOR (as online), and keypoints: K random candidates, then FPS (the
  paper's training selection), per scale.

The held-out split (never trained on, used by evaluation): the last ``held_out_fraction`` of the
route by arc length, in every trial. Arc length is measured along trial 0's ground-truth path;
other trials' frames are projected onto it (nearest point of similar heading). Training frames,
map and online, end ``held_out_margin_m`` before the held-out segment starts, so that no training
image looks into it. That margin strip is the *validation* segment: never trained on and never
evaluated, it is where the covariance calibration is fitted (errors on frames the network has
seen are optimistic).
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Sequence

import numpy as np
from numpy.typing import ArrayLike
from scipy.spatial import cKDTree
from tqdm import tqdm

from da4ad.core.so3 import wrap_angle, yaw_of
from da4ad.io.errors import InputError, LogError
from da4ad.io.outputs import AtomicFile, atomic_write_text
from da4ad.io.poses import PoseTrack
from da4ad.io.records import CameraInfo
from da4ad.io.profile import SensorProfile, load_profile
from da4ad.io.topics import TopicConfig

from .config import DataConfig, SamplerConfig, SplitConfig
from .frames import PoseKind, ground_truth_track, posed_frames
from .keypoints import select_keypoints
from .mapping import visible_lidar_points

log = logging.getLogger(__name__)

CACHE_VERSION = 1
MAX_MAP_LEAD_M = 12.0  # m, map frames a validation cache keeps before its strip (nearest-frame search: 10 m)


# ---- manifest and route coordinate ------------------------------------------------------------

@dataclass(frozen=True)
class TrialLog:
    """One simulated trial: index, name, condition and log path."""

    index: int
    name: str
    condition: str
    path: Path


def read_manifest(data_dir: str | Path) -> tuple[dict, list[TrialLog]]:
    """The simulator's manifest.json of a data folder and its trials (InputError when absent)."""
    data_dir = Path(data_dir)
    path = data_dir / "manifest.json"
    if not path.is_file():
        raise InputError(f"{path}: no manifest.json; simulate the data first (`da4ad simulate {data_dir}`)")
    try:
        m = json.loads(path.read_text())
        trials = [TrialLog(int(t["index"]), str(t["name"]), str(t["condition"]), data_dir / t["path"])
                  for t in m["trials"]]
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as err:
        raise InputError(f"{path}: not a simulator manifest ({err})") from None
    for t in trials:
        if not t.path.is_file():
            raise InputError(f"{path}: trial {t.index} log {t.path.name} is missing")
    return m, sorted(trials, key=lambda t: t.index)


class RouteCoordinate:
    """Arc length along the mapping trial's ground-truth path.

    track: trial 0's PoseTrack. ``arc_length(xy (N, 2), yaw (N,))`` -> (N,) m: the arc length of
    the nearest path sample whose heading is within 60 deg (a crossing street is not the route).
    """

    def __init__(self, track: PoseTrack, step_m: float = 0.5) -> None:
        pos = track.positions[:, :2]
        seg = np.linalg.norm(np.diff(pos, axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(seg)])
        # resample by distance (a stop leaves many samples at one place)
        grid = np.arange(0.0, s[-1] + step_m, step_m)
        keep = np.concatenate([[True], np.diff(s) > 1e-6])
        s_u, pos_u = s[keep], pos[keep]
        self.s = np.minimum(grid, s_u[-1])
        self.xy = np.column_stack([np.interp(self.s, s_u, pos_u[:, k]) for k in range(2)])
        d = np.gradient(self.xy, axis=0) if len(self.xy) > 1 else np.array([[1.0, 0.0]])
        self.heading = np.arctan2(d[:, 1], d[:, 0])
        self.length_m = float(s_u[-1])
        self._tree = cKDTree(self.xy)

    def arc_length(self, xy: ArrayLike, yaw: ArrayLike) -> np.ndarray:
        """(N,) arc length (m) of positions xy (N, 2) with headings yaw (N,) rad."""
        xy = np.atleast_2d(np.asarray(xy, dtype=np.float64))
        yaw = np.atleast_1d(np.asarray(yaw, dtype=np.float64))
        k = min(16, len(self.s))
        _, idx = self._tree.query(xy, k=k)
        idx = idx.reshape(len(xy), k)
        dyaw = np.abs(wrap_angle(self.heading[idx] - yaw[:, None]))
        ok = dyaw < math.radians(60.0)
        first = np.where(ok.any(1), ok.argmax(1), 0)  # nearest first; fall back to the nearest
        return self.s[idx[np.arange(len(xy)), first]]

    def held_out_start_m(self, split: SplitConfig) -> float:
        """Arc length where the held-out segment starts."""
        return (1.0 - split.held_out_fraction) * self.length_m

    def training_end_m(self, split: SplitConfig) -> float:
        """Arc length where training frames end."""
        return self.held_out_start_m(split) - split.held_out_margin_m


def route_coordinate(data_dir: str | Path, topics: TopicConfig = TopicConfig(),
                     profile: SensorProfile | None = None) -> RouteCoordinate:
    """The route coordinate of a data folder (trial 0's poses: the profile's mapping_pose)."""
    _, trials = read_manifest(data_dir)
    mapping = [t for t in trials if t.index == 0]
    if not mapping:
        raise InputError(f"{data_dir}: the manifest has no trial 0 (the mapping run)")
    return RouteCoordinate(ground_truth_track(mapping[0].path, topics, profile=profile, kind="mapping"))


# ---- the cache -------------------------------------------------------------------------------------

def _fingerprint(conf: DataConfig, trials: list[TrialLog], segment: str = "training",
                 spacing: float | None = None, profile: SensorProfile | None = None) -> str:
    parts: list = [CACHE_VERSION, conf.model_dump(mode="json"),
                   [(t.index, t.path.name, t.path.stat().st_size) for t in trials]]
    if segment != "training" or (spacing is not None and spacing != conf.online_spacing_m):
        parts.append([segment, spacing])  # the training cache keeps its old fingerprint
    if profile is not None and profile != load_profile(None):
        parts.append(profile.model_dump(mode="json"))  # another log layout: other frames
    blob = json.dumps(parts, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def first_stamp_at(log: str | Path, route: "RouteCoordinate", s: float,
                   topics: TopicConfig = TopicConfig(), profile: SensorProfile | None = None,
                   kind: PoseKind = "truth") -> int | None:
    """The first stamp (int ns, on a 10 Hz grid from the start of the profile's ``kind`` pose
    source) at which a trial has reached arc length ``s`` m of the route; None when it never does."""
    track = ground_truth_track(log, topics, profile=profile, kind=kind)
    t = np.arange(track.start_ns, track.end_ns, 100_000_000, dtype=np.int64)
    pos, rot = track.interpolate(t)
    inside = np.flatnonzero(route.arc_length(pos[:, :2], rot.as_euler("ZYX")[:, 0]) >= s)
    return int(t[inside[0]]) if inside.size else None


def weights_split(info: dict) -> SplitConfig:
    """The held-out split a weights' JSON records (``train_config.data.split``; defaults when absent)."""
    return SplitConfig(**info.get("train_config", {}).get("data", {}).get("split", {}))


def _read_from(log: Path, route: "RouteCoordinate", s: float, topics: TopicConfig,
               profile: SensorProfile | None, kind: PoseKind) -> int | None:
    """Where to start reading a log for frames from arc length ``s``: a second before the trial
    gets there (None: from the start)."""
    if s <= 0.0:
        return None
    t = first_stamp_at(log, route, s, topics, profile, kind)
    return None if t is None else t - 1_000_000_000


def _camera_dict(info: CameraInfo) -> dict:
    return {"name": info.name, "width": info.width, "height": info.height, "K": np.asarray(info.K).tolist(),
            "T_body_camera": np.asarray(info.T_body_camera).tolist()}


def _camera_from(d: dict) -> CameraInfo:
    return CameraInfo(d["name"], int(d["width"]), int(d["height"]), np.array(d["K"]), np.array(d["T_body_camera"]))


def _used_trials(data_dir: Path, conf: DataConfig) -> tuple[list[TrialLog], list[int]]:
    _, trials = read_manifest(data_dir)
    online_ids = conf.trials if conf.trials is not None else [t.index for t in trials if t.index != 0]
    by_index = {t.index: t for t in trials}
    for i in [0, *online_ids]:
        if i not in by_index:
            raise InputError(f"{data_dir}/manifest.json: no trial {i} (have {sorted(by_index)})")
    if 0 in online_ids:
        raise InputError("data.trials: trial 0 is the mapping run, not an online trial")
    return [by_index[0]] + [by_index[i] for i in online_ids], list(online_ids)


def cache_fingerprint(data_dir: str | Path, conf: DataConfig, profile: SensorProfile | None = None) -> str:
    """The fingerprint a cache of these logs, settings and sensor profile carries (without
    building it)."""
    return _fingerprint(conf, _used_trials(Path(data_dir), conf)[0], profile=profile)


Segment = Literal["training", "validation", "all"]


def segment_range(route: "RouteCoordinate", split: SplitConfig, segment: Segment) -> tuple[float, float]:
    """Arc-length range [begin, end) m of the online frames of a cache segment: ``training`` from
    the route start to the training end; ``validation`` the margin strip between the training
    end and the held-out start (never trained on, never evaluated); ``all`` the whole route (a
    calibration data set of its own: another town, never trained on)."""
    if segment == "training":
        return 0.0, route.training_end_m(split)
    if segment == "all":
        return 0.0, route.length_m
    begin, end = route.training_end_m(split), route.held_out_start_m(split)
    if end - begin <= 0.0:
        raise InputError("split.held_out_margin_m is 0: there is no validation strip to calibrate on")
    return begin, end


def build_cache(data_dir: str | Path, conf: DataConfig, cache_dir: str | Path,
                topics: TopicConfig = TopicConfig(), progress: bool = True,
                segment: Segment = "training", online_spacing_m: float | None = None,
                profile: SensorProfile | None = None) -> Path:
    """Read one segment of every trial into ``cache_dir`` (kept when its fingerprint matches):
    online frames with arc length in :func:`segment_range` (every ``online_spacing_m``, default
    the config's), map frames of trial 0 from MAX_MAP_LEAD_M before it to its end. ``profile``:
    where the sensors and poses are in the logs (None: the simulator's, renamed by ``topics``);
    trial 0 is posed by its mapping_pose, the online trials by their truth_pose.
    Returns cache_dir."""
    data_dir, cache_dir = Path(data_dir), Path(cache_dir)
    used, online_ids = _used_trials(data_dir, conf)
    by_index = {t.index: t for t in used}
    spacing = conf.online_spacing_m if online_spacing_m is None else float(online_spacing_m)
    fp = _fingerprint(conf, used, segment, spacing, profile)
    meta_path = cache_dir / "cache.json"
    if meta_path.is_file():
        try:
            if json.loads(meta_path.read_text()).get("fingerprint") == fp:
                log.info("%s: training cache exists with the same settings, kept", cache_dir)
                return cache_dir
        except json.JSONDecodeError:
            pass
    cache_dir.mkdir(parents=True, exist_ok=True)
    if meta_path.exists():
        meta_path.unlink()  # incomplete until the new cache.json is written last

    route = RouteCoordinate(ground_truth_track(by_index[0].path, topics, profile=profile, kind="mapping"))
    s_begin, s_end = segment_range(route, conf.split, segment)
    cams = list(conf.cameras)
    cameras: dict[str, dict] = {}

    # map frames of trial 0 with their candidates
    imgs, poses, stamps, arcs, uvs, xyzs, counts = [], [], [], [], [], [], []
    map_begin = s_begin - MAX_MAP_LEAD_M if s_begin > 0.0 else 0.0
    bar = _route_bar("cache map frames", map_begin, s_end, progress)
    for pf in posed_frames(by_index[0].path, cams, topics, conf.map_spacing_m, with_lidar=True,
                           start_ns=_read_from(by_index[0].path, route, map_begin, topics, profile, "mapping"),
                           profile=profile, poses="mapping"):
        s = float(route.arc_length(pf.T_world_body[None, :2, 3], [float(yaw_of(pf.T_world_body[:3, :3]))])[0])
        if s < map_begin:
            continue
        if s >= s_end:
            break
        for c in cams:
            cameras.setdefault(c, _camera_dict(pf.cameras[c]))
            uv, pw, _ = visible_lidar_points(pf.lidar_points(), pf.T_world_body, pf.cameras[c], conf.visibility)
            uvs.append(uv.astype(np.float32))
            xyzs.append((pw - pf.T_world_body[:3, 3]).astype(np.float32))
            counts.append(len(uv))
        imgs.append(np.stack([pf.images[c] for c in cams]))
        poses.append(pf.T_world_body)
        stamps.append(pf.stamp_ns)
        arcs.append(s)
        _bar_to(bar, s - map_begin)
    _bar_to(bar, bar.total)  # the segment is walked: the bar ends at its total
    bar.close()
    if not imgs:
        raise LogError(f"{by_index[0].path}: no map frame with LiDAR in the {segment} segment "
                       f"({map_begin:.0f} m <= s < {s_end:.0f} m)")
    _save_npy(cache_dir / "map_images.npy", np.stack(imgs))
    _save_npy(cache_dir / "map_poses.npy", np.stack(poses))
    _save_npy(cache_dir / "cand_uv.npy", np.concatenate(uvs))
    _save_npy(cache_dir / "cand_xyz.npy", np.concatenate(xyzs))
    _save_npy(cache_dir / "cand_offsets.npy", np.concatenate([[0], np.cumsum(counts)]).astype(np.int64))
    map_info = {"frames": len(imgs), "stamps": stamps, "arc_length_m": arcs}
    del imgs

    online: list[dict] = []
    for i in online_ids:
        t = by_index[i]
        imgs, poses, stamps, arcs = [], [], [], []
        bar = _route_bar(f"cache trial {i} {t.name}", s_begin, s_end, progress)
        for pf in posed_frames(t.path, cams, topics, spacing,
                               start_ns=_read_from(t.path, route, s_begin, topics, profile, "truth"),
                               profile=profile, poses="truth"):
            T = pf.T_world_body
            s = float(route.arc_length(T[None, :2, 3], [float(yaw_of(T[:3, :3]))])[0])
            if s < s_begin:
                continue
            if s >= s_end:
                # the route is driven once from start to end: past s_end only held-out frames follow
                break
            imgs.append(np.stack([pf.images[c] for c in cams]))
            poses.append(T)
            stamps.append(pf.stamp_ns)
            arcs.append(s)
            _bar_to(bar, s - s_begin)
        _bar_to(bar, bar.total)
        bar.close()
        if not imgs:
            log.warning("trial %d: no frame in the %s segment", i, segment)
            continue
        _save_npy(cache_dir / f"online_{i:02d}_images.npy", np.stack(imgs))
        _save_npy(cache_dir / f"online_{i:02d}_poses.npy", np.stack(poses))
        online.append({"trial": i, "name": t.name, "condition": t.condition, "frames": len(imgs),
                       "stamps": stamps, "arc_length_m": arcs})
    if not online:
        raise LogError(f"{data_dir}: no online frame in the {segment} segment of trials {online_ids}")
    meta = {"version": CACHE_VERSION, "fingerprint": fp, "config": conf.model_dump(mode="json"),
            "segment": segment, "online_spacing_m": spacing, "begin_m": s_begin, "end_m": s_end,
            "cameras": cameras, "camera_order": cams, "route_length_m": route.length_m,
            "held_out_start_m": route.held_out_start_m(conf.split), "training_end_m": s_end,
            "map": map_info, "online": online}
    atomic_write_text(meta_path, json.dumps(meta))  # last: the cache is complete from here on
    return cache_dir


def _route_bar(desc: str, begin_m: float, end_m: float, progress: bool) -> tqdm:
    """A bar over the route's arc length [begin_m, end_m) in metres: a cache walks its segment of
    the route once, so the total is known before the first frame (moved by :func:`_bar_to`)."""
    return tqdm(total=max(end_m - begin_m, 0.0), desc=desc, disable=not progress, leave=False,
                bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.0f}/{total:.0f} m of route [{elapsed}<{remaining}]")


def _bar_to(bar: tqdm, position_m: float) -> None:
    """Move the bar to ``position_m`` (never back, never past its total)."""
    position_m = min(position_m, bar.total)
    if position_m > bar.n:
        bar.update(position_m - bar.n)


def _save_npy(path: Path, array: np.ndarray) -> None:
    """``np.save`` through an AtomicFile (temporary name, fsync, rename; an OS failure is an
    OutputError naming the file)."""
    with AtomicFile(path, "wb") as f:
        np.save(f, array)


# ---- pairs -------------------------------------------------------------------------------------------

@dataclass
class Pair:
    """One training sample.

    online, map_image: (H, W, 3) uint8 RGB; camera: their CameraInfo (one camera, both sides);
    keypoints {s: (uv (M, 2) float32 map-image pixels, points_world (M, 3) float64 m)};
    T_world_prior (4, 4); truth (3,) (dx, dy, dyaw) with T_world_true = T_world_prior @ T(truth);
    online_index, map_index: frame indices in the cache; trial: the online trial; source: the
    cache (data folder) it comes from, in the sampler's order.
    """

    online: np.ndarray
    map_image: np.ndarray
    camera: CameraInfo
    keypoints: dict[int, tuple[np.ndarray, np.ndarray]]
    T_world_prior: np.ndarray
    truth: np.ndarray
    online_index: int
    map_index: int
    trial: int
    source: int = 0


class TrainingCache:
    """Memory-mapped view of a cache folder written by :func:`build_cache`."""

    def __init__(self, cache_dir: str | Path) -> None:
        self.dir = Path(cache_dir)
        meta_path = self.dir / "cache.json"
        if not meta_path.is_file():
            raise InputError(f"{self.dir}: no complete training cache (cache.json missing)")
        self.meta = json.loads(meta_path.read_text())
        if self.meta.get("version") != CACHE_VERSION:
            raise InputError(f"{meta_path}: cache version {self.meta.get('version')}, expected {CACHE_VERSION}")
        self.camera_order: list[str] = list(self.meta["camera_order"])
        self.cameras = {c: _camera_from(d) for c, d in self.meta["cameras"].items()}
        self.map_images = np.load(self.dir / "map_images.npy", mmap_mode="r")  # (Nm, C, H, W, 3)
        self.map_poses = np.load(self.dir / "map_poses.npy")
        self.cand_uv = np.load(self.dir / "cand_uv.npy", mmap_mode="r")
        self.cand_xyz = np.load(self.dir / "cand_xyz.npy", mmap_mode="r")
        self.cand_offsets = np.load(self.dir / "cand_offsets.npy")
        self.online_images, self.online_poses, online_trials = [], [], []
        for o in self.meta["online"]:
            self.online_images.append(np.load(self.dir / f"online_{o['trial']:02d}_images.npy", mmap_mode="r"))
            self.online_poses.append(np.load(self.dir / f"online_{o['trial']:02d}_poses.npy"))
            online_trials.append(np.full(o["frames"], o["trial"]))
        # a flat index over all online frames: (trial slot, frame)
        self.online_slot = np.concatenate([np.full(o["frames"], k) for k, o in enumerate(self.meta["online"])])
        self.online_frame = np.concatenate([np.arange(o["frames"]) for o in self.meta["online"]])
        self.online_trial = np.concatenate(online_trials)
        self._map_tree = cKDTree(self.map_poses[:, :2, 3])
        self.map_yaw = np.arctan2(self.map_poses[:, 1, 0], self.map_poses[:, 0, 0])

    @property
    def n_online(self) -> int:
        """Number of online frames."""
        return int(self.online_slot.size)

    def candidates(self, map_index: int, camera: int) -> tuple[np.ndarray, np.ndarray]:
        """(uv (N, 2) float64 px, points_world (N, 3) float64 m) of a map frame's camera."""
        k = map_index * len(self.camera_order) + camera
        a, b = int(self.cand_offsets[k]), int(self.cand_offsets[k + 1])
        uv = np.asarray(self.cand_uv[a:b], dtype=np.float64)
        pw = np.asarray(self.cand_xyz[a:b], dtype=np.float64) + self.map_poses[map_index, :3, 3]
        return uv, pw

    def nearest_map_frame(self, T: np.ndarray, max_distance_m: float, max_yaw_rad: float = math.radians(45.0)
                          ) -> int | None:
        """Index of the map frame nearest to a pose's position with a heading within max_yaw_rad."""
        k = min(8, len(self.map_poses))
        dist, idx = self._map_tree.query(T[:2, 3], k=k)
        yaw = float(yaw_of(T[:3, :3]))
        for d, i in zip(np.atleast_1d(dist), np.atleast_1d(idx)):
            if d > max_distance_m:
                return None
            if abs((self.map_yaw[i] - yaw + math.pi) % (2 * math.pi) - math.pi) < max_yaw_rad:
                return int(i)
        return None


def offset_transform(offset: np.ndarray) -> np.ndarray:
    """T(dx, dy, dyaw) (4, 4)."""
    c, s = math.cos(offset[2]), math.sin(offset[2])
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:2, 3] = offset[:2]
    return T


def batch_shard(batch_size: int, rank: int = 0, world_size: int = 1) -> range:
    """The samples of a global batch of ``batch_size`` that process ``rank`` of ``world_size``
    draws: contiguous, sizes differing by at most one (the first ``batch_size % world_size``
    processes take one more); over the ranks a partition of ``range(batch_size)`` in order."""
    if not 0 <= rank < world_size or world_size > batch_size:
        raise InputError(f"batch_shard: rank {rank} of {world_size} processes for a batch of {batch_size} "
                         "(every process needs at least one sample)")
    base, extra = divmod(batch_size, world_size)
    start = rank * base + min(rank, extra)
    return range(start, start + base + (1 if rank < extra else 0))


class PairSampler:
    """Pair ``i`` of a training run, a pure function of (seed, i) and the caches.

    Several caches (towns) pool their online frames: pair i draws one of all their frames
    uniformly and pairs it with a map frame of the same cache. With one cache the draws are
    those of a single-town run."""

    def __init__(self, caches: TrainingCache | Sequence[TrainingCache], conf: SamplerConfig,
                 scales: tuple[int, ...], seed: int, cameras: list[str] | None = None) -> None:
        self.caches = [caches] if isinstance(caches, TrainingCache) else list(caches)
        if not self.caches:
            raise InputError("no training cache to draw pairs from")
        self.conf, self.scales, self.seed = conf, tuple(scales), int(seed)
        self.cameras = list(cameras or self.caches[0].camera_order)
        for cache in self.caches:
            for c in self.cameras:
                if c not in cache.camera_order:
                    raise InputError(f"cameras: {c!r} is not in the training cache {cache.dir} "
                                     f"({cache.camera_order})")
        # the flat index of each cache's first online frame, then the total
        self._first = np.cumsum([0] + [cache.n_online for cache in self.caches])

    def batch(self, i: int, samples: Sequence[int] | range, camera: str | None = None) -> list[Pair]:
        """The pairs ``samples`` of batch ``i`` (all of one camera, :meth:`camera_for` by default):
        a process's shard of the global batch (:func:`batch_shard`) or the whole of it."""
        cam = self.camera_for(i) if camera is None else camera
        return [self.pair(i, cam, b) for b in samples]

    def camera_for(self, i: int) -> str:
        """The camera of batch i (one camera per batch: the matcher takes one CameraInfo)."""
        return self.cameras[int(np.random.default_rng([self.seed, i, 7]).integers(len(self.cameras)))]

    def pair(self, i: int, camera: str | None = None, sub: int = 0) -> Pair:
        """Sample ``sub`` of batch ``i`` (camera: default :meth:`camera_for`): deterministic in
        (seed, i, sub)."""
        rng = np.random.default_rng([self.seed, i, sub])
        c = self.conf
        cam_name = self.camera_for(i) if camera is None else camera
        for _ in range(100):  # redraw when no map frame is near or it has too few candidates
            j = int(rng.integers(self._first[-1]))
            source = int(np.searchsorted(self._first, j, side="right")) - 1
            cache = self.caches[source]
            j -= int(self._first[source])
            camera_slot = cache.camera_order.index(cam_name)
            slot, fr = int(cache.online_slot[j]), int(cache.online_frame[j])
            T_true = cache.online_poses[slot][fr]
            truth = np.array([rng.uniform(-c.prior_range_m, c.prior_range_m),
                              rng.uniform(-c.prior_range_m, c.prior_range_m),
                              math.radians(rng.uniform(-c.prior_range_deg, c.prior_range_deg))])
            T_prior = T_true @ np.linalg.inv(offset_transform(truth))
            m = cache.nearest_map_frame(T_prior, c.max_map_distance_m)
            if m is None:
                continue
            uv, pw = cache.candidates(m, camera_slot)
            if len(uv) < c.min_candidates:
                continue
            kps = {}
            for s in self.scales:
                sel = select_keypoints(uv, pw, c.keypoints_per_scale, "fps", None, c.num_candidates, rng)
                kps[s] = (uv[sel].astype(np.float32), pw[sel])
            online = np.asarray(cache.online_images[slot][fr, camera_slot])
            online = self._augment(online, rng)
            return Pair(online, np.asarray(cache.map_images[m, camera_slot]), cache.cameras[cam_name], kps,
                        T_prior, truth, j, m, int(cache.online_trial[j]), source)
        raise InputError(f"{', '.join(str(c.dir) for c in self.caches)}: no usable pair found in 100 "
                         f"draws (map frames too far or too few LiDAR candidates)")

    def _augment(self, image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Seeded gain and contrast jitter of the online image (uint8 in, uint8 out)."""
        c = self.conf
        if c.brightness <= 0 and c.contrast <= 0:
            return image
        gain = 1.0 + rng.uniform(-c.brightness, c.brightness)
        contrast = 1.0 + rng.uniform(-c.contrast, c.contrast)
        x = image.astype(np.float32)
        mean = x.mean()
        x = (x - mean) * contrast + mean * gain
        return np.clip(x + 0.5, 0, 255).astype(np.uint8)
