"""``da4ad demo``: the main job on the embedded default.

Today it simulates the mapping trial and one online trial of the default route (one camera) and
prints what the logs hold; the replay stages (map, DA4AD, fusion, report) join as they land.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from da4ad.sim.config import load_sim_config
from da4ad.sim.drive import main as simulate


def format_manifest(manifest_path: Path) -> str:
    """A plain-text table of a simulation manifest."""
    m = json.loads(Path(manifest_path).read_text())
    lines = [f"route: {m['route_length_m']:.0f} m, {m['intersections']} intersections, "
             f"cameras: {','.join(m['cameras'])}, seed {m['seed']}",
             f"{'trial':<16}{'condition':<12}{'dur s':>7}{'dist m':>8}{'imu':>7}{'images':>7}"
             f"{'lidar':>6}{'gnss':>6}{'MB':>7}{'MB/km':>7}{'wall s':>8}"]
    for t in m["trials"]:
        c = t["messages"]
        lines.append(f"{t['index']:>2} {t['name']:<13}{t['condition']:<12}{t['duration_s']:>7.1f}"
                     f"{t['distance_m']:>8.0f}{c.get('imu', 0):>7}{c.get('camera', 0):>7}"
                     f"{c.get('lidar', 0):>6}{c.get('gnss', 0):>6}{t['size_bytes'] / 1e6:>7.1f}"
                     f"{t['mb_per_km']:>7.1f}{t['wall_s']:>8.1f}" + ("  (kept)" if t.get("skipped") else ""))
    return "\n".join(lines)


def run_demo(out: Path, quick: bool = False) -> Path:
    """Simulate the demo data (trial 0 maps, trial 1 is the online drive) and print the summary."""
    cfg = load_sim_config()
    t0 = time.perf_counter()
    manifest = simulate(cfg, out / "logs", trials=[0, 1], duration_s=30.0 if quick else None)
    print(format_manifest(manifest))
    print(f"demo data in {out / 'logs'} ({time.perf_counter() - t0:.1f} s)")
    return manifest
