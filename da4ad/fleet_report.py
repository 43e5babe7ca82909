"""The fleet report of a ``da4ad batch`` run: per-log rows, distributions over the fleet, the
worst logs, and the comparison against an earlier fleet (the regression check before a merge).

Pure functions (:func:`fleet_rows` reads each task's result file; the rest compute on plain
data) and one writer, :func:`write_fleet_report`, which puts ``fleet_report.md``,
``fleet_report.json`` and ``fleet_report.png`` beside ``fleet.json``. Re-render one with
``python -m da4ad.fleet_report DIR [--compare OLD/fleet.json]``.

Per-log row: the Table 1 columns of the fused trajectory (replay's metrics.json ``table1.fused``;
localize's summary.json ``accuracy``), DA4AD's N/A share (availability), the fused NEES mean, the
log's own fault metadata (simulated logs: preset/severity and scheduled events), the real-time
factor and the task's wall time. Logs without ground truth have no accuracy columns.

Comparison rule (:data:`NOISE_RULE`): logs are matched by content (the log's SHA-256), else by
file name; a log got worse when its fused horizontal RMS rose by more than
max(:data:`NOISE_ABS_M`, :data:`NOISE_REL` x the old RMS), better when it fell by more than that;
a log that failed now and completed before is worse, the reverse better.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from da4ad.io.errors import Da4adError, InputError
from da4ad.io.outputs import atomic_path, atomic_write_json, atomic_write_text

NOISE_ABS_M = 0.005  # m: the smallest change of horizontal RMS that counts
NOISE_REL = 0.10  # of the old RMS
NOISE_RULE = (f"|change of fused horizontal RMS| > max({NOISE_ABS_M * 1000:g} mm, "
              f"{NOISE_REL * 100:g} % of the old RMS); a log failing now that completed before "
              f"is worse, the reverse better")
WORST = 10  # logs listed as the worst
# Table 1 columns (da4ad.metrics.AccuracyRow), then the fleet's own: (key, header, digits).
TABLE1 = [("horizontal_rms", "horiz RMS m", 3), ("horizontal_max", "horiz max m", 3),
          ("under_0_1m_pct", "<0.1m %", 1), ("under_0_2m_pct", "<0.2m %", 1), ("under_0_3m_pct", "<0.3m %", 1),
          ("longitudinal_rms", "long RMS m", 3), ("longitudinal_max", "long max m", 3),
          ("lateral_rms", "lat RMS m", 3), ("lateral_max", "lat max m", 3),
          ("yaw_rms_deg", "yaw RMS deg", 3), ("yaw_max_deg", "yaw max deg", 3),
          ("under_0_1deg_pct", "<0.1deg %", 1), ("under_0_3deg_pct", "<0.3deg %", 1),
          ("under_0_6deg_pct", "<0.6deg %", 1)]
EXTRA = [("visual_na_pct", "DA4AD N/A %", 1), ("nees_mean", "NEES mean", 2),
         ("real_time_factor", "real time x", 1), ("wall_s", "task s", 1)]
COLUMNS = TABLE1 + EXTRA
FILES = ("fleet_report.md", "fleet_report.json", "fleet_report.png")


def _finite(x: Any) -> float | None:
    return float(x) if isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) else None


def _read_json(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def row_from_result(command: str, result: dict[str, Any]) -> dict[str, float | None]:
    """The numeric columns of one task's result file (metrics.json / summary.json)."""
    if command == "replay":
        acc = (result.get("table1") or {}).get("fused") or {}
        nees = (result.get("fused_nees") or {}).get("mean")
        extra = {"visual_na_pct": result.get("visual_na_pct"), "nees_mean": nees,
                 "real_time_factor": result.get("real_time_factor")}
    elif command == "localize":
        acc = result.get("accuracy") or {}
        extra = {"visual_na_pct": acc.get("na_pct")}
    else:
        acc, extra = {}, {}
    return {k: _finite(acc.get(k)) for k, _, _ in TABLE1} | {k: _finite(v) for k, v in extra.items()}


def fleet_rows(fleet: dict[str, Any], fleet_dir: Path) -> list[dict[str, Any]]:
    """One row per log of ``fleet`` (fleet.json's data), its numbers read from the task folder
    under ``fleet_dir``."""
    from da4ad.batch import RESULT_FILE

    command = fleet.get("command", "replay")
    rows = []
    for e in fleet.get("logs", []):
        folder = fleet_dir / e["name"] if e.get("name") else None
        ok = e.get("status") in ("done", "skipped") and folder is not None
        result = _read_json(folder / RESULT_FILE.get(command, "metrics.json")) if ok else {}  # type: ignore[operator]
        report = f"{e['name']}/report.md" if ok and (folder / "report.md").is_file() else None  # type: ignore[operator]
        faults = e.get("log_faults")
        rows.append({"log": e["log"], "name": e.get("name", ""), "status": e.get("status"),
                     "error": e.get("error", ""), "attempts": e.get("attempts", 0),
                     "log_sha256": e.get("log_sha256", ""), "report": report,
                     "faults": _faults_text(faults), **row_from_result(command, result),
                     "wall_s": _finite(e.get("wall_s")) if ok else None})
    return rows


def _faults_text(f: dict[str, Any] | None) -> str:
    if not f:
        return ""
    events = f.get("events")
    return f"{f.get('preset', '?')}/{f.get('severity', '?')}" + ("" if events is None else f", {events} events")


def quantile(values: Sequence[float], q: float) -> float:
    """Linear-interpolation quantile (numpy's default) of a non-empty sequence."""
    xs = sorted(values)
    pos = q * (len(xs) - 1)
    lo = math.floor(pos)
    hi = min(lo + 1, len(xs) - 1)
    return xs[lo] + (xs[hi] - xs[lo]) * (pos - lo)


def distributions(rows: Sequence[dict[str, Any]]) -> dict[str, dict[str, float | int | None]]:
    """Per column: logs with a value, median, p90 and max over the fleet."""
    out: dict[str, dict[str, float | int | None]] = {}
    for key, _, _ in COLUMNS:
        xs = [r[key] for r in rows if r.get(key) is not None]
        out[key] = {"logs": len(xs), "median": quantile(xs, 0.5) if xs else None,
                    "p90": quantile(xs, 0.9) if xs else None, "max": max(xs) if xs else None}
    return out


def worst(rows: Sequence[dict[str, Any]], n: int = WORST) -> list[dict[str, Any]]:
    """The failed logs, then the ``n`` with the largest fused horizontal RMS."""
    failed = [r for r in rows if r["status"] == "failed"]
    scored = sorted((r for r in rows if r.get("horizontal_rms") is not None),
                    key=lambda r: (-r["horizontal_rms"], r["log"]))
    return failed + scored[:n]


def noise_threshold(old_rms: float) -> float:
    return max(NOISE_ABS_M, NOISE_REL * abs(old_rms))


def compare(old: Sequence[dict[str, Any]], new: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Which logs got better or worse beyond noise (:data:`NOISE_RULE`), matched by content
    hash, else by file name."""
    by_sha = {r["log_sha256"]: r for r in old if r.get("log_sha256")}
    by_name = {Path(r["log"]).name: r for r in old}
    matched: set[int] = set()
    changes: list[dict[str, Any]] = []
    unmatched: list[str] = []
    for r in new:
        o = by_sha.get(r.get("log_sha256") or "") or by_name.get(Path(r["log"]).name)
        if o is None:
            unmatched.append(r["log"])
            continue
        matched.add(id(o))
        verdict, delta = "same", None
        a, b = o.get("horizontal_rms"), r.get("horizontal_rms")
        if r["status"] == "failed" and o["status"] != "failed":
            verdict = "worse"
        elif o["status"] == "failed" and r["status"] != "failed":
            verdict = "better"
        elif a is not None and b is not None:
            delta = b - a
            if abs(delta) > noise_threshold(a):
                verdict = "worse" if delta > 0 else "better"
        changes.append({"log": r["log"], "verdict": verdict, "old_rms": a, "new_rms": b, "delta_m": delta,
                        "threshold_m": None if a is None else noise_threshold(a),
                        "old_status": o["status"], "new_status": r["status"], "report": r.get("report")})
    counts = {v: sum(c["verdict"] == v for c in changes) for v in ("worse", "better", "same")}
    return {"rule": NOISE_RULE, "counts": {**counts, "new_logs": len(unmatched),
                                           "gone_logs": sum(id(o) not in matched for o in old)},
            "worse": [c for c in changes if c["verdict"] == "worse"],
            "better": [c for c in changes if c["verdict"] == "better"],
            "changes": changes, "new_logs": unmatched}


def _f(x: Any, digits: int) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def _link(r: dict[str, Any]) -> str:
    name = Path(r["log"]).name
    return f"[{name}]({r['report']})" if r.get("report") else name


def report_markdown(fleet: dict[str, Any], rows: Sequence[dict[str, Any]], dist: dict[str, Any],
                    bad: Sequence[dict[str, Any]], comparison: dict[str, Any] | None) -> str:
    """The fleet report as Markdown (links relative to the fleet folder)."""
    c = fleet.get("counts", {})
    inputs = fleet.get("inputs", {})
    lines = [f"# Fleet report: batch {fleet.get('command')}", "",
             f"{c.get('total', len(rows))} logs: {c.get('done', 0)} done, {c.get('skipped', 0)} skipped "
             f"(complete from an earlier run), {c.get('failed', 0)} failed; engine {fleet.get('engine')}, "
             f"{fleet.get('wall_s', 0.0):.1f} s. Map `{inputs.get('map') or '(none)'}`, weights "
             f"`{inputs.get('weights') or '(none)'}`, config `{inputs.get('config') or '(packaged default)'}`.",
             "", "## Distributions over the fleet", "",
             "| column | logs | median | p90 | max |", "|---|---:|---:|---:|---:|"]
    for key, head, digits in COLUMNS:
        d = dist[key]
        if d["logs"]:
            lines.append(f"| {head} | {d['logs']} | {_f(d['median'], digits)} | {_f(d['p90'], digits)} | "
                         f"{_f(d['max'], digits)} |")
    lines += ["", "## Worst logs", "", "| log | status | horiz RMS m | horiz max m | NEES mean | faults | error |",
              "|---|---|---:|---:|---:|---|---|"]
    lines += [f"| {_link(r)} | {r['status']} | {_f(r.get('horizontal_rms'), 3)} | "
              f"{_f(r.get('horizontal_max'), 3)} | {_f(r.get('nees_mean'), 2)} | {r['faults']} | "
              f"{r['error']} |" for r in bad]
    if comparison is not None:
        k = comparison["counts"]
        lines += ["", "## Against the earlier fleet", "", f"Rule: {comparison['rule']}.", "",
                  f"{k['worse']} worse, {k['better']} better, {k['same']} within noise; {k['new_logs']} logs "
                  f"not in the earlier fleet, {k['gone_logs']} of it not here.", ""]
        for verdict in ("worse", "better"):
            if comparison[verdict]:
                lines += [f"| {verdict} | old RMS m | new RMS m | change m | noise m | status |",
                          "|---|---:|---:|---:|---:|---|"]
                lines += [f"| {_link(x)} | {_f(x['old_rms'], 3)} | {_f(x['new_rms'], 3)} | "
                          f"{_f(x['delta_m'], 3)} | {_f(x['threshold_m'], 3)} | {x['old_status']} -> "
                          f"{x['new_status']} |" for x in comparison[verdict]]
                lines.append("")
    heads = ["log", "status", *[h for _, h, _ in COLUMNS], "faults"]
    lines += ["", "## Every log", "", "| " + " | ".join(heads) + " |",
              "|---|---|" + "---:|" * len(COLUMNS) + "---|"]
    for r in rows:
        lines.append(f"| {_link(r)} | {r['status']} | " + " | ".join(_f(r.get(k), d) for k, _, d in COLUMNS)
                     + f" | {r['faults']} |")
    return "\n".join(lines) + "\n"


def figure(rows: Sequence[dict[str, Any]], comparison: dict[str, Any] | None) -> Any:
    """The fleet's plots (a matplotlib Figure on the Agg canvas): the distribution of fused
    horizontal RMS over the logs, and old against new RMS when there is a comparison (else the
    real-time factors)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 4.2), layout="constrained")
    FigureCanvasAgg(fig)
    ax1, ax2 = fig.subplots(1, 2)
    rms = sorted(r["horizontal_rms"] for r in rows if r.get("horizontal_rms") is not None)
    if rms:
        ax1.step(rms, [(i + 1) / len(rms) for i in range(len(rms))], where="post", label="this fleet")
    if comparison is not None:
        old = sorted(c["old_rms"] for c in comparison["changes"] if c["old_rms"] is not None)
        if old:
            ax1.step(old, [(i + 1) / len(old) for i in range(len(old))], where="post", label="earlier fleet")
        pts = [c for c in comparison["changes"] if c["old_rms"] is not None and c["new_rms"] is not None]
        colours = {"worse": "tab:red", "better": "tab:green", "same": "tab:gray"}
        for verdict, colour in colours.items():
            sel = [c for c in pts if c["verdict"] == verdict]
            ax2.scatter([c["old_rms"] for c in sel], [c["new_rms"] for c in sel], s=14, c=colour,
                        label=f"{verdict} ({len(sel)})")
        if pts:
            hi = max(max(c["old_rms"], c["new_rms"]) for c in pts) * 1.05
            xs = [hi * i / 50 for i in range(51)]
            ax2.plot(xs, xs, "k-", lw=0.8)
            ax2.plot(xs, [x + noise_threshold(x) for x in xs], "k:", lw=0.8, label="noise band")
            ax2.plot(xs, [max(x - noise_threshold(x), 0.0) for x in xs], "k:", lw=0.8)
        ax2.set(xlabel="earlier fleet: fused horizontal RMS [m]", ylabel="this fleet [m]",
                title="per log, against the earlier fleet")
        ax2.legend(fontsize=8)
    else:
        rtf = [r["real_time_factor"] for r in rows if r.get("real_time_factor") is not None]
        if rtf:
            ax2.hist(rtf, bins=min(30, max(5, len(rtf) // 3)))
        ax2.set(xlabel="real-time factor (log s / wall s)", ylabel="logs", title="replay speed per log")
    ax1.set(xlabel="fused horizontal RMS [m]", ylabel="share of logs", title="distribution over the fleet",
            ylim=(0, 1.02))
    if rms or comparison is not None:
        ax1.legend(fontsize=8)
    ax1.grid(alpha=0.3)
    return fig


def load_fleet(path: Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """(fleet.json's data, its rows) of a fleet.json (rows read from its folder)."""
    data = _read_json(path)
    if not isinstance(data.get("logs"), list):
        raise InputError(f"{path}: not a fleet.json of da4ad batch (no 'logs' list)")
    return data, fleet_rows(data, path.parent)


def write_fleet_report(fleet_dir: Path, fleet: dict[str, Any], compare_to: Path | None = None) -> Path:
    """fleet_report.md / .json / .png into ``fleet_dir``; returns the Markdown's path."""
    fleet_dir = Path(fleet_dir)
    rows = fleet_rows(fleet, fleet_dir)
    dist = distributions(rows)
    bad = worst(rows)
    comparison = None
    if compare_to is not None:
        _, old_rows = load_fleet(Path(compare_to))
        comparison = compare(old_rows, rows)
        comparison["earlier"] = str(compare_to)
    atomic_write_json(fleet_dir / "fleet_report.json",
                      {"command": fleet.get("command"), "counts": fleet.get("counts"), "rows": rows,
                       "distributions": dist, "worst": [r["log"] for r in bad], "comparison": comparison})
    fig = figure(rows, comparison)
    with atomic_path(fleet_dir / "fleet_report.png") as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    return atomic_write_text(fleet_dir / "fleet_report.md", report_markdown(fleet, rows, dist, bad, comparison))


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m da4ad.fleet_report", description=__doc__.splitlines()[0])
    ap.add_argument("fleet_dir", type=Path, help="the output folder of da4ad batch (holds fleet.json)")
    ap.add_argument("--compare", type=Path, help="an earlier fleet.json")
    args = ap.parse_args(argv)
    try:
        data, _ = load_fleet(args.fleet_dir / "fleet.json")
        print(write_fleet_report(args.fleet_dir, data, args.compare))
    except Da4adError as err:
        print(f"fleet_report: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
