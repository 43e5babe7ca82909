"""Pipeline stage ``train``: DA4AD end to end on the simulated trials, then covariance calibration.

``main(conf, data_dir, out, work_dir, resume, extra_data) -> Path`` (the weights file):

1. the training cache (:func:`~.dataset.build_cache`, kept when up to date): map frames of trial
   0 and online frames of trials 1..n of the TRAINING segment only; the held-out segment (last
   30 % of the route by arc length, every trial) is never read. ``extra_data``: more data
   folders (other towns), each cached the same way (its own held-out segment never read) and
   pooled with the first one's frames;
2. iterations: a batch of pairs (:class:`~.dataset.PairSampler`, pair i a pure function of the
   seed and i), LFE over the map and online images in one forward pass, map descriptors and
   attention sampled at the FPS keypoints (with gradients), the WFM cascade with the
   attention-WEIGHTED average (the paper's training mode), the losses of eqs. 3-5 at every level
   (:func:`~.losses.cascade_losses`), Adam with warm-up and cosine decay, gradient clipping;
3. a CSV loss log, a tqdm progress bar, checkpoints (safetensors: weights and Adam moments;
   JSON: iteration, elapsed time) every ``checkpoint_every`` iterations and at the end;
   ``resume`` continues from the checkpoint and, since pair i depends on (seed, i) only and the
   schedule on i only, ends with the weights an uninterrupted run would have;
4. calibration: the stage :mod:`.calibrate` (:func:`~.calibrate.calibration_record`, also alone as
   :func:`~.calibrate.recalibrate`, ``da4ad calibrate``) on ``calibration.frames`` fresh pairs;
5. the weights (safetensors) and their JSON: configs, the held-out rule and its arc lengths, the
   data used, the loss history, timing, the calibration and the exact command.

CPU by default (``num_threads`` is applied by the CLI, da4ad.runtime, not here); ``device: auto``
uses a GPU when present. Deterministic on one device and thread count.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from da4ad.io.errors import InputError
from da4ad.io.outputs import AtomicFile, OutputSet, atomic_write_json
from da4ad.io.profile import SensorProfile

from .calibrate import calibration_record, work_folder
from .config import OptimConfig, TrainConfig
from .dataset import Pair, PairSampler, TrainingCache, build_cache, cache_fingerprint
from .losses import DEG_PER_RAD, cascade_losses
from .mapping import sample_features
from .matching import WFM, KeypointSet, OnlineCamera
from .model import LFE, resolve_precision
from .network import (NETWORK_FORMAT, images_to_tensor, load_network, read_sidecar, read_tensors,
                      resolve_device, save_network, write_network_files)

log = logging.getLogger(__name__)


def learning_rate(conf: OptimConfig, iteration: int, total: int) -> float:
    """Warm-up then cosine decay; a pure function of the iteration (so resume needs no state)."""
    if iteration < conf.warmup:
        return conf.lr * (iteration + 1) / conf.warmup
    span = max(total - conf.warmup, 1)
    t = min(max(iteration - conf.warmup, 0) / span, 1.0)
    return conf.min_lr + 0.5 * (conf.lr - conf.min_lr) * (1.0 + math.cos(math.pi * t))


def build_networks(conf: TrainConfig) -> tuple[LFE, WFM]:
    """Fresh (seeded) or ``init_weights`` networks."""
    if conf.init_weights:
        lfe, wfm, _ = load_network(conf.init_weights)
        return lfe, wfm
    wfm_conf = conf.wfm.conf()
    if "levels" in wfm_conf:
        wfm_conf["levels"] = tuple(wfm_conf["levels"])
    return LFE(conf.lfe.conf()), WFM(wfm_conf)


# ---- one step ---------------------------------------------------------------------------------------

def batch_tensors(pairs: list[Pair], scales: tuple[int, ...], device: torch.device
                  ) -> tuple[torch.Tensor, dict[int, tuple[torch.Tensor, list[np.ndarray]]], torch.Tensor, torch.Tensor]:
    """Images (2B, 3, H, W) (map images first, then online), per scale (uv (B, M, 2) padded,
    per-sample world points), T_world_prior (B, 4, 4) float64, truth (B, 3)."""
    B = len(pairs)
    imgs = images_to_tensor([p.map_image for p in pairs] + [p.online for p in pairs], device)
    kp: dict[int, tuple[torch.Tensor, list[np.ndarray]]] = {}
    for s in scales:
        M = max(len(p.keypoints[s][0]) for p in pairs)
        uv = torch.zeros(B, M, 2, device=device)
        for b, p in enumerate(pairs):
            u = torch.as_tensor(p.keypoints[s][0], device=device)
            uv[b, :len(u)] = u
        kp[s] = (uv, [p.keypoints[s][1] for p in pairs])
    T = torch.as_tensor(np.stack([p.T_world_prior for p in pairs]), dtype=torch.float64, device=device)
    truth = torch.as_tensor(np.stack([p.truth for p in pairs]), dtype=torch.float32, device=device)
    return imgs, kp, T, truth


def training_step(lfe: LFE, wfm: WFM, pairs: list[Pair], conf: TrainConfig, device: torch.device
                  ) -> dict[str, torch.Tensor]:
    """Forward pass and losses of one batch (one camera). Returns the loss dict of
    :func:`~.losses.cascade_losses` (``"total"`` is what is minimized)."""
    cam = pairs[0].camera
    B = len(pairs)
    scales = tuple(sorted({int(lv["scale"]) for lv in wfm.levels}))
    imgs, kp, T, truth = batch_tensors(pairs, scales, device)
    out = lfe(imgs, precision=conf.precision)
    map_out = {s: (out[s][0][:B], out[s][1][:B]) for s in scales}
    online = [OnlineCamera(cam, {s: out[s][0][B:] for s in scales})]
    keypoints = {}
    for s in scales:
        uv, pts = kp[s]
        d, w = sample_features(map_out, s, uv, cam.width, cam.height)
        lens = [len(p) for p in pts]
        keypoints[s] = KeypointSet.stack(pts, [d[b, :n] for b, n in enumerate(lens)],
                                         [w[b, :n] for b, n in enumerate(lens)], device=device)
    res = wfm(keypoints, online, T, conf.marginalization)
    lc = conf.loss
    losses = cascade_losses(wfm, res, keypoints, online, T, truth, lc.alpha, lc.beta, lc.C,
                            DEG_PER_RAD if lc.yaw_in_degrees else 1.0)
    if lc.similarity_weight != 1.0:
        losses["total"] = losses["total"] + (lc.similarity_weight - 1.0) * losses["similarity"]
    with torch.no_grad():
        e = (res.offset - truth).abs()
        losses["err_x_m"], losses["err_y_m"], losses["err_yaw_deg"] = e[:, 0].mean(), e[:, 1].mean(), e[:, 2].mean() * DEG_PER_RAD
    return losses


# ---- checkpoints ----------------------------------------------------------------------------------

def _optimizer_tensors(opt: torch.optim.Adam, params: list[torch.nn.Parameter]) -> tuple[dict, dict]:
    tensors, steps = {}, {}
    for i, p in enumerate(params):
        st = opt.state.get(p)
        if not st:
            continue
        tensors[f"optim.{i}.exp_avg"] = st["exp_avg"]
        tensors[f"optim.{i}.exp_avg_sq"] = st["exp_avg_sq"]
        steps[str(i)] = float(st["step"])
    return tensors, steps


def save_checkpoint(work: Path, lfe: LFE, wfm: WFM, opt: torch.optim.Adam, params: list, iteration: int,
                    elapsed_s: float) -> None:
    """checkpoint.safetensors (weights + Adam moments) and checkpoint.json (iteration, time)."""
    tensors, steps = _optimizer_tensors(opt, params)
    with OutputSet(work, label="checkpoint", manifest=False) as outputs:  # the pair, as one set
        with outputs.temp_path("checkpoint.safetensors") as tmp:
            save_network(tmp, lfe, wfm, tensors)
        outputs.write_json("checkpoint.json", {"iteration": iteration, "elapsed_s": elapsed_s,
                                               "adam_steps": steps}, indent=None)


def load_checkpoint(work: Path, lfe: LFE, wfm: WFM, opt: torch.optim.Adam, params: list,
                    device: torch.device) -> tuple[int, float]:
    """Restore a checkpoint into the networks and optimizer; returns (iteration, elapsed_s)."""
    state_path, info_path = work / "checkpoint.safetensors", work / "checkpoint.json"
    if not (state_path.is_file() and info_path.is_file()):
        raise InputError(f"{work}: no checkpoint to resume from (checkpoint.safetensors / .json)")
    tensors, _ = read_tensors(state_path)
    info = json.loads(info_path.read_text())
    lfe.load_state_dict({k[4:]: v for k, v in tensors.items() if k.startswith("lfe.")})
    wfm.load_state_dict({k[4:]: v for k, v in tensors.items() if k.startswith("wfm.")})
    for i, p in enumerate(params):
        if f"optim.{i}.exp_avg" in tensors:
            opt.state[p] = {"step": torch.tensor(info["adam_steps"][str(i)]),
                            "exp_avg": tensors[f"optim.{i}.exp_avg"].to(device),
                            "exp_avg_sq": tensors[f"optim.{i}.exp_avg_sq"].to(device)}
    return int(info["iteration"]), float(info["elapsed_s"])


LOG_FIELDS = ["iteration", "lr", "total", "absolute", "concentration", "similarity",
              "level0_total", "level1_total", "level2_total", "err_x_m", "err_y_m", "err_yaw_deg", "elapsed_s"]


def _truncate_log(path: Path, iteration: int) -> None:
    """Keep the CSV rows up to ``iteration`` (a resume rewrites what came after the checkpoint)."""
    if not path.is_file():
        return
    with open(path, newline="") as f:
        rows = [r for r in csv.DictReader(f) if int(r["iteration"]) <= iteration]
    with AtomicFile(path, "w", newline="") as f:  # temp name, fsync, rename: the old log or the cut one
        w = csv.DictWriter(f, LOG_FIELDS)
        w.writeheader()
        w.writerows(rows)


# ---- the stage --------------------------------------------------------------------------------------

def main(conf: TrainConfig, data_dir: str | Path, out: str | Path, work_dir: str | Path | None = None,
         resume: bool = False, command: str = "", progress: bool = True,
         extra_data: list[str | Path] | tuple = (), profile: SensorProfile | None = None) -> Path:
    """Train, calibrate and write the weights to ``out`` (+ its JSON). work_dir (default:
    ``DATA_DIR/da4ad_train/<out stem>``, beside the data it derives from and never inside the
    package) holds the caches (``cache`` for data_dir, ``cache_extra_<k>`` for extra_data[k]),
    checkpoints and the CSV loss log. The calibration and the held-out record use data_dir.
    profile: where the sensors and poses are in every folder's logs (None: the simulator's)."""
    out = Path(out)
    work = work_folder(data_dir, out, work_dir)
    out.parent.mkdir(parents=True, exist_ok=True)
    sources = [Path(data_dir), *(Path(d) for d in extra_data)]
    cache_dirs = [work / "cache"] + [work / f"cache_extra_{k}" for k in range(len(sources) - 1)]
    if out.is_file() and not resume:
        info = read_sidecar(out)
        if info.get("train_config") == conf.model_dump(mode="json") and \
                _data_fingerprints(info) == [cache_fingerprint(d, conf.data, profile) for d in sources]:
            log.info("%s: trained with the same config on the same data, kept", out)
            return out
    device = resolve_device(conf.device)
    resolve_precision(conf.precision, device, "precision")  # warns where bfloat16 is emulated
    t_cache = time.perf_counter()
    caches = [TrainingCache(build_cache(d, conf.data, c, progress=progress, profile=profile))
              for d, c in zip(sources, cache_dirs)]
    cache = caches[0]
    cache_s = time.perf_counter() - t_cache

    lfe, wfm = build_networks(conf)
    lfe, wfm = lfe.to(device).train(), wfm.to(device).train()
    params = [p for p in list(lfe.parameters()) + list(wfm.parameters()) if p.requires_grad]
    opt = torch.optim.Adam(params, lr=conf.optim.lr, weight_decay=conf.optim.weight_decay)
    scales = tuple(sorted({int(lv["scale"]) for lv in wfm.levels}))
    sampler = PairSampler(caches, conf.sampler, scales, conf.seed, conf.data.cameras)
    log_path = work / "loss_log.csv"
    start, elapsed = 0, 0.0
    if resume:
        start, elapsed = load_checkpoint(work, lfe, wfm, opt, params, device)
        _truncate_log(log_path, start)
    elif log_path.exists():
        log_path.unlink()
    atomic_write_json(work / "train_config.json", conf.model_dump(mode="json"))

    new_log = not log_path.exists()
    f_log = open(log_path, "a", newline="")
    writer = csv.DictWriter(f_log, LOG_FIELDS)
    if new_log:
        writer.writeheader()
    acc: dict[str, float] = {}
    n_acc = 0
    history: list[dict] = []
    t0 = time.perf_counter() - elapsed
    cpu0 = time.process_time()
    bar = tqdm(total=conf.iterations, initial=start, desc="train", unit="it", disable=not progress)
    try:
        for it in range(start, conf.iterations):
            lr = learning_rate(conf.optim, it, conf.iterations)
            for g in opt.param_groups:
                g["lr"] = lr
            camera = sampler.camera_for(it)
            pairs = [sampler.pair(it, camera, b) for b in range(conf.batch_size)]
            losses = training_step(lfe, wfm, pairs, conf, device)
            opt.zero_grad(set_to_none=True)
            losses["total"].backward()
            torch.nn.utils.clip_grad_norm_(params, conf.optim.grad_clip)
            opt.step()
            for k in LOG_FIELDS[2:-1]:
                if k in losses:
                    acc[k] = acc.get(k, 0.0) + float(losses[k].detach())
            n_acc += 1
            done = it + 1
            if done % conf.log_every == 0 or done == conf.iterations:
                row = {"iteration": done, "lr": lr, "elapsed_s": round(time.perf_counter() - t0, 2),
                       **{k: v / n_acc for k, v in acc.items()}}
                writer.writerow(row)
                f_log.flush()
                bar.set_postfix(loss=f"{row['total']:.2f}", ex=f"{row['err_x_m']:.2f}",
                                ey=f"{row['err_y_m']:.2f}", eyaw=f"{row['err_yaw_deg']:.2f}")
                acc, n_acc = {}, 0
            if done % conf.checkpoint_every == 0 or done == conf.iterations:
                save_checkpoint(work, lfe, wfm, opt, params, done, time.perf_counter() - t0)
            bar.update(1)
    finally:
        bar.close()
        f_log.close()
    train_s = time.perf_counter() - t0
    # CPU seconds of this process (all threads) during this session's iterations: on a shared
    # machine wall time overstates what the run needs; cpu_s / num_threads is the dedicated time
    train_cpu_s = time.process_time() - cpu0
    with open(log_path, newline="") as f:
        rows = list(csv.DictReader(f))
    step = max(1, len(rows) // 20)
    history = [{k: float(v) for k, v in r.items()} for r in rows[::step]] + ([{k: float(v) for k, v in rows[-1].items()}] if rows else [])

    lfe.eval()
    wfm.eval()
    tmp_weights = work / "weights.safetensors"
    save_network(tmp_weights, lfe, wfm)
    calib: dict[str, Any] = {}
    t_cal = time.perf_counter()
    if conf.calibration.frames > 0:
        calib = calibration_record(lfe, wfm, data_dir, conf, work, device, progress, profile)
    cal_s = time.perf_counter() - t_cal

    meta = cache.meta
    sidecar = {
        "format": NETWORK_FORMAT,
        "command": command,
        "train_config": conf.model_dump(mode="json"),
        "lfe_conf": lfe.conf, "wfm_conf": wfm.conf,
        "held_out": {
            "rule": "the last held_out_fraction of the route by arc length (trial 0's ground-truth path), in "
                    "every trial; training frames (map and online) end held_out_margin_m before it",
            "held_out_fraction": conf.data.split.held_out_fraction,
            "held_out_margin_m": conf.data.split.held_out_margin_m,
            "route_length_m": meta["route_length_m"], "held_out_start_m": meta["held_out_start_m"],
            "training_end_m": meta["training_end_m"]},
        "data": {**_data_record(data_dir, cache),
                 "extra": [_data_record(d, c) for d, c in zip(sources[1:], caches[1:])]},
        "training": {"iterations": conf.iterations, "batch_size": conf.batch_size, "device": str(device),
                     "num_threads": conf.num_threads, "cache_s": round(cache_s, 1), "train_s": round(train_s, 1),
                     "train_cpu_s_this_session": round(train_cpu_s, 1),
                     "calibration_s": round(cal_s, 1), "resumed": bool(resume),
                     "final": history[-1] if history else {}, "history": history},
        "calibration": calib,
    }
    return write_network_files(tmp_weights, out, sidecar, command)


def _data_record(data_dir: str | Path, cache: TrainingCache) -> dict[str, Any]:
    """What the weights' JSON records of one training data folder."""
    meta = cache.meta
    return {"data_dir": str(data_dir), "cache_fingerprint": meta["fingerprint"], "map_frames": meta["map"]["frames"],
            "route_length_m": meta["route_length_m"], "training_end_m": meta["training_end_m"],
            "online": [{k: o[k] for k in ("trial", "name", "condition", "frames")} for o in meta["online"]]}


def _data_fingerprints(info: dict) -> list[str | None]:
    """The cache fingerprints of the data folders a weights' JSON records, first folder first."""
    data = info.get("data", {})
    return [data.get("cache_fingerprint")] + [d.get("cache_fingerprint") for d in data.get("extra", [])]


