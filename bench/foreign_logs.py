"""Issue 19 benchmark: a drive in logs another tool wrote against the same drive in our own format.

    .venv/bin/python bench/foreign_logs.py [--work DIR] [--duration S] [--variants bgr8,bayer_rggb8]
                                           [--resume] [--json docs/results/foreign_logs.json]

1. simulate the mapping trial and one online trial twice, same seed, same route segment, GNSS at
   1 Hz: once with the simulator's default camera (native) and once through the 1280 x 720
   plumb_bob camera preset with lossless output (the foreign source);
2. rewrite the foreign source as rosbag2 MCAPs with the ``rosbags`` package (tests/foreign_testkit.py:
   its writer and typestore, other topic and frame names, an upside-down IMU, raw ``bgr8`` or
   ``bayer_rggb8`` images, float64 LiDAR without ring), one pair per image encoding (variant);
3. ``da4ad profile`` on every foreign log, used as written (no edit);
4. ``da4ad build-map`` and ``da4ad replay`` on the native pair, and with ``--profile`` on each
   foreign pair;
5. print the fused horizontal RMS of each, side by side, and the foreign / native ratio (the
   target: at most 1.3), and write the figures with their provenance to the JSON.

Each stage runs as a CLI subprocess (its output in WORK/logs/STAGE.log); with ``--resume`` the
stages whose outputs exist are kept (the simulator keeps its own logs when their settings match).
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT / "bench"))
import foreign_testkit as FK  # noqa: E402  (tests/foreign_testkit.py)
from provenance import provenance  # noqa: E402  (bench/provenance.py)

DEFAULT_JSON = ROOT / "docs" / "results" / "foreign_logs.json"
DEFAULT_WORK = Path("/tmp/da4ad_foreign_logs")
SEGMENT = (0.7, 1.0)  # the held-out part of the route, as the demo drives it
TARGET_RATIO = 1.3
TRIALS = (0, 1)  # the mapping trial and the first online trial
PY = sys.executable


class BenchError(RuntimeError):
    """A stage failed: one line naming it and its log."""


class Stages:
    """Runs the stages in order, timing each; a stage whose outputs exist is kept with --resume."""

    def __init__(self, work: Path, resume: bool) -> None:
        self.work, self.resume = work, resume
        self.logs = work / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)
        self.times: dict[str, float] = {}
        self.kept: list[str] = []
        self.state_path = work / "stages.json"
        self.state: dict[str, float] = json.loads(self.state_path.read_text()) \
            if resume and self.state_path.exists() else {}

    def done(self, name: str, outputs: Sequence[Path]) -> bool:
        if self.resume and name in self.state and all(p.exists() for p in outputs):
            self.times[name] = self.state[name]
            self.kept.append(name)
            print(f"  {name}: kept ({self.state[name]:.0f} s when it ran)")
            return True
        return False

    def finish(self, name: str, t0: float) -> None:
        self.times[name] = self.state[name] = time.perf_counter() - t0
        tmp = self.state_path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.state, indent=1))
        tmp.replace(self.state_path)
        print(f"  {name}: {self.times[name]:.0f} s")

    def cli(self, name: str, argv: Sequence[str], outputs: Sequence[Path],
            python: Sequence[str] = ("-m", "da4ad.cli")) -> None:
        """``da4ad ARGV`` (or ``python PYTHON ARGV``) as a subprocess unless kept; its stdout and
        stderr in logs/NAME.log."""
        if self.done(name, outputs):
            return
        t0 = time.perf_counter()
        log = self.logs / f"{name}.log"
        with open(log, "w") as f:
            f.write("$ da4ad " + " ".join(argv) + "\n")
            f.flush()
            rc = subprocess.run([PY, *python, *argv], stdout=f, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, cwd=self.work).returncode
        if rc != 0:
            tail = [line for line in log.read_text().splitlines() if line.strip()][-1:]
            raise BenchError(f"stage {name}: da4ad exited {rc} ({log}): {tail[0] if tail else 'no output'}")
        missing = [str(p) for p in outputs if not p.exists()]
        if missing:
            raise BenchError(f"stage {name}: da4ad exited 0 but wrote no {', '.join(missing)} ({log})")
        self.finish(name, t0)


def simulate(stages: Stages, name: str, foreign: bool, out: Path, duration_s: float) -> dict[int, Path]:
    """The mapping and online trials of one camera setup; {trial index: log path}."""
    from da4ad.sim.drive import main as run_sim

    manifest = out / "manifest.json"
    if not stages.done(name, [manifest]):
        t0 = time.perf_counter()
        run_sim(FK.foreign_sim_config(foreign), out, trials=list(TRIALS), duration_s=duration_s,
                progress=False, segment=SEGMENT)
        stages.finish(name, t0)
    trials = {t["index"]: out / t["path"] for t in json.loads(manifest.read_text())["trials"]}
    if set(trials) != set(TRIALS):
        raise BenchError(f"{manifest}: trials {sorted(trials)}, expected {list(TRIALS)}")
    return trials


def convert(stages: Stages, name: str, src: Path, bag: Path, encoding: str) -> Path:
    mcap = bag / f"{bag.name}.mcap"
    if not stages.done(name, [mcap]):
        t0 = time.perf_counter()
        if bag.exists():  # a conversion of an earlier run not marked done: redo it
            shutil.rmtree(bag)
        FK.convert_log(src, bag, encoding)
        stages.finish(name, t0)
    return mcap


def _metrics(path: Path) -> dict[str, Any]:
    m = json.loads(path.read_text())
    t1 = m.get("table1", {})
    fused = t1.get("fused", {})
    visual = t1.get("DA4AD (visual only)", {})
    counters = m.get("counters", {})
    return {"fused_horizontal_rms_m": fused.get("horizontal_rms"),
            "fused_horizontal_max_m": fused.get("horizontal_max"),
            "fused_yaw_rms_deg": fused.get("yaw_rms_deg"),
            "visual_horizontal_rms_m": visual.get("horizontal_rms"),
            "visual_frames": visual.get("frames"),
            "visual_na_pct": m.get("visual_na_pct"),
            "fused_nees_mean": (m.get("fused_nees") or {}).get("mean"),
            "gnss_counters": {k: v for k, v in counters.items() if "gnss" in k},
            "na_reasons": counters.get("na_reasons"),
            "real_time_factor": m.get("real_time_factor"),
            "log_span_s": m.get("log_span_s"),
            "complete": m.get("complete", True)}


def _map_frames(map_path: Path) -> int | None:
    try:
        from da4ad.visual_meas.mapdb import MapDB

        with MapDB.open(map_path) as db:
            return len(db.frame_ids())
    except Exception:  # noqa: BLE001 - a figure for the JSON, never fatal
        return None


def run(args: argparse.Namespace, argv: Sequence[str]) -> dict[str, Any]:
    work: Path = args.work
    if work.exists() and any(work.iterdir()) and not args.resume:
        raise BenchError(f"{work}: not empty; give --resume to keep its finished stages or another --work")
    stages = Stages(work, args.resume)
    t_start = time.perf_counter()
    print(f"work folder {work}; {args.duration:g} s per trial of route segment {SEGMENT}, "
          f"variants {', '.join(args.variants)}")
    native = simulate(stages, "simulate_native", False, work / "native" / "logs", args.duration)
    source = simulate(stages, "simulate_foreign_source", True, work / "foreign_source" / "logs", args.duration)
    runs: dict[str, dict[str, Any]] = {}

    def pipeline(label: str, mapping: Path, online: Path, folder: Path,
                 profiles: tuple[Path, Path] | None) -> None:
        map_db = folder / "map.db"
        replay_dir = folder / "replay"
        map_argv = ["build-map", str(mapping), "--out", str(map_db), "-q"]
        replay_argv = ["replay", str(online), "--map", str(map_db), "--out", str(replay_dir), "-q"]
        if profiles is not None:
            map_argv += ["--profile", str(profiles[0])]
            replay_argv += ["--profile", str(profiles[1])]
        stages.cli(f"build_map_{label}", map_argv, [map_db])
        stages.cli(f"replay_{label}", replay_argv, [replay_dir / "metrics.json"])
        runs[label] = {"mapping_log": str(mapping), "online_log": str(online),
                       "map_frames": _map_frames(map_db), **_metrics(replay_dir / "metrics.json")}

    pipeline("native", native[0], native[1], work / "native", None)
    for enc in args.variants:
        folder = work / enc
        folder.mkdir(exist_ok=True)
        logs = {role: convert(stages, f"convert_{enc}_{role}", source[i], folder / f"{role}_bag", enc)
                for role, i in (("mapping", 0), ("online", 1))}
        profiles = {}
        for role, log in logs.items():
            prof = folder / f"{role}_profile.yaml"
            stages.cli(f"profile_{enc}_{role}", ["profile", str(log), "--out", str(prof)], [prof])
            profiles[role] = prof
        pipeline(enc, logs["mapping"], logs["online"], folder, (profiles["mapping"], profiles["online"]))
        runs[enc]["profiles"] = {role: str(p) for role, p in profiles.items()}
        runs[enc]["log_bytes"] = {role: log.stat().st_size for role, log in logs.items()}

    base = runs["native"]["fused_horizontal_rms_m"]
    table = []
    labels = [*args.variants]
    for enc in labels:
        rms = runs[enc]["fused_horizontal_rms_m"]
        ratio = rms / base if (rms is not None and base) else None
        runs[enc]["ratio_to_native"] = ratio
        runs[enc]["within_target"] = ratio is not None and math.isfinite(ratio) and ratio <= TARGET_RATIO
        table.append((enc, rms, ratio))
    print(f"\nfused horizontal RMS, the same drive ({args.duration:g} s per trial, online trial "
          f"{TRIALS[1]}), target foreign <= {TARGET_RATIO}x native:")
    print(f"  {'log':<28}{'fused RMS m':>12}{'DA4AD RMS m':>13}{'N/A %':>8}{'ratio':>8}")
    for label in ["native", *labels]:
        r = runs[label]
        ratio = r.get("ratio_to_native")
        name = "native (simulator)" if label == "native" else f"foreign rosbags {label}"
        print(f"  {name:<28}{_fmt(r['fused_horizontal_rms_m'], 4):>12}{_fmt(r['visual_horizontal_rms_m'], 4):>13}"
              f"{_fmt(r['visual_na_pct'], 1):>8}{_fmt(ratio, 2) if ratio is not None else '-':>8}")
    return {**provenance(__file__, argv), "wall_s": time.perf_counter() - t_start,
            "duration_s_per_trial": args.duration, "segment": list(SEGMENT), "trials": list(TRIALS),
            "gnss_rate_hz": FK.GNSS_RATE_HZ, "foreign_camera_preset": FK.CAMERA_PRESET,
            "foreign_hfov_deg": FK.foreign_sim_config(True).camera(FK.SIM_CAMERA).hfov_deg,
            "foreign_topics": FK.FOREIGN_TOPICS, "target_ratio": TARGET_RATIO,
            "runs": runs, "stage_s": stages.times, "stages_kept": stages.kept,
            "all_within_target": all(runs[e]["within_target"] for e in args.variants)}


def _fmt(x: Any, digits: int) -> str:
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.{digits}f}"


def _finite(data: Any) -> Any:
    """NaN / inf as None (strict JSON)."""
    if isinstance(data, float) and not math.isfinite(data):
        return None
    if isinstance(data, dict):
        return {k: _finite(v) for k, v in data.items()}
    if isinstance(data, (list, tuple)):
        return [_finite(v) for v in data]
    return data


def _variants(text: str) -> list[str]:
    names = [v for v in text.split(",") if v]
    bad = [v for v in names if v not in FK.FOREIGN_ENCODINGS]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"expected a comma list of {', '.join(FK.FOREIGN_ENCODINGS)}, got {text!r}")
    return names


def _duration(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"expected seconds > 0, got {text!r}")
    return v


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="foreign_logs", description=__doc__.splitlines()[0])
    p.add_argument("--work", type=Path, default=DEFAULT_WORK, help=f"work folder (default {DEFAULT_WORK})")
    p.add_argument("--duration", type=_duration, default=20.0, help="seconds of each trial (default 20)")
    p.add_argument("--variants", type=_variants, default=list(FK.FOREIGN_ENCODINGS),
                   help="image encodings of the foreign pairs (default: bgr8,bayer_rggb8)")
    p.add_argument("--resume", action="store_true", help="keep the finished stages of an earlier run in WORK")
    p.add_argument("--json", type=Path, default=DEFAULT_JSON, help="figures to write (default: docs/results/)")
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_args(argv)
    try:
        result = run(args, argv)
    except (BenchError, FK.ConvertError) as err:
        print(f"foreign_logs: error: {err}", file=sys.stderr)
        return 2
    args.json.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.json.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(_finite(result), indent=1) + "\n")
    tmp.replace(args.json)
    print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
