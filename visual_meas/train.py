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
   JSON: iteration, elapsed time) every ``checkpoint_every`` iterations and at the end. The
   log's rows wait in memory and are committed with each checkpoint, as one set
   (:func:`save_checkpoint`): after a kill the work folder holds a checkpoint and the log up to
   exactly its iteration, never a cut row or rows past it. ``resume`` continues from the
   checkpoint and, since pair i depends on (seed, i) only and the schedule on i only, ends with
   the weights (and the log) an uninterrupted run would have;
4. calibration: the stage :mod:`.calibrate` (:func:`~.calibrate.calibration_record`, also alone as
   :func:`~.calibrate.recalibrate`, ``da4ad calibrate``) on ``calibration.frames`` fresh pairs;
5. the weights (safetensors) and their JSON: configs, the held-out rule and its arc lengths, the
   data used, the loss history, timing, the calibration and the exact command.

CPU by default (``num_threads`` is applied by the CLI, da4ad.runtime, not here); ``device: auto``
uses a GPU when present. Deterministic on one device and thread count. Several processes
(``nproc``, or torchrun): :mod:`.distributed` (each a shard of every global batch, DDP, batch
norm over the global batch; process 0 writes), the same batches and, to float rounding, the
same gradients and weights as one process; each process takes ``num_threads / nproc`` threads.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from da4ad.io.errors import InputError
from da4ad.io.outputs import OutputSet, atomic_write_json
from da4ad.io.profile import SensorProfile

from .calibrate import calibration_record, work_folder
from .config import OptimConfig, TrainConfig
from .dataset import Pair, PairSampler, TrainingCache, batch_shard, build_cache, cache_fingerprint
from .distributed import (SINGLE, Ranks, barrier, check_nproc, data_parallel, finish, global_means, init, loss_weight,
                          plain_batch_norm, process_device, spawn, sync_batch_norm, threads_per_process, torchrun_env)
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


class Trainee(torch.nn.Module):
    """The LFE and the WFM as one module whose forward is :func:`training_step` (the module
    DistributedDataParallel wraps: every parameter that gets a gradient is inside it)."""

    def __init__(self, lfe: LFE, wfm: WFM) -> None:
        super().__init__()
        self.lfe, self.wfm = lfe, wfm

    def forward(self, pairs: list[Pair], conf: TrainConfig, device: torch.device) -> dict[str, torch.Tensor]:
        """The loss dict of :func:`training_step` for ``pairs``."""
        return training_step(self.lfe, self.wfm, pairs, conf, device)


def batch_gradients(model: torch.nn.Module, pairs: list[Pair], conf: TrainConfig, device: torch.device,
                    ranks: Ranks = SINGLE) -> dict[str, torch.Tensor]:
    """Forward and backward of this process's shard ``pairs`` of a global batch of
    ``conf.batch_size`` pairs through ``model`` (a :class:`Trainee`, or DDP around one): the loss
    is weighted (:func:`~.distributed.loss_weight`) so that the gradients left in the parameters
    (all-reduced by DDP) are those of the global batch mean. Returns the shard's loss dict."""
    losses = model(pairs, conf, device)
    weight = loss_weight(len(pairs), conf.batch_size, ranks)
    (losses["total"] if weight == 1.0 else losses["total"] * weight).backward()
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


LOG_FIELDS = ["iteration", "lr", "total", "absolute", "concentration", "similarity",
              "level0_total", "level1_total", "level2_total", "err_x_m", "err_y_m", "err_yaw_deg", "elapsed_s"]
LOG_NAME = "loss_log.csv"


def save_checkpoint(work: Path, lfe: LFE, wfm: WFM, opt: torch.optim.Adam, params: list, iteration: int,
                    elapsed_s: float, log_rows: list[dict[str, Any]] | None = None) -> None:
    """checkpoint.safetensors (weights + Adam moments), checkpoint.json (iteration, time) and the
    loss log (``log_rows``: every CSV row up to ``iteration``) committed as one set: after a kill
    the folder holds the previous checkpoint with its own log, or this one with this log."""
    tensors, steps = _optimizer_tensors(opt, params)
    with OutputSet(work, label="checkpoint", manifest=False) as outputs:  # the files, as one set
        with outputs.temp_path("checkpoint.safetensors") as tmp:
            save_network(tmp, lfe, wfm, tensors)
        info: dict[str, Any] = {"iteration": iteration, "elapsed_s": elapsed_s, "adam_steps": steps}
        if log_rows is not None:
            with outputs.open(LOG_NAME, "w", newline="") as f:
                assert f.file is not None
                writer = csv.DictWriter(f.file, LOG_FIELDS)
                writer.writeheader()
                writer.writerows(log_rows)
            info["log_rows"] = len(log_rows)
        outputs.write_json("checkpoint.json", info, indent=None)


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


def committed_log(work: Path, iteration: int) -> list[dict[str, Any]]:
    """The loss log's rows up to ``iteration`` (the checkpoint's: a resume rewrites what came
    after it); [] without a log."""
    path = work / LOG_NAME
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        return [r for r in csv.DictReader(f) if int(r["iteration"]) <= iteration]


# ---- the stage --------------------------------------------------------------------------------------

def main(conf: TrainConfig, data_dir: str | Path, out: str | Path, work_dir: str | Path | None = None,
         resume: bool = False, command: str = "", progress: bool = True,
         extra_data: list[str | Path] | tuple = (), profile: SensorProfile | None = None,
         nproc: int | None = None) -> Path:
    """Train, calibrate and write the weights to ``out`` (+ its JSON). work_dir (default:
    ``DATA_DIR/da4ad_train/<out stem>``, beside the data it derives from and never inside the
    package) holds the caches (``cache`` for data_dir, ``cache_extra_<k>`` for extra_data[k]),
    checkpoints and the CSV loss log. The calibration and the held-out record use data_dir.
    profile: where the sensors and poses are in every folder's logs (None: the simulator's).

    nproc: training processes (:mod:`.distributed`): None or 1 trains in this process (or, under
    torchrun, in the processes torchrun started: nproc None or their number); more spawns that
    many on this machine, each computing its shard of every global batch of ``batch_size`` pairs,
    with the one-process run's batches, gradients and weights (to float rounding)."""
    env = torchrun_env()
    if env is not None and env[1] > 1:
        rank, world, local = env
        if nproc is not None and nproc != world:
            raise InputError(f"--nproc {nproc}: torchrun started {world} processes (WORLD_SIZE); leave --nproc "
                             "out under torchrun")
        check_nproc(world, conf.batch_size)
        torch.set_num_threads(threads_per_process(conf.num_threads, world))
        ranks = init(rank, world, resolve_device(conf.device), "env://", "torchrun", local)
        try:
            return _train(conf, data_dir, out, work_dir, resume, command, progress, extra_data, profile, ranks)
        finally:
            finish(ranks)
    n = 1 if nproc is None else int(nproc)
    check_nproc(n, conf.batch_size)
    if n == 1:
        return _train(conf, data_dir, out, work_dir, resume, command, progress, extra_data, profile, SINGLE)
    device = resolve_device(conf.device)
    if device.type == "cuda" and torch.cuda.device_count() < n:
        raise InputError(f"--nproc {n} with device {conf.device}: one GPU per process, this machine has "
                         f"{torch.cuda.device_count()}")
    spawn(_spawned, n, (conf, str(data_dir), str(out), None if work_dir is None else str(work_dir), resume,
                        command, progress, [str(d) for d in extra_data], profile),
          log_level=logging.getLogger().getEffectiveLevel())
    return Path(out)


def _spawned(rank: int, nproc: int, init_method: str, conf: TrainConfig, data_dir: str, out: str,
             work_dir: str | None, resume: bool, command: str, progress: bool, extra_data: list[str],
             profile: SensorProfile | None) -> None:
    """One process of ``main(..., nproc)``: its share of the CPU threads, the process group, the loop."""
    torch.set_num_threads(threads_per_process(conf.num_threads, nproc))
    ranks = init(rank, nproc, resolve_device(conf.device), init_method, "spawn")
    try:
        _train(conf, data_dir, out, work_dir, resume, command, progress, extra_data, profile, ranks)
    finally:
        finish(ranks)


def _train(conf: TrainConfig, data_dir: str | Path, out: str | Path, work_dir: str | Path | None,
           resume: bool, command: str, progress: bool, extra_data: Sequence[str | Path],
           profile: SensorProfile | None, ranks: Ranks) -> Path:
    """:func:`main` in one process of ``ranks`` (process 0 alone writes and calibrates)."""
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
    device = process_device(resolve_device(conf.device), ranks)
    resolve_precision(conf.precision, device, "precision")  # warns where bfloat16 is emulated
    show = progress and ranks.main
    t_cache = time.perf_counter()
    if not ranks.main:
        barrier(ranks)  # process 0 builds the caches; the others then find them complete
    caches = [TrainingCache(build_cache(d, conf.data, c, progress=show, profile=profile))
              for d, c in zip(sources, cache_dirs)]
    if ranks.main:
        barrier(ranks)
    cache = caches[0]
    cache_s = time.perf_counter() - t_cache

    lfe, wfm = build_networks(conf)
    lfe, wfm = lfe.to(device).train(), wfm.to(device).train()
    lfe = sync_batch_norm(lfe, device, ranks)  # statistics over the global batch (BatchNorm2d alone: one process)
    params = [p for p in list(lfe.parameters()) + list(wfm.parameters()) if p.requires_grad]
    opt = torch.optim.Adam(params, lr=conf.optim.lr, weight_decay=conf.optim.weight_decay)
    scales = tuple(sorted({int(lv["scale"]) for lv in wfm.levels}))
    sampler = PairSampler(caches, conf.sampler, scales, conf.seed, conf.data.cameras)
    shard = batch_shard(conf.batch_size, ranks.rank, ranks.world_size)
    start, elapsed = 0, 0.0
    log_rows: list[dict[str, Any]] = []
    if resume:
        start, elapsed = load_checkpoint(work, lfe, wfm, opt, params, device)
        log_rows = committed_log(work, start)
    if ranks.main:
        atomic_write_json(work / "train_config.json", conf.model_dump(mode="json"))
    model = data_parallel(Trainee(lfe, wfm), ranks)

    acc: dict[str, float] = {}
    n_acc = 0
    t0 = time.perf_counter() - elapsed
    cpu0 = time.process_time()
    bar = tqdm(total=conf.iterations, initial=start, desc="train", unit="it", disable=not show)
    try:
        for it in range(start, conf.iterations):
            lr = learning_rate(conf.optim, it, conf.iterations)
            for g in opt.param_groups:
                g["lr"] = lr
            opt.zero_grad(set_to_none=True)
            losses = batch_gradients(model, sampler.batch(it, shard), conf, device, ranks)
            torch.nn.utils.clip_grad_norm_(params, conf.optim.grad_clip)
            opt.step()
            for k in LOG_FIELDS[2:-1]:
                if k in losses:
                    acc[k] = acc.get(k, 0.0) + float(losses[k].detach())
            n_acc += 1
            done = it + 1
            if done % conf.log_every == 0 or done == conf.iterations:
                means = global_means({k: v / n_acc for k, v in acc.items()}, len(shard), conf.batch_size,
                                     ranks, device)
                row = {"iteration": done, "lr": lr, "elapsed_s": round(time.perf_counter() - t0, 2), **means}
                log_rows.append(row)  # on disk with the next checkpoint
                bar.set_postfix(loss=f"{row['total']:.2f}", ex=f"{row['err_x_m']:.2f}",
                                ey=f"{row['err_y_m']:.2f}", eyaw=f"{row['err_yaw_deg']:.2f}")
                acc, n_acc = {}, 0
            if ranks.main and (done % conf.checkpoint_every == 0 or done == conf.iterations):
                save_checkpoint(work, lfe, wfm, opt, params, done, time.perf_counter() - t0, log_rows)
            bar.update(1)
    finally:
        bar.close()
    train_s = time.perf_counter() - t0
    # CPU seconds of this process (all threads) during this session's iterations: on a shared
    # machine wall time overstates what the run needs; cpu_s / num_threads is the dedicated time
    train_cpu_s = time.process_time() - cpu0
    if not ranks.main:
        return out
    lfe = plain_batch_norm(lfe)
    step = max(1, len(log_rows) // 20)
    history = [{k: float(v) for k, v in r.items()} for r in log_rows[::step]] + \
        ([{k: float(v) for k, v in log_rows[-1].items()}] if log_rows else [])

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
    threads = torch.get_num_threads()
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
                     "num_threads": conf.num_threads, "processes": ranks.record(threads),
                     "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                     "cache_s": round(cache_s, 1), "train_s": round(train_s, 1),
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


