"""Training on several processes (visual_meas/distributed.py, train.main(nproc=...)): on the CPU
with gloo, two processes give the one-process gradients of the same global batch (batch norm over
the whole batch, unequal shards weighted) and, through the real training loop, the same weights
after three optimizer steps; the shards partition the batch; --nproc is checked before any work."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

import da4ad.visual_meas.train as train_mod
from da4ad.io.errors import InputError
from da4ad.visual_meas.config import load_train_config
from da4ad.visual_meas.dataset import batch_shard, build_cache
from da4ad.visual_meas.distributed import check_nproc, spawn, threads_per_process
from da4ad.visual_meas.network import load_network, read_sidecar
from vm_ddp import rank_fails, rank_states, states

# Tolerances: the relative L2 distance ||a - b|| / ||a|| over a network's gradient (or weight)
# tensors, float32 sums taken in another order (other batch splits in the convolutions,
# per-process partial sums, then the all-reduce). With group norm the training step is well
# conditioned and two processes match one to about 1e-7. With batch norm the untrained LFE's
# gradient is not: one process summing the same two pairs in the other order already moves it
# by 5e-3 (the WFM's by 1e-6), two processes by about 1e-2 (WFM 4e-6) for batch 2 and 4e-4 for
# batch 3; unsynchronized batch norm gives 1.0 (WFM 2e-2). A small conv-BN net, well
# conditioned, checks the synchronized batch norm itself to float rounding.
EXACT_REL = 1e-5
BATCH_NORM_LFE_REL, BATCH_NORM_WFM_REL = 5e-2, 1e-4
# Weights after three Adam steps (group norm): about 3e-5 apart. Adam's first steps are near
# lr * sign(gradient), so elements whose gradient is below float rounding step either way.
WEIGHT_REL = 1e-4


def _rel(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor], prefix: str) -> float:
    keys = [k for k in a if k.startswith(prefix)]
    assert keys, prefix
    num = sum(float(((a[k].double() - b[k].double()) ** 2).sum()) for k in keys)
    den = sum(float((a[k].double() ** 2).sum()) for k in keys)
    return (num / den) ** 0.5


def _conf(batch_size: int = 3, iterations: int = 3, norm: str = "batch"):
    return load_train_config(None, {
        "iterations": iterations, "batch_size": batch_size, "checkpoint_every": 2, "log_every": 1,
        "num_threads": 2,
        "data": {"map_spacing_m": 1.0, "online_spacing_m": 1.0,
                 "split": {"held_out_fraction": 0.1, "held_out_margin_m": 0.0}},
        "sampler": {"keypoints_per_scale": 16, "num_candidates": 256, "prior_range_m": 1.0},
        "lfe": {"encoder_channels": [8, 8, 16, 16], "decoder_channels": 16, "head_channels": 8, "norm": norm},
        "optim": {"warmup": 1},
        "calibration": {"frames": 0}})


@pytest.fixture(scope="module")
def cache_dir(sim_data, tmp_path_factory) -> Path:
    return build_cache(sim_data, _conf().data, tmp_path_factory.mktemp("ddp") / "cache", progress=False)


def test_shards_partition_the_batch() -> None:
    for batch in range(1, 9):
        for world in range(1, batch + 1):
            shards = [batch_shard(batch, r, world) for r in range(world)]
            assert [i for s in shards for i in s] == list(range(batch))  # in order, each sample once
            assert max(map(len, shards)) - min(map(len, shards)) <= 1 and min(map(len, shards)) >= 1
    with pytest.raises(InputError, match="at least one sample"):
        batch_shard(2, 0, 3)
    with pytest.raises(InputError, match="exceeds batch_size 2"):
        check_nproc(3, 2)
    with pytest.raises(InputError, match="at least one process"):
        check_nproc(0, 2)
    assert threads_per_process(2, 2) == 1 and threads_per_process(8, 3) == 2 and threads_per_process(1, 4) == 1


def test_two_processes_give_the_one_process_gradients(cache_dir, tmp_path) -> None:
    """Batch 3 over 2 processes (shards of 2 and 1 pairs): the all-reduced gradients equal the
    one-process gradients of the same 3 pairs, with group norm and with batch norm (statistics
    over the global batch: running averages equal too)."""
    confs = {"group": _conf(batch_size=3, norm="group"), "batch": _conf(batch_size=3, norm="batch")}
    one = states(confs, cache_dir, iteration=1)
    spawn(rank_states, 2, (confs, str(cache_dir), 1, str(tmp_path)))
    r0, r1 = (load_file(str(tmp_path / f"state_{r}.safetensors")) for r in (0, 1))
    assert set(r0) == set(one) and sum(k.startswith("batch/grad.") for k in one) > 50
    for k in one:
        if "/grad." in k or "/buffer." in k:
            torch.testing.assert_close(r0[k], r1[k], rtol=0, atol=0, msg=k)  # every process steps alike
    for prefix in ("small/grad.", "small/buffer.", "group/grad.lfe.", "group/grad.wfm.", "batch/buffer."):
        assert _rel(one, r0, prefix) < EXACT_REL, prefix
    assert _rel(one, r0, "batch/grad.lfe.") < BATCH_NORM_LFE_REL
    assert _rel(one, r0, "batch/grad.wfm.") < BATCH_NORM_WFM_REL
    for norm in confs:
        # the shards hold different pairs (2 and 1), not replicas; weighted by their sizes, their
        # mean losses give the batch mean, which an unweighted average of the two does not
        l0, l1, l3 = (float(s[f"{norm}/loss.total"]) for s in (r0, r1, one))
        assert l0 != l1 and abs((l0 + l1) / 2 - l3) > 1e-3 * abs(l3)
        assert (2 * l0 + l1) / 3 == pytest.approx(l3, rel=2e-5)


def _weights(path: Path) -> dict[str, torch.Tensor]:
    lfe, wfm, _ = load_network(path)
    return {**{"lfe." + k: v for k, v in lfe.state_dict().items()},
            **{"wfm." + k: v for k, v in wfm.state_dict().items()}}


def test_three_steps_on_two_processes_give_the_same_weights(sim_data, cache_dir, tmp_path) -> None:
    """The real loop (sampler shards, DDP, logging, checkpoints) with group norm (well conditioned:
    see the tolerances above): two processes end where one does."""
    conf = _conf(batch_size=2, iterations=3, norm="group")
    runs = {}
    for n in (1, 2):
        work = tmp_path / f"n{n}" / "work"
        work.mkdir(parents=True)
        (work / "cache").symlink_to(cache_dir)
        runs[n] = train_mod.main(conf, sim_data, tmp_path / f"n{n}" / "w.safetensors", work, progress=False, nproc=n)
    a, b = _weights(runs[1]), _weights(runs[2])
    assert a.keys() == b.keys()
    fresh = _weights_of_fresh(conf)
    for net in ("lfe.", "wfm."):
        assert _rel(a, fresh, net) > 1e-4  # three steps moved the weights
        assert _rel(a, b, net) < WEIGHT_REL, net
    rows = {n: list(csv.DictReader(open(tmp_path / f"n{n}" / "work" / "loss_log.csv"))) for n in (1, 2)}
    assert [int(r["iteration"]) for r in rows[2]] == [1, 2, 3]
    for r1, r2 in zip(rows[1], rows[2]):  # the logged losses are global-batch means in both
        assert float(r2["total"]) == pytest.approx(float(r1["total"]), rel=2e-5)
    info = read_sidecar(runs[2])["training"]
    assert info["processes"] == {"nproc": 2, "backend": "gloo", "launcher": "spawn", "threads_per_process": 1}
    assert info["finished"] and read_sidecar(runs[1])["training"]["processes"]["nproc"] == 1
    ck = json.loads((tmp_path / "n2" / "work" / "checkpoint.json").read_text())
    assert ck["iteration"] == 3 and ck["log_rows"] == 3


def _weights_of_fresh(conf) -> dict[str, torch.Tensor]:
    lfe, wfm = train_mod.build_networks(conf)
    return {**{"lfe." + k: v for k, v in lfe.state_dict().items()},
            **{"wfm." + k: v for k, v in wfm.state_dict().items()}}


def test_a_failing_process_is_one_line_of_its_error() -> None:
    with pytest.raises(InputError, match=r"^process 1 of 2: cache.json: a broken cache \(test\)$"):
        spawn(rank_fails, 2, (1,))


def test_cli_nproc_is_checked_before_any_work(sim_data, tmp_path) -> None:
    def cli(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "da4ad.cli", "train", str(sim_data), "--out",
                               str(tmp_path / "out" / "w.safetensors"), "--work-dir", str(tmp_path / "work"), *args],
                              capture_output=True, text=True, timeout=120)

    bad = cli("--nproc", "0")
    assert bad.returncode == 2 and "--nproc: expected an integer >= 1, got '0'" in bad.stderr
    config = tmp_path / "train.yaml"
    config.write_text("batch_size: 2\n")
    over = cli("--nproc", "3", "--config", str(config))
    assert over.returncode == 2
    assert over.stderr.strip().splitlines() == ["da4ad: error: --nproc 3 exceeds batch_size 2: every process computes "
                                                "at least one pair of the global batch (raise batch_size in the "
                                                "training config)"]
    assert not (tmp_path / "work").exists() and not (tmp_path / "out").exists()


def test_nproc_under_torchrun_must_match(sim_data, tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("RANK", "0")
    monkeypatch.setenv("WORLD_SIZE", "2")
    with pytest.raises(InputError, match="torchrun started 2 processes"):
        train_mod.main(_conf(batch_size=2), sim_data, tmp_path / "w.safetensors", tmp_path / "work", nproc=3)
    assert not (tmp_path / "work").exists()
