"""``da4ad demo``: the whole pipeline on the embedded default, from nothing.

1. simulate the mapping trial (noon, with LiDAR) and one online trial (afternoon, weeks later) of
   the default route with one front camera, over the route's held-out segment (its last 30 %, by
   arc length: never trained on, see the weights' JSON);
2. build the DA4AD map from the mapping trial (shipped weights);
3. replay the online trial with the ESKF (IMU + DA4AD + GNSS), scoring the SIFT + PnP baseline on
   the same priors;
4. print the Table 1 summary (visual only, fused, baseline) and where the outputs and plots are.
Stages whose outputs exist with the same settings are kept (hloc style), so a second run is fast.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from da4ad.core.metrics import AccuracyRow, markdown_table
from da4ad.io.outputs import outputs_line
from da4ad.replay_config import load_replay_config
from da4ad.replay import main as replay
from da4ad.runtime import configure_process
from da4ad.sim.config import load_sim_config
from da4ad.sim.drive import main as simulate
from da4ad.visual_meas.config import load_mapping_config
from da4ad.visual_meas.mapping import read_report
from da4ad.visual_meas.mapping import main as build_map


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


DEMO_SEGMENT = (0.7, 1.0)  # the held-out part of the route (train.yaml: split.held_out_fraction)


def _accuracy_row(row: dict[str, Any]) -> AccuracyRow:
    """A Table 1 row of metrics.json (null: NaN)."""
    values: dict[str, Any] = {f: (float("nan") if v is None else v) for f, v in row.items()}
    return AccuracyRow(**values)


def run_demo(out: Path, quick: bool = False, online_trial: int = 1) -> Path:
    """Run the demo into ``out``; returns the replay's metrics.json. ``quick``: 40 s clips."""
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    cfg = load_sim_config()
    duration = 40.0 if quick else None
    manifest = simulate(cfg, out / "logs", trials=[0, online_trial], duration_s=duration, segment=DEMO_SEGMENT)
    timings["simulate"] = time.perf_counter() - t0
    print(format_manifest(manifest))
    trials = {t["index"]: out / "logs" / t["path"] for t in json.loads(manifest.read_text())["trials"]}

    t1 = time.perf_counter()
    mapping = load_mapping_config()
    configure_process(mapping.num_threads)  # the stage's torch CPU threads (da4ad/runtime.py)
    map_path = build_map(mapping, trials[0], out / "map.db")
    timings["build-map"] = time.perf_counter() - t1
    print(read_report(map_path).text())

    t2 = time.perf_counter()
    rcfg = load_replay_config(None, {"outputs": {"baseline": True}})
    metrics_path = replay(trials[online_trial], map_path, out / "replay", rcfg)
    timings["replay"] = time.perf_counter() - t2

    m = json.loads(metrics_path.read_text())
    rows = {k: _accuracy_row(row) for k, row in m["table1"].items()}
    print("\nTable 1 on the online trial "
          f"({json.loads(manifest.read_text())['trials'][1]['condition']}, one camera):\n")
    print(markdown_table(rows))
    nees = m.get("fused_nees", {}).get("mean")
    print(f"\nfused NEES (x, y, yaw) mean {nees if nees is None else round(nees, 2)} (consistent: 3); "
          f"DA4AD N/A {m['visual_na_pct']:.1f} %; real-time factor of the replay "
          f"{m['real_time_factor']:.2f}x")
    print("stage wall times: " + ", ".join(f"{k} {v:.0f} s" for k, v in timings.items())
          + f"; total {time.perf_counter() - t0:.0f} s")
    print(outputs_line(out / "replay"))  # the files the replay committed (its output set's manifest)
    return metrics_path
