"""Per-frame DA4AD latency per stage (LFE, matching, total) on CPU (1 and 2 torch threads, the
LFE in float32 and, where the CPU has native bfloat16, in bfloat16) and, when present, on a GPU:
one camera and a three-camera rig, 64 map keypoints per camera and scale; each beside a
reference timed in the same run, frame by frame in turn: the same localizer on the code path
before the speed work (the tensor-ops matching, WFM backend torch, and the eager LFE forward).
The ratio (this version / reference) is what a loaded machine leaves stable.

    python bench/da4ad_latency.py [--map MAP.db --log LOG.mcap] [--weights W] [--frames N]
        [--out docs/results/da4ad_latency.json] [--system-malloc] [--record]

With a map and a log the localizer runs on the log's first frames at ground-truth priors
perturbed by 0.5 m / 0.5 deg (one camera; the rig on a synthetic frame when the log lacks its
cameras); without them on a synthetic map frame (random 3-D keypoints and a textured image: the
same tensor sizes, so the same time). Prints median / p95 ms per stage, the reference's median,
the ratio and the load average around each run; writes them with the provenance stamp
(bench/provenance.py) to ``--out``. ``--record``: also writes the median total per camera epoch
of the packaged localizer's setting (CPU, its thread count and LFE precision) for one camera
and the rig into the weights' JSON as ``latency`` (``total_ms`` per camera count, with the
machine, load average, date and command): the figure a replay's ``latency.mode: fixed`` takes
(docs/latency.md).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from da4ad.io.records import CameraFrame, CameraInfo
from da4ad.runtime import retain_freed_memory
from da4ad.visual_meas.dataset import offset_transform
from da4ad.visual_meas.config import LocalizerConfig
from da4ad.visual_meas.localizer import Localizer
from da4ad.visual_meas.mapdb import MapDB, MapKeypoints
from da4ad.visual_meas.matching import WFM
from da4ad.visual_meas.model import LFE, native_bf16, resolve_precision
from da4ad.visual_meas.network import default_weights_path, read_sidecar, save_network, write_sidecar
from provenance import command, machine, now, provenance  # bench/provenance.py

ROOT = Path(__file__).resolve().parents[1]
TARGETS_MS = {"1": 30.0, "3": 80.0}  # issue 22: per frame on 2 threads, median

R_BODY_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
RIG = {"front": 0.0, "front_left": 60.0, "front_right": -60.0}


def rig_camera(name: str, yaw_deg: float) -> CameraInfo:
    """The default 384 x 192 camera (fx = 192) at a mounting yaw."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("ZY", [yaw_deg, 5.0], degrees=True).as_matrix() @ R_BODY_OPTICAL
    T[:3, 3] = (1.5, 0.0, 1.6)
    return CameraInfo(name, 384, 192, np.array([[192.0, 0, 191.5], [0, 192.0, 95.5], [0, 0, 1]]), T)


def synthetic(tmp: Path, cams: list[CameraInfo], n: int = 64) -> tuple[Path, list[list[CameraFrame]], list[np.ndarray]]:
    """A one-frame map with n keypoints per camera and scale, and textured frames."""
    rng = np.random.default_rng(0)
    T = np.eye(4)
    kps: dict[int, MapKeypoints] = {}
    for s in (2, 4, 8):
        pts, des, ci = [], [], []
        for k, cam in enumerate(cams):
            a = math.radians(RIG[cam.name]) + rng.uniform(-0.6, 0.6, n)
            r = rng.uniform(5.0, 30.0, n)
            pts.append(np.column_stack([r * np.cos(a), r * np.sin(a), rng.uniform(-1.0, 4.0, n)]))
            d = rng.normal(size=(n, 8))
            des.append(d / np.linalg.norm(d, axis=1, keepdims=True))
            ci.append(np.full(n, k))
        kps[s] = MapKeypoints(np.concatenate(pts), np.concatenate(des).astype(np.float32),
                              np.ones(n * len(cams), np.float32), np.concatenate(ci))
    path = tmp / f"map_{len(cams)}.db"
    with MapDB.create(path, overwrite=True) as db:
        db.add_frame(0, T, cams, kps)
    img = np.kron(rng.integers(0, 255, (24, 48, 3)).astype(np.uint8), np.ones((8, 8, 1), np.uint8))
    frames = [[CameraFrame(0, c.name, img, c) for c in cams]]
    return path, frames, [offset_transform(np.array([0.3, -0.2, 0.005]))]


def reference(loc: Localizer) -> Localizer:
    """``loc`` on the code path before the speed work: the tensor-ops matching and the eager
    LFE forward (the same arithmetic, without the compiled loop and the frozen graph)."""
    lfe = loc.lfe
    loc.wfm.backend = "torch"
    lfe.descriptors = lambda x, precision="float32": {  # type: ignore[method-assign]
        s: d for s, (d, _) in lfe(x, with_heat=False, precision=precision).items()}
    return loc


def run(loc: Localizer, ref: Localizer, frames: list[list[CameraFrame]], priors: list[np.ndarray], n: int
        ) -> tuple[dict[str, tuple[float, float]], dict[str, tuple[float, float]]]:
    """(median, p95) ms per timing key of ``loc`` and of ``ref`` over n calls each, taken in
    turn frame by frame (after 3 warm-up calls each), so that both see the same load."""
    times: tuple[dict[str, list[float]], dict[str, list[float]]] = ({}, {})
    for i in range(n + 3):
        for which in ((loc, ref) if i % 2 == 0 else (ref, loc)):
            m = which.localize(frames[i % len(frames)], priors[i % len(priors)])
            if i >= 3:
                for key, v in m.timings.items():
                    times[0 if which is loc else 1].setdefault(key, []).append(v)
    return tuple({k: (float(np.median(v)), float(np.quantile(v, 0.95))) for k, v in t.items()}  # type: ignore[return-value]
                 for t in times)


def log_frames(log: str, cameras: list[str]) -> list:
    """Every 10th posed frame of ``log`` (10 at most); [] when the log lacks a camera."""
    from da4ad.io.errors import LogError
    from da4ad.visual_meas.frames import posed_frames

    pfs = []
    try:
        for k, pf in enumerate(posed_frames(log, cameras)):
            if k % 10 == 0:
                pfs.append(pf)
            if len(pfs) >= 10:
                break
    except LogError:
        return []
    return pfs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--map")
    ap.add_argument("--log")
    ap.add_argument("--weights")
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--out", default=str(ROOT / "docs" / "results" / "da4ad_latency.json"),
                    help="the JSON the figures go to ('' for none)")
    ap.add_argument("--system-malloc", action="store_true",
                    help="leave glibc's malloc thresholds alone (the CLI raises them: da4ad/runtime.py)")
    ap.add_argument("--record", action="store_true",
                    help="write the packaged localizer setting's median total per camera epoch into the "
                         "weights' JSON (latency.total_ms), the figure replay's latency mode fixed takes")
    args = ap.parse_args()
    if args.record and not args.weights:
        raise SystemExit("--record needs --weights (name the weights whose JSON takes the figure)")
    if not args.system_malloc:
        retain_freed_memory()
    tmp = Path(tempfile.mkdtemp())
    try:
        weights = Path(args.weights) if args.weights else default_weights_path()
    except Exception:  # no shipped weights yet: untrained ones time the same
        weights = tmp / "w.safetensors"
        save_network(weights, LFE(), WFM())
    # float32 on 1 and 2 threads, bfloat16 beside it where the CPU has it natively, then a GPU
    precisions = ["float32"] + (["bfloat16"] if native_bf16() else [])
    runs = [("cpu", t, p) for t in (1, 2) for p in precisions]
    packaged = LocalizerConfig()  # the setting a replay runs with: its figure is the one recorded
    recorded_run = ("cpu", packaged.num_threads, resolve_precision(packaged.lfe_precision, torch.device("cpu"),
                                                                   "lfe_precision"))
    recorded: dict[str, float] = {}
    recorded_load: dict[str, list[float]] = {}
    if torch.cuda.is_available():
        runs += [("cuda", 1, p) for p in ("float32", "bfloat16") if p == "float32" or torch.cuda.is_bf16_supported()]
    rows: list[dict[str, Any]] = []
    sources = {}
    for rig in (["front"], list(RIG)):
        pfs = log_frames(args.log, rig) if args.map and args.log else []
        if pfs:
            frames = [pf.camera_frames() for pf in pfs]
            priors = [pf.T_world_body @ offset_transform(np.array([0.5, -0.5, math.radians(0.5)])) for pf in pfs]
            map_path = Path(args.map)
        else:
            if args.map and args.log:
                print(f"{args.log}: no {'+'.join(rig)} images; {len(rig)} camera(s) timed on a synthetic frame")
            map_path, frames, priors = synthetic(tmp, [rig_camera(c, RIG[c]) for c in rig])
        sources[str(len(rig))] = "log" if pfs else "synthetic"
        for dev, threads, precision in runs:
            torch.set_num_threads(threads)
            conf = LocalizerConfig(na_max_std=[], device=dev, max_map_yaw_diff_deg=180.0,
                                   num_threads=threads, lfe_precision=precision)
            load0 = os.getloadavg()[0]
            with Localizer(map_path, weights, conf) as loc, reference(Localizer(map_path, weights, conf)) as ref:
                res, base = run(loc, ref, frames, priors, args.frames)
            load = [round(load0, 2), round(os.getloadavg()[0], 2)]
            ratio = res["total_ms"][0] / base["total_ms"][0]
            cells = "  ".join(f"{k.replace('_ms', '')} {res[k][0]:.1f}/{res[k][1]:.1f}"
                              for k in ("lfe_ms", "match_ms", "total_ms") if k in res)
            where = f"{threads} thread{'s' * (threads > 1)}" if dev == "cpu" else "GPU"
            print(f"{len(rig)} camera(s) on {dev} ({where}, LFE {precision}): {cells}  ms median/p95; "
                  f"reference total {base['total_ms'][0]:.1f} ms, ratio {ratio:.3f}; load average {load[0]}->{load[1]}",
                  flush=True)
            rows.append({"cameras": len(rig), "source": sources[str(len(rig))], "device": dev,
                         "threads": threads, "lfe_precision": precision,
                         **{k: {"median": round(v[0], 2), "p95": round(v[1], 2)} for k, v in res.items()
                            if k in ("lfe_ms", "match_ms", "total_ms")},
                         "reference_total_ms": {"median": round(base["total_ms"][0], 2),
                                                "p95": round(base["total_ms"][1], 2)},
                         "reference_lfe_ms": round(base["lfe_ms"][0], 2),
                         "reference_match_ms": round(base["match_ms"][0], 2),
                         "ratio": round(ratio, 4), "load_average_1min": load})
            if (dev, threads, precision) == recorded_run:
                recorded[str(len(rig))] = round(res["total_ms"][0], 2)
                recorded_load[str(len(rig))] = load
    if args.out:
        out = Path(args.out)
        result = {**provenance(__file__, sys.argv[1:]), "frames": args.frames, "weights": weights.name,
                  "keypoints_per_camera_and_scale": 64, "sources": sources,
                  "reference": "the same localizer on the code path before the speed work (WFM backend torch, "
                               "the eager LFE forward), timed in turn frame by frame in the same run",
                  "targets_ms": {"threads": 2, **TARGETS_MS}, "runs": rows}
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(result, indent=2) + "\n")
        print(f"-> {out}")
    if args.record:
        info = read_sidecar(weights)
        info["latency"] = {"total_ms": recorded, "device": "cpu", "num_threads": recorded_run[1],
                           "lfe_precision": recorded_run[2], "frames": args.frames,
                           "source": sources.get("1", "synthetic"), "load_average_1min": recorded_load,
                           "machine": "{node} ({cpus} CPUs, {processor})".format(**machine()),
                           "date": now().isoformat(timespec="seconds"), "command": command(__file__, sys.argv[1:])}
        print(f"latency.total_ms {recorded} -> {write_sidecar(weights, info)}")

if __name__ == "__main__":
    main()
