"""Full replays (DA4AD + ESKF) of the held-out route segment of every online trial: the fused
Table 1 per condition (issue 5, section 5), beside DA4AD visual-only, with NEES and the
real-time factor.

Each trial's window starts where its ground truth enters the held-out segment (the split
recorded with the shipped weights: the last 30 % of the route by arc length) and runs to the
log's end. Data: ``da4ad simulate DATA --trials 0-9`` (whole route) and ``da4ad build-map
DATA/00_map_noon.mcap --out MAP``.

    .venv/bin/python bench/replay_heldout.py DATA --map MAP --out OUT [--trials 1,5,9] [--weights W]
        [--localizer PRESET_OR_YAML] [--system-malloc] [--json RESULT.json] [--reference EARLIER.json]

A trial whose replay folder under OUT already holds a complete metrics.json is not replayed again
(a killed run resumes where it stopped). ``--json`` writes every trial's figures with the run's
provenance; ``--reference`` (an earlier ``--json``) adds each trial's fused RMS against it.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from da4ad.runtime import configure_process

sys.path.insert(0, str(Path(__file__).resolve().parent))
from provenance import provenance  # noqa: E402  (bench/provenance.py)

if TYPE_CHECKING:
    from da4ad.visual_meas.dataset import RouteCoordinate


def held_out_start_s(log: Path, route: RouteCoordinate, start_m: float) -> float:
    """Seconds after the log's first message when the car enters the held-out part."""
    from da4ad.io.reader import LogReader
    from da4ad.visual_meas.dataset import first_stamp_at

    t = first_stamp_at(log, route, start_m)
    if t is None:
        raise SystemExit(f"{log}: never enters the held-out segment")
    return float((t - (LogReader(log).summary().start_ns or 0)) * 1e-9)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data_dir", type=Path)
    ap.add_argument("--map", required=True, type=Path)
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--trials", help="e.g. 1,5,9 (default: every online trial)")
    ap.add_argument("--weights", type=Path, help="network weights (default: the shipped ones; the map must be "
                    "built with them)")
    ap.add_argument("--localizer", help="localizer preset in configs/visual_meas/ or a YAML path (default: the "
                    "replay config's), e.g. one with lfe_precision: float32")
    ap.add_argument("--system-malloc", action="store_true",
                    help="leave glibc's malloc thresholds alone (the CLI raises them: da4ad/runtime.py)")
    ap.add_argument("--json", type=Path, help="write the figures with the run's provenance here")
    ap.add_argument("--reference", type=Path, help="an earlier --json: each trial's fused RMS against it")
    args = ap.parse_args()
    t_start = time.perf_counter()
    # as the CLI does: OpenMP's wait policy and malloc before torch loads (the imports below)
    configure_process(malloc=not args.system_malloc)
    from da4ad.replay_config import load_replay_config
    from da4ad.replay import main as replay
    from da4ad.visual_meas.dataset import RouteCoordinate, read_manifest, weights_split
    from da4ad.visual_meas.frames import ground_truth_track
    from da4ad.visual_meas.network import default_weights_path, read_sidecar

    _, trials = read_manifest(args.data_dir)
    split = weights_split(read_sidecar(args.weights or default_weights_path()))
    route = RouteCoordinate(ground_truth_track([t for t in trials if t.index == 0][0].path))
    start_m = route.held_out_start_m(split)
    wanted = None if args.trials is None else {int(x) for x in args.trials.split(",")}
    overrides: dict = {"outputs": {"foxglove": False, "plots": False}}
    if args.localizer:
        overrides["localizer"] = args.localizer
    config = load_replay_config(None, overrides)
    rows = []
    for trial in trials:
        if trial.index == 0 or (wanted is not None and trial.index not in wanted):
            continue
        start = held_out_start_s(trial.path, route, start_m)
        done = args.out / trial.path.stem / "metrics.json"
        metrics = json.loads(done.read_text()) if done.is_file() else None
        if metrics is None or metrics.get("interrupted") or not metrics.get("complete", True):
            metrics = json.loads(replay(trial.path, args.map, args.out / trial.path.stem, config, args.weights,
                                        start_s=start, progress=False).read_text())
        rows.append((trial.condition, start, metrics))
        fused, vis = metrics["table1"]["fused"], metrics["table1"]["DA4AD (visual only)"]
        print(f"{trial.condition:11s} from {start:5.1f} s: fused RMS {fused['horizontal_rms']:.3f} "
              f"max {fused['horizontal_max']:.3f} m; visual RMS {vis['horizontal_rms']:.3f} "
              f"N/A {vis['na_pct']:.1f} %; RTF {metrics['real_time_factor']:.2f}x", flush=True)
    print("\n| condition | log s | DA4AD N/A % | DA4AD RMS m | fused RMS m | fused max m | fused lat RMS m "
          "| fused yaw RMS ° | fused NEES | inside 95 % bounds % | real-time factor |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for cond, _, m in rows:
        f, v = m["table1"]["fused"], m["table1"]["DA4AD (visual only)"]
        print(f"| {cond} | {m['log_span_s']:.0f} | {v['na_pct']:.1f} | {v['horizontal_rms']:.3f} | "
              f"{f['horizontal_rms']:.3f} | {f['horizontal_max']:.3f} | {f['lateral_rms']:.3f} | "
              f"{f['yaw_rms_deg']:.3f} | {m['fused_nees']['mean']:.2f} | "
              f"{m['fused_nees']['inside_95pct_bounds_pct']:.1f} | {m['real_time_factor']:.2f} |")
    figures = [_figures(cond, start, m) for cond, start, m in rows]
    if args.reference:
        earlier = {r["condition"]: r for r in json.loads(args.reference.read_text())["trials"]}
        for r in figures:
            if r["condition"] in earlier:
                r["fused_rms_vs_reference"] = r["fused_rms_m"] / earlier[r["condition"]]["fused_rms_m"]
                print(f"{r['condition']:11s} fused RMS {r['fused_rms_m']:.4f} m = "
                      f"{r['fused_rms_vs_reference']:.3f}x the reference's")
    if args.json:
        result = {**provenance(__file__, sys.argv[1:]), "wall_s": time.perf_counter() - t_start,
                  "data": str(args.data_dir), "map": str(args.map), "trials": figures}
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=1) + "\n")
        print(f"figures: {args.json}")


def _figures(condition: str, start_s: float, m: dict) -> dict:
    """One trial's row as data (the printed table's columns, by name)."""
    f, v = m["table1"]["fused"], m["table1"]["DA4AD (visual only)"]
    return {"condition": condition, "start_s": start_s, "log_s": m["log_span_s"], "visual_na_pct": v["na_pct"],
            "visual_rms_m": v["horizontal_rms"], "fused_rms_m": f["horizontal_rms"],
            "fused_max_m": f["horizontal_max"], "fused_lateral_rms_m": f["lateral_rms"],
            "fused_yaw_rms_deg": f["yaw_rms_deg"], "fused_nees_mean": m["fused_nees"]["mean"],
            "fused_nees_inside_95pct_pct": m["fused_nees"]["inside_95pct_bounds_pct"],
            "real_time_factor": m["real_time_factor"]}


if __name__ == "__main__":
    main()
