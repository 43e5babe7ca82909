"""Process functions of the DDP tests (importable by the spawned processes): one batch's
gradients and batch-norm statistics through the training code's own DDP wrapping."""

from __future__ import annotations

from pathlib import Path

import torch
from safetensors.torch import save_file
from torch import nn

from da4ad.visual_meas.config import TrainConfig
from da4ad.visual_meas.dataset import PairSampler, TrainingCache, batch_shard
from da4ad.visual_meas.distributed import SINGLE, Ranks, data_parallel, finish, init, loss_weight, sync_batch_norm
from da4ad.visual_meas.train import Trainee, batch_gradients, build_networks


def batch_state(conf: TrainConfig, cache_dir: str | Path, iteration: int, ranks: Ranks = SINGLE
                ) -> dict[str, torch.Tensor]:
    """Gradients (``grad.NAME``) of batch ``iteration``'s global mean loss after this process's
    shard went through :func:`~da4ad.visual_meas.train.batch_gradients`, and the batch-norm
    buffers (``buffer.NAME``) after that forward pass; the shard's losses (``loss.KEY``)."""
    torch.manual_seed(1234 + ranks.rank)  # a per-process torch RNG state: the step must not use it
    lfe, wfm = build_networks(conf)
    lfe = sync_batch_norm(lfe.train(), torch.device("cpu"), ranks)
    trainee = Trainee(lfe, wfm.train())
    model = data_parallel(trainee, ranks)
    scales = tuple(sorted({int(lv["scale"]) for lv in wfm.levels}))
    sampler = PairSampler(TrainingCache(cache_dir), conf.sampler, scales, conf.seed, conf.data.cameras)
    shard = batch_shard(conf.batch_size, ranks.rank, ranks.world_size)
    losses = batch_gradients(model, sampler.batch(iteration, shard), conf, torch.device("cpu"), ranks)
    out = {f"grad.{n}": p.grad.detach().clone() for n, p in trainee.named_parameters() if p.grad is not None}
    out.update({f"buffer.{n}": b.detach().clone() for n, b in trainee.named_buffers() if "running" in n})
    out.update({f"loss.{k}": v.detach().reshape(1).clone() for k, v in losses.items()})
    return out


def small_net_state(ranks: Ranks = SINGLE, batch_size: int = 6) -> dict[str, torch.Tensor]:
    """Gradients and running statistics of a conv - BatchNorm2d - ReLU - conv net on this
    process's shard of a fixed batch (inputs far from zero mean), through the same batch-norm
    conversion, DDP wrapping and loss weighting as training."""
    torch.manual_seed(0)
    net = nn.Sequential(nn.Conv2d(3, 6, 3, padding=1), nn.BatchNorm2d(6), nn.ReLU(inplace=True), nn.Conv2d(6, 2, 1))
    x = 3.0 + 0.5 * torch.randn(batch_size, 3, 8, 8, generator=torch.Generator().manual_seed(1))
    target = torch.randn(batch_size, 2, 8, 8, generator=torch.Generator().manual_seed(2))
    net = sync_batch_norm(net, torch.device("cpu"), ranks)
    model = data_parallel(net, ranks)
    shard = batch_shard(batch_size, ranks.rank, ranks.world_size)
    s = slice(shard.start, shard.stop)
    loss = ((model(x[s]) - target[s]) ** 2).mean() * loss_weight(len(shard), batch_size, ranks)
    loss.backward()
    out = {f"grad.{n}": p.grad.detach().clone() for n, p in net.named_parameters() if p.grad is not None}
    out.update({f"buffer.{n}": b.detach().clone() for n, b in net.named_buffers() if "running" in n})
    return out


def states(confs: dict[str, TrainConfig], cache_dir: str | Path, iteration: int, ranks: Ranks = SINGLE
           ) -> dict[str, torch.Tensor]:
    """:func:`batch_state` of each named config (keys ``NAME/...``) and :func:`small_net_state`
    (``small/...``)."""
    out = {f"small/{k}": v for k, v in small_net_state(ranks).items()}
    for name, conf in confs.items():
        out.update({f"{name}/{k}": v for k, v in batch_state(conf, cache_dir, iteration, ranks).items()})
    return out


def rank_states(rank: int, nproc: int, init_method: str, confs: dict[str, TrainConfig], cache_dir: str,
                iteration: int, out_dir: str) -> None:
    """:func:`states` in process ``rank`` of a gloo group; written to OUT_DIR/state_RANK.safetensors."""
    torch.set_num_threads(1)
    ranks = init(rank, nproc, torch.device("cpu"), init_method, "spawn")
    try:
        state = states(confs, cache_dir, iteration, ranks)
    finally:
        finish(ranks)
    save_file({k: v.contiguous() for k, v in state.items()}, str(Path(out_dir) / f"state_{rank}.safetensors"))


def rank_fails(rank: int, nproc: int, init_method: str, failing: int) -> None:
    """Process ``failing`` raises an InputError once the group is up; the others wait in a collective."""
    from da4ad.io.errors import InputError

    ranks = init(rank, nproc, torch.device("cpu"), init_method, "spawn")
    if rank == failing:
        raise InputError("cache.json: a broken cache (test)")
    torch.distributed.barrier()
    finish(ranks)
