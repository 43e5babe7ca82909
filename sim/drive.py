"""Pipeline stage: simulate trials of the route and write each as one ROS 2 MCAP log.

``main(config, out_dir, ...) -> Path`` (hloc style) writes ``<out_dir>/<index>_<name>.mcap`` per
trial and ``manifest.json``; a trial whose log already exists with the same settings is skipped.
Messages are written in time order: IMU and ground truth at their rates, each camera frame with its
CameraInfo, LiDAR scans, GNSS fixes, and /tf_static first. Header stamp = measurement time = log time,
except where the trial's sensor faults (sim/faults.py) say otherwise: an IMU clock step offsets
header stamps (log time keeps the true arrival), a camera latency stamps images after their
exposure. The truth of the faults goes to the ``da4ad.faults`` metadata record and the manifest.
Each camera's images go out in its ``encoding`` (sim/config.py): sensor_msgs/CompressedImage (jpeg,
png) on ``topics.image``, sensor_msgs/Image (rgb8, bgr8, mono8, bayer_*8) on ``raw_image_topic``; its
CameraInfo carries its lens (distortion_model, D). A trial with ``changes`` (sim/town/changes.py) drives
the town as changed since the mapping trial, rendered by a renderer of its own; with ``changes.mask``
each frame also writes ``/camera/<name>/change_mask`` (sensor_msgs/Image mono8, the change-mask bits).
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from da4ad.io.errors import ConfigError
from da4ad.io.outputs import atomic_write_text
from da4ad.io.records import CameraFrame, ImuSample, PoseStamped
from da4ad.io.writer import LogWriter

from .conditions import load_condition
from .config import LENS_KEYS, CameraConfig, SimConfig
from .faults import FAULTS_METADATA, FaultsConfig, apply_exposure, apply_gnss_faults, apply_imu_faults, \
    camera_plan, draw_schedule
from .gnss import simulate_gnss_track
from .imu import simulate_imu_arrays
from .lidar import Lidar
from .render import Renderer
from .route import Route, build_route
from .town.build import Town, build_town
from .town.config import STYLE_KEYS, TownConfig
from .town.scene import MapTrial
from .trajectory import Trajectory, drive

log = logging.getLogger(__name__)

NEAR_RADIUS_M = 150.0  # dynamic objects farther than this are not drawn (beyond the tiles drawn)
# sensor_msgs/Image mono8 of a trial with ``changes.mask``: per pixel the change-mask bits (sim/town/changes.py)
CHANGE_MASK_TOPIC = "/camera/{camera}/change_mask"


@dataclass
class TrialSummary:
    """What one simulated log holds."""

    index: int
    name: str
    condition: str
    seed: int
    path: str
    duration_s: float
    distance_m: float
    messages: dict[str, int] = field(default_factory=dict)
    size_bytes: int = 0
    wall_s: float = 0.0
    skipped: bool = False
    fingerprint: str = ""
    faults: dict = field(default_factory=dict)  # FaultSchedule.truth(): the faults of this log
    changes: dict = field(default_factory=dict)  # the map changes drawn for this trial (counts; empty: none)


@dataclass
class World:
    """The static part shared by all trials: the route and the town built around it."""

    route: Route
    town: Town


def build_world(cfg: SimConfig) -> World:
    town = build_town(build_route(cfg.route, cfg.seed), cfg.town, cfg.seed + 1)
    return World(town.route, town)  # the route with the street widths of the town's style


def trial_trajectory(cfg: SimConfig, world: World, index: int) -> Trajectory:
    """Trial ``index``'s ground-truth drive, starting at its own date."""
    trial = cfg.trials[index]
    start = cfg.start_utc_ns + int(trial.days_after_first * 86400e9)
    return drive(world.route, cfg.drive, cfg.trial_seed(index), start_ns=start)


def _fingerprint(cfg: SimConfig, index: int, cameras: list[str], duration_s: float | None,
                 segment: tuple[float, float] | None = None) -> str:
    dump = cfg.model_dump(mode="json")
    # Without faults the fingerprint is the one from before fault schedules existed (same bytes).
    if not FaultsConfig.model_validate(dump["faults"]).active:
        dump.pop("faults")
    for trial in dump["trials"]:
        if trial["faults"] is None:
            trial.pop("faults")
        if trial["changes"] is None:  # likewise town styles and map changes
            trial.pop("changes")
    town_defaults = TownConfig().model_dump(mode="json")
    for key in STYLE_KEYS:
        if dump["town"][key] == town_defaults[key]:
            dump["town"].pop(key)
    # Likewise keys that came with lenses, raw images and sensor profiles, while at their defaults.
    lens_defaults = CameraConfig(name="_").model_dump(mode="json")
    for camera in dump["cameras"]:
        for key in LENS_KEYS:
            if camera[key] == lens_defaults[key] or (key == "distortion" and not any(camera[key])):
                camera.pop(key)
    if dump["raw_image_topic"] == SimConfig.model_fields["raw_image_topic"].default:
        dump.pop("raw_image_topic")
    if not dump["topics"].get("camera_topics", True):
        dump["topics"].pop("camera_topics")
    parts = [dump, index, cameras, duration_s] + ([list(segment)] if segment else [])
    blob = json.dumps(parts, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def simulate_trial(cfg: SimConfig, world: World, index: int, out_path: Path,
                   cameras: list[str] | None = None, duration_s: float | None = None,
                   renderer: Renderer | None = None, progress: bool = True,
                   segment: tuple[float, float] | None = None) -> TrialSummary:
    """Simulate trial ``index`` into ``out_path`` (written to a temporary name, renamed at the end;
    Ctrl-C leaves a valid log of everything written so far). ``segment`` (u0, u1): only the part
    of the drive between these fractions of the route's length; ``duration_s`` then counts from
    the segment's start."""
    if not 0 <= index < len(cfg.trials):
        raise ConfigError(f"trials: no trial {index}; the config has {len(cfg.trials)} (0..{len(cfg.trials) - 1})")
    trial = cfg.trials[index]
    seed = cfg.trial_seed(index)
    condition = load_condition(trial.condition)
    if trial.changes is not None and index == 0:
        raise ConfigError("trials.0.changes: the mapping trial is the map; changes belong to later trials")
    infos = cfg.camera_infos(cameras)
    cam_cfgs = [cfg.camera(i.name) for i in infos]
    image_topics = [cfg.image_topic(i.name) for i in infos]
    traj = trial_trajectory(cfg, world, index)
    t_begin, t_end = segment_times(traj, segment)
    if duration_s is not None:
        t_end = min(t_end, t_begin + int(duration_s * 1e9))
    town, map_trial, own_renderer = world.town, None, False
    if trial.changes is not None:  # the town as this trial sees it, and a renderer of its own
        town = world.town.changed(trial.changes, seed)
        map_trial = MapTrial(cfg.trial_seed(0), load_condition(cfg.trials[0].condition), trial_trajectory(cfg, world, 0))
        renderer, own_renderer = Renderer(town, infos), True
    mask = trial.changes is not None and trial.changes.mask
    scene = town.trial_scene(seed, condition, ego=traj, map_trial=map_trial)
    renderer = renderer or Renderer(world.town, infos)
    lidar = Lidar(cfg.lidar, renderer) if (trial.lidar or index == 0) else None
    rng_frames = np.random.SeedSequence([seed, 1])
    t0_wall = time.perf_counter()

    cam_t = np.arange(t_begin, t_end + 1, int(round(1e9 / cfg.camera_rate_hz)), dtype=np.int64)  # exposures
    faults = cfg.trial_faults(index)
    schedule = draw_schedule(faults, seed, (t_begin, t_end), traj.start_ns, int(round(1e9 / cfg.imu.rate_hz)),
                             cam_t)
    imu_t, gyro, accel, _ = simulate_imu_arrays(traj, cfg.imu.rate_hz, cfg.imu.noise, seed + 1)
    imu = apply_imu_faults(imu_t, gyro, accel, schedule)
    keep = (imu.true_ns >= t_begin) & (imu.true_ns <= t_end)
    imu_t, imu_log, gyro, accel = imu.stamp_ns[keep], imu.log_ns[keep], imu.gyro[keep], imu.accel[keep]
    gt_t = np.arange(t_begin, t_end + 1, int(round(1e9 / cfg.ground_truth_rate_hz)), dtype=np.int64)
    camera = camera_plan(cam_t, schedule)
    cam_i = np.flatnonzero(camera.keep)
    lidar_t = np.arange(t_begin, t_end + 1, int(round(1e9 / cfg.lidar_rate_hz)), dtype=np.int64) \
        if lidar is not None else np.zeros(0, np.int64)
    gnss = [f for f in apply_gnss_faults(simulate_gnss_track(traj, cfg.gnss, seed + 2), schedule).fixes()
            if t_begin <= f.stamp_ns <= t_end] if cfg.gnss.enabled else []
    gt = traj.sample(gt_t)

    # One time-ordered schedule of (log time, kind, index); ties keep the order of `kinds`.
    kinds = ["imu", "gt", "gnss", "lidar", "camera"]
    stamps = [imu_log, gt_t, np.array([f.stamp_ns for f in gnss], np.int64), lidar_t, camera.stamp_ns[cam_i]]
    sched_t = np.concatenate(stamps)
    sched_k = np.concatenate([np.full(len(s), k) for k, s in enumerate(stamps)])
    sched_i = np.concatenate([np.arange(len(s)) for s in stamps[:-1]] + [cam_i])
    order = np.lexsort((sched_i, sched_k, sched_t))
    counts = dict.fromkeys(["imu", "ground_truth", "gnss", "lidar", "camera"], 0)
    topics = cfg.topics
    gyro_var = cfg.imu.noise.gyroscope_noise_density**2 * cfg.imu.rate_hz
    accel_var = cfg.imu.noise.accelerometer_noise_density**2 * cfg.imu.rate_hz
    frame_seeds = rng_frames.generate_state(len(cam_t))

    with LogWriter(out_path, datum=cfg.datum_lla) as writer:
        writer.write_metadata("da4ad.trial", {
            "index": str(index), "name": trial.name, "condition": trial.condition, "seed": str(seed),
            "route_length_m": f"{world.route.length_m:.1f}", "cameras": ",".join(i.name for i in infos),
            "fingerprint": _fingerprint(cfg, index, [i.name for i in infos], duration_s, segment)})
        if faults.active:
            writer.write_metadata(FAULTS_METADATA, schedule.metadata())
        writer.write_tf_static(cfg.static_transforms(infos), stamp_ns=int(t_begin))
        bar = tqdm(total=len(cam_t), desc=f"trial {index} {trial.name}", unit="frame",
                   disable=not progress, leave=False)
        for j in order:
            kind, i = kinds[sched_k[j]], int(sched_i[j])
            if kind == "imu":
                writer.write_imu(topics.imu, ImuSample(int(imu_t[i]), gyro[i], accel[i]), gyro_var, accel_var,
                                 log_time_ns=int(imu_log[i]))
                counts["imu"] += 1
            elif kind == "gt":
                writer.write_odometry(topics.ground_truth, _gt_record(gt, i))
                counts["ground_truth"] += 1
            elif kind == "gnss":
                writer.write_gnss(topics.gnss, gnss[i])
                counts["gnss"] += 1
            elif kind == "lidar":
                assert lidar is not None  # lidar_t is empty without a lidar
                T = traj.pose_matrix(int(lidar_t[i]))
                scan = lidar.scan(T, int(lidar_t[i]), scene.instances_at(int(lidar_t[i]), near_xy=T[:2, 3],
                                                                          radius_m=NEAR_RADIUS_M),
                                  seed + 3 + i, condition=condition)
                writer.write_lidar(topics.lidar, scan)
                counts["lidar"] += 1
            else:
                t, stamp = int(cam_t[i]), int(camera.stamp_ns[i])  # exposure, header stamp
                T = traj.pose_matrix(t)
                views = renderer.render(T, condition, scene.instances_at(t, near_xy=T[:2, 3], radius_m=NEAR_RADIUS_M),
                                        int(frame_seeds[i]))
                for info, cam_cfg, image_topic in zip(infos, cam_cfgs, image_topics):
                    rgb = apply_exposure(views[info.name][0], float(camera.gain[i]))
                    writer.write_camera_info(topics.camera_info.format(camera=info.name), info, stamp)
                    frame = CameraFrame(stamp, info.name, rgb, info)
                    if cam_cfg.raw:
                        writer.write_raw_image(image_topic, frame, cam_cfg.encoding)
                    else:
                        writer.write_image(image_topic, frame, cfg.jpeg_quality, cam_cfg.encoding)
                if mask:
                    bits = renderer.change_mask(
                        T, condition, scene.instances_at(t, near_xy=T[:2, 3], radius_m=NEAR_RADIUS_M),
                        scene.instances_at(t, near_xy=T[:2, 3], radius_m=NEAR_RADIUS_M, map_world=True))
                    for info in infos:
                        grey = np.repeat(bits[info.name][..., None], 3, -1)  # mono8 of equal channels: the bits
                        writer.write_raw_image(CHANGE_MASK_TOPIC.format(camera=info.name),
                                               CameraFrame(stamp, info.name, grey, info), "mono8")
                    counts["change_mask"] = counts.get("change_mask", 0) + len(infos)
                counts["camera"] += len(infos)
                bar.update(1)
        bar.close()
    if own_renderer:
        renderer.release()
    ends = traj.sample(np.array([t_begin, t_end]))
    drawn = dict(town.change.counts) if town.change is not None else {}
    return TrialSummary(index, trial.name, trial.condition, seed, str(out_path),
                        (t_end - t_begin) / 1e9, float(ends.u[1] - ends.u[0]), counts,
                        out_path.stat().st_size, time.perf_counter() - t0_wall, faults=schedule.truth(),
                        changes=drawn)


def segment_times(traj: Trajectory, segment: tuple[float, float] | None) -> tuple[int, int]:
    """(first, last) stamp ns of the drive between route fractions segment = (u0, u1)."""
    if segment is None:
        return traj.start_ns, traj.end_ns
    u0, u1 = segment
    if not 0.0 <= u0 < u1 <= 1.0:
        raise ConfigError(f"segment: expected 0 <= u0 < u1 <= 1 (fractions of the route), got {segment}")
    t = np.arange(traj.start_ns, traj.end_ns + 1, 10_000_000, dtype=np.int64)
    u = traj.sample(t).u / traj.route.length_m
    inside = np.flatnonzero((u >= u0) & (u <= u1))
    if not len(inside):
        raise ConfigError(f"segment: the drive never enters route fraction {segment}")
    return int(t[inside[0]]), int(t[inside[-1]])


def _gt_record(gt, i: int) -> PoseStamped:
    return PoseStamped(int(gt.t_ns[i]), gt.position[i], gt.rotation[i].as_quat(), "map", "base_link",
                       gt.velocity[i], gt.angular_velocity[i], None)


def main(cfg: SimConfig, out_dir: Path, trials: list[int] | None = None,
         cameras: list[str] | None = None, duration_s: float | None = None,
         progress: bool = True, segment: tuple[float, float] | None = None) -> Path:
    """Simulate the selected trials (default: all) into ``out_dir``; returns the manifest path.
    Logs that already exist with the same settings (fingerprint in their metadata) are kept."""
    out_dir = Path(out_dir)
    trials = list(range(len(cfg.trials))) if trials is None else trials
    cam_names = cfg.resolve_cameras(cameras)
    for index in trials:
        if not 0 <= index < len(cfg.trials):
            raise ConfigError(f"--trials: no trial {index}; the config has {len(cfg.trials)} (0..{len(cfg.trials) - 1})")
    if duration_s is not None and not (math.isfinite(duration_s) and duration_s > 0):
        raise ConfigError(f"--duration: expected a finite number of seconds > 0, got {duration_s}")
    out_dir.mkdir(parents=True, exist_ok=True)  # only once the arguments are known to be good
    world = build_world(cfg)
    renderer = None
    summaries: list[TrialSummary] = []
    manifest_path = out_dir / "manifest.json"
    for index in trials:
        trial = cfg.trials[index]
        path = out_dir / f"{index:02d}_{trial.name}.mcap"
        fp = _fingerprint(cfg, index, cam_names, duration_s, segment)
        existing = _existing_summary(manifest_path, index, fp)
        if existing is not None and path.exists():
            log.info("trial %d: %s exists with the same settings, skipped", index, path.name)
            existing.skipped = True
            summaries.append(existing)
            continue
        if renderer is None:
            renderer = Renderer(world.town, cfg.camera_infos(cam_names))
        s = simulate_trial(cfg, world, index, path, cam_names, duration_s, renderer, progress, segment)
        s.fingerprint = fp
        summaries.append(s)
        _write_manifest(manifest_path, cfg, world, cam_names, duration_s, summaries, segment)
    _write_manifest(manifest_path, cfg, world, cam_names, duration_s, summaries, segment)
    return manifest_path


def _existing_summary(manifest: Path, index: int, fp: str) -> TrialSummary | None:
    if not manifest.exists():
        return None
    try:
        data = json.loads(manifest.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    for t in data.get("trials", []):
        if t.get("index") == index and t.get("fingerprint") == fp:
            fields = {k: t[k] for k in TrialSummary.__dataclass_fields__ if k in t}
            return TrialSummary(**fields)
    return None


def _write_manifest(path: Path, cfg: SimConfig, world: World, cameras: list[str],
                    duration_s: float | None, summaries: list[TrialSummary],
                    segment: tuple[float, float] | None = None) -> None:
    trials = []
    for s in summaries:
        d = {k: getattr(s, k) for k in TrialSummary.__dataclass_fields__}
        d["path"] = Path(s.path).name
        d["mb_per_km"] = (s.size_bytes / 1e6) / max(s.distance_m / 1e3, 1e-9)
        trials.append(d)
    data = {
        "seed": cfg.seed,
        "route_length_m": world.route.length_m,
        "intersections": len(world.route.intersections),
        "cameras": cameras,
        "duration_s": duration_s,
        "segment": list(segment) if segment else None,
        "datum_lla": list(cfg.datum_lla),
        "topics": cfg.topics.model_dump(),
        "trials": trials,
    }
    atomic_write_text(path, json.dumps(data, indent=2))
