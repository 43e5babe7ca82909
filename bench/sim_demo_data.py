"""Issue 2 benchmark: generating the demo data (the mapping trial plus one online trial of the
default route, one camera), wall time against the 3-minute target, and the logs' size per km.

    .venv/bin/python bench/sim_demo_data.py [--out DIR] [--segment 0.7,1.0]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from da4ad.sim.config import load_sim_config
from da4ad.sim.drive import main as simulate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", help="output folder (default: a temporary one)")
    ap.add_argument("--segment", help="only this part of the route, e.g. 0.7,1.0")
    args = ap.parse_args()
    segment = tuple(float(x) for x in args.segment.split(",")) if args.segment else None
    out = Path(args.out or tempfile.mkdtemp(prefix="da4ad_bench_"))
    t0 = time.perf_counter()
    manifest = simulate(load_sim_config(), out, trials=[0, 1], progress=False, segment=segment)
    wall = time.perf_counter() - t0
    m = json.loads(manifest.read_text())
    frames = sum(t["messages"]["camera"] for t in m["trials"])
    print(f"route {m['route_length_m']:.0f} m; trials 0+1{' segment ' + args.segment if segment else ''}: "
          f"{wall:.1f} s wall (target <= 180 s for the whole route), {frames / wall:.1f} camera frames/s overall")
    for t in m["trials"]:
        print(f"  {t['name']:<10} {t['duration_s']:.0f} s of driving, {t['distance_m']:.0f} m, "
              f"{t['size_bytes'] / 1e6:.1f} MB = {t['mb_per_km']:.1f} MB/km, {t['wall_s']:.1f} s")


if __name__ == "__main__":
    main()
