"""Training on several processes: torch.distributed data parallelism for ``da4ad train``.

Two launchers, one training loop (:func:`~.train.main`):

- ``da4ad train --nproc N``: :func:`spawn` starts N processes on this machine
  (``torch.multiprocessing``, start method ``spawn``), which meet through a file store in a
  temporary folder (no port to pick);
- ``torchrun --nproc-per-node N -m da4ad.cli train ...`` (or several nodes): each process finds
  ``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK`` and the rendezvous (``MASTER_ADDR``/``MASTER_PORT``) in
  its environment (:func:`torchrun_env`) and joins through ``env://``.

Backend: gloo on the CPU, NCCL on CUDA (one GPU per process, ``cuda:LOCAL_RANK``).

What makes N processes train exactly what one process trains with the same global batch:

- the batch is split, not replicated: process r draws the samples :func:`~.dataset.batch_shard`
  gives it (contiguous, sizes differing by at most one) of the global batch of ``batch_size``
  pairs; a pair is a pure function of (seed, iteration, sample), augmentation and keypoint
  selection included, so the shards together are the one-process batch;
- each process's loss is weighted by ``n_r * N / batch_size`` (:func:`loss_weight`) before the
  backward pass, so DistributedDataParallel's average of the gradients is the gradient of the
  global batch mean, even with unequal shards;
- batch normalization (the LFE's default ``norm: batch``) takes its statistics over the whole
  global batch: :func:`sync_batch_norm` turns every BatchNorm2d into torch's SyncBatchNorm on
  CUDA and into :class:`DistributedBatchNorm2d` on the CPU (torch's SyncBatchNorm refuses CPU
  tensors); both give the one-process statistics and running averages, and their gradients
  flow through the all-reduce. The model has no dropout and draws nothing from torch's RNG
  while training;
- the gradients are all-reduced by DDP before clipping, so every process clips and steps with
  the same gradient: the weights stay identical on every process.

Process 0 alone writes (checkpoints, the loss log, the weights and their JSON), shows the
progress bar and calibrates; the others stop after the last iteration. A failing process takes
the others down: :func:`spawn` terminates them and raises one line naming the process and its
error; Ctrl-C (or SIGTERM to the launcher) interrupts every process, whose outputs stay as the
last checkpoint committed them.
"""

from __future__ import annotations

import datetime
import inspect
import json
import logging
import os
import shutil
import signal
import socket
import sys
import tempfile
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, TypeVar, cast

import torch
import torch.distributed as dist
from torch import nn

from da4ad.io import errors as errors_module
from da4ad.io.errors import Da4adError, InputError

log = logging.getLogger(__name__)

Launcher = Literal["single", "spawn", "torchrun"]
M = TypeVar("M", bound=nn.Module)
TIMEOUT = datetime.timedelta(minutes=60)  # a collective waiting longer fails (cache building is inside one)
STOP_GRACE_S = 20.0  # s, an interrupted or failed run's processes get this long to stop before SIGKILL


@dataclass(frozen=True)
class Ranks:
    """This process's place among the training processes (the one-process run: rank 0 of 1)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    backend: str | None = None  # "gloo" or "nccl"; None for one process
    launcher: Launcher = "single"

    @property
    def main(self) -> bool:
        """Whether this process writes the outputs (rank 0)."""
        return self.rank == 0

    @property
    def active(self) -> bool:
        """Whether there is more than one process (collectives needed)."""
        return self.world_size > 1

    def record(self, threads: int) -> dict[str, Any]:
        """What the weights' JSON records of the run's processes."""
        return {"nproc": self.world_size, "backend": self.backend, "launcher": self.launcher,
                "threads_per_process": threads}


SINGLE = Ranks()


def backend_for(device: torch.device) -> str:
    """gloo on the CPU, NCCL on CUDA."""
    return "nccl" if device.type == "cuda" else "gloo"


def torchrun_env() -> tuple[int, int, int] | None:
    """(rank, world_size, local_rank) when launched by torchrun (its environment), else None."""
    if "RANK" not in os.environ or "WORLD_SIZE" not in os.environ:
        return None
    try:
        rank, world = int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"])
        local = int(os.environ.get("LOCAL_RANK", rank))
    except ValueError:
        raise InputError(f"RANK={os.environ['RANK']!r} / WORLD_SIZE={os.environ['WORLD_SIZE']!r} / "
                         f"LOCAL_RANK={os.environ.get('LOCAL_RANK')!r}: the torchrun environment must "
                         "hold integers") from None
    if world < 1 or not 0 <= rank < world:
        raise InputError(f"RANK={rank}, WORLD_SIZE={world}: the torchrun environment is inconsistent")
    return rank, world, local


def check_nproc(nproc: int, batch_size: int) -> None:
    """Every process needs at least one pair of the global batch: 1 <= nproc <= batch_size."""
    if nproc < 1:
        raise InputError(f"--nproc {nproc}: at least one process")
    if nproc > batch_size:
        raise InputError(f"--nproc {nproc} exceeds batch_size {batch_size}: every process computes at least "
                         "one pair of the global batch (raise batch_size in the training config)")


def threads_per_process(num_threads: int, world_size: int) -> int:
    """The torch CPU threads of one process: the config's num_threads shared out (at least 1)."""
    return max(1, int(num_threads) // max(1, int(world_size)))


def process_device(device: torch.device, ranks: Ranks) -> torch.device:
    """The device of this process: ``cuda:LOCAL_RANK`` for CUDA (one GPU each), else ``device``."""
    if device.type != "cuda" or not ranks.active:
        return device
    if torch.cuda.device_count() <= ranks.local_rank:
        raise InputError(f"device cuda: process {ranks.rank} needs GPU {ranks.local_rank}, this machine has "
                         f"{torch.cuda.device_count()}")
    torch.cuda.set_device(ranks.local_rank)
    return torch.device("cuda", ranks.local_rank)


def init(rank: int, world_size: int, device: torch.device, init_method: str, launcher: Launcher,
         local_rank: int | None = None) -> Ranks:
    """Join the process group (gloo or NCCL by ``device``) and return this process's Ranks."""
    backend = backend_for(device)
    ranks = Ranks(rank, world_size, rank if local_rank is None else local_rank, backend, launcher)
    if backend == "nccl":
        process_device(device, ranks)
    dist.init_process_group(backend, init_method=init_method, rank=rank, world_size=world_size,
                            timeout=TIMEOUT)
    return ranks


def finish(ranks: Ranks) -> None:
    """Leave the process group (no-op for one process)."""
    if ranks.active and dist.is_initialized():
        dist.destroy_process_group()


def barrier(ranks: Ranks) -> None:
    """Wait for every process (no-op for one process)."""
    if ranks.active:
        dist.barrier()


def loss_weight(shard_size: int, batch_size: int, ranks: Ranks) -> float:
    """The factor of this process's (shard-mean) loss that makes DDP's averaged gradient the
    gradient of the global batch mean: n_r * N / B (1 for one process)."""
    return shard_size * ranks.world_size / batch_size


def global_means(values: dict[str, float], shard_size: int, batch_size: int, ranks: Ranks,
                 device: torch.device) -> dict[str, float]:
    """Batch means over the global batch from each process's shard means (same keys everywhere)."""
    if not ranks.active:
        return dict(values)
    keys = sorted(values)
    t = torch.tensor([values[k] * shard_size for k in keys], dtype=torch.float64, device=device)
    dist.all_reduce(t)
    return {k: float(v) / batch_size for k, v in zip(keys, t.tolist())}


# ---- batch normalization over the global batch ----------------------------------------------------

class _AllReduceSum(torch.autograd.Function):
    """Sum over the processes with its gradient: the backward pass sums the gradients likewise
    (every process's loss depends on every process's input)."""

    @staticmethod
    def forward(ctx: Any, tensor: torch.Tensor, group: Any) -> torch.Tensor:
        ctx.group = group
        out = tensor.clone(memory_format=torch.contiguous_format)
        dist.all_reduce(out, group=group)
        return out

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor, None]:
        out = grad.clone(memory_format=torch.contiguous_format)
        dist.all_reduce(out, group=ctx.group)
        return out, None


def all_reduce_sum(tensor: torch.Tensor, group: Any = None) -> torch.Tensor:
    """The sum of ``tensor`` over the processes of ``group`` (default: all), differentiable."""
    out = _AllReduceSum.apply(tensor, group)
    assert isinstance(out, torch.Tensor)
    return out


class DistributedBatchNorm2d(nn.BatchNorm2d):
    """BatchNorm2d whose training statistics cover every process's batch (gloo, the CPU).

    One differentiable all-reduce per call carries (count, sum, sum of squares) in float64, each
    process's part computed about its own mean (accurate in float32); the backward pass
    all-reduces their gradients, so the gradient is that of the global batch. Running averages
    follow BatchNorm2d (momentum, unbiased variance), so they equal the one-process ones. In eval
    mode, or without a process group, it is BatchNorm2d. State dict keys are BatchNorm2d's.
    """

    def __init__(self, *args: Any, process_group: Any = None, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.process_group = process_group

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, C, H, W) -> (B, C, H, W)."""
        if not (self.training and dist.is_available() and dist.is_initialized()
                and dist.get_world_size(self.process_group) > 1):
            return super().forward(x)
        xf = x.float()
        n = xf.numel() // xf.shape[1]
        local_mean = xf.mean(dim=(0, 2, 3))
        local_m2 = (xf - local_mean.view(1, -1, 1, 1)).square().sum(dim=(0, 2, 3))
        m64 = local_mean.double()  # the sums of squares combine in float64 (mean^2 may dwarf the variance)
        part = torch.cat([m64.new_full((1,), float(n)), n * m64, local_m2.double() + n * m64.square()])
        total = all_reduce_sum(part, self.process_group)
        count = total[0]
        mean = total[1:1 + xf.shape[1]] / count
        var = (total[1 + xf.shape[1]:] / count - mean.square()).clamp_min(0.0)
        y = (xf - mean.float().view(1, -1, 1, 1)) * torch.rsqrt(var.float() + self.eps).view(1, -1, 1, 1)
        if self.affine:
            y = y * self.weight.view(1, -1, 1, 1) + self.bias.view(1, -1, 1, 1)
        if self.track_running_stats and self.running_mean is not None and self.running_var is not None:
            with torch.no_grad():
                assert self.num_batches_tracked is not None
                self.num_batches_tracked.add_(1)
                factor = (1.0 / float(self.num_batches_tracked) if self.momentum is None
                          else float(self.momentum))
                unbiased = var * (count / (count - 1.0)) if float(count) > 1 else var
                self.running_mean.mul_(1.0 - factor).add_(factor * mean.to(self.running_mean.dtype))
                self.running_var.mul_(1.0 - factor).add_(factor * unbiased.to(self.running_var.dtype))
        return y.to(x.dtype)


def sync_batch_norm(module: M, device: torch.device, ranks: Ranks) -> M:
    """``module`` with every BatchNorm2d taking its statistics over all processes (unchanged for
    one process): torch's SyncBatchNorm on CUDA, :class:`DistributedBatchNorm2d` on the CPU (its
    own process group, apart from DDP's gradient all-reduces). Parameters and buffers are kept."""
    if not ranks.active:
        return module
    if device.type == "cuda":
        return cast(M, nn.SyncBatchNorm.convert_sync_batchnorm(module))
    group = dist.new_group(backend="gloo")
    return cast(M, _replace_batch_norm(module, group))


def _replace_batch_norm(module: nn.Module, group: Any) -> nn.Module:
    if isinstance(module, nn.BatchNorm2d) and not isinstance(module, DistributedBatchNorm2d):
        new = DistributedBatchNorm2d(module.num_features, module.eps, module.momentum, module.affine,
                                     module.track_running_stats, process_group=group)
        new.load_state_dict(module.state_dict())
        new.train(module.training)
        return new.to(next((t.device for t in module.state_dict().values()), torch.device("cpu")))
    for name, child in module.named_children():
        setattr(module, name, _replace_batch_norm(child, group))
    return module


def plain_batch_norm(module: M) -> M:
    """``module`` with every synchronized batch norm back to a plain BatchNorm2d (same state), for
    what follows training on one process (calibration, saving)."""
    if isinstance(module, (DistributedBatchNorm2d, nn.SyncBatchNorm)):
        new = nn.BatchNorm2d(module.num_features, module.eps, module.momentum, module.affine,
                             module.track_running_stats)
        new.load_state_dict(module.state_dict())
        new.train(module.training)
        return cast(M, new.to(next((t.device for t in module.state_dict().values()), torch.device("cpu"))))
    for name, child in module.named_children():
        setattr(module, name, plain_batch_norm(child))
    return module


def data_parallel(module: nn.Module, ranks: Ranks) -> nn.Module:
    """DistributedDataParallel around ``module`` (itself for one process). Inputs are not moved
    (they are built on the process's device); buffers are not broadcast: synchronized batch norm
    keeps them equal on every process."""
    if not ranks.active:
        return module
    ddp = nn.parallel.DistributedDataParallel
    if "forward_sync_buffers" in inspect.signature(ddp).parameters:  # torch >= 2.13's name
        return ddp(module, device_ids=None, forward_sync_buffers=False)
    return ddp(module, device_ids=None, broadcast_buffers=False)


# ---- the --nproc launcher -------------------------------------------------------------------------

def spawn(fn: Callable[..., Any], nproc: int, args: tuple[Any, ...], log_level: int = logging.INFO) -> None:
    """Run ``fn(rank, nproc, init_method, *args)`` in ``nproc`` new processes of this machine
    (start method spawn); ``fn`` joins the process group itself (:func:`init` with that
    ``init_method``: a file store in a temporary folder). Returns when all have finished.

    A process that raises takes the others down (terminated after ``STOP_GRACE_S``); its error
    comes back as one line of the same Da4adError type (``process R of N: ...``; another
    exception: a Da4adError naming its type, with its traceback logged at debug level). Ctrl-C
    here or in the processes: every process is interrupted, then KeyboardInterrupt is raised."""
    folder = Path(tempfile.mkdtemp(prefix="da4ad-ddp-"))
    os.environ.setdefault("GLOO_SOCKET_IFNAME", _loopback_interface())  # one machine: loopback
    context = torch.multiprocessing.start_processes(
        _entry, args=(fn, nproc, str(folder), args, log_level), nprocs=nproc, join=False, start_method="spawn")
    try:
        while not context.join(grace_period=STOP_GRACE_S):
            pass
    except KeyboardInterrupt:
        _stop(context.processes)
        raise
    except (torch.multiprocessing.ProcessRaisedException, torch.multiprocessing.ProcessExitedException) as err:
        raise _rank_error(folder, nproc, err) from None
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def _loopback_interface() -> str:
    """The name of the loopback network interface ("lo" on Linux)."""
    try:
        names = [name for _, name in socket.if_nameindex()]
    except OSError:
        return "lo"
    return next((n for n in names if n.startswith("lo")), "lo")


def _entry(rank: int, fn: Callable[..., Any], nproc: int, folder: str, args: tuple[Any, ...],
           log_level: int) -> None:
    """One spawned process: logging as the launcher's, then ``fn``; errors recorded for the
    launcher (a Da4adError by type and message, any other with its traceback)."""
    logging.basicConfig(level=log_level, format=f"%(levelname)s %(name)s [{rank}]: %(message)s")
    try:
        fn(rank, nproc, f"file://{folder}/store", *args)
    except KeyboardInterrupt:
        sys.exit(130)
    except Da4adError as err:
        _write_error(folder, rank, type(err).__name__, str(err), "")
        sys.exit(2)
    except Exception as err:  # noqa: BLE001 - reported to the launcher, which raises it as one line
        _write_error(folder, rank, type(err).__name__, str(err).splitlines()[0] if str(err) else "",
                     traceback.format_exc())
        sys.exit(1)


def _write_error(folder: str, rank: int, kind: str, message: str, trace: str) -> None:
    path = Path(folder) / f"error_{rank}.json"
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps({"type": kind, "message": message, "traceback": trace}))
    os.replace(tmp, path)


def _rank_error(folder: Path, nproc: int, err: Exception) -> Da4adError:
    """The one-line error of a failed run: the first process that recorded a Da4adError, else the
    first that recorded any error, else how the failing process ended."""
    records = []
    for path in sorted(folder.glob("error_*.json"), key=lambda p: p.stat().st_mtime_ns):
        try:
            records.append((int(path.stem.split("_")[1]), json.loads(path.read_text())))
        except (OSError, ValueError):
            continue
    ours = [r for r in records if hasattr(errors_module, r[1].get("type", ""))]
    if not (ours or records):
        index = getattr(err, "error_index", "?")
        return Da4adError(f"training process {index} of {nproc} ended without an error message ({err})")
    rank, rec = (ours or records)[0]
    kind = getattr(errors_module, rec["type"], None)
    if isinstance(kind, type) and issubclass(kind, Da4adError):
        return kind(f"process {rank} of {nproc}: {rec['message']}")
    log.debug("process %s of %d:\n%s", rank, nproc, rec.get("traceback", ""))
    return Da4adError(f"training process {rank} of {nproc} failed: {rec['type']}: {rec['message']} "
                      "(run with -v for its traceback)")


def _stop(processes: list[Any]) -> None:
    """Interrupt every live process (SIGINT), wait up to STOP_GRACE_S, then kill what is left."""
    for p in processes:
        if p.is_alive() and p.pid is not None:
            try:
                os.kill(p.pid, signal.SIGINT)
            except ProcessLookupError:
                pass
    for p in processes:
        p.join(STOP_GRACE_S)
    for p in processes:
        if p.is_alive():
            p.kill()
            p.join()


__all__ = ["DistributedBatchNorm2d", "Ranks", "SINGLE", "backend_for", "barrier", "check_nproc", "data_parallel",
           "finish", "global_means", "init", "loss_weight", "plain_batch_norm", "process_device", "spawn",
           "sync_batch_norm", "threads_per_process", "torchrun_env"]
