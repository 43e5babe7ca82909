"""Pipeline stage ``build-map``: the DA4AD map database from the mapping trial's log.

``main(conf, mapping_log, out, weights) -> Path`` (hloc style; a map already built with the same
settings, weights and log is kept). For map frames every ``spacing_m`` metres of travel:

1. the LiDAR scan nearest in time (world coordinates, from the log's ground truth and
   /tf_static) is projected into each camera; a coarse z-buffer (:func:`visible_lidar_points`)
   drops points that the camera cannot see although the LiDAR, mounted elsewhere, did (the
   surface behind a pole, a parked car, a tree trunk), and a one-pixel buffer keeps the nearest
   point per pixel: the survivors are the AKS candidates;
2. LFE inference on the frame's images (all cameras in one batch);
3. per scale s in {2, 4, 8}: the attention heatmap sampled at the candidates is the weight of
   WFPS (paper eq. 2; FPS / top-K / random as presets for the ablations), K random candidates
   first, M keypoints kept per camera;
4. keypoints' 3-D world points, descriptors (float16 in the file) and attention weights, the
   frame's pose and cameras go to :class:`~.mapdb.MapDB`;
5. the SIFT baseline's features of the same frame (with the same visible LiDAR points) go to
   their own table of the same file (:mod:`.baseline`).

The size of the DA4AD part is recorded (meta ``da4ad_bytes``) before the SIFT table is added,
so the MB/km figure of the learned map does not include the baseline's features.

Several drives of one area make one map (their frames in the order given). :mod:`.tiles` builds
the same map in parallel square tiles and merges them (``da4ad batch build-map``).
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import time
from dataclasses import asdict, dataclass
from collections.abc import Callable, Iterable, Iterator, Sequence, Sized
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from scipy.ndimage import minimum_filter
from tqdm import tqdm

from da4ad.io.datum import DatumChoice, datum_from_track, resolve_datum
from da4ad.io.errors import InputError, MapError
from da4ad.io.geodesy import geodetic_to_enu
from da4ad.io.outputs import atomic_path, remove_stale_temps
from da4ad.io.records import CameraInfo, GnssFix
from da4ad.io.profile import SensorProfile
from da4ad.io.progress import SpanBar
from da4ad.io.topics import TopicConfig

from .config import MappingConfig, VisibilityConfig
from .frames import LogSensors, PosedFrame, posed_frames, resolve_profile
from .geometry import project_world_points, sample_at_pixels
from .keypoints import select_keypoints
from .mapdb import DATUM_META, MapDB, MapKeypoints
from .model import LFE
from .network import default_weights_path, file_sha256, images_to_tensor, load_network, resolve_device

if TYPE_CHECKING:
    from .baseline import SiftBaseline  # for the annotation; imported at run time only where a SIFT map is built

log = logging.getLogger(__name__)

DATUM_AGREE_M = 0.01  # m, the largest offset between two drives' datums taken as one map frame


# ---- LiDAR visibility ---------------------------------------------------------------------------

def visible_lidar_points(points_world: np.ndarray, T_world_body: np.ndarray, camera: CameraInfo,
                         conf: VisibilityConfig = VisibilityConfig()
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The LiDAR points a camera sees, with a z-buffer against occlusion.

    points_world (N, 3) world m; T_world_body (4, 4) the image's body pose. A point projected
    into the image is kept when its depth is at most ``nearest + max(tol_m, rel * nearest)``, with
    ``nearest`` the smallest depth of any point within the ``window_cells`` x ``window_cells``
    neighbourhood of ``cell_px`` pixel cells around it: a sparse LiDAR leaves gaps of a few pixels
    between its points on a foreground surface, through which background points seen from the
    LiDAR's viewpoint would otherwise show. Of several survivors in one pixel the nearest is kept.
    Returns uv (M, 2) float64 pixels, points (M, 3) float64 world m, depth (M,) m.
    """
    pw = np.asarray(points_world, dtype=np.float64)
    if pw.ndim != 2 or pw.shape[1] != 3:
        raise InputError(f"visible_lidar_points: points must be (N, 3), got {pw.shape}")
    empty = (np.zeros((0, 2)), np.zeros((0, 3)), np.zeros(0))
    if len(pw) == 0:
        return empty
    uv, depth, valid = project_world_points(pw, T_world_body, camera, conf.min_depth_m)
    valid &= depth <= conf.max_depth_m
    uv, depth, pw = uv[valid], depth[valid], pw[valid]
    if len(pw) == 0:
        return empty
    c = int(conf.cell_px)
    hc, wc = -(-camera.height // c), -(-camera.width // c)
    cell = np.clip(np.floor((uv + 0.5) / c).astype(np.int64), 0, [wc - 1, hc - 1])
    zbuf = np.full(hc * wc, np.inf)
    np.minimum.at(zbuf, cell[:, 1] * wc + cell[:, 0], depth)
    near = minimum_filter(zbuf.reshape(hc, wc), size=int(conf.window_cells), mode="nearest")
    z0 = near[cell[:, 1], cell[:, 0]]
    keep = depth <= z0 + np.maximum(conf.depth_tolerance_m, conf.depth_tolerance_rel * z0)
    uv, depth, pw = uv[keep], depth[keep], pw[keep]
    # one point per pixel: the nearest
    pix = np.floor(uv + 0.5).astype(np.int64)
    flat = pix[:, 1] * camera.width + pix[:, 0]
    order = np.lexsort((depth, flat))
    first = np.ones(order.size, dtype=bool)
    first[1:] = flat[order][1:] != flat[order][:-1]
    sel = order[first]
    return uv[sel], pw[sel], depth[sel]


# ---- keypoints of one map frame ------------------------------------------------------------------

def sample_features(lfe_out: dict[int, tuple[torch.Tensor, torch.Tensor]], scale: int, uv: torch.Tensor,
                    width: int, height: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Descriptors and attention at full-resolution pixels of one scale's maps.

    lfe_out: {s: (desc (B, D, h, w), heat (B, 1, h, w))}; uv (B, N, 2) pixels -> (desc (B, N, D),
    heat (B, N)). Bilinear, the same sampling the matcher applies to the online maps.
    """
    desc, heat = lfe_out[scale]
    d = sample_at_pixels(desc, uv, width, height).permute(0, 2, 1)
    w = sample_at_pixels(heat, uv, width, height)[:, 0]
    return d, w


def frame_keypoints(lfe_out: dict[int, tuple[torch.Tensor, torch.Tensor]], candidates: list[tuple[np.ndarray, np.ndarray]],
                    cameras: list[CameraInfo], conf: MappingConfig, seed: tuple[int, ...]
                    ) -> dict[int, MapKeypoints]:
    """AKS + descriptor sampling for one map frame.

    lfe_out: the LFE output of the frame's images, batch index = camera position; candidates:
    per camera (uv (N_c, 2) px, points_world (N_c, 3) m). seed: the frame's seed tuple (a numpy
    stream per scale and camera derives from it). Returns {scale: MapKeypoints} with all cameras'
    keypoints together (camera_index = camera position).
    """
    out: dict[int, MapKeypoints] = {}
    for scale in sorted(lfe_out):
        pts, des, wts, cis = [], [], [], []
        for ci, (cam, (uv, pw)) in enumerate(zip(cameras, candidates)):
            if len(uv) == 0:
                continue
            dev = lfe_out[scale][0].device
            uv_t = torch.as_tensor(uv, dtype=torch.float32, device=dev)[None]
            # the attention heatmap at every candidate: the weights of WFPS / top-K
            heat = sample_at_pixels(lfe_out[scale][1][ci:ci + 1], uv_t, cam.width, cam.height)[0, 0]
            rng = np.random.default_rng([*seed, scale, ci])
            sel = select_keypoints(uv, pw, conf.keypoints_per_scale, conf.keypoints,
                                   heat.cpu().double().numpy(), conf.num_candidates, rng, conf.keypoint_space)
            one = {s: (lfe_out[s][0][ci:ci + 1], lfe_out[s][1][ci:ci + 1]) for s in (scale,)}
            d, w = sample_features(one, scale, uv_t[:, sel], cam.width, cam.height)
            pts.append(pw[sel])
            des.append(d[0].cpu().numpy())
            wts.append(w[0].cpu().numpy())
            cis.append(np.full(len(sel), ci, dtype=np.int64))
        if pts:
            out[scale] = MapKeypoints(np.concatenate(pts), np.concatenate(des).astype(np.float32),
                                      np.concatenate(wts).astype(np.float32), np.concatenate(cis))
    return out


# ---- the stage -------------------------------------------------------------------------------------

@dataclass
class MapReport:
    """What ``build-map`` wrote: frames, route length, sizes (whole file, DA4AD part, SIFT part),
    MB/km of each, keypoints per scale, wall time."""

    path: str
    frames: int
    route_length_m: float
    bytes_total: int
    bytes_da4ad: int
    bytes_sift: int
    mb_per_km_total: float
    mb_per_km_da4ad: float
    mb_per_km_sift: float
    keypoints_per_scale: dict[int, int]
    wall_s: float
    skipped: bool = False
    datum: dict | None = None  # the map frame's datum (io.datum.DatumChoice.as_dict); None: none stored

    def text(self) -> str:
        """A few lines for the terminal."""
        kp = ", ".join(f"s={s}: {n}" for s, n in sorted(self.keypoints_per_scale.items()))
        return (f"map {self.path}: {self.frames} frames over {self.route_length_m:.0f} m"
                f"{' (kept, same settings)' if self.skipped else f' in {self.wall_s:.1f} s'}\n"
                f"  DA4AD {self.bytes_da4ad / 1e6:.2f} MB = {self.mb_per_km_da4ad:.2f} MB/km; "
                f"SIFT baseline {self.bytes_sift / 1e6:.2f} MB = {self.mb_per_km_sift:.2f} MB/km; "
                f"file {self.bytes_total / 1e6:.2f} MB\n  keypoints {kp}\n  datum: "
                + (self.datum.get("note") or self.datum.get("source", "?") if self.datum else
                   "none (GNSS in a replay needs the log's datum or the profile's gnss.datum)"))


def _fingerprint(conf: MappingConfig, logs: Sequence[Path], weights_sha: str,
                 profile: SensorProfile | None = None) -> str:
    """The map's settings, logs (names and sizes) and weights; a profile other than the packaged one too."""
    sizes = [p.stat().st_size for p in logs]
    names = [p.name for p in logs]
    parts: list = [conf.model_dump(mode="json", exclude={"num_threads", "device"}),
                   *((names[0], sizes[0]) if len(logs) == 1 else (names, sizes)), weights_sha]
    if profile is not None and profile != resolve_profile(None):
        parts.append(profile.model_dump(mode="json"))
    blob = json.dumps(parts, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def map_meta(conf: MappingConfig, logs: Sequence[str | Path], weights: Path, weights_sha: str,
             profile: SensorProfile | None, datum: dict | None) -> dict[str, Any]:
    """The meta a map of ``logs`` starts with: fingerprint, mapping log(s), weights, datum
    (``DatumChoice.as_dict``, None: none stored)."""
    paths = [Path(p) for p in logs]
    meta: dict[str, Any] = {"fingerprint": _fingerprint(conf, paths, weights_sha, profile),
                            "mapping_log": paths[0].name, "weights_sha256": weights_sha, "weights": weights.name}
    if len(paths) > 1:
        meta["mapping_logs"] = [p.name for p in paths]
    if datum is not None:
        meta[DATUM_META] = datum
    return meta


def read_report(path: str | Path, skipped: bool = False) -> MapReport:
    """The size report of an existing map built by :func:`main`."""
    with MapDB.open(path) as db:
        meta = db.meta
        stats = db.stats()
    route = float(meta.get("route_length_m", stats.route_length_m))
    per_km = lambda b: b / 1e6 / (route / 1e3) if route > 0 else float("nan")  # noqa: E731
    da4ad = int(meta.get("da4ad_bytes", stats.bytes_total))
    sift = max(stats.bytes_total - da4ad, 0) if meta.get("sift") else 0
    return MapReport(str(path), stats.frames, route, stats.bytes_total, da4ad, sift, per_km(stats.bytes_total),
                     per_km(da4ad), per_km(sift), stats.keypoints_per_scale, float(meta.get("wall_s", 0.0)), skipped,
                     meta.get(DATUM_META))


def main(conf: MappingConfig, mapping_log: str | Path | Sequence[str | Path], out: str | Path,
         weights: str | Path | None = None, topics: TopicConfig = TopicConfig(), overwrite: bool = False,
         progress: bool = True, profile: SensorProfile | None = None) -> Path:
    """Build the map of ``mapping_log`` into ``out`` (SQLite) with the LFE of ``weights`` (default:
    the shipped weights). Returns ``out``. A map at ``out`` with the same fingerprint (settings,
    weights, logs) is kept; one with another fingerprint is replaced (MapError without overwrite
    when it is not a map we built). ``profile``: where the cameras, the LiDAR and the mapping
    poses are in the log (None: the simulator's, renamed by ``topics``); images are rectified
    into the network's view, their virtual pinhole stored with the map frame. Several logs
    (drives of one area): their frames in the order given, the spacing restarting with each
    drive; their datums must agree (:func:`drives_datum`). :mod:`.tiles` builds the same map
    in parallel tiles."""
    logs = [Path(mapping_log)] if isinstance(mapping_log, (str, Path)) else [Path(p) for p in mapping_log]
    out = Path(out)
    if not logs:
        raise InputError(f"{out}: build-map needs a mapping log")
    for path in logs:
        if not path.is_file():
            raise InputError(f"{path}: mapping log not found")
    weights = Path(weights) if weights is not None else default_weights_path()
    weights_sha = file_sha256(weights)
    fp = _fingerprint(conf, logs, weights_sha, profile)
    if out.exists():
        try:
            with MapDB.open(out) as db:
                old = db.meta
        except MapError:
            if not overwrite:
                raise MapError(f"{out}: exists and is not a DA4AD map; remove it or pass overwrite") from None
            old = {}
        if old.get("fingerprint") == fp and old.get("complete", False):
            log.info("%s: map exists with the same settings, kept", out)
            if DATUM_META not in old:  # built before maps held their datum
                try:
                    choice = drives_datum([LogSensors.open(p, profile, topics=topics) for p in logs])
                except InputError as err:
                    log.warning("%s: the map keeps no datum: %s", out, err)
                    return out
                if choice.datum is not None:
                    with MapDB.open(out, writable=True) as db:
                        db.set_meta(DATUM_META, choice.as_dict())
            return out
    device = resolve_device(conf.device)
    lfe, _, _ = load_network(weights)
    sensors = [LogSensors.open(p, profile, topics=topics) for p in logs]  # one per log: datum and frames
    choice = drives_datum(sensors)
    meta = map_meta(conf, logs, weights, weights_sha, profile, choice.as_dict() if choice.datum is not None else None)

    def inputs() -> Iterator[MapInputFrame]:
        index = 0
        for drive, (path, s) in enumerate(zip(logs, sensors)):
            for pf in map_frames(conf, path, topics, s):
                yield map_input_frame(pf, conf, index, drive)
                index += 1

    write_map(inputs(), conf, out, lfe, device, meta, progress, source=", ".join(map(str, logs)),
              span_ns=_map_window(conf, sensors[0]) if len(logs) == 1 else None)
    return out  # the summary: read_report(out) (the CLI prints it)


def map_input_frame(pf: PosedFrame, conf: MappingConfig, index: int | None = None, drive: int = 0) -> MapInputFrame:
    """A posed frame (read with LiDAR) as the map's input: the configured cameras' images and
    CameraInfos, each camera's visible LiDAR points (:func:`visible_lidar_points`)."""
    cams = [pf.cameras[c] for c in conf.cameras]
    cands = [visible_lidar_points(pf.lidar_points(), pf.T_world_body, cam, conf.visibility)[:2] for cam in cams]
    return MapInputFrame(pf.stamp_ns, pf.T_world_body, [pf.images[c] for c in conf.cameras], cams, cands,
                         index, drive)


@dataclass
class MapInputFrame:
    """One map frame's inputs: stamp_ns, T_world_body (4, 4) ground truth, images (H, W, 3)
    uint8 per camera, their CameraInfos, and per camera the visible LiDAR candidates (uv (N, 2)
    px, points_world (N, 3) m)."""

    stamp_ns: int
    T_world_body: np.ndarray
    images: list[np.ndarray]
    cameras: list[CameraInfo]
    candidates: list[tuple[np.ndarray, np.ndarray]]
    index: int | None = None  # the frame's index in the map (its keypoint seed); None: its position in the stream
    drive: int = 0  # which drive (mapping log) it comes from: the route length restarts with each


def write_map(frames: Iterable[MapInputFrame], conf: MappingConfig, out: str | Path, lfe: LFE,
              device: torch.device | str = "cpu", meta: dict | None = None, progress: bool = True,
              source: str = "", span_ns: tuple[int, int] | None = None,
              extra_meta: Callable[[], dict[str, Any]] | None = None) -> Path:
    """Run LFE + AKS over map frames and write the map (and the SIFT table) to ``out``, through
    a unique temporary file fsynced and renamed at the end (da4ad.io.outputs.atomic_path: a
    failed or interrupted build leaves no map under ``out``). Returns out. The progress bar
    counts ``span_ns`` (start, end) in seconds of log when given (the frames' stamps move it),
    else the frames (out of ``len(frames)`` when it has one). ``extra_meta``: called once the
    frames are in, its values stored as meta too. A frame's keypoint seed is (``conf.seed``,
    its ``index``, else its position in ``frames``)."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(out)  # of builds that were killed
    with atomic_path(out) as tmp:
        _write_map_file(frames, conf, out, tmp, lfe, device, meta, progress, source, span_ns, extra_meta)
    return out


def _write_map_file(frames: Iterable[MapInputFrame], conf: MappingConfig, out: Path, tmp: Path, lfe: LFE,
                    device: torch.device | str, meta: dict | None, progress: bool, source: str,
                    span_ns: tuple[int, int] | None = None,
                    extra_meta: Callable[[], dict[str, Any]] | None = None) -> None:
    lfe = lfe.to(device).eval()
    t0 = time.perf_counter()
    meta = {**(meta or {}), "config": conf.model_dump(mode="json"), "complete": False,
            "descriptor_dim": int(lfe.conf["descriptor_dim"]), "scales": list(lfe.scales)}
    sift = None
    if conf.sift:
        from .baseline import SiftBaseline
        sift = SiftBaseline({"max_map_features": conf.sift_features})
    desc = f"build-map {out.name}"
    span = SpanBar(desc, *span_ns, enabled=progress) if span_ns is not None else None
    count = None if span is not None else tqdm(total=len(frames) if isinstance(frames, Sized) else None,
                                               desc=desc, unit="frame", disable=not progress, leave=False)

    def step(fr: MapInputFrame) -> None:
        if span is not None:
            span.at(fr.stamp_ns)
        elif count is not None:
            count.update(1)

    try:
        _fill_map(frames, conf, out, tmp, lfe, device, meta, sift, step, t0, source, extra_meta)
        if span is not None:
            span.finish()  # the whole stretch of log was read: the bar ends at its total
    except MapError as err:  # name the map the user asked for, not its temporary file
        raise MapError(str(err).replace(str(tmp), str(out))) from None
    finally:  # stopped early: the bar stays where it got
        for bar in (span, count):
            if bar is not None:
                bar.close()


def _fill_map(frames: Iterable[MapInputFrame], conf: MappingConfig, out: Path, tmp: Path, lfe: LFE,
              device: torch.device | str, meta: dict, sift: SiftBaseline | None,
              step: Callable[[MapInputFrame], None], t0: float, source: str,
              extra_meta: Callable[[], dict[str, Any]] | None = None) -> None:
    """The map's frames and meta into the new database at ``tmp`` (see _write_map_file)."""
    xy: list[tuple[int, np.ndarray]] = []
    with MapDB.create(tmp, meta) as db:
        for idx, fr in enumerate(frames):
            with torch.inference_mode():
                lfe_out = lfe(images_to_tensor(fr.images, device))
            seed = (conf.seed, idx if fr.index is None else fr.index)
            kps = frame_keypoints(lfe_out, fr.candidates, fr.cameras, conf, seed)
            fid = db.add_frame(fr.stamp_ns, fr.T_world_body, fr.cameras, kps)
            if sift is not None:
                sift.add(sift.map_frame_multi(fid, fr.images, fr.cameras, fr.T_world_body,
                                              [c[1] for c in fr.candidates]))
            xy.append((fr.drive, fr.T_world_body[:2, 3]))
            step(fr)
        if not xy:
            raise MapError(f"{source or out}: no map frame (no images of cameras {conf.cameras} with a "
                           f"LiDAR scan nearby)")
        db.set_meta("route_length_m", route_length(xy, conf.spacing_m))
        db.commit()
        db.set_meta("da4ad_bytes", db.stats().bytes_total)
        db.set_meta("sift", sift is not None)
        db.set_meta("wall_s", time.perf_counter() - t0)
        for key, value in (extra_meta() if extra_meta is not None else {}).items():
            db.set_meta(key, value)
    if sift is not None:
        sift.save(tmp)
    with MapDB.open(tmp, writable=True) as db:
        db.set_meta("complete", True)


def route_length(frames_xy: Iterable[tuple[int, np.ndarray]], spacing_m: float) -> float:
    """The route a map's frames stand for: per drive, the path from its first to its last frame
    plus one spacing (each frame stands for one spacing of route). frames_xy: (drive, (2,)
    position m) of the frames in map order."""
    route_m, last = 0.0, dict[int, np.ndarray]()
    for drive, xy in frames_xy:
        if drive in last:
            route_m += float(np.linalg.norm(xy - last[drive]))
        last[drive] = xy
    return route_m + spacing_m * len(last)


def _map_window(conf: MappingConfig, sensors: LogSensors) -> tuple[int, int]:
    """(start, end) ns of the log the map is built from (its progress bar's span): the mapping
    poses' span, cut by start_s / end_s (seconds after the poses' start)."""
    track = sensors.pose_track("mapping")
    t0, t1 = int(track.start_ns), int(track.end_ns)
    start_ns = t0 if conf.start_s is None else min(t0 + int(conf.start_s * 1e9), t1)
    end_ns = t1 if conf.end_s is None else min(t0 + int(conf.end_s * 1e9), t1)
    return start_ns, max(end_ns, start_ns)


def mapping_datum(sensors: LogSensors) -> DatumChoice:
    """The datum of the map frame (the mapping poses' frame), in this order: the mapping log's
    datum metadata, the profile's ``gnss.datum``, else estimated from the log's GNSS fixes
    against the mapping poses (io.datum.datum_from_track; the antenna at the profile's
    lever_arm_m, else from tf, else the body origin). A log without GNSS gives source "none"
    (a map without a datum); too few or inconsistent fixes are an InputError."""
    path, prof = sensors.path, sensors.profile
    pdatum = prof.gnss.datum.to_datum() if prof.gnss.datum is not None else None
    choice = resolve_datum(str(path), log_datum=sensors.reader.datum, profile_datum=pdatum)
    gnss_topic = prof.gnss.topic
    if choice.datum is None and gnss_topic is not None and gnss_topic in sensors.channels:
        arm = (np.asarray(prof.gnss.lever_arm_m, float) if prof.gnss.lever_arm_m is not None
               else sensors.gnss_lever_arm())
        fixes = [r for _, r in sensors.reader.messages([gnss_topic]) if isinstance(r, GnssFix)]
        est = datum_from_track(fixes, sensors.pose_track("mapping"), arm, f"{path}: {gnss_topic}")
        for text in est.warnings():
            log.warning("%s: datum estimate: %s", path, text)
        where = "the antenna at the body origin" if arm is None else f"lever arm {np.round(arm, 3).tolist()} m"
        choice = DatumChoice(est.datum, "estimated",
                             f"estimated from {est.fixes} GNSS fixes against the mapping poses ({where}; "
                             f"residual {est.rms_m:.2f} m RMS, yaw "
                             + ("n/a" if est.yaw_deg is None else f"{est.yaw_deg:+.2f} deg") + ")", est)
    log.info("%s: datum: %s", path, choice.note)
    return choice


def drives_datum(sensors: Sequence[LogSensors]) -> DatumChoice:
    """The map's datum from its drives (:func:`mapping_datum` of each): the first drive's that
    has one; every other drive's datum must lie within ``DATUM_AGREE_M`` of it (one map frame),
    else an InputError naming both logs."""
    choices = [mapping_datum(s) for s in sensors]
    k = next((i for i, c in enumerate(choices) if c.datum is not None), 0)
    first = choices[k].datum
    for s, c in zip(sensors, choices):
        if first is None or c.datum is None:
            continue
        off = geodetic_to_enu(c.datum.lat0, c.datum.lon0, c.datum.h0, first)
        if float(np.abs(off).max()) > DATUM_AGREE_M:
            raise InputError(f"{s.path}: its datum lies {np.round(off, 3).tolist()} m (ENU) from the datum of "
                             f"{sensors[k].path}: the drives are in different map frames (give them one datum: "
                             f"the sensor profile's gnss.datum)")
    return choices[k]


def map_read_window(conf: MappingConfig, sensors: LogSensors) -> tuple[int | None, int | None]:
    """(start, end) ns of log time the map's frames are read from: start_s / end_s after the
    mapping poses' start (None: the log's own start / end)."""
    start_ns = end_ns = None
    if conf.start_s is not None or conf.end_s is not None:
        t0 = sensors.pose_track("mapping").start_ns
        start_ns = None if conf.start_s is None else t0 + int(conf.start_s * 1e9)
        end_ns = None if conf.end_s is None else t0 + int(conf.end_s * 1e9)
    return start_ns, end_ns


def posed_map_frames(conf: MappingConfig, log_path: Path, topics: TopicConfig, sensors: LogSensors,
                     spacing_m: float, start_ns: int | None, end_ns: int | None) -> Iterator[PosedFrame]:
    """Posed frames of the configured cameras with LiDAR, ``spacing_m`` apart, from log times
    [start_ns, end_ns); InputError when a camera has no CameraInfo."""
    for pf in posed_frames(log_path, list(conf.cameras), topics, spacing_m, with_lidar=True,
                           start_ns=start_ns, end_ns=end_ns, sensors=sensors):
        missing = [c for c in conf.cameras if c not in pf.cameras]
        if missing:
            raise InputError(f"{log_path}: cameras {missing} have no CameraInfo in the log")
        yield pf


def map_frames(conf: MappingConfig, log_path: Path, topics: TopicConfig,
               sensors: LogSensors) -> Iterator[PosedFrame]:
    """The log's map frames (PosedFrame with LiDAR, posed by the profile's mapping poses, every
    ``spacing_m`` of travel), limited by start_s / end_s / max_frames."""
    count = 0
    for pf in posed_map_frames(conf, log_path, topics, sensors, conf.spacing_m, *map_read_window(conf, sensors)):
        yield pf
        count += 1
        if conf.max_frames is not None and count >= conf.max_frames:
            return


def report_dict(report: MapReport) -> dict:
    """The report as JSON-ready data."""
    d = asdict(report)
    d["keypoints_per_scale"] = {str(k): v for k, v in report.keypoints_per_scale.items()}
    return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in d.items()}
