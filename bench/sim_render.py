"""Benchmark: camera frames/s and LiDAR scans/s on the default town (printed, not asserted).

    python bench/sim_render.py [--frames 100] [--cameras 1|3] [--condition noon] [--seed 7]

Drives the default route's trajectory at 10 Hz from 20 s in, renders every camera, scans the
LiDAR, and prints wall and CPU time per frame/scan (CPU time counts llvmpipe's threads too, so
it is the fairer figure on a shared machine), triangles drawn, and the town build time.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from da4ad.sim.conditions import load_condition
from da4ad.sim.lidar import Lidar, LidarConfig
from da4ad.sim.render import Renderer, camera_info
from da4ad.sim.route import RouteConfig, build_route
from da4ad.sim.town.build import build_town
from da4ad.sim.town.config import TownConfig
from da4ad.sim.trajectory import DriveConfig, drive


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--cameras", type=int, choices=(1, 3), default=1)
    ap.add_argument("--condition", default="noon")
    ap.add_argument("--seed", type=int, default=7)
    args = ap.parse_args()

    t0 = time.perf_counter()
    route = build_route(RouteConfig(), args.seed)
    town = build_town(route, TownConfig(), args.seed)
    t_town = time.perf_counter() - t0
    traj = drive(route, DriveConfig(), args.seed + 1)
    cams = [camera_info("front", 384, 192, 192.0)]
    if args.cameras == 3:
        cams += [camera_info("front_left", 384, 192, 192.0, position_m=(1.4, 0.3, 1.6), yaw_deg=60.0),
                 camera_info("front_right", 384, 192, 192.0, position_m=(1.4, -0.3, 1.6), yaw_deg=-60.0)]
    t0 = time.perf_counter()
    renderer = Renderer(town, cams)
    lidar = Lidar(LidarConfig(), renderer)
    t_init = time.perf_counter() - t0
    cond = load_condition(args.condition)
    scene = town.trial_scene(1, cond, traj)
    times = np.arange(args.frames) * 100_000_000 + traj.start_ns + 20_000_000_000
    times = times[times < traj.end_ns]

    def run(fn) -> tuple[np.ndarray, np.ndarray, list[float]]:
        wall, cpu, tris = [], [], []
        for k, t in enumerate(times):
            T = traj.pose_matrix(int(t))
            inst = scene.instances_at(int(t), T[:2, 3], 150.0)
            c0, w0 = time.process_time(), time.perf_counter()
            n = fn(T, int(t), inst, k)
            wall.append(time.perf_counter() - w0)
            cpu.append(time.process_time() - c0)
            tris.append(n)
        return np.array(wall) * 1e3, np.array(cpu) * 1e3, tris

    def cam_frame(T, t, inst, k):
        renderer.render(T, cond, inst, k)
        return renderer.last_stats["triangles"]

    def lidar_scan(T, t, inst, k):
        lidar.scan(T, t, inst, k, cond)
        return lidar.last_stats.get("lidar_triangles", 0)

    cw, cc, ct = run(cam_frame)
    lw, lc, lt = run(lidar_scan)
    print(f"town: {town.stats['triangles']} triangles, {town.stats['blocks']} blocks, "
          f"built in {t_town:.1f} s; renderer+lidar init {t_init:.1f} s")
    print(f"camera ({len(cams)} x 384x192, {args.condition}): {1e3 / np.median(cw):.1f} frames/s "
          f"(median wall {np.median(cw):.1f} ms, mean {cw.mean():.1f} ms, CPU {np.median(cc):.1f} ms), "
          f"{np.mean(ct):.0f} triangles/frame")
    print(f"lidar (32 x 1800): {1e3 / np.median(lw):.1f} scans/s (median wall {np.median(lw):.1f} ms, "
          f"mean {lw.mean():.1f} ms, CPU {np.median(lc):.1f} ms), {np.mean(lt):.0f} triangles/scan")


if __name__ == "__main__":
    main()
