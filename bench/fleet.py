"""Fleet bench: ``da4ad batch replay`` over simulated short logs, on Ray and in a process pool.

    python bench/fleet.py                 # 18 logs of 8 s and the map tiles; writes docs/results/fleet.json
    python bench/fleet.py --logs 4 --out /tmp/fleet.json   # a quick look
    python bench/fleet.py --only tiles    # the map-tile section alone, merged into the JSON

Measures (mapless GNSS + IMU replay, one task per log, one CPU thread per task):

- the logs replayed one after the other inside this process (:func:`da4ad.batch.run_task`
  called directly): the library's own time per log;
- the fleet on Ray with 1 and with 2 workers (Ray started once per worker count, its start timed
  apart), each twice: with fresh workers (they import the library on their first task) and
  again with the same, warm workers; the speed-up of 2 workers over 1 (warm, cold, with Ray's
  start);
- the per-task overhead of Ray against running the task in-process: the warm 1-worker fleet's
  time minus the time its tasks took inside the worker (the same library call), per task; and the
  round trip of an empty Ray task;
- the same fleet in the process pool with 2 workers;
- a worker killed mid-task (``kill -9`` once the task has written its outputs into its temporary
  folder): what the run records, that no folder without its completion marker sits under a final
  name, and the cost of the rerun, which completes only the missing log;
- the fleet report over the fleet, compared against the 1-worker fleet (same inputs: no log may
  change beyond noise), and its time per log;
- map tiles (``batch build-map``): one simulated mapping drive (``--tiles-drive`` s, with LiDAR)
  built sequentially in this process and as tiles of ``--tile-size`` m on Ray with 1 and 2
  workers (fresh, then warm), each merged map compared with the sequential one table for table;
  the wall times (plan, tiles, merge) and the speed-ups. Its figures go to the JSON's ``tiles``
  object with their own provenance.

The replays run with a fleet's config (``outputs: {plots: false, foxglove: false}``: no per-log
PNGs or Foxglove file; the fleet report is the fleet's plot). The bench process is the driver;
the workers are the only other processes it starts. The 1-minute load average before and after
goes into the JSON: on a machine shared with other work the speed-up reads low. Results go to
docs/results/fleet.json with the commit, date, machine and command; ``bench/render_results.py``
renders them into docs/fleet.md.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import signal
import statistics
import sys
import threading
import time
from pathlib import Path
from typing import Any, Sequence

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
from provenance import provenance  # noqa: E402  (bench/provenance.py)

DEFAULT_OUT = ROOT / "docs" / "results" / "fleet.json"
DEFAULT_WORK = Path("/tmp/da4ad_bench_fleet")
CONDITIONS = ["afternoon", "sunset", "noon", "overcast", "wet", "autumn"]
# the config's faults (realistic), IMU spikes inside the short clip, none at all
FAULTS = [None, {"preset": "imu_spikes", "severity": "low", "quiet_start_s": 1.0, "quiet_end_s": 1.0},
          {"preset": "ideal"}]
SPEEDUP_TARGET = 1.7
TILES_DRIVE_S = 20.0  # s, the mapping drive of the tile section
TILE_SIZE_M = 40.0  # m, its tiles' edge


def simulate_logs(folder: Path, n: int, duration_s: float, seed: int) -> list[Path]:
    """``n`` short online trials (varied conditions and faults) driving mid-route; reused when
    the folder already holds them."""
    from da4ad.sim.config import load_sim_config
    from da4ad.sim.drive import main as simulate

    done = folder / "bench_logs.json"
    if done.is_file() and json.loads(done.read_text()) == {"n": n, "duration_s": duration_s, "seed": seed}:
        return sorted(folder.glob("*.mcap"))
    shutil.rmtree(folder, ignore_errors=True)
    trials = [{"name": "map_noon", "condition": "noon", "lidar": False}]
    for i in range(n):
        t: dict[str, Any] = {"name": f"log{i + 1:02d}", "condition": CONDITIONS[i % len(CONDITIONS)],
                             "lidar": False, "days_after_first": float(i)}
        if FAULTS[i % len(FAULTS)] is not None:
            t["faults"] = FAULTS[i % len(FAULTS)]
        trials.append(t)
    cfg = load_sim_config(None, {"seed": seed, "trials": trials, "camera_rate_hz": 1.0})
    simulate(cfg, folder, trials=list(range(1, n + 1)), cameras=["front"], duration_s=duration_s,
             progress=False, segment=(0.2, 0.6))
    done.write_text(json.dumps({"n": n, "duration_s": duration_s, "seed": seed}))
    return sorted(folder.glob("*.mcap"))


def in_process(logs: list[Path], out: Path, config: Path) -> dict[str, Any]:
    """Each log's task run directly in this process, one after the other."""
    from da4ad.batch import BatchOptions, Task, inputs_digest, run_task

    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    digest, _ = inputs_digest(BatchOptions("replay", out, config=config))
    times = []
    t0 = time.perf_counter()
    for log in logs:
        t = time.perf_counter()
        r = run_task(Task("replay", str(log), str(out), None, None, str(config), digest))
        if r["status"] != "done":
            raise SystemExit(f"in-process replay of {log} failed: {r.get('error')}")
        times.append(time.perf_counter() - t)
    return {"total_s": time.perf_counter() - t0, "first_s": times[0],
            "median_s": statistics.median(times), "per_log_s": times}


def fleet(logs: list[Path], out: Path, workers: int, use_ray: bool, fresh: bool = True,
          **kw: Any) -> dict[str, Any]:
    """One ``run_batch``; its wall time with and without the engine's start."""
    from da4ad.batch import BatchOptions, run_batch

    if fresh:
        shutil.rmtree(out, ignore_errors=True)
    lines: list[str] = []
    t0 = time.perf_counter()
    data = run_batch(logs, BatchOptions("replay", out, workers=workers, use_ray=use_ray, progress=False, **kw),
                     say=lines.append)
    wall = time.perf_counter() - t0
    tasks = sum(e["wall_s"] or 0.0 for e in data["logs"] if e["status"] == "done")
    return {"wall_s": wall, "fleet_s": data["wall_s"], "engine_start_s": wall - data["wall_s"],
            "task_sum_s": tasks, "counts": data["counts"], "engine": data["engine"], "say": lines, "data": data}


def ray_fleets(logs: list[Path], work: Path, workers: int, config: Path, repeats: int = 3) -> dict[str, Any]:
    """Ray started here with ``workers`` CPUs, then the fleet with fresh workers (they import
    the library on their first task) and ``repeats`` times again with the same, warm workers
    (the best of them counts: the machine may be shared)."""
    import ray

    t = time.perf_counter()
    ray.init(num_cpus=workers, include_dashboard=False, logging_level=logging.WARNING, log_to_driver=False,
             _system_config={"worker_niceness": 0})
    start = time.perf_counter() - t
    try:
        cold = fleet(logs, work / f"ray{workers}", workers, True, config=config)
        warm = [fleet(logs, work / f"ray{workers}_warm", workers, True, config=config) for _ in range(repeats)]
    finally:
        ray.shutdown()
    best = min(warm, key=lambda f: f["fleet_s"])
    return {"start_s": start, "cold_s": cold["fleet_s"], "warm_s": best["fleet_s"],
            "warm_all_s": [f["fleet_s"] for f in warm], "warm_task_sum_s": best["task_sum_s"],
            "engine": cold["engine"], "all_done": all(f["counts"]["done"] == len(logs) for f in [cold, *warm])}


def ray_noop_roundtrip(k: int = 200) -> dict[str, float]:
    """ms per empty Ray task (submitted one at a time, then all at once) on a started Ray."""
    import ray

    ray.init(num_cpus=1, include_dashboard=False, logging_level=logging.WARNING, log_to_driver=False)
    try:
        noop = ray.remote(lambda: None)
        ray.get(noop.remote())  # the worker is up
        t = time.perf_counter()
        for _ in range(k):
            ray.get(noop.remote())
        serial = (time.perf_counter() - t) / k
        t = time.perf_counter()
        ray.get([noop.remote() for _ in range(k)])
        batched = (time.perf_counter() - t) / k
    finally:
        ray.shutdown()
    return {"serial_ms": 1000 * serial, "batched_ms": 1000 * batched, "tasks": k}


def killed_worker(logs: list[Path], work: Path, config: Path, use_ray: bool) -> dict[str, Any]:
    """A fleet whose task on the middle log is killed (SIGKILL) after it wrote its outputs into
    its temporary folder; then the rerun."""
    from da4ad.batch import FAULT_ENV, MARKER

    out, pidfile = work / ("kill_ray" if use_ray else "kill_pool"), work / "hang.pid"
    shutil.rmtree(out, ignore_errors=True)
    pidfile.unlink(missing_ok=True)
    victim = logs[len(logs) // 2]
    os.environ[FAULT_ENV] = f"hang:{victim.name}:{pidfile}"
    killed: dict[str, float] = {}

    def kill() -> None:
        t0 = time.monotonic()
        while time.monotonic() - t0 < 600:
            if pidfile.is_file() and pidfile.read_text().strip():
                os.kill(int(pidfile.read_text()), signal.SIGKILL)
                killed["at_s"] = time.monotonic() - t0
                return
            time.sleep(0.05)

    th = threading.Thread(target=kill, daemon=True)
    th.start()
    try:
        first = fleet(logs, out, 2, use_ray, max_retries=0, config=config)
    finally:
        del os.environ[FAULT_ENV]
    th.join(5)
    partial = [p.name for p in out.iterdir() if p.is_dir() and not (p / MARKER).is_file()]
    temps = [p.name for p in out.iterdir() if p.name.startswith(".") and p.name.endswith(".partial")]
    rerun = fleet(logs, out, 2, use_ray, fresh=False, config=config)
    failed = [Path(e["log"]).name for e in first["data"]["logs"] if e["status"] == "failed"]
    redone = [Path(e["log"]).name for e in rerun["data"]["logs"] if e["status"] == "done"]
    entries = [Path(e["log"]).name for e in rerun["data"]["logs"]]
    return {"engine": first["engine"], "victim": victim.name, "killed": "at_s" in killed,
            "first_counts": first["counts"], "first_failed": failed,
            "first_errors": [e["error"] for e in first["data"]["logs"] if e["status"] == "failed"],
            "final_folders_without_marker": partial, "temporary_folders_left": temps,
            "first_wall_s": first["wall_s"], "rerun_wall_s": rerun["wall_s"], "rerun_fleet_s": rerun["fleet_s"],
            "rerun_counts": rerun["counts"], "rerun_redone": redone,
            "rerun_completes_only_the_missing": sorted(redone) == sorted(failed),
            "each_log_once": sorted(entries) == sorted(p.name for p in logs)}


def output_mb_per_log(out: Path) -> float:
    """Mean size of a task folder (a mapless replay's outputs)."""
    folders = [p for p in out.iterdir() if p.is_dir()]
    return sum(f.stat().st_size for p in folders for f in p.rglob("*") if f.is_file()) / max(len(folders), 1) / 1e6


def sha256_rate(logs: list[Path]) -> float:
    """MB/s of the key's streamed SHA-256 over the logs (read from the page cache here)."""
    from da4ad.batch import content_sha256

    t = time.perf_counter()
    for p in logs:
        content_sha256(p)
    return sum(p.stat().st_size for p in logs) / 1e6 / (time.perf_counter() - t)


def report_cost(out: Path, compare_to: Path) -> dict[str, Any]:
    """The fleet report with its comparison: all of it, and the part that grows with the logs
    (reading each log's metrics, both fleets, and comparing them; the rest is the plot)."""
    from da4ad.fleet_report import compare, fleet_rows, load_fleet, write_fleet_report

    data = json.loads((out / "fleet.json").read_text())
    t = time.perf_counter()
    compare(load_fleet(compare_to)[1], fleet_rows(data, out))
    rows_s = time.perf_counter() - t
    t = time.perf_counter()
    write_fleet_report(out, data, compare_to=compare_to)
    s = time.perf_counter() - t
    rep = json.loads((out / "fleet_report.json").read_text())
    return {"s": s, "per_log_ms": 1000 * rows_s / max(len(data["logs"]), 1), "fixed_s": s - rows_s,
            "comparison": rep["comparison"]["counts"], "md_bytes": (out / "fleet_report.md").stat().st_size}


def mapping_drive(folder: Path, duration_s: float, seed: int) -> Path:
    """One simulated mapping drive (trial 0: noon, with LiDAR, the front camera) of ``duration_s``
    from the route's start, moving from the first second; the simulator keeps it on a rerun."""
    from da4ad.sim.config import load_sim_config
    from da4ad.sim.drive import main as simulate

    cfg = load_sim_config(None, {"seed": seed, "drive": {"start_still_s": 0.0}})
    simulate(cfg, folder, trials=[0], cameras=["front"], duration_s=duration_s, progress=False)
    return sorted(folder.glob("00_*.mcap"))[0]


def map_tiles(work: Path, duration_s: float, tile_size_m: float, seed: int) -> dict[str, Any]:
    """The mapping drive built sequentially (``da4ad build-map``'s library call, in this process,
    the config's torch threads) and as tiles (``batch build-map`` on Ray with 1 and with 2 workers,
    each first with fresh workers, then again into a new folder with the same, warm ones); each
    merged map compared with the sequential one table for table (:func:`map_differences`)."""
    import ray
    import torch

    from da4ad.batch import MAP_DB, BatchOptions, run_batch
    from da4ad.visual_meas.config import load_mapping_config
    from da4ad.visual_meas.mapping import main as build_map
    from da4ad.visual_meas.mapping import read_report
    from da4ad.visual_meas.tiles import map_differences

    folder = work / "tiles"
    t = time.perf_counter()
    log = mapping_drive(folder / "drive", duration_s, seed)
    sim_s = time.perf_counter() - t
    conf = load_mapping_config()
    seq = folder / "sequential.db"
    seq.unlink(missing_ok=True)
    torch.set_num_threads(conf.num_threads)
    t = time.perf_counter()
    build_map(conf, log, seq, progress=False)
    seq_s = time.perf_counter() - t
    rep = read_report(seq)
    print(f"tiles: sequential build-map of {rep.frames} frames over {rep.route_length_m:.0f} m: {seq_s:.1f} s",
          flush=True)
    runs: dict[str, Any] = {}
    for workers in (1, 2):
        t = time.perf_counter()
        ray.init(num_cpus=workers, include_dashboard=False, logging_level=logging.WARNING, log_to_driver=False,
                 _system_config={"worker_niceness": 0})
        start = time.perf_counter() - t
        try:
            for label in ("fresh", "warm"):
                out = folder / f"ray{workers}_{label}"
                shutil.rmtree(out, ignore_errors=True)
                t = time.perf_counter()
                data = run_batch([log], BatchOptions("build-map", out, workers=workers, use_ray=True, progress=False,
                                                     tile_size_m=tile_size_m), say=lambda _: None)
                wall = time.perf_counter() - t
                m = data["map"]
                runs[f"w{workers}_{label}"] = {
                    "wall_s": wall, "plan_s": m["plan_s"], "merge_s": m.get("merge_s"), "status": m["status"],
                    "counts": data["counts"], "engine": data["engine"], "ray_start_s": start,
                    "task_sum_s": sum(e["wall_s"] or 0.0 for e in data["logs"] if e["status"] == "done"),
                    "differences": map_differences(seq, out / MAP_DB) if m["status"] == "merged" else ["not merged"]}
                print(f"tiles: ray {workers} worker(s), {label}: {wall:.1f} s ({data['counts']['total']} tiles), "
                      f"equal: {not runs[f'w{workers}_{label}']['differences']}", flush=True)
        finally:
            ray.shutdown()
    w1, w2 = runs["w1_warm"], runs["w2_warm"]
    equal = all(not r["differences"] for r in runs.values())
    return {
        "drive_s": duration_s, "simulate_s": sim_s, "log_mb": log.stat().st_size / 1e6, "route_m": rep.route_length_m,
        "frames": rep.frames, "map_mb": rep.bytes_total / 1e6, "map_mb_per_km": rep.mb_per_km_total,
        "mapping_config": conf.model_dump(mode="json"), "tile_size_m": tile_size_m, "tiles": w1["counts"]["total"],
        "sequential_s": seq_s, "runs": runs, "equal": equal,
        "speedup_2_over_1": w1["wall_s"] / w2["wall_s"],
        "speedup_2_over_1_fresh": runs["w1_fresh"]["wall_s"] / runs["w2_fresh"]["wall_s"],
        "speedup_2_over_sequential": seq_s / w2["wall_s"],
        "targets": [{"target": "the merged map equals the sequential one (every table, byte for byte)",
                     "status": "PASS" if equal else "FAIL",
                     "detail": f"{len(runs)} tiled builds of {rep.frames} frames in {w1['counts']['total']} tiles of "
                               f"{tile_size_m:g} m" + ("" if equal else f": {[r['differences'] for r in runs.values()]}")}],
    }


def targets(d: dict[str, Any]) -> list[dict[str, str]]:
    sp = d["ray"]["speedup_2_over_1"]
    k = d["killed_worker"]
    return [
        {"target": f"speed-up with 2 workers >= {SPEEDUP_TARGET:g}x", "status": "PASS" if sp >= SPEEDUP_TARGET else "FAIL",
         "detail": f"{sp:.2f}x with warm workers; {d['ray']['speedup_2_over_1_cold']:.2f}x with fresh ones "
                   f"(their imports), {d['ray']['speedup_2_over_1_with_start']:.2f}x with Ray's start; 1-min load "
                   f"average {d['load_average_1min']['before']:.1f} before, {d['load_average_1min']['after']:.1f} after"},
        {"target": "a killed worker leaves no partial output under a final name",
         "status": "PASS" if k["killed"] and not k["final_folders_without_marker"] and not k["temporary_folders_left"]
         else "FAIL", "detail": f"{len(k['final_folders_without_marker'])} incomplete final folders, "
                                f"{len(k['temporary_folders_left'])} temporary folders left"},
        {"target": "the rerun completes only the missing logs, each log listed once",
         "status": "PASS" if k["rerun_completes_only_the_missing"] and k["each_log_once"] else "FAIL",
         "detail": f"redone {', '.join(k['rerun_redone']) or 'none'}; failed before: "
                   f"{', '.join(k['first_failed']) or 'none'}"},
        {"target": "same inputs: no log changes beyond noise between fleets",
         "status": "PASS" if d["report"]["comparison"]["worse"] == d["report"]["comparison"]["better"] == 0 else "FAIL",
         "detail": f"{d['report']['comparison']}"},
    ]


def main(argv: Sequence[str] | None = None) -> int:
    args_list = sys.argv[1:] if argv is None else list(argv)
    ap = argparse.ArgumentParser(prog="bench/fleet.py", description=__doc__.splitlines()[0])
    ap.add_argument("--logs", type=int, default=18, help="simulated logs (default 18)")
    ap.add_argument("--duration", type=float, default=8.0, help="seconds per log (default 8)")
    ap.add_argument("--seed", type=int, default=7, help="simulator seed")
    ap.add_argument("--work", type=Path, default=DEFAULT_WORK, help="work folder (logs and fleets)")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="JSON to write")
    ap.add_argument("--only", choices=["all", "tiles"], default="all",
                    help="tiles: only the map-tile section, merged into the JSON at --out (its replay figures kept)")
    ap.add_argument("--tiles-drive", type=float, default=TILES_DRIVE_S, help="seconds of the mapping drive (tiles)")
    ap.add_argument("--tile-size", type=float, default=TILE_SIZE_M, help="tile edge, m (tiles)")
    args = ap.parse_args(args_list)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    meta = provenance(__file__, args_list)
    load_before = os.getloadavg()
    work = args.work
    work.mkdir(parents=True, exist_ok=True)
    if args.only == "tiles":
        tiles = {**meta, "load_average_1min": {"before": load_before[0]},
                 **map_tiles(work, args.tiles_drive, args.tile_size, args.seed)}
        tiles["load_average_1min"]["after"] = os.getloadavg()[0]
        d = json.loads(args.out.read_text()) if args.out.is_file() else {}
        d["tiles"] = tiles
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(d, indent=2) + "\n")
        print(json.dumps({k: tiles[k] for k in ("frames", "tiles", "sequential_s", "speedup_2_over_1", "equal")}))
        print(f"wrote the tiles section of {args.out}")
        return 0
    # a fleet's replay config: no per-log PNGs or Foxglove file (the fleet report is its plot)
    config = work / "fleet_replay.yaml"
    config.write_text("outputs: {plots: false, foxglove: false}\n")

    t = time.perf_counter()
    logs = simulate_logs(work / "logs", args.logs, args.duration, args.seed)
    sim_s = time.perf_counter() - t
    print(f"{len(logs)} logs of {args.duration:g} s simulated in {sim_s:.0f} s", flush=True)
    inproc = in_process(logs, work / "inprocess", config)
    print(f"in-process: {inproc['total_s']:.1f} s ({inproc['median_s']:.2f} s per log)", flush=True)
    ray1 = ray_fleets(logs, work, 1, config)
    print(f"ray 1 worker: {ray1['cold_s']:.1f} s, warm {ray1['warm_s']:.1f} s (+ {ray1['start_s']:.1f} s start)",
          flush=True)
    ray2 = ray_fleets(logs, work, 2, config)
    print(f"ray 2 workers: {ray2['cold_s']:.1f} s, warm {ray2['warm_s']:.1f} s (+ {ray2['start_s']:.1f} s start)",
          flush=True)
    pool2 = fleet(logs, work / "pool2", 2, False, config=config)
    print(f"process pool 2 workers: {pool2['fleet_s']:.1f} s", flush=True)
    noop = ray_noop_roundtrip()
    kill = killed_worker(logs, work, config, use_ray=True)
    print(f"killed worker: rerun {kill['rerun_wall_s']:.1f} s, redone {kill['rerun_redone']}", flush=True)
    rep = report_cost(work / "ray2_warm", work / "ray1" / "fleet.json")
    n = len(logs)
    log_s = sum(json.loads((work / "inprocess" / p.name / "metrics.json").read_text())["log_span_s"]
                for p in (work / "inprocess").iterdir() if p.is_dir())
    d: dict[str, Any] = {
        **meta,
        "load_average_1min": {"before": load_before[0], "after": os.getloadavg()[0]},
        "replay_config": config.read_text().strip(),
        "logs": n, "log_duration_s": args.duration, "log_span_s_total": log_s,
        "log_mb_mean": sum(p.stat().st_size for p in logs) / n / 1e6, "simulate_s": sim_s,
        "output_mb_per_log": output_mb_per_log(work / "ray2_warm"), "sha256_mb_s": sha256_rate(logs),
        "in_process": {**{k: v for k, v in inproc.items() if k != "per_log_s"},
                       "warm_mean_s": statistics.mean(inproc["per_log_s"][1:] or inproc["per_log_s"])},
        "ray": {"engine": ray1["engine"], "w1": ray1, "w2": ray2,
                "speedup_2_over_1": ray1["warm_s"] / ray2["warm_s"],
                "speedup_2_over_1_cold": ray1["cold_s"] / ray2["cold_s"],
                "speedup_2_over_1_with_start": (ray1["start_s"] + ray1["cold_s"]) / (ray2["start_s"] + ray2["cold_s"]),
                # the fleet's time beyond the tasks' own (measured inside the worker: the same
                # library call as in-process), per task, 1 warm worker
                "overhead_per_task_s": (ray1["warm_s"] - ray1["warm_task_sum_s"]) / n,
                "noop_roundtrip": noop},
        "pool": {"w2": {k: pool2[k] for k in ("wall_s", "fleet_s", "engine_start_s")}},
        "killed_worker": kill,
        "report": rep,
    }
    d["targets"] = targets(d)
    tiles_meta = {**meta, "load_average_1min": {"before": os.getloadavg()[0]}}
    d["tiles"] = {**tiles_meta, **map_tiles(work, args.tiles_drive, args.tile_size, args.seed)}
    d["tiles"]["load_average_1min"]["after"] = os.getloadavg()[0]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(d, indent=2) + "\n")
    print(json.dumps({k: d[k] for k in ("in_process", "ray", "pool", "report", "targets")}, indent=1))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
