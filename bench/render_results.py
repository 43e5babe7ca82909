"""Renders the docs' result tables from the bench outputs in docs/results/*.json.

    python bench/render_results.py            # rewrite every block in README.md and docs/*.md
    python bench/render_results.py --check    # exit 1 and name the blocks that differ

A block is the text between ``<!-- results:NAME -->`` and ``<!-- /results -->``; NAME is one
of RENDERERS. Its body is replaced by what the renderer makes of the JSON, so no figure in the
docs is typed by hand. Every block ends with the stamp of the JSON it came from (commit, date,
machine, command). A JSON that is missing renders as a line saying which bench writes it.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import statistics
import sys
from pathlib import Path
from typing import Any, Callable

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results"
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
BLOCK = re.compile(r"(<!-- results:(?P<name>[a-z0-9_]+) -->\n)(?P<body>.*?)(<!-- /results -->)", re.S)

# Targets the project set itself (the issues'), checked against the JSON that measures them:
# (name, JSON file, how to read the measured value, comparison, limit, unit).
DEMO_TARGETS: list[tuple[str, Callable[[dict[str, Any]], float | None], str, float, str]] = [
    ("fused horizontal RMS", lambda d: _row(d, "fused", "horizontal_rms"), "<=", 0.05, "m"),
    ("fused horizontal max", lambda d: _row(d, "fused", "horizontal_max"), "<=", 0.5, "m"),
    ("DA4AD (1 camera) N/A", lambda d: _row(d, "DA4AD (visual only)", "na_pct"), "<=", 1.0, "%"),
    ("DA4AD (1 camera) horizontal RMS", lambda d: _row(d, "DA4AD (visual only)", "horizontal_rms"), "<=", 0.10, "m"),
    ("DA4AD (1 camera) lateral RMS", lambda d: _row(d, "DA4AD (visual only)", "lateral_rms"), "<=", 0.05, "m"),
    ("DA4AD (1 camera) yaw RMS", lambda d: _row(d, "DA4AD (visual only)", "yaw_rms_deg"), "<=", 0.10, "deg"),
    ("DA4AD RMS below the SIFT + PnP baseline's", lambda d: _ratio(d), ">=", 3.0, "x"),
    ("DA4AD map size (1 camera)", lambda d: (d.get("map_mb_per_km") or {}).get("da4ad"), "<=", 5.0, "MB/km"),
]
# Targets no bench writes JSON for yet: (target, the bench that prints it).
UNMEASURED_TARGETS = [
    ("DA4AD on the held-out segment (9 conditions): 1 camera and 3 cameras", "da4ad evaluate"),
    ("ESKF consistency (Monte-Carlo ANEES inside its 95 % band)", "bench/fusion_consistency.py"),
    ("demo data simulated in <= 3 min", "bench/sim_demo_data.py"),
]


def _row(d: dict[str, Any], method: str, key: str) -> float | None:
    return ((d.get("table1") or {}).get(method) or {}).get(key)


def _ratio(d: dict[str, Any]) -> float | None:
    base, ours = _row(d, "SIFT+PnP baseline (visual only)", "horizontal_rms"), _row(d, "DA4AD (visual only)", "horizontal_rms")
    return None if not base or not ours else base / ours


def _f(x: Any, digits: int) -> str:
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.{digits}f}"


def load(name: str) -> dict[str, Any] | None:
    path = RESULTS / f"{name}.json"
    return json.loads(path.read_text()) if path.is_file() else None


def stamp(d: dict[str, Any], what: str) -> str:
    """One line: which commit, when, where and how the figures were measured."""
    m = d.get("machine") or {}
    dirty = d.get("uncommitted") or []
    return (f"*{what}: measured at commit `{str(d.get('commit', '?'))[:7]}`"
            + (f" with {len(dirty)} uncommitted file{'s' if len(dirty) != 1 else ''}" if dirty else "")
            + f", {str(d.get('date', '?'))[:10]}, on `{m.get('node', '?')}` ({m.get('cpus', '?')} CPUs), "
            f"`{d.get('command', '?')}`; source `docs/results/{what}.json`.*")


def missing(name: str, bench: str) -> str:
    return f"*Not measured yet: `docs/results/{name}.json` is written by `{bench}`.*"


# ----------------------------------------------------------------------------- renderers

def demo_cost() -> str:
    d = load("demo")
    if d is None:
        return missing("demo", "python bench/demo_results.py")
    st, disk = d["stage_s"], d["disk_bytes"]
    return (f"`make demo`: **{d['wall_s'] / 60:.1f} min** ({d['wall_s_is']}: simulate "
            f"{st['simulate'] / 60:.1f} min, build-map {st['build-map'] / 60:.1f} min, replay "
            f"{st['replay'] / 60:.1f} min at {d['real_time_factor']:.2f}x real time) and "
            f"**{disk['total'] / 1e6:.0f} MB** on disk (logs {disk['logs'] / 1e6:.0f} MB, map "
            f"{disk['map.db'] / 1e6:.0f} MB, replay outputs {disk['replay'] / 1e6:.0f} MB), plus the "
            f"virtual environment. " + stamp(d, "demo"))


def demo_table() -> str:
    d = load("demo")
    if d is None:
        return missing("demo", "python bench/demo_results.py")
    lines = ["| method | epochs | N/A % | horiz RMS m | horiz max m | <0.1 m % | long RMS m | lat RMS m "
             "| yaw RMS deg | <0.1 deg % |", "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for name, r in d["table1"].items():
        lines.append(f"| {name} | {r['frames']} | {_f(r['na_pct'], 1)} | {_f(r['horizontal_rms'], 3)} | "
                     f"{_f(r['horizontal_max'], 3)} | {_f(r['under_0_1m_pct'], 1)} | "
                     f"{_f(r['longitudinal_rms'], 3)} | {_f(r['lateral_rms'], 3)} | "
                     f"{_f(r['yaw_rms_deg'], 3)} | {_f(r['under_0_1deg_pct'], 1)} |")
    lines += ["", f"Online trial: {d['online_condition']}, {d['driven_m']:.0f} m of the route's "
              f"held-out segment ({d['log_span_s']:.0f} s of log), one front camera, latency "
              f"`{d['latency_mode']}`, LFE {d['lfe_precision']}. Fused NEES over (x, y, yaw): mean "
              f"{_f(d['fused_nees_mean'], 2)} (consistent: 3), {_f(d['fused_nees_inside_95pct_bounds_pct'], 1)} % "
              f"of epochs inside the chi2(3) 95 % bounds. " + stamp(d, "demo")]
    return "\n".join(lines)


def targets() -> str:
    """The targets not met, from every JSON that measures one; then those no JSON measures."""
    return _targets(met_line=False)


def targets_met() -> str:
    """Every target a JSON measures, met or not, and those no JSON measures."""
    return _targets(met_line=True)


def _speed_targets(d: dict[str, Any]) -> list[tuple[tuple[str, str], str]]:
    """bench/fusion_speed.py's targets: ((key in targets_met, label), what was measured)."""
    t, r = d["targets"], d["replays"]
    backend = d.get("backend", "numba")

    def x(row: dict[str, Any], log_s: float, digits: int = 0) -> str:
        # wall time on a shared machine; the CPU time is the figure that compares across runs
        cpu = f" ({_f(log_s / row['cpu_s'], digits)}x by CPU time)" if row.get("cpu_s") else ""
        return f"{_f(row.get('real_time_x'), digits)}x real time{cpu}"

    def replay(name: str) -> str:
        return x(r.get(f"{name}_{backend}") or {}, d["replay_log_s"])
    return [(("propagation_over_gtsam", f"IMU propagation <= {t['propagation_over_gtsam']:g}x gtsam's preintegration"),
             f"{_f(d['propagation_over_gtsam'], 2)}x"),
            (("replay_x", f"fusion-only replay >= {t['replay_x']:g}x real time"), replay("batched")),
            (("replay_outputs_x", f"fusion-only replay with a FusedState per epoch >= {t['replay_outputs_x']:g}x"),
             replay("batched_outputs")),
            (("smoother_x", f"smoother >= {t['smoother_x']:g}x real time"),
             x(d["smoother"], d["smoother"]["log_s"], 1))]


def _latency_targets(d: dict[str, Any]) -> list[tuple[str, bool, str]]:
    """bench/da4ad_latency.py's targets: (label, met, what was measured), per camera count."""
    t = d["targets_ms"]
    out = []
    for cams in ("1", "3"):
        runs = {r["threads"]: r for r in d["runs"] if str(r["cameras"]) == cams and r.get("device", "cpu") == "cpu"}
        run = runs.get(t["threads"])
        if run is None or cams not in t:
            continue
        got = run["total_ms"]["median"]
        others = "; ".join(f"{n} thread{'s' if n != 1 else ''}: {_f(r['total_ms']['median'], 1)} ms"
                           for n, r in sorted(runs.items()) if n != t["threads"])
        out.append((f"DA4AD per frame, {cams} camera{'s' if cams != '1' else ''} on {t['threads']} threads "
                    f"<= {t[cams]:g} ms", got <= t[cams],
                    f"{_f(got, 1)} ms median ({_f(run.get('ratio'), 2)}x the same-run reference"
                    + (f"; {others}" if others else "") + ")"))
    return out


def _targets(met_line: bool) -> str:
    lines = ["| target | measured | source |", "|---|---|---|"]
    met: list[str] = []
    demo = load("demo")
    if demo is not None:
        for name, get, op, limit, unit in DEMO_TARGETS:
            v = get(demo)
            ok = v is not None and (v <= limit if op == "<=" else v >= limit)
            label = f"{name} {op} {limit:g} {unit}"
            if ok:
                met.append(label)
            else:
                lines.append(f"| {label} | {_f(v, 3)} {unit} (demo trial) | demo `{demo['commit'][:7]}` |")
    speed = load("fusion_speed")
    if speed is not None:
        for label, got in _speed_targets(speed):
            if speed["targets_met"].get(label[0]):
                met.append(label[1])
            else:
                lines.append(f"| {label[1]} | {got} | fusion_speed `{speed['commit'][:7]}` |")
    latency = load("da4ad_latency")
    if latency is not None:
        for label, ok, got in _latency_targets(latency):
            if ok:
                met.append(label)
            else:
                lines.append(f"| {label} | {got} | da4ad_latency `{latency['commit'][:7]}` |")
    for src, key in (("fault_matrix", "targets"), ("fleet", "targets"), ("fault_inputs", None)):
        d = load(src)
        if d is None:
            continue
        if key:
            for t in d[key]:
                if t["status"] == "PASS":
                    met.append(t["target"])
                else:
                    lines.append(f"| {t['target']} | {t['status']}: {t['detail']} | {src} `{d['commit'][:7]}` |")
        else:
            for k, v in d["summary"]["targets"].items():
                if isinstance(v, int) and v > 0:
                    lines.append(f"| {k.replace('_', ' ')}: 0 cases | {v} | {src} `{d['commit'][:7]}` |")
                elif isinstance(v, int):
                    met.append(f"{k.replace('_', ' ')}: 0 cases")
    if met_line:
        lines += ["", "Met: " + ("; ".join(met) if met else "none") + "."]
    lines += ["", "Not measured by a bench JSON yet: " + "; ".join(f"{t} (`{b}`)" for t, b in UNMEASURED_TARGETS) + "."]
    return "\n".join(lines)


def fault_matrix() -> str:
    d = load("fault_matrix")
    if d is None:
        return missing("fault_matrix", "python bench/fault_matrix.py")
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in d["runs"]:
        groups.setdefault((r["sensors"], r["estimator"]), []).append(r)
    lines = ["| setup | estimator | runs | never recovered | late recovery | silent > 0.5 % | median RMS m "
             "| worst RMS m | worst silent % |", "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for (sensors, est), rs in groups.items():
        ok = [r for r in rs if "error" not in r]
        lines.append(
            f"| {sensors} | {est} | {len(rs)} | {sum(r.get('never_recovered', True) for r in rs)} | "
            f"{sum(1 for r in ok if r['faults']['late'])} | {sum(1 for r in ok if r['silent_share'] > 0.005)} | "
            f"{_f(statistics.median(r['rms_m'] for r in ok) if ok else None, 3)} | "
            f"{_f(max((r['rms_m'] for r in ok), default=None), 2)} | "
            f"{_f(100 * max((r['silent_share'] for r in ok), default=0.0), 1)} |")
    lines += ["", "| target | status | detail |", "|---|---|---|"]
    lines += [f"| {t['target']} | {t['status']} | {t['detail']} |" for t in d["targets"]]
    if d.get("gtsam_pooled"):
        lines += ["", "| GNSS + IMU 1 Hz, 1 fix in 5 withheld: preset | trials | scored fixes | ESKF RMS m "
                  "| GTSAM iSAM2 RMS m | ESKF max m | GTSAM max m |", "|---|---:|---:|---:|---:|---:|---:|"]
        lines += [f"| {p['preset']}/{p['severity']} | {p['trials']} | {p['scored']} | {_f(p['eskf_rms_m'], 3)} | "
                  f"{_f(p['gtsam_rms_m'], 3)} | {_f(p['eskf_max_m'], 2)} | {_f(p['gtsam_max_m'], 2)} |"
                  for p in d["gtsam_pooled"]]
    return "\n".join(lines + ["", stamp(d, "fault_matrix")])


def fault_inputs() -> str:
    d = load("fault_inputs")
    if d is None:
        return missing("fault_inputs", "python bench/fault_inputs.py")
    s = d["summary"]
    lines = ["| outcome | cases |", "|---|---:|"] + [f"| {k} | {v} |" for k, v in s["outcomes"].items()]
    lines += ["", f"{s['as_expected']} of {s['cases']} cases as expected; errors with one line naming the "
              f"input: {s['targets']['errors_one_line_naming']}."]
    if s.get("unexpected"):
        lines += ["", "Not as expected: " + "; ".join(f"`{c}`" for c in s["unexpected"]) + "."]
    return "\n".join(lines + ["", stamp(d, "fault_inputs")])


def foreign_logs() -> str:
    d = load("foreign_logs")
    if d is None:
        return missing("foreign_logs", "python bench/foreign_logs.py")
    runs, target = d["runs"], d.get("target_ratio")
    lines = [f"The same drive ({d['duration_s_per_trial']:g} s of the mapping trial and of online trial "
             f"{d['trials'][1]}, GNSS at {d['gnss_rate_hz']:g} Hz): the simulator's own log against rosbag2 MCAPs "
             f"written by `rosbags` through the `{d['foreign_camera_preset']}` camera "
             f"({_f(d.get('foreign_hfov_deg'), 0)} deg), each through the profile `da4ad profile` wrote.", "",
             "| log | fused horizontal RMS m | fused max m | DA4AD horizontal RMS m | DA4AD N/A % "
             f"| foreign / native (target <= {_f(target, 1)}) |", "|---|---:|---:|---:|---:|---:|"]
    for label, r in runs.items():
        name = ("native: the simulator's log" if label == "native" else f"diagnostic: {label}"
                if r.get("diagnostic") else f"foreign: rosbags `{label}`")
        ratio = r.get("ratio_to_native")
        verdict = "" if label == "native" else (f"{_f(ratio, 2)}" + (" (met)" if r.get("within_target") else ""))
        lines.append(f"| {name} | {_f(r.get('fused_horizontal_rms_m'), 3)} | {_f(r.get('fused_horizontal_max_m'), 3)} "
                     f"| {_f(r.get('visual_horizontal_rms_m'), 3)} | {_f(r.get('visual_na_pct'), 1)} | "
                     f"{verdict or '-'} |")
    return "\n".join(lines + ["", stamp(d, "foreign_logs")])


def rectify_quality() -> str:
    d = load("rectify_quality")
    if d is None:
        return missing("rectify_quality", "python bench/rectify_quality.py")
    lens, nat = d["lens_camera"], d["native_camera"]
    lines = [f"{d['frames']} frames of trial {d['trial']} ({d['condition']}), rendered through the "
             f"{lens['width']} x {lens['height']} lens and by the network's {nat['width']} x {nat['height']} "
             f"camera; sensor noise {d['sensor_noise']}, automatic exposure {d.get('auto_exposure', 'on')}. "
             "Sharpness: mean absolute Laplacian over the native render's (above 1: aliasing).", "",
             "| resampling | PSNR dB | mean abs diff (8-bit) | sharpness | ms per image |", "|---|---:|---:|---:|---:|"]
    lines += [f"| `{name}` | {_f(c['psnr_db'], 2)} | {_f(c['mad'], 2)} | {_f(c['sharpness'], 2)} | "
              f"{_f(c['ms_per_image'], 1)} |" for name, c in d["candidates"].items()]
    return "\n".join(lines + ["", stamp(d, "rectify_quality")])


# The plan for a fleet on a cluster (docs/fleet.md): its inputs, not measurements.
FLEET_PLAN = {"logs": 10_000, "log_min": 30.0, "node_cpus": 16, "window_h": 8.0}


def fleet() -> str:
    d = load("fleet")
    if d is None:
        return missing("fleet", "python bench/fleet.py")
    r, p, k, rep = d["ray"], d["pool"], d["killed_worker"], d["report"]
    lines = ["| measured | value |", "|---|---:|",
             f"| logs (simulated, {d['log_duration_s']:g} s each, {d['log_mb_mean']:.1f} MB) | {d['logs']} |",
             f"| in this process, one after the other: total s (median per log s) | "
             f"{d['in_process']['total_s']:.1f} ({d['in_process']['median_s']:.2f}) |",
             f"| Ray, 1 worker: fleet s with fresh / warm workers, best of {len(r['w1']['warm_all_s'])} "
             f"(+ Ray's start s) | {r['w1']['cold_s']:.1f} / {r['w1']['warm_s']:.1f} (+ {r['w1']['start_s']:.1f}) |",
             f"| Ray, 2 workers: fleet s with fresh / warm workers, best of {len(r['w2']['warm_all_s'])} "
             f"(+ Ray's start s) | {r['w2']['cold_s']:.1f} / {r['w2']['warm_s']:.1f} (+ {r['w2']['start_s']:.1f}) |",
             f"| speed-up of 2 workers over 1: warm / fresh / with Ray's start | {r['speedup_2_over_1']:.2f}x / "
             f"{r['speedup_2_over_1_cold']:.2f}x / {r['speedup_2_over_1_with_start']:.2f}x |",
             f"| Ray's time per task beyond the task's own (the library call, as in-process), 1 warm "
             f"worker, s | {r['overhead_per_task_s']:.3f} |",
             f"| an empty Ray task's round trip, one at a time / all at once, ms | "
             f"{r['noop_roundtrip']['serial_ms']:.2f} / {r['noop_roundtrip']['batched_ms']:.2f} |",
             f"| process pool, 2 workers (fresh processes): fleet s | {p['w2']['fleet_s']:.1f} |",
             f"| 1-minute load average of the machine, before / after | {d['load_average_1min']['before']:.1f} / "
             f"{d['load_average_1min']['after']:.1f} |",
             f"| a worker killed mid-task: the run (done / failed) | {k['first_counts']['done']} / "
             f"{k['first_counts']['failed']} in {k['first_wall_s']:.1f} s |",
             f"| ... final folders without their marker, temporary folders left | "
             f"{len(k['final_folders_without_marker'])}, {len(k['temporary_folders_left'])} |",
             f"| ... the rerun: done / skipped, s | {k['rerun_counts']['done']} / {k['rerun_counts']['skipped']}, "
             f"{k['rerun_wall_s']:.1f} |",
             f"| fleet report with the comparison: s (per log ms, the plot s) | {rep['s']:.2f} "
             f"({rep['per_log_ms']:.1f}, {rep['fixed_s']:.2f}) |",
             "", "| target | status | detail |", "|---|---|---|"]
    lines += [f"| {t['target']} | {t['status']} | {t['detail']} |" for t in d["targets"]]
    return "\n".join(lines + ["", stamp(d, "fleet")])


def fleet_plan() -> str:
    d = load("fleet")
    if d is None:
        return missing("fleet", "python bench/fleet.py")
    P = FLEET_PLAN
    log_s = P["log_min"] * 60
    # a task's own time per second of log (1 warm worker, best pass; fixed per-log costs in)
    cpu_per_log_s = d["ray"]["w1"]["warm_task_sum_s"] / d["log_span_s_total"]
    task_s = log_s * cpu_per_log_s + max(d["ray"]["overhead_per_task_s"], 0.0)
    cpu_h = P["logs"] * task_s / 3600
    eff = d["ray"]["speedup_2_over_1"] / 2
    nodes_ideal = math.ceil(cpu_h / (P["window_h"] * P["node_cpus"]))
    nodes = math.ceil(cpu_h / (P["window_h"] * P["node_cpus"] * min(eff, 1.0)))
    mb_per_s = d["log_mb_mean"] / d["log_duration_s"]
    logs_tb = P["logs"] * log_s * mb_per_s / 1e6
    hash_h = P["logs"] * log_s * mb_per_s / d["sha256_mb_s"] / 3600
    rep = d["report"]
    return "\n".join([
        f"Inputs of the plan: {P['logs']:,} logs of {P['log_min']:g} min, nodes of {P['node_cpus']} CPUs, "
        f"the fleet done in {P['window_h']:g} h (overnight). From the bench: a mapless replay task takes "
        f"{cpu_per_log_s:.3f} s per second of log on one thread (its fixed per-log costs included, so an "
        f"upper bound for long logs; wall time on a shared machine, so above its CPU time) plus "
        f"{max(d['ray']['overhead_per_task_s'], 0.0):.3f} s of Ray per task; 2 workers on the bench's 2 cores "
        f"ran at {100 * eff:.0f} % parallel efficiency (load average in the table above).", "",
        "| quantity | value |", "|---|---:|",
        f"| CPU time per log, s | {task_s:.0f} |",
        f"| CPU time of the fleet, h | {cpu_h:,.0f} |",
        f"| nodes for the window: at 100 % efficiency / at the bench's | {nodes_ideal} / {nodes} |",
        f"| logs to read (at {mb_per_s:.2f} MB per s of log, camera at 1 Hz as in the bench) | {logs_tb:.1f} TB |",
        f"| their SHA-256 for the keys, CPU h (at {d['sha256_mb_s']:.0f} MB/s; once per new log) | {hash_h:.1f} |",
        f"| replay outputs (at {d['output_mb_per_log']:.2f} MB per {d['log_duration_s']:g} s log, scaled) | "
        f"{P['logs'] * d['output_mb_per_log'] * log_s / d['log_duration_s'] / 1e6:.1f} TB |",
        f"| the fleet report with its comparison ({rep['per_log_ms']:.1f} ms per log + {rep['fixed_s']:.1f} s "
        f"for the plot) | {(P['logs'] * rep['per_log_ms'] / 1000 + rep['fixed_s']) / 60:.1f} min, "
        f"{P['logs'] * rep['md_bytes'] / max(d['logs'], 1) / 1e6:.1f} MB of Markdown |",
        "", stamp(d, "fleet")])


def fleet_tiles() -> str:
    d = load("fleet")
    t = (d or {}).get("tiles")
    if t is None:
        return missing("fleet", "python bench/fleet.py --only tiles")
    r = t["runs"]

    def row(w: int) -> str:
        return (f"| tiled on Ray, {w} worker{'s' * (w > 1)}: s with fresh / warm workers (+ Ray's start s) | "
                f"{r[f'w{w}_fresh']['wall_s']:.1f} / {r[f'w{w}_warm']['wall_s']:.1f} (+ {r[f'w{w}_fresh']['ray_start_s']:.1f}) |")
    w2 = r["w2_warm"]
    equal = sum(not x["differences"] for x in r.values())
    lines = ["| measured | value |", "|---|---:|",
             f"| mapping drive (simulated, {t['drive_s']:g} s with LiDAR, front camera, {t['log_mb']:.0f} MB) | "
             f"{t['route_m']:.0f} m, {t['frames']} map frames |",
             f"| tiles of {t['tile_size_m']:g} m | {t['tiles']} |",
             f"| sequential build-map in this process: s (per frame) | {t['sequential_s']:.1f} "
             f"({t['sequential_s'] / t['frames']:.2f}) |",
             row(1), row(2),
             f"| ... of the warm 2-worker build: the plan (a read of the drive) / the merge, s | "
             f"{w2['plan_s']:.1f} / {w2['merge_s']:.2f} |",
             f"| speed-up of 2 workers over 1: warm / fresh | {t['speedup_2_over_1']:.2f}x / "
             f"{t['speedup_2_over_1_fresh']:.2f}x |",
             f"| 2 warm workers against the sequential build | {t['speedup_2_over_sequential']:.2f}x |",
             f"| merged maps equal to the sequential one (every table, byte for byte) | {equal} of {len(r)} |",
             f"| 1-minute load average of the machine, before / after | {t['load_average_1min']['before']:.1f} / "
             f"{t['load_average_1min']['after']:.1f} |"]
    return "\n".join(lines + ["", stamp(t, "fleet")])


# The plan for a 100 km map on a cluster (docs/fleet.md): its inputs, not measurements.
MAP_PLAN = {"km": 100.0, "node_cpus": 16, "window_h": 1.0, "tile_m": 200.0}


def fleet_tiles_plan() -> str:
    d = load("fleet")
    t = (d or {}).get("tiles")
    if t is None:
        return missing("fleet", "python bench/fleet.py --only tiles")
    P = MAP_PLAN
    km = t["route_m"] / 1000
    w1, w2 = t["runs"]["w1_warm"], t["runs"]["w2_warm"]
    per_frame = w1["task_sum_s"] / t["frames"]  # the tile tasks' own time, fixed per-tile costs in
    frames = P["km"] * t["frames"] / km
    cpu_h = frames * per_frame / 3600
    eff = min(t["speedup_2_over_1"] / 2, 1.0)
    nodes = math.ceil(cpu_h / (P["window_h"] * P["node_cpus"] * eff))
    tiles = math.ceil(P["km"] * 1000 / P["tile_m"])
    return "\n".join([
        f"Inputs of the plan: a {P['km']:g} km map (one drive or several), nodes of {P['node_cpus']} CPUs, the "
        f"tiles built in {P['window_h']:g} h, tiles of {P['tile_m']:g} m. From the bench: "
        f"{t['frames'] / km:.0f} map frames per km (spacing {t['mapping_config']['spacing_m']:g} m), a tile task "
        f"takes {per_frame:.2f} s per frame on one thread (its fixed costs included: an upper bound), 2 workers ran "
        f"at {100 * eff:.0f} % parallel efficiency on the bench's shared 2 cores.", "",
        "| quantity | value |", "|---|---:|",
        f"| map frames | {frames:,.0f} |",
        f"| tiles along the route (at least; a drive that turns crosses more) | {tiles:,} |",
        f"| CPU time of the tiles, h | {cpu_h:,.1f} |",
        f"| nodes for the window at the bench's efficiency | {nodes} |",
        f"| the plan: one read of every drive, on the driver (at {w2['plan_s'] / km:.1f} s per km, fixed costs in) | "
        f"{P['km'] * w2['plan_s'] / km / 60:.0f} min |",
        f"| the merge, on one node (at {1000 * w2['merge_s'] / t['frames']:.1f} ms per frame) | "
        f"{frames * w2['merge_s'] / t['frames'] / 60:.1f} min |",
        f"| mapping logs to read (at {t['log_mb'] / km:.0f} MB per km) | {P['km'] * t['log_mb'] / km / 1000:.0f} GB |",
        f"| the map (at {t['map_mb_per_km']:.1f} MB per km, SIFT table in) | {P['km'] * t['map_mb_per_km']:.0f} MB |",
        "", stamp(t, "fleet")])


def fusion_speed() -> str:
    d = load("fusion_speed")
    if d is None:
        return missing("fusion_speed", "python bench/fusion_speed.py")
    us, ref = d["propagation_us_per_sample"], d["propagation_us_per_sample"]["gtsam_combined"]
    t, met, b = d["targets"], d["targets_met"], d["backend"]
    span = d["replay_log_s"]

    def yes(key: str) -> str:
        return "met" if met.get(key) else "not met"

    lines = [f"Propagation timed on the `Propagator.propagate` calls of one {span:.0f} s replay "
             f"({d['imu_samples']} IMU samples at 200 Hz, DA4AD at 10 Hz arriving late), per IMU "
             f"sample, beside gtsam's and filterpy's in the same rounds (best round; wall time on a "
             f"shared machine, CPU time in the replays' column).", "",
             "| quantity | measured | target |", "|---|---:|---:|"]
    for k in [f"propagate_{x}" for x in d["backends"]] + ["gtsam_combined", "gtsam_imu", "filterpy"]:
        label = {"gtsam_combined": "gtsam PreintegratedCombinedMeasurements",
                 "gtsam_imu": "gtsam PreintegratedImuMeasurements",
                 "filterpy": "filterpy EKF predict (15 states)"}.get(k, f"ours, `{k[10:]}` backend")
        target = (f"<= {t['propagation_over_gtsam']:g}x gtsam ({yes('propagation_over_gtsam')})"
                  if k == f"propagate_{b}" else "")
        lines.append(f"| propagation per sample: {label} | {us[k]:.2f} us ({us[k] / ref:.2f}x gtsam, "
                     f"{us[k] / us['filterpy']:.2f}x filterpy) | {target} |")
    rows = [("batched", "fusion-only replay, IMU batched", "replay_x"),
            ("batched_outputs", "the same with a FusedState per epoch", "replay_outputs_x"),
            ("per_sample", "fusion-only replay, IMU per sample", None),
            ("batched_20", "batched, 20-state model", None)]
    for key, label, target in rows:
        r = d["replays"].get(f"{key}_{b}")
        if r is None:
            continue
        lines.append(f"| {label} | {r['real_time_x']:.0f}x real time ({span / r['cpu_s']:.0f}x by CPU "
                     f"time) | " + (f">= {t[target]:g}x ({yes(target)})" if target else "") + " |")
    st = d["stages_us_per_epoch"]
    lines.append(f"| a 10 Hz epoch, batched: propagation / updates / the rest | "
                 f"{st['propagation']:.0f} / {st['updates']:.0f} / {st['rest']:.0f} us | |")
    sm = d["smoother"]
    lines.append(f"| fixed-lag smoother ({sm['log_s']:.0f} s clip) | {sm['real_time_x']:.1f}x real time | "
                 f">= {t['smoother_x']:g}x ({yes('smoother_x')}) |")
    mem = d.get("memory")
    if mem:
        lines.append(f"| resident set of a streamed {mem['log_s'] / 3600:.0f} h replay: peak / growth "
                     f"from the first {mem['rss_mb_marks'][0][0] / 60:.0f} min to the end | "
                     f"{mem['rss_peak_mb']:.0f} MB / {mem['rss_growth_mb']:+.2f} MB | flat |")
    return "\n".join(lines + ["", stamp(d, "fusion_speed")])


def heldout_replays() -> str:
    d = load("heldout_replays")
    if d is None:
        return missing("heldout_replays", "python bench/replay_heldout.py DATA --map MAP --out OUT --json ...")
    lines = ["| condition | log s | DA4AD N/A % | DA4AD RMS m | fused RMS m | fused max m | fused lat RMS m "
             "| fused yaw RMS deg | fused NEES | inside 95 % bounds % |", "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in d["trials"]:
        lines.append(f"| {r['condition']} | {r['log_s']:.0f} | {_f(r['visual_na_pct'], 1)} | {_f(r['visual_rms_m'], 3)} | "
                     f"{_f(r['fused_rms_m'], 3)} | {_f(r['fused_max_m'], 3)} | {_f(r['fused_lateral_rms_m'], 3)} | "
                     f"{_f(r['fused_yaw_rms_deg'], 3)} | {_f(r['fused_nees_mean'], 2)} | "
                     f"{_f(r['fused_nees_inside_95pct_pct'], 1)} |")
    return "\n".join(lines + ["", stamp(d, "heldout_replays")])


RENDERERS: dict[str, Callable[[], str]] = {
    "demo_cost": demo_cost, "demo_table": demo_table, "targets": targets, "targets_met": targets_met,
    "fault_matrix": fault_matrix, "fault_inputs": fault_inputs, "heldout_replays": heldout_replays,
    "foreign_logs": foreign_logs, "rectify_quality": rectify_quality,
    "fleet": fleet, "fleet_plan": fleet_plan, "fleet_tiles": fleet_tiles, "fleet_tiles_plan": fleet_tiles_plan,
    "fusion_speed": fusion_speed,
}


def blocks(text: str) -> list[tuple[str, str]]:
    """(name, body) of every results block in ``text``."""
    return [(m["name"], m["body"]) for m in BLOCK.finditer(text)]


def render(name: str) -> str:
    """A block's body (ends with a newline)."""
    if name not in RENDERERS:
        raise SystemExit(f"results block {name!r}: unknown; known: {', '.join(RENDERERS)}")
    return RENDERERS[name]().rstrip("\n") + "\n"


def update(text: str) -> str:
    """``text`` with every block's body rendered anew."""
    return BLOCK.sub(lambda m: m.group(1) + render(m["name"]) + m.group(4), text)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true", help="change nothing; exit 1 if a block differs")
    ap.add_argument("files", nargs="*", type=Path, help="markdown files (default: README.md and docs/*.md)")
    args = ap.parse_args(argv)
    stale = []
    for path in args.files or DOCS:
        text = path.read_text()
        new = update(text)
        if new != text:
            stale.append(path)
            if not args.check:
                path.write_text(new)
    for path in stale:
        print(f"{path.relative_to(ROOT) if path.is_relative_to(ROOT) else path}: "
              + ("results blocks differ from docs/results/*.json" if args.check else "rendered"))
    return 1 if args.check and stale else 0


if __name__ == "__main__":
    sys.exit(main())
