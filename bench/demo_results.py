"""What `da4ad demo` costs and prints, as data: docs/results/demo.json.

    python bench/demo_results.py [--out DIR] [--json docs/results/demo.json]
        runs `da4ad demo --out DIR` (a fresh DIR: the demo keeps stages it finds done), timing it
    python bench/demo_results.py --collect DIR
        reads a finished demo folder instead (e.g. a fresh clone's demo_out after `make demo`);
        the commit is that of the git checkout DIR lies in, the time the sum of the stage times
        the folder records (simulate, build-map, replay: no install, no start-up)

Both write the demo's Table 1 rows (DA4AD, SIFT + PnP, fused), the fused NEES, DA4AD's N/A
share, the replay's real-time factor, the stage times and the disk each part takes, with the
provenance (commit, uncommitted files, date, machine, command). `bench/render_results.py`
renders the README's tables from it.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from provenance import git, provenance  # bench/provenance.py

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_JSON = ROOT / "docs" / "results" / "demo.json"


def _du(path: Path) -> int:
    """Bytes of the files under ``path`` (or of the file)."""
    if path.is_file():
        return path.stat().st_size
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def collect(out: Path) -> dict[str, Any]:
    """The figures of a finished demo folder (logs/, map.db, replay/)."""
    metrics_path = out / "replay" / "metrics.json"
    for need in (metrics_path, out / "logs" / "manifest.json", out / "map.db"):
        if not need.exists():
            raise SystemExit(f"{need}: missing: not a finished `da4ad demo` folder")
    m = json.loads(metrics_path.read_text())
    if not m.get("complete", True):
        raise SystemExit(f"{metrics_path}: the replay was interrupted ({m.get('reason')})")
    manifest = json.loads((out / "logs" / "manifest.json").read_text())
    sys.path.insert(0, str(ROOT))
    from da4ad.visual_meas.mapping import read_report

    rep = read_report(out / "map.db")
    online = [t for t in manifest["trials"] if t["index"] != 0]
    return {
        "table1": m["table1"],
        "fused_nees_mean": (m.get("fused_nees") or {}).get("mean"),
        "fused_nees_inside_95pct_bounds_pct": (m.get("fused_nees") or {}).get("inside_95pct_bounds_pct"),
        "visual_na_pct": m.get("visual_na_pct"),
        "real_time_factor": m.get("real_time_factor"),
        "log_span_s": m.get("log_span_s"),
        "latency_mode": m["info"].get("latency_mode"),
        "lfe_precision": m["info"].get("lfe_precision"),
        "online_condition": online[0]["condition"] if online else None,
        "route_m": manifest.get("route_length_m"),
        "segment": manifest.get("segment"),
        "driven_m": sum(t["distance_m"] for t in manifest["trials"] if t["index"] == 0),
        "stage_s": {"simulate": sum(t["wall_s"] for t in manifest["trials"]),
                    "build-map": rep.wall_s, "replay": m.get("wall_s")},
        "disk_bytes": {"logs": _du(out / "logs"), "map.db": _du(out / "map.db"),
                       "replay": _du(out / "replay"), "total": _du(out)},
        "map_mb_per_km": {"da4ad": rep.mb_per_km_da4ad, "sift": rep.mb_per_km_sift, "total": rep.mb_per_km_total},
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, help="folder for the demo run (default: a new one under /tmp)")
    ap.add_argument("--collect", type=Path, help="read a finished demo folder instead of running the demo")
    ap.add_argument("--json", type=Path, default=DEFAULT_JSON)
    args = ap.parse_args(argv)
    argv = sys.argv[1:] if argv is None else argv
    # a run here: this checkout, now, this command; a collected folder: its checkout, its replay's time
    checkout: Path = ROOT
    date: dt.datetime | None = None
    command: str | None = None
    if args.collect is not None:
        out = args.collect.resolve()
        figures = collect(out)
        checkout = Path(git("rev-parse", "--show-toplevel", cwd=out).strip() or out)
        wall, how = sum(v for v in figures["stage_s"].values() if v), "the sum of the stage times the folder records"
        date = dt.datetime.fromtimestamp((out / "replay" / "metrics.json").stat().st_mtime, dt.timezone.utc)
        command = "make demo (collected: python bench/demo_results.py --collect DIR)"
    else:
        out = (args.out or Path(f"/tmp/da4ad_demo_bench_{os.getpid()}")).resolve()
        if out.exists() and any(out.iterdir()):
            raise SystemExit(f"{out}: not empty (the demo would keep what it finds there): give a new --out")
        t0 = time.perf_counter()
        rc = subprocess.run([sys.executable, "-m", "da4ad.cli", "demo", "--out", str(out)], cwd=ROOT).returncode
        wall, how = time.perf_counter() - t0, "`da4ad demo` from start to exit (no install)"
        if rc != 0:
            raise SystemExit(f"da4ad demo exited {rc}")
        figures = collect(out)
    result = {**provenance(__file__, argv, cwd=checkout, date=date, command_line=command),
              "wall_s": wall, "wall_s_is": how, **figures}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=1) + "\n")
    print(f"{args.json}: demo at {result['commit'][:7]}: {wall / 60:.1f} min, "
          f"{figures['disk_bytes']['total'] / 1e6:.0f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
