"""The training's loss log is committed with each checkpoint, as one set: at any moment (so
after a kill) the work folder's loss_log.csv holds exactly the rows up to the checkpoint's
iteration, and a resume continues both to what an uninterrupted run writes."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import textwrap

import pytest

import da4ad.visual_meas.train as train_mod
from da4ad.visual_meas.config import load_train_config


def _conf(iterations: int = 5):
    return load_train_config(None, {
        "iterations": iterations, "checkpoint_every": 2, "log_every": 1,
        "data": {"map_spacing_m": 1.0, "online_spacing_m": 1.0,
                 "split": {"held_out_fraction": 0.1, "held_out_margin_m": 0.0}},
        "sampler": {"keypoints_per_scale": 16, "num_candidates": 256, "prior_range_m": 1.0},
        "lfe": {"encoder_channels": [8, 8, 16, 16], "decoder_channels": 16, "head_channels": 8},
        "calibration": {"frames": 0}})


def _rows(work) -> list[dict[str, str]]:
    with open(work / "loss_log.csv", newline="") as f:
        return list(csv.DictReader(f))


def _on_disk(work) -> tuple[int, list[int]]:
    ck = json.loads((work / "checkpoint.json").read_text())["iteration"] if (work / "checkpoint.json").exists() else 0
    rows = [int(r["iteration"]) for r in _rows(work)] if (work / "loss_log.csv").exists() else []
    return ck, rows


def test_log_matches_the_checkpoint_at_every_step_and_after_resume(sim_data, tmp_path, monkeypatch) -> None:
    conf = _conf()
    full = train_mod.main(conf, sim_data, tmp_path / "a" / "w.safetensors", tmp_path / "a" / "work", progress=False)
    assert [int(r["iteration"]) for r in _rows(tmp_path / "a" / "work")] == [1, 2, 3, 4, 5]

    work = tmp_path / "b" / "work"
    work.mkdir(parents=True)
    (work / "cache").symlink_to(tmp_path / "a" / "work" / "cache")
    real_step, seen = train_mod.training_step, []

    def checked(*args, **kwargs):
        ck, rows = _on_disk(work)  # what a kill at this moment would leave
        seen.append((ck, rows))
        assert rows == list(range(1, ck + 1))
        if len(seen) == 4:  # iteration 4: rows 1-3 computed, checkpoint 2 on disk
            raise KeyboardInterrupt
        return real_step(*args, **kwargs)

    monkeypatch.setattr(train_mod, "training_step", checked)
    with pytest.raises(KeyboardInterrupt):
        train_mod.main(conf, sim_data, tmp_path / "b" / "w.safetensors", work, progress=False)
    assert seen == [(0, []), (0, []), (2, [1, 2]), (2, [1, 2])]
    assert _on_disk(work) == (2, [1, 2])
    assert not [p for p in os.listdir(work) if p.endswith(".partial")]
    monkeypatch.setattr(train_mod, "training_step", real_step)
    train_mod.main(conf, sim_data, tmp_path / "b" / "w.safetensors", work, resume=True, progress=False)
    a, b = _rows(tmp_path / "a" / "work"), _rows(work)
    assert [r["iteration"] for r in b] == [r["iteration"] for r in a]
    assert [r["total"] for r in b] == [r["total"] for r in a]  # the same losses, written the same way
    assert json.loads((work / "checkpoint.json").read_text())["log_rows"] == 5
    assert full.is_file()


def test_sigkill_leaves_the_log_of_the_checkpoint(sim_data, tmp_path) -> None:
    """A real SIGKILL during iteration 4 (after checkpoint 2): the folder holds checkpoint 2 and
    rows 1-2, whole; --resume then completes the log."""
    conf = _conf()
    work = tmp_path / "work"
    script = textwrap.dedent(f"""
        import os, signal, sys
        import da4ad.visual_meas.train as t
        from da4ad.visual_meas.config import TrainConfig
        conf = TrainConfig.model_validate_json({conf.model_dump_json()!r})
        real, calls = t.training_step, []
        def step(*a, **k):
            calls.append(1)
            if len(calls) == 4:
                os.kill(os.getpid(), signal.SIGKILL)
            return real(*a, **k)
        t.training_step = step
        t.main(conf, {str(sim_data)!r}, {str(tmp_path / 'w.safetensors')!r}, {str(work)!r}, progress=False)
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]
    assert _on_disk(work) == (2, [1, 2])
    assert all(r["total"] for r in _rows(work))
    train_mod.main(conf, sim_data, tmp_path / "w.safetensors", work, resume=True, progress=False)
    assert _on_disk(work) == (5, [1, 2, 3, 4, 5])
