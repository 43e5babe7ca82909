"""Simulated data for the visual_meas stage tests (mapping, training, localization, baseline,
evaluation): a few seconds of the default route, generated once per test session.

- :func:`sim_clip`: ``simulate(..., duration_s=3)`` of trials 0 (mapping, with LiDAR) and 1
  (afternoon), one front camera, into a session temp folder (the simulator's own skip logic
  keeps it for the rest of the session).
- :func:`fresh_weights`: an untrained (seeded) LFE + WFM written as a weights file, for tests
  that check plumbing rather than accuracy.
"""

from __future__ import annotations

from pathlib import Path

from da4ad.visual_meas.network import save_network, write_sidecar
from da4ad.visual_meas.matching import WFM
from da4ad.visual_meas.model import LFE


def sim_clip(out: Path, trials: tuple[int, ...] = (0, 1), duration_s: float = 3.0,
             cameras: tuple[str, ...] = ("front",)) -> Path:
    """Simulate a short clip of the default world; returns the data folder (with manifest.json)."""
    from da4ad.sim.config import load_sim_config
    from da4ad.sim.drive import main as simulate

    # moving from the first frame, and quickly up to speed: a 3 s clip covers about 10 m
    cfg = load_sim_config(None, {"drive": {"start_still_s": 0.0, "accel_mps2": 4.0}})
    simulate(cfg, out, list(trials), list(cameras), duration_s, progress=False)
    return out


def fresh_weights(path: Path, calibration_factor: float | None = None) -> Path:
    """Untrained seeded LFE + WFM as a weights file (+ JSON with the factor when given)."""
    save_network(path, LFE(), WFM())
    if calibration_factor is not None:
        write_sidecar(path, {"calibration": {"factor": calibration_factor}})
    return path


def held_out_clip(route_fraction: float = 0.85, map_frames: int = 6, online_frames: int = 3,
                  spacing_m: float = 3.0, online_trial: int = 1):
    """A short clip on the HELD-OUT segment of the default route, rendered directly (no log):
    map frames of trial 0 (noon, with LiDAR) every ``spacing_m`` from ``route_fraction`` of the
    route on, and online frames of ``online_trial`` in the same stretch.

    Returns (map_inputs: list[MapInputFrame], online: list[PosedFrame]). The held-out segment
    is the last 30 % of the route (weights' JSON); 0.85 lies well inside it.
    """
    import numpy as np

    from da4ad.sim.conditions import load_condition
    from da4ad.sim.config import load_sim_config
    from da4ad.sim.drive import build_world, trial_trajectory
    from da4ad.sim.lidar import Lidar
    from da4ad.sim.render import Renderer
    from da4ad.visual_meas.frames import PosedFrame
    from da4ad.visual_meas.mapping import MapInputFrame, visible_lidar_points

    cfg = load_sim_config()
    world = build_world(cfg)
    cam = cfg.camera_infos(["front"])[0]
    renderer = Renderer(world.town, [cam])
    lidar = Lidar(cfg.lidar, renderer)
    u0 = route_fraction * world.route.length_m

    def stamps(index: int, us: np.ndarray) -> np.ndarray:
        tr = trial_trajectory(cfg, world, index)
        t = np.arange(tr.start_ns, tr.end_ns, 20_000_000, dtype=np.int64)
        u = tr.sample(t).u
        return tr, t[np.searchsorted(u, us)]

    def condition(index: int):
        return load_condition(cfg.trials[index].condition)

    tr0, t_map = stamps(0, u0 + spacing_m * np.arange(map_frames))
    scene0 = world.town.trial_scene(cfg.trial_seed(0), condition(0))
    maps = []
    for k, t in enumerate(t_map):
        T = tr0.pose_matrix(int(t))
        inst = scene0.instances_at(int(t))
        rgb, _ = renderer.render(T, condition(0), inst, 1000 + k)[cam.name]
        scan = lidar.scan(T, int(t), inst, 2000 + k)
        T_wl = T @ cfg.lidar.T_body_lidar
        pw = scan.points.astype(np.float64) @ T_wl[:3, :3].T + T_wl[:3, 3]
        uv, pts, _ = visible_lidar_points(pw, T, cam)
        maps.append(MapInputFrame(int(t), T, [rgb], [cam], [(uv, pts)]))
    span = spacing_m * (map_frames - 1)
    tr1, t_on = stamps(online_trial, u0 + span * (np.arange(online_frames) + 0.5) / online_frames)
    scene1 = world.town.trial_scene(cfg.trial_seed(online_trial), condition(online_trial))
    online = []
    for k, t in enumerate(t_on):
        T = tr1.pose_matrix(int(t))
        rgb, _ = renderer.render(T, condition(online_trial), scene1.instances_at(int(t)), 3000 + k)[cam.name]
        online.append(PosedFrame(int(t), T, {cam.name: rgb}, {cam.name: cam}))
    renderer.release()
    return maps, online
