"""How close a rectified lens image comes to the image the network was trained on.

    .venv/bin/python bench/rectify_quality.py [--frames N] [--json docs/results/rectify_quality.json]

The same simulated scene is rendered twice at each of N poses of the foreign bench's online drive
(tests/foreign_testkit.py): through the 1280 x 720 plumb_bob camera preset and by the simulator's
default camera (the network's 384 x 192, 90 deg pinhole, the view the shipped weights were trained
on), same mounting, sensor noise and automatic exposure off (the comparison is of the optics and
the resampling, not of noise draws or of each camera metering its own view). The lens image is then
rectified into the network's view by each candidate resampling and compared with the native render
over the pixels both have: PSNR (dB), mean absolute difference (8-bit levels) and the sharpness
ratio (mean absolute Laplacian of the rectified image over the native one's; below 1: blurrier,
above: more high-frequency content than the native render, i.e. aliasing).

Candidates (all with the virtual camera of io/rectify.py, principal point (W-1)/2, (H-1)/2):
``bilinear``: one bilinear remap from the full-resolution source; ``bilinear_w2``: the same
with the principal point at (W/2, H/2) (half a pixel off the simulator's convention);
``pre_area_S``: the source shrunk by S with INTER_AREA, then the remap (maps scaled exactly);
``pyrdown``: the source through cv2.pyrDown once, then the remap; ``super_N``: bilinear remap
onto an N x N finer grid of the output, then INTER_AREA down by N (an N x N box average per
output pixel); ``rectifier``: io/rectify.py's Rectifier.for_network as it stands.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT / "bench"))
import foreign_testkit as FK  # noqa: E402  (tests/foreign_testkit.py)
from provenance import provenance  # noqa: E402  (bench/provenance.py)

DEFAULT_JSON = ROOT / "docs" / "results" / "rectify_quality.json"
SEGMENT = (0.7, 1.0)  # as bench/foreign_logs.py drives it
TRIAL = 1  # the online trial of the foreign bench
LENS_NAME = "front_lens"


def _virtual_K(width: int, height: int, hfov_deg: float, half: bool = False) -> np.ndarray:
    f = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
    cx, cy = (width / 2.0, height / 2.0) if half else ((width - 1) / 2.0, (height - 1) / 2.0)
    return np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])


def _maps(info: Any, K_out: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Float maps: output pixel -> full-resolution source pixel (OpenCV's lens model)."""
    return cv2.initUndistortRectifyMap(np.asarray(info.K, float), np.asarray(info.distortion, float),
                                       np.eye(3), K_out, size, cv2.CV_32FC1)


def _remap(img: np.ndarray, mx: np.ndarray, my: np.ndarray) -> np.ndarray:
    return cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def candidates(info: Any, width: int, height: int, hfov: float
               ) -> dict[str, Callable[[np.ndarray], np.ndarray]]:
    """name -> function(source image) -> rectified image (width x height)."""
    out: dict[str, Callable[[np.ndarray], np.ndarray]] = {}
    K = _virtual_K(width, height, hfov)
    mx, my = _maps(info, K, (width, height))
    out["bilinear"] = lambda img: _remap(img, mx, my)
    mxh, myh = _maps(info, _virtual_K(width, height, hfov, half=True), (width, height))
    out["bilinear_w2"] = lambda img: _remap(img, mxh, myh)
    W, H = int(info.width), int(info.height)
    for s in (2, 3, 4):
        sw, sh = round(W / s), round(H / s)
        ax, ay = sw / W, sh / H  # exact per axis: u' = (u + 0.5) * sw / W - 0.5

        def pre(img: np.ndarray, sw: int = sw, sh: int = sh, ax: float = ax, ay: float = ay) -> np.ndarray:
            small = cv2.resize(img, (sw, sh), interpolation=cv2.INTER_AREA)
            return _remap(small, ((mx + 0.5) * ax - 0.5).astype(np.float32),
                          ((my + 0.5) * ay - 0.5).astype(np.float32))
        out[f"pre_area_{s}"] = pre
    pw, ph = (W + 1) // 2, (H + 1) // 2  # pyrDown's size; its sample k sits at source 2k + 0.5

    def pyr(img: np.ndarray) -> np.ndarray:
        return _remap(cv2.pyrDown(img, dstsize=(pw, ph)), ((mx + 0.5) / 2 - 0.5).astype(np.float32),
                      ((my + 0.5) / 2 - 0.5).astype(np.float32))
    out["pyrdown"] = pyr
    for n in (2, 3, 4):
        Kn = K.copy()
        Kn[0, 0] *= n
        Kn[1, 1] *= n
        Kn[0, 2] = (K[0, 2] + 0.5) * n - 0.5
        Kn[1, 2] = (K[1, 2] + 0.5) * n - 0.5
        nx, ny = _maps(info, Kn, (width * n, height * n))

        def sup(img: np.ndarray, nx: np.ndarray = nx, ny: np.ndarray = ny) -> np.ndarray:
            return cv2.resize(_remap(img, nx, ny), (width, height), interpolation=cv2.INTER_AREA)
        out[f"super_{n}"] = sup
    from da4ad.io.rectify import Rectifier, TRAINED_VIEW

    if (TRAINED_VIEW.width, TRAINED_VIEW.height, TRAINED_VIEW.hfov_deg) == (width, height, hfov):
        rect = Rectifier.for_network(info)
        out["rectifier"] = rect.apply
    return out


def compare(got: np.ndarray, want: np.ndarray, valid: np.ndarray) -> dict[str, float]:
    g, w = got.astype(np.float64), want.astype(np.float64)
    d = (g - w)[valid]
    mse = float(np.mean(d ** 2))
    lap = lambda x: np.abs(cv2.Laplacian(cv2.cvtColor(x, cv2.COLOR_RGB2GRAY).astype(np.float64), cv2.CV_64F))  # noqa: E731
    inner = cv2.erode(valid.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    sharp = float(lap(got)[inner].mean() / max(lap(want)[inner].mean(), 1e-9))
    return {"psnr_db": 10 * math.log10(255.0 ** 2 / max(mse, 1e-12)), "mad": float(np.mean(np.abs(d))),
            "sharpness": sharp}


def run(frames: int) -> dict[str, Any]:
    from da4ad.sim.conditions import load_condition
    from da4ad.sim.drive import NEAR_RADIUS_M, build_world, segment_times, trial_trajectory
    from da4ad.sim.render import Renderer

    cfg_lens = FK.foreign_sim_config(True)
    cfg_native = FK.foreign_sim_config(False)
    lens = cfg_lens.camera(FK.SIM_CAMERA).info()
    native = cfg_native.camera(FK.SIM_CAMERA).info()
    lens = dataclasses.replace(lens, name=LENS_NAME)
    if not np.allclose(lens.T_body_camera, native.T_body_camera):
        raise SystemExit("rectify_quality: the lens camera and the native camera are mounted differently")
    t0 = time.perf_counter()
    world = build_world(cfg_native)
    trial = cfg_native.trials[TRIAL]
    condition = load_condition(trial.condition).model_copy(update={"sensor_noise_std": 0.0,
                                                                          "auto_exposure": False})
    traj = trial_trajectory(cfg_native, world, TRIAL)
    scene = world.town.trial_scene(cfg_native.trial_seed(TRIAL), condition, ego=traj)
    t_begin, t_end = segment_times(traj, SEGMENT)
    t_end = min(t_end, t_begin + int(20e9))
    stamps = np.linspace(t_begin, t_end, frames).astype(np.int64)
    renderer = Renderer(world.town, [native, lens])
    hfov = 2 * math.degrees(math.atan((native.width / 2) / native.K[0, 0]))
    cands = candidates(lens, native.width, native.height, hfov)
    per: dict[str, list[dict[str, float]]] = {name: [] for name in cands}
    cost: dict[str, float] = dict.fromkeys(cands, 0.0)
    for i, t in enumerate(stamps):
        T = traj.pose_matrix(int(t))
        views = renderer.render(T, condition, scene.instances_at(int(t), near_xy=T[:2, 3], radius_m=NEAR_RADIUS_M),
                                1000 + i)
        want, src = views[native.name][0], views[LENS_NAME][0]
        outs = {}
        for name, fn in cands.items():
            best = math.inf
            for _ in range(3):  # the fastest of three: the machine is shared
                c0 = time.perf_counter()
                outs[name] = fn(src)
                best = min(best, time.perf_counter() - c0)
            cost[name] += best
        white = cands["bilinear"](np.full(src.shape[:2], 255, np.uint8)) == 255  # pixels the source covers
        for name, got in outs.items():
            per[name].append(compare(got, want, white))
        print(f"  frame {i + 1}/{frames}: " + ", ".join(f"{n} {per[n][-1]['psnr_db']:.2f}" for n in cands), flush=True)
    summary = {name: {k: float(np.mean([r[k] for r in rows])) for k in rows[0]} | {
        "ms_per_image": 1e3 * cost[name] / frames, "per_frame_psnr_db": [r["psnr_db"] for r in rows]}
        for name, rows in per.items()}
    return {"frames": frames, "stamps_ns": [int(s) for s in stamps], "trial": TRIAL, "segment": list(SEGMENT),
            "condition": trial.condition, "sensor_noise": "off", "auto_exposure": "off",
            "lens_camera": {"width": lens.width, "height": lens.height, "fx": float(lens.K[0, 0]),
                            "distortion": [float(v) for v in lens.distortion]},
            "native_camera": {"width": native.width, "height": native.height, "fx": float(native.K[0, 0]),
                              "cx": float(native.K[0, 2]), "cy": float(native.K[1, 2])},
            "wall_s": time.perf_counter() - t0, "candidates": summary}


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = argparse.ArgumentParser(prog="rectify_quality", description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=6, help="poses rendered (default 6)")
    p.add_argument("--json", type=Path, default=DEFAULT_JSON, help="figures to write")
    args = p.parse_args(argv)
    if args.frames < 1:
        p.error("--frames must be >= 1")
    result = {**provenance(__file__, argv), **run(args.frames)}
    print(f"\n  {'candidate':<14}{'PSNR dB':>9}{'MAD':>7}{'sharp':>7}{'ms':>7}")
    for name, r in result["candidates"].items():
        print(f"  {name:<14}{r['psnr_db']:>9.2f}{r['mad']:>7.2f}{r['sharpness']:>7.2f}{r['ms_per_image']:>7.1f}")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.json.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, indent=1) + "\n")
    tmp.replace(args.json)
    print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
