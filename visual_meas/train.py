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
4. calibration (:func:`calibration_record`, also alone as :func:`recalibrate`): a map of the cached
   map frames of ``calibration.segment`` (the training segment, or the validation strip: the
   margin between the training end and the held-out start, never trained on, never evaluated)
   or of the whole route of ``calibration.data_dir`` (a data set of its own: another town,
   never trained on; WFPS, as build-map), the localizer on ``calibration.frames`` fresh pairs there;
   on frames never trained on, the N/A limits chosen (``calibration.na_search``: of a grid, the
   most accurate rule that keeps as many frames as the configured check; applied with
   ``na_search.apply``), then the factor fitted on the frames the limits accept (:mod:`.calibration`);
5. the weights (safetensors) and their JSON: configs, the held-out rule and its arc lengths, the
   data used, the loss history, timing, the calibration and the exact command.

CPU by default with ``torch.set_num_threads(num_threads)``; ``device: auto`` uses a GPU when
present. Deterministic on one device and thread count.
"""

from __future__ import annotations

import csv
import itertools
import json
import logging
import math
import time
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from pydantic import Field, PositiveFloat
from tqdm import tqdm

from da4ad.io.config import StrictModel, load_config, packaged_config
from da4ad.io.errors import InputError
from da4ad.io.outputs import OutputSet, atomic_write_json
from da4ad.io.records import CameraFrame

from .calibration import AccuracyScales, calibrate, na_rule_rows, offset_errors, rank_na_rules, rescale
from .dataset import DataConfig, Pair, PairSampler, SamplerConfig, TrainingCache, build_cache, cache_fingerprint
from .localizer import (DEFAULT_NA_MAX_STD, Localizer, load_localizer_config, load_network, over_limits,
                        read_sidecar, read_tensors, resolve_na_limits, save_network, write_sidecar)
from .losses import DEG_PER_RAD, cascade_losses
from .mapdb import MapDB
from .mapping import MapInputFrame, MappingConfig, images_to_tensor, resolve_device, sample_features, write_map
from .matching import WFM, KeypointSet, OnlineCamera
from .model import LFE, resolve_precision

log = logging.getLogger(__name__)


class OptimConfig(StrictModel):
    """Optimizer and schedule."""

    lr: float = Field(1e-3, gt=0.0)  # Adam learning rate after warm-up
    min_lr: float = Field(2e-5, ge=0.0)  # cosine decay floor at the last iteration
    warmup: int = Field(100, ge=0)  # iterations of linear warm-up
    weight_decay: float = Field(0.0, ge=0.0)  # L2 (Adam's weight_decay)
    grad_clip: float = Field(10.0, gt=0.0)  # max global gradient norm


class LossConfig(StrictModel):
    """Weights of the paper's losses (eqs. 3-5) at every cascade level."""

    alpha: float = Field(1.0, ge=0.0)  # absolute loss weight (eq. 3)
    beta: float = Field(1.0, ge=0.0)  # concentration loss weight (eq. 4)
    C: float = 1.0  # similarity hinge constant (eq. 5)
    similarity_weight: float = Field(1.0, ge=0.0)  # scales eq. 5 (the paper: 1)
    yaw_in_degrees: bool = True  # yaw terms in degrees (balances them with the metre terms)


class NaSearchConfig(StrictModel):
    """The grid of N/A limits ``da4ad calibrate`` scores on calibration frames never trained on
    (null in a list: that level unchecked). Of the rules that keep at least as many frames as the
    configured check (less ``availability_slack_pct``), the most accurate one is chosen
    (accuracy: the sum of the kept frames' horizontal, lateral and yaw RMS, each over its scale)
    and recorded; with ``apply`` it goes into the weights' JSON (``calibration.na_max_std``)."""

    enabled: bool = True  # run the search and record it (calibration.na_search in the JSON)
    apply: bool = False  # also write the chosen limits (calibration.na_max_std, which the localizer then
    # takes) and fit the factor on the frames they accept; off: the configured check stays (README:
    # in closed loop the chosen rule let the wet road diverge)
    # factors on the coarse limits of localizer.DEFAULT_NA_MAX_STD
    coarse_scales: list[PositiveFloat | None] = Field([1.0, 1.2, 1.5, None], min_length=1)
    middle_m: list[PositiveFloat | None] = Field([0.20, 0.22, 0.24, 0.26, 0.28, 0.30, None],
                                                 min_length=1)  # m, x and y of the middle level(s)
    middle_yaw_deg: list[PositiveFloat | None] = Field([0.4, 0.5, 0.6, None], min_length=1)  # deg
    fine_m: list[PositiveFloat | None] = Field([0.08, 0.09, 0.10, None], min_length=1)  # m, x and y, final level
    availability_slack_pct: float = Field(0.0, ge=0.0, le=100.0)  # points of availability a rule may give up
    rms_scale_m: float = Field(0.10, gt=0.0)  # accuracy scales: horizontal RMS, m
    lateral_scale_m: float = Field(0.05, gt=0.0)  # lateral RMS, m
    yaw_scale_deg: float = Field(0.10, gt=0.0)  # yaw RMS, deg

    def rules(self, levels: int) -> np.ndarray:
        """(M, levels, 3) candidate limits (m, m, rad; inf: unchecked): coarse x candidates,
        the middle levels (x = y, yaw), the final level (x = y)."""
        def inf(v: float | None) -> float:
            return math.inf if v is None else float(v)
        coarse = np.array(DEFAULT_NA_MAX_STD[0].values())
        out = []
        for c, m, my, f in itertools.product(self.coarse_scales, self.middle_m, self.middle_yaw_deg, self.fine_m):
            rule = np.full((levels, 3), math.inf)
            rule[0] = coarse * inf(c)
            rule[1:levels - 1] = [inf(m), inf(m), math.radians(inf(my))]
            if levels > 1:
                rule[levels - 1, :2] = inf(f)
            out.append(rule)
        return np.unique(np.array(out), axis=0)  # fewer levels: duplicate rules collapse

    def scales(self) -> AccuracyScales:
        """The accuracy score's scales."""
        return AccuracyScales(self.rms_scale_m, self.lateral_scale_m, self.yaw_scale_deg)


class CalibrationConfig(StrictModel):
    """The covariance calibration after training."""

    frames: int = Field(300, ge=0)  # pairs localized for the fit (0: skip)
    method: Literal["mean", "median", "quantile", "spread"] = "spread"  # see calibration.py
    segment: Literal["training", "validation"] = "training"  # where the pairs come from: the
    # training segment or the margin strip before the held-out segment (never trained on)
    data_dir: str | None = None  # a calibration data set of its own (another town, never trained
    # on): when given, the pairs come from its whole route and ``segment`` is not used
    spacing_m: float = Field(1.0, gt=0.0)  # m between cached online frames of the validation strip
    seed_offset: int = 1_000_003  # pairs drawn from seed + this (not the training stream)
    na_search: NaSearchConfig = NaSearchConfig()  # N/A limits chosen on frames never trained on


class TrainConfig(StrictModel):
    """``da4ad train`` settings (configs/visual_meas/train.yaml documents every key)."""

    seed: int = 0  # pairs, keypoints and augmentation derive from it
    iterations: int = Field(6000, ge=1)
    batch_size: int = Field(1, ge=1)  # pairs per iteration
    data: DataConfig = DataConfig()
    sampler: SamplerConfig = SamplerConfig()
    optim: OptimConfig = OptimConfig()
    loss: LossConfig = LossConfig()
    lfe: dict[str, Any] = {}  # overrides of model.default_conf
    wfm: dict[str, Any] = {}  # overrides of matching.default_conf (levels, cost_gain, ...)
    marginalization: Literal["weighted", "reduce"] = "weighted"  # training: the paper's weighted average
    init_weights: str | None = None  # start from these weights (fine-tuning) instead of scratch
    checkpoint_every: int = Field(250, ge=1)  # iterations
    log_every: int = Field(10, ge=1)  # iterations between CSV rows (averages over the interval)
    num_threads: int = Field(2, ge=1)  # torch CPU threads
    device: str = "cpu"  # "cpu", "cuda" or "auto" (GPU when present)
    precision: Literal["float32", "bfloat16"] = "float32"  # the LFE's arithmetic (model.LFE.forward)
    calibration: CalibrationConfig = CalibrationConfig()
    mapping: MappingConfig = MappingConfig(sift=False)  # the calibration map (as build-map, no SIFT)


def load_train_config(path: str | Path | None = None, overrides: dict | None = None) -> TrainConfig:
    """The packaged configs/visual_meas/train.yaml or a user file, with overrides on top."""
    return load_config(TrainConfig, path or packaged_config("visual_meas/train.yaml"), overrides)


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
    wfm_conf = dict(conf.wfm)
    if "levels" in wfm_conf:
        wfm_conf["levels"] = tuple(dict(lv) for lv in wfm_conf["levels"])
    return LFE(dict(conf.lfe)), WFM(wfm_conf)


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
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, LOG_FIELDS)
        w.writeheader()
        w.writerows(rows)


# ---- the stage --------------------------------------------------------------------------------------

def main(conf: TrainConfig, data_dir: str | Path, out: str | Path, work_dir: str | Path | None = None,
         resume: bool = False, command: str = "", progress: bool = True,
         extra_data: list[str | Path] | tuple = ()) -> Path:
    """Train, calibrate and write the weights to ``out`` (+ its JSON). work_dir (default:
    ``DATA_DIR/da4ad_train/<out stem>``, beside the data it derives from and never inside the
    package) holds the caches (``cache`` for data_dir, ``cache_extra_<k>`` for extra_data[k]),
    checkpoints and the CSV loss log. The calibration and the held-out record use data_dir."""
    out = Path(out)
    work = _work_dir(data_dir, out, work_dir)
    out.parent.mkdir(parents=True, exist_ok=True)
    sources = [Path(data_dir), *(Path(d) for d in extra_data)]
    cache_dirs = [work / "cache"] + [work / f"cache_extra_{k}" for k in range(len(sources) - 1)]
    if out.is_file() and not resume:
        info = read_sidecar(out)
        if info.get("train_config") == conf.model_dump(mode="json") and \
                _data_fingerprints(info) == [cache_fingerprint(d, conf.data) for d in sources]:
            log.info("%s: trained with the same config on the same data, kept", out)
            return out
    torch.set_num_threads(conf.num_threads)
    device = resolve_device(conf.device)
    resolve_precision(conf.precision, device, "precision")  # warns where bfloat16 is emulated
    t_cache = time.perf_counter()
    caches = [TrainingCache(build_cache(d, conf.data, c, progress=progress)) for d, c in zip(sources, cache_dirs)]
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
        calib = calibration_record(lfe, wfm, data_dir, conf, work, device, progress)
    cal_s = time.perf_counter() - t_cal

    meta = cache.meta
    sidecar = {
        "format": "da4ad-network-1",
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
    return _write_weights(tmp_weights, out, sidecar, command)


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


def _work_dir(data_dir: str | Path, out: Path, work_dir: str | Path | None) -> Path:
    """The work folder (created): ``work_dir``, default DATA_DIR/da4ad_train/<out stem>."""
    work = Path(work_dir) if work_dir is not None else Path(data_dir) / "da4ad_train" / out.stem
    work.mkdir(parents=True, exist_ok=True)
    return work


def _write_weights(src: Path | None, out: Path, sidecar: dict[str, Any], command: str) -> Path:
    """``src`` copied to ``out`` (None: ``out`` is kept) and the weights' JSON, committed as one
    set (da4ad.io.outputs.OutputSet): a kill or a failure never pairs new weights with an old
    JSON, and a second run writing the same weights is refused."""
    with OutputSet(out.parent, label=out.name, manifest=False, command=command or None) as outputs:
        if src is not None:
            outputs.copy(src, out.name)
        write_sidecar(out, sidecar, outputs)
    return out


def calibration_record(lfe: LFE, wfm: WFM, data_dir: str | Path, conf: TrainConfig, work: Path,
                       device: torch.device, progress: bool = True) -> dict[str, Any]:
    """Build (or keep) the cache of ``calibration.segment`` (or of the whole route of
    ``calibration.data_dir``), choose the N/A limits there when its frames were never trained on
    (``calibration.na_search``), fit on the frames they accept, and return the sidecar's
    ``calibration`` entry (factor, spread model, N/A limits, the frames' errors and N/A
    statistics). With calibration data and the spread method the model's shape comes from
    ``calibration.segment`` and its factor from the calibration data (:func:`~.calibration.rescale`)."""
    c = conf.calibration

    def samples(segment: str) -> tuple[TrainingCache, np.ndarray, np.ndarray, np.ndarray]:
        if segment == "training":
            cache_dir = work / "cache"
            build_cache(data_dir, conf.data, cache_dir, progress=progress)
        else:
            own = segment == "all"  # the calibration data set: its own trials, whatever data.trials says
            cache_dir = work / ("calibration_data_cache" if own else "calibration_cache")
            build_cache(c.data_dir if own else data_dir,
                        conf.data.model_copy(update={"trials": None}) if own else conf.data,
                        cache_dir, progress=progress, segment=segment, online_spacing_m=c.spacing_m)
        cache = TrainingCache(cache_dir)
        return (cache, *calibration_samples(lfe, wfm, cache, conf, work, device, progress))

    segment = "all" if c.data_dir is not None else c.segment
    cache, err, covs, stds = samples(segment)
    limits, search = _configured_na_limits(len(wfm.levels)), None
    if segment != "training" and c.na_search.enabled:  # frames never trained on choose the limits
        chosen, search = choose_na_limits(err, stds, c.na_search, limits)
        search["applied"] = c.na_search.apply
        limits = chosen if c.na_search.apply else limits
    ok = _accepted(stds, limits)
    stats = segment_statistics(err, stds, ok)
    log.info("calibration frames (%s): %s", cache.meta.get("segment", "training"), stats)
    extra: dict[str, Any] = {} if search is None else {"na_search": search}
    if segment == "all" and c.method == "spread":
        _, shape_err, shape_covs, shape_stds = samples(c.segment)
        shape_ok = _accepted(shape_stds, limits)
        shape = calibrate(*_fit_frames(shape_err, shape_covs, shape_ok), "spread")
        cal = rescale(*_fit_frames(err, covs, ok), shape.spread)
        extra["spread_shape"] = {"segment": c.segment, "samples": shape.samples, "factor": shape.factor,
                                 "nees_before": shape.before.as_dict(),
                                 "segment_errors": segment_statistics(shape_err, shape_stds, shape_ok)}
    else:
        cal = calibrate(*_fit_frames(err, covs, ok), c.method)
    log.info("calibration factor %.3g (%s on %d %s frames)", cal.factor, cal.method, cal.samples, segment)
    if search is not None and c.na_search.apply:  # the limits the localizer takes for these weights
        extra["na_max_std"] = limits_record(limits)
    return {**cal.as_dict(), "segment": segment, "data_dir": c.data_dir,
            "segment_m": [round(cache.meta.get("begin_m", 0.0), 1),
                          round(cache.meta.get("end_m", cache.meta["training_end_m"]), 1)],
            "segment_errors": stats, **extra}


def recalibrate(conf: TrainConfig, data_dir: str | Path, weights: str | Path, out: str | Path | None = None,
                work_dir: str | Path | None = None, command: str = "", progress: bool = True) -> Path:
    """Fit the covariance calibration of existing weights anew (``da4ad calibrate``) and write it
    into the sidecar JSON of ``out`` (default: the weights' own); the network is not changed."""
    weights = Path(weights)
    out = Path(out) if out is not None else weights
    work = _work_dir(data_dir, out, work_dir)
    torch.set_num_threads(conf.num_threads)
    device = resolve_device(conf.device)
    lfe, wfm, _ = load_network(weights, device)
    lfe.eval()
    wfm.eval()
    sidecar = read_sidecar(weights)
    t = time.perf_counter()
    calib = calibration_record(lfe, wfm, data_dir, conf, work, device, progress)
    calib["recalibrated"] = {"command": command, "seconds": round(time.perf_counter() - t, 1),
                             "previous": {k: sidecar.get("calibration", {}).get(k)
                                          for k in ("factor", "method", "segment", "na_max_std")}}
    return _write_weights(weights if out != weights else None, out, {**sidecar, "calibration": calib},
                          command)


def calibration_samples(lfe: LFE, wfm: WFM, cache: TrainingCache, conf: TrainConfig, work: Path,
                        device: torch.device, progress: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Map of the cache's map frames, the localizer (factor 1, no N/A check) on fresh pairs of its
    online frames: the errors (N, 3) (m, m, rad), uncalibrated covariances (N, 3, 3) and raw
    marginal stds per cascade level (N, levels, 3) of every frame that reached the matcher."""
    map_path = work / "calibration_map.db"
    mconf = conf.mapping.model_copy(update={"cameras": list(cache.camera_order), "sift": False})

    def frames():
        for m in range(len(cache.map_poses)):
            cams = [cache.cameras[c] for c in cache.camera_order]
            yield MapInputFrame(int(cache.meta["map"]["stamps"][m]), cache.map_poses[m],
                                [np.asarray(cache.map_images[m, k]) for k in range(len(cams))], cams,
                                [cache.candidates(m, k) for k in range(len(cams))])

    write_map(frames(), mconf, map_path, lfe, device, {"purpose": "calibration"}, progress)
    sampler = PairSampler(cache, conf.sampler.model_copy(update={"brightness": 0.0, "contrast": 0.0}),
                          tuple(sorted({int(lv["scale"]) for lv in wfm.levels})),
                          conf.seed + conf.calibration.seed_offset, conf.data.cameras)
    errors, covs, level_stds = [], [], []
    with MapDB.open(map_path) as db:
        # the packaged online settings with factor 1 and no N/A check: every frame yields its raw
        # covariance; the caller applies the N/A limits
        lconf = load_localizer_config(None, {"calibration_factor": 1.0, "device": str(device),
                                             "num_threads": conf.num_threads, "na_max_std": []})
        loc = Localizer(db, (lfe, wfm, {}), lconf)
        for i in tqdm(range(conf.calibration.frames), desc="calibrate", disable=not progress, leave=False):
            p = sampler.pair(i)
            frame = CameraFrame(0, p.camera.name, p.online, p.camera)
            vm = loc.localize([frame], p.T_world_prior)
            if "std_levels" not in vm.marginals:  # N/A before matching (no map frame, image)
                continue
            level_stds.append(vm.marginals["std_levels"])
            errors.append(offset_errors(vm.offset[None], p.truth[None])[0])
            covs.append(vm.covariance)  # factor 1: raw volume covariance + floor
    if not errors:
        raise InputError("calibration: no calibration frame reached the matcher")
    return np.array(errors), np.array(covs), np.array(level_stds)


def _configured_na_limits(levels: int) -> list[np.ndarray]:
    """The packaged localizer config's N/A limits (its null: DEFAULT_NA_MAX_STD) as (3,) arrays;
    the JSON of the weights being calibrated is not consulted (its limits are what is chosen)."""
    limits, _ = resolve_na_limits(load_localizer_config().na_max_std, {}, levels)
    return [np.array(lim.values()) for lim in limits]


def _accepted(stds: np.ndarray, limits: list[np.ndarray]) -> np.ndarray:
    """(N,) bool: the frames whose stds (N, levels, 3) pass the N/A limits."""
    return ~over_limits(stds, limits).any(axis=(-2, -1))


def choose_na_limits(errors: np.ndarray, stds: np.ndarray, search: NaSearchConfig,
                     configured: list[np.ndarray]) -> tuple[list[np.ndarray], dict[str, Any]]:
    """Score the search's grid on the frames (errors (N, 3), stds (N, levels, 3)) and return the
    chosen limits, one (3,) per level (the configured ones, padded, when no candidate keeps as
    many frames, at least max(10, 10 %) of them, and is more accurate), with a record for the
    JSON: the configured and the chosen rule's figures and the most accurate candidates."""
    levels = stds.shape[1]
    base = np.full((1, levels, 3), math.inf)
    for li, lim in enumerate(configured):
        base[0, li] = lim
    rules = np.concatenate([base, search.rules(levels)])  # 0: the configured rule
    rows = na_rule_rows(errors, stds, rules)
    scales = search.scales()
    floor = max(rows[0]["available_pct"] - search.availability_slack_pct,
                100.0 * max(10, 0.1 * len(errors)) / max(len(errors), 1))  # too few frames: no fit either

    def entry(i: int) -> dict[str, Any]:
        return {"na_max_std": limits_record(list(rules[i])), "score": scales.score(rows[i]), **rows[i]}

    ranked = rank_na_rules(rows, scales, floor)  # the configured rule (0) wins ties
    if not ranked:
        log.warning("N/A search: no rule keeps %.0f %% of the %d calibration frames; keeping the configured "
                    "limits", floor, len(errors))
    pick = ranked[0] if ranked else 0
    kept = [i for i in ranked if i != 0]
    record = {"frames": int(len(errors)), "candidates": int(len(rules) - 1), "min_available_pct": floor,
              "scales": {"rms_m": search.rms_scale_m, "lateral_rms_m": search.lateral_scale_m,
                         "yaw_rms_deg": search.yaw_scale_deg},
              "configured": entry(0), "chosen": entry(pick), "best": [entry(i) for i in kept[:12]]}
    log.info("N/A search: %s", record["chosen"])
    # every level kept (null: unchecked), so the localizer checks exactly what was scored here
    return list(rules[pick]), record


def limits_record(limits: list[np.ndarray]) -> list[dict[str, float | None]]:
    """JSON form of per-level limits (m, m, rad; inf: unchecked) as StdLimit fields (m, m, deg;
    null: unchecked), to 6 significant digits."""
    def val(v: float, deg: bool = False) -> float | None:
        return float(f"{math.degrees(v) if deg else v:.6g}") if math.isfinite(v) else None
    return [{"x_m": val(lim[0]), "y_m": val(lim[1]), "yaw_deg": val(lim[2], True)} for lim in limits]


def segment_statistics(err: np.ndarray, stds: np.ndarray, ok: np.ndarray) -> dict[str, Any]:
    """Availability and errors of calibration frames (errors (N, 3), stds (N, levels, 3), ok (N,)
    the frames the N/A limits accept), with the quantiles of each level's std."""
    return {"frames": len(ok), "available_pct": float(100 * ok.mean()),
            "rms_x_m": _rms(err[ok, 0]), "rms_y_m": _rms(err[ok, 1]), "rms_yaw_deg": math.degrees(_rms(err[ok, 2])),
            "rms_x_all_m": _rms(err[:, 0]), "rms_y_all_m": _rms(err[:, 1]),
            "rms_yaw_all_deg": math.degrees(_rms(err[:, 2])),
            # quantiles (50, 90, 99 %) of each level's marginal std (m, m, deg): where the N/A
            # limits sit in the distribution
            "std_quantiles": {f"level{li}": {q: [float(v) for v in np.quantile(
                stds[:, li] * [1.0, 1.0, 180.0 / np.pi], float(q) / 100, axis=0)]
                for q in ("50", "90", "99")} for li in range(stds.shape[1])}}


def _fit_frames(err: np.ndarray, covs: np.ndarray, ok: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The frames the fit uses: those the N/A limits accept (all, with a warning, when too few)."""
    if ok.sum() < max(10, 0.1 * len(ok)):
        log.warning("calibration: only %d of %d frames pass the N/A check; fitting on all of them",
                    int(ok.sum()), len(ok))
        return err, covs
    return err[ok], covs[ok]


def _rms(v: np.ndarray) -> float:
    """Root mean square; NaN for no values."""
    return float(np.sqrt(np.mean(v ** 2))) if len(v) else math.nan
