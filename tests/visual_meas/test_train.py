"""Training: the cache and pair sampler on a simulated clip, two iterations with checkpoints and
a deterministic resume after an interruption, the weights' JSON (held-out rule, command,
calibration), and the learning-rate schedule."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest
import torch

import da4ad.visual_meas.calibrate as calibrate_mod
import da4ad.visual_meas.train as train_mod
from da4ad.io.errors import InputError
from da4ad.visual_meas.calibrate import recalibrate
from da4ad.visual_meas.calibration import na_rule_rows, over_limits, rank_na_rules
from da4ad.visual_meas.config import (AccuracyScales, DataConfig, NaSearchConfig, OptimConfig, SamplerConfig,
                                      load_train_config)
from da4ad.visual_meas.dataset import MAX_MAP_LEAD_M, PairSampler, TrainingCache, build_cache, offset_transform
from da4ad.visual_meas.geometry import project_world_points
from da4ad.visual_meas.localizer import Localizer
from da4ad.visual_meas.mapdb import MapDB
from da4ad.visual_meas.network import load_network, read_sidecar
from da4ad.visual_meas.train import learning_rate
from vm_sim import fresh_weights


def _tiny(iterations: int = 2, calibration_frames: int = 0):
    return load_train_config(None, {
        "iterations": iterations, "checkpoint_every": 1, "log_every": 1,
        "data": {"map_spacing_m": 1.0, "online_spacing_m": 1.0,
                 "split": {"held_out_fraction": 0.1, "held_out_margin_m": 0.0}},
        "sampler": {"keypoints_per_scale": 16, "num_candidates": 256, "prior_range_m": 1.0},
        "calibration": {"frames": calibration_frames, "segment": "training"},
        "mapping": {"spacing_m": 1.0, "keypoints_per_scale": 16, "num_candidates": 256}})


def _state(path) -> dict[str, torch.Tensor]:
    lfe, wfm, _ = load_network(path)
    return {**{"lfe." + k: v for k, v in lfe.state_dict().items()}, **{"wfm." + k: v for k, v in wfm.state_dict().items()}}


def test_cache_and_pairs(sim_data, tmp_path) -> None:
    conf = _tiny()
    cache_dir = build_cache(sim_data, conf.data, tmp_path / "cache", progress=False)
    cache = TrainingCache(cache_dir)
    meta = cache.meta
    assert meta["map"]["frames"] >= 3 and cache.n_online >= 3
    # only the training segment is cached
    assert max(meta["map"]["arc_length_m"]) < meta["training_end_m"]
    assert all(max(o["arc_length_m"]) < meta["training_end_m"] for o in meta["online"])
    stamp = (cache_dir / "cache.json").stat().st_mtime_ns
    build_cache(sim_data, conf.data, cache_dir, progress=False)  # same settings: kept
    assert (cache_dir / "cache.json").stat().st_mtime_ns == stamp

    sampler = PairSampler(cache, conf.sampler, (2, 4, 8), seed=5)
    a, b = sampler.pair(3), sampler.pair(3, "front")
    np.testing.assert_array_equal(a.online, b.online)
    np.testing.assert_array_equal(a.T_world_prior, b.T_world_prior)
    c = sampler.pair(4)
    assert not np.array_equal(a.truth, c.truth)
    # the truth offset maps the prior onto the online frame's ground truth, within the range
    slot, fr = cache.online_slot[a.online_index], cache.online_frame[a.online_index]
    np.testing.assert_allclose(a.T_world_prior @ offset_transform(a.truth), cache.online_poses[slot][fr], atol=1e-9)
    assert np.all(np.abs(a.truth[:2]) <= 1.0) and abs(np.degrees(a.truth[2])) <= conf.sampler.prior_range_deg
    # the map frame is the one nearest to the PRIOR
    d = np.linalg.norm(cache.map_poses[:, :2, 3] - a.T_world_prior[:2, 3], axis=1)
    assert a.map_index == int(np.argmin(d))
    # keypoints: LiDAR candidates of that map frame, reprojecting onto their pixels
    for s, (uv, pw) in a.keypoints.items():
        assert len(uv) == 16
        uv2, _, ok = project_world_points(pw, cache.map_poses[a.map_index], a.camera)
        assert ok.all() and np.abs(uv2 - uv).max() < 0.05


def test_pairs_pool_several_towns(sim_data, tmp_path) -> None:
    """Two caches (here of one folder at two frame spacings, as two towns would be) pool their
    online frames: pairs come from both, each with its own cache's map frame and ground truth; one
    cache alone draws what a one-town sampler draws."""
    conf = _tiny()
    one = TrainingCache(build_cache(sim_data, conf.data, tmp_path / "t1", progress=False))
    two = TrainingCache(build_cache(sim_data, conf.data.model_copy(update={"online_spacing_m": 0.4,
                                                                           "map_spacing_m": 0.7}),
                                    tmp_path / "t2", progress=False))
    assert one.n_online != two.n_online
    pooled = PairSampler([one, two], conf.sampler, (2, 4, 8), seed=5)
    pairs = [pooled.pair(i) for i in range(40)]
    assert {p.source for p in pairs} == {0, 1}
    for p in pairs:
        cache = (one, two)[p.source]
        slot, fr = cache.online_slot[p.online_index], cache.online_frame[p.online_index]
        np.testing.assert_allclose(p.T_world_prior @ offset_transform(p.truth), cache.online_poses[slot][fr], atol=1e-9)
        np.testing.assert_array_equal(p.map_image, cache.map_images[p.map_index, 0])
    alone, listed = PairSampler(one, conf.sampler, (2, 4, 8), seed=5), PairSampler([one], conf.sampler, (2, 4, 8), seed=5)
    for i in range(5):
        np.testing.assert_array_equal(alone.pair(i).online, listed.pair(i).online)
    with pytest.raises(InputError, match="not in the training cache"):
        PairSampler([one, two], conf.sampler, (2, 4, 8), seed=5, cameras=["rear"])


def test_two_iterations_and_deterministic_resume(sim_data, tmp_path, monkeypatch) -> None:
    conf = _tiny(iterations=2, calibration_frames=6)
    full = train_mod.main(conf, sim_data, tmp_path / "a" / "w.safetensors", tmp_path / "a" / "w.work",
                          command="da4ad train X --out w", progress=False)
    rows_a = list(csv.DictReader(open(tmp_path / "a" / "w.work" / "loss_log.csv")))
    assert [int(r["iteration"]) for r in rows_a] == [1, 2]
    assert all(np.isfinite(float(r["total"])) for r in rows_a)

    # an interruption after the first iteration's checkpoint, then --resume
    real_step, calls = train_mod.training_step, {"n": 0}

    def interrupted(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real_step(*args, **kwargs)

    monkeypatch.setattr(train_mod, "training_step", interrupted)
    out_b = tmp_path / "b" / "w.safetensors"
    for run in ("b", "c"):  # the later runs share run a's cache (same logs and settings: kept)
        (tmp_path / run / "w.work").mkdir(parents=True)
        (tmp_path / run / "w.work" / "cache").symlink_to(tmp_path / "a" / "w.work" / "cache")
    with pytest.raises(KeyboardInterrupt):
        train_mod.main(conf, sim_data, out_b, tmp_path / "b" / "w.work", progress=False)
    assert json.loads((tmp_path / "b" / "w.work" / "checkpoint.json").read_text())["iteration"] == 1
    assert not out_b.exists()
    monkeypatch.setattr(train_mod, "training_step", real_step)
    train_mod.main(conf, sim_data, out_b, tmp_path / "b" / "w.work", resume=True, progress=False)
    sa, sb = _state(full), _state(out_b)
    assert sa.keys() == sb.keys()
    for k in sa:
        torch.testing.assert_close(sa[k], sb[k], rtol=0, atol=0, msg=k)
    rows_b = list(csv.DictReader(open(tmp_path / "b" / "w.work" / "loss_log.csv")))
    assert [r["total"] for r in rows_b] == [r["total"] for r in rows_a]

    stamp = full.stat().st_mtime_ns  # the same config on the same data: the weights are kept
    train_mod.main(conf, sim_data, full, tmp_path / "a" / "w.work", progress=False)
    assert full.stat().st_mtime_ns == stamp
    info = read_sidecar(full)
    assert info["command"] == "da4ad train X --out w"
    assert info["held_out"]["held_out_fraction"] == 0.1 and "arc length" in info["held_out"]["rule"]
    assert info["training"]["iterations"] == 2 and info["training"]["train_s"] > 0
    cal = info["calibration"]
    assert cal["factor"] > 0 and cal["samples"] >= 1 and "nees_after" in cal
    # a different seed gives different weights (the seed is really used)
    other = train_mod.main(conf.model_copy(update={"seed": 1, "calibration": conf.calibration.model_copy(update={"frames": 0})}),
                           sim_data, tmp_path / "c" / "w.safetensors", tmp_path / "c" / "w.work", progress=False)
    assert any(not torch.equal(sa[k], v) for k, v in _state(other).items())


def test_training_lowers_the_loss(sim_data, tmp_path, monkeypatch) -> None:
    """The training loop (optimizer, schedule, clipping) on a tiny config fits one fixed batch:
    within 8 iterations the absolute loss (eq. 3) and the offset errors fall, not only the
    similarity term (eq. 5), which the per-cell net's last bias can lower alone."""
    real_pair = PairSampler.pair

    def batch_zero(self, it, *args, **kwargs):  # every iteration draws iteration 0's pairs
        return real_pair(self, 0, *args, **kwargs)

    monkeypatch.setattr(PairSampler, "pair", batch_zero)
    conf = _tiny(iterations=8).model_copy(update={
        "checkpoint_every": 100,
        "optim": OptimConfig(lr=2e-4, min_lr=2e-4, warmup=0)})
    train_mod.main(conf, sim_data, tmp_path / "w.safetensors", tmp_path / "work", progress=False)
    with open(tmp_path / "work" / "loss_log.csv") as f:
        rows = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]
    first, last = rows[0], rows[-1]
    assert last["total"] < 0.8 * first["total"]
    assert last["absolute"] < 0.5 * first["absolute"]
    assert last["err_x_m"] + last["err_y_m"] < 0.5 * (first["err_x_m"] + first["err_y_m"])


def test_train_on_two_data_folders(sim_data, tmp_path, capsys) -> None:
    """``da4ad train A B``: B's training segment is cached beside A's and recorded in the JSON;
    the same command again keeps the weights."""
    import yaml

    from da4ad.cli import main as cli_main

    conf = _tiny(iterations=1, calibration_frames=0).model_dump(mode="json")
    (tmp_path / "train.yaml").write_text(yaml.safe_dump(conf))
    out = tmp_path / "w.safetensors"
    argv = ["train", str(sim_data), str(sim_data), "--out", str(out), "--config", str(tmp_path / "train.yaml"),
            "--work-dir", str(tmp_path / "work"), "-q"]
    assert cli_main(argv) == 0
    info = read_sidecar(out)
    assert (tmp_path / "work" / "cache_extra_0" / "cache.json").is_file()
    assert [d["data_dir"] for d in info["data"]["extra"]] == [str(sim_data)]
    assert info["data"]["extra"][0]["cache_fingerprint"] == info["data"]["cache_fingerprint"]
    assert info["command"].startswith(f"da4ad train {sim_data} {sim_data} --out")
    stamp = out.stat().st_mtime_ns
    assert cli_main(argv) == 0
    assert out.stat().st_mtime_ns == stamp


def test_validation_strip_cache_and_recalibrate(sim_data, tmp_path) -> None:
    """The calibration's frames come from the margin strip between the training end and the
    held-out start (disjoint from both); recalibrating leaves the network untouched and records
    the fit in the new weights' JSON."""
    conf = load_train_config(None, {
        "data": {"map_spacing_m": 1.0, "online_spacing_m": 1.0,
                 "split": {"held_out_fraction": 0.2, "held_out_margin_m": 3.0}},
        "sampler": {"keypoints_per_scale": 16, "num_candidates": 256, "prior_range_m": 1.0},
        "calibration": {"frames": 6, "segment": "validation", "spacing_m": 0.5},
        "mapping": {"spacing_m": 1.0, "keypoints_per_scale": 16, "num_candidates": 256}})
    train = TrainingCache(build_cache(sim_data, conf.data, tmp_path / "train", progress=False)).meta
    val = TrainingCache(build_cache(sim_data, conf.data, tmp_path / "val", progress=False,
                                    segment="validation", online_spacing_m=0.5)).meta
    assert val["segment"] == "validation" and val["online_spacing_m"] == 0.5
    assert val["begin_m"] == pytest.approx(train["training_end_m"])
    assert val["end_m"] == pytest.approx(train["held_out_start_m"]) and val["end_m"] - val["begin_m"] == pytest.approx(3.0)
    arcs = [a for o in val["online"] for a in o["arc_length_m"]]
    assert len(arcs) >= 2 and min(arcs) >= val["begin_m"] and max(arcs) < val["end_m"]
    assert all(max(o["arc_length_m"]) < train["training_end_m"] for o in train["online"])  # disjoint
    assert min(val["map"]["arc_length_m"]) >= val["begin_m"] - MAX_MAP_LEAD_M
    assert max(val["map"]["arc_length_m"]) < val["end_m"]
    assert val["fingerprint"] != train["fingerprint"]

    weights = fresh_weights(tmp_path / "w.safetensors", calibration_factor=1.0)
    out = recalibrate(conf, sim_data, weights, tmp_path / "w2.safetensors", tmp_path / "work",
                      command="da4ad calibrate X", progress=False)
    sa, sb = _state(weights), _state(out)
    for k in sa:
        torch.testing.assert_close(sa[k], sb[k], rtol=0, atol=0, msg=k)
    cal = read_sidecar(out)["calibration"]
    assert cal["segment"] == "validation" and cal["samples"] >= 1 and cal["factor"] > 0
    assert cal["segment_m"] == [round(val["begin_m"], 1), round(val["end_m"], 1)]
    assert cal["recalibrated"]["command"] == "da4ad calibrate X"
    assert cal["recalibrated"]["previous"]["factor"] == 1.0
    assert read_sidecar(weights)["calibration"] == {"factor": 1.0}  # the input is left alone
    search = cal["na_search"]  # frames never trained on choose N/A limits: recorded, not applied by default
    assert search["candidates"] == len(NaSearchConfig().rules(len(load_network(out)[1].levels)))
    assert search["applied"] is False and "na_max_std" not in cal
    assert search["frames"] < 10 and search["chosen"] == search["configured"]  # a rule must keep 10 frames
    assert search["configured"]["na_max_std"][0] == {"x_m": 0.8, "y_m": 0.6, "yaw_deg": 1.1}

    no_margin = conf.data.model_copy(update={"split": conf.data.split.model_copy(update={"held_out_margin_m": 0.0})})
    with pytest.raises(InputError, match="no validation strip"):
        build_cache(sim_data, no_margin, tmp_path / "none", progress=False, segment="validation")


def test_resume_without_checkpoint_fails(sim_data, tmp_path) -> None:
    with pytest.raises(InputError, match="no checkpoint"):
        train_mod.main(_tiny(1), sim_data, tmp_path / "w.safetensors", tmp_path / "w.work", resume=True, progress=False)


def test_learning_rate_schedule() -> None:
    c = OptimConfig(lr=1e-3, min_lr=1e-5, warmup=10)
    lrs = [learning_rate(c, i, 100) for i in range(100)]
    assert lrs[0] == pytest.approx(1e-4) and lrs[9] == pytest.approx(1e-3)
    assert all(a >= b for a, b in zip(lrs[10:], lrs[11:]))  # monotone decay after warm-up
    assert lrs[-1] == pytest.approx(1e-5, rel=0.05)


def test_data_config_rejects_trial_zero(sim_data, tmp_path) -> None:
    with pytest.raises(InputError, match="mapping run"):
        build_cache(sim_data, DataConfig(trials=[0]), tmp_path / "x", progress=False)
    with pytest.raises(InputError, match="no manifest"):
        build_cache(tmp_path, DataConfig(), tmp_path / "y", progress=False)
    with pytest.raises(ValueError):
        SamplerConfig(keypoints_per_scale=0)


def test_calibrate_cli(sim_data, tmp_path, capsys) -> None:
    """``da4ad calibrate`` prints what it fitted; a split without a validation strip is a one-line
    error naming the setting."""
    import yaml

    from da4ad.cli import main as cli_main

    conf = {"data": {"map_spacing_m": 1.0, "online_spacing_m": 1.0,
                     "split": {"held_out_fraction": 0.2, "held_out_margin_m": 3.0}},
            "sampler": {"keypoints_per_scale": 16, "num_candidates": 256, "prior_range_m": 1.0},
            "calibration": {"frames": 4, "segment": "validation"},
            "mapping": {"spacing_m": 1.0, "keypoints_per_scale": 16, "num_candidates": 256}}
    (tmp_path / "train.yaml").write_text(yaml.safe_dump(conf))
    weights = fresh_weights(tmp_path / "w.safetensors", calibration_factor=1.0)
    args = ["calibrate", str(sim_data), "--weights", str(weights), "--config", str(tmp_path / "train.yaml"), "-q"]
    assert cli_main(args + ["--out", str(tmp_path / "o.safetensors"), "--work-dir", str(tmp_path / "work")]) == 0
    out = capsys.readouterr().out
    assert "validation frames" in out and "base factor" in out
    assert read_sidecar(tmp_path / "o.safetensors")["calibration"]["segment"] == "validation"

    conf["data"]["split"]["held_out_margin_m"] = 0.0
    (tmp_path / "bad.yaml").write_text(yaml.safe_dump(conf))
    bad = ["calibrate", str(sim_data), "--weights", str(weights), "--config", str(tmp_path / "bad.yaml"),
           "--out", str(tmp_path / "b.safetensors"), "--work-dir", str(tmp_path / "work2"), "-q"]
    assert cli_main(bad) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "held_out_margin_m" in err[0]

    # a calibration data set of its own: the factor from its whole route, the spread's shape from
    # the training segment (no validation strip needed)
    conf["calibration"]["segment"] = "training"
    conf["calibration"]["na_search"] = {"apply": True}  # the chosen N/A limits go into the JSON
    (tmp_path / "own.yaml").write_text(yaml.safe_dump(conf))
    good = ["calibrate", str(sim_data), "--calibration-data", str(sim_data), "--weights", str(weights),
            "--config", str(tmp_path / "own.yaml"), "--out", str(tmp_path / "c.safetensors"),
            "--work-dir", str(tmp_path / "work3"), "-q"]
    assert cli_main(good) == 0
    assert "all frames" in capsys.readouterr().out
    cal = read_sidecar(tmp_path / "c.safetensors")["calibration"]
    assert cal["segment"] == "all" and cal["data_dir"] == str(sim_data.resolve()) and cal["samples"] >= 1
    assert cal["segment_m"][0] == 0.0 and "--calibration-data" in cal["recalibrated"]["command"]
    assert cal["method"] == "spread" and cal["spread_shape"]["segment"] == "training"
    assert cal["spread_shape"]["samples"] >= 1
    assert cal["na_search"]["applied"] is True and cal["na_max_std"] == cal["na_search"]["chosen"]["na_max_std"]
    with MapDB.open(tmp_path / "work3" / "calibration_map.db") as db, \
            Localizer(db, tmp_path / "c.safetensors") as loc:  # the localizer takes them
        assert loc.na_source == "weights"
        assert calibrate_mod.limits_record([np.array(v.values()) for v in loc.na_limits]) == cal["na_max_std"]


def test_na_search_takes_the_most_accurate_rule_keeping_as_many_frames() -> None:
    """Frames whose middle level is flat (std 0.3 m) are the gross errors. With a coarse limit
    looser than the configured one the grid keeps as many frames as the configured check while
    rejecting exactly them: that rule is chosen; the record lists it and the configured rule.
    When no candidate is more accurate at that availability, or no rule keeps 10 % of the
    frames, the configured limits stay."""
    rng = np.random.default_rng(0)
    n = 200
    stds = np.full((n, 3, 3), 0.05)
    stds[:, 0] = [0.3, 0.3, 0.01]
    err = rng.normal(0.0, 0.02, (n, 3))
    err[:, 2] *= 0.01  # rad
    bad = np.arange(n) % 10 == 0  # 10 %: a flat middle level and a 1 m error
    stds[bad, 1, :2] = 0.3
    err[bad, 0] = 1.0
    over = np.flatnonzero(~bad)[:bad.sum()]
    stds[over, 0, 0] = 0.9  # as many good frames over the configured coarse limit (0.8 m) only
    search = NaSearchConfig()
    rules = search.rules(3)
    assert rules.shape == (4 * 7 * 4 * 4, 3, 3)
    configured = [np.array([0.8, 0.6, math.radians(1.1)])]
    limits, record = calibrate_mod.choose_na_limits(err, stds, search, configured)
    chosen, base = record["chosen"], record["configured"]
    assert base["available_pct"] == pytest.approx(90.0) and base["max_m"] > 1.0  # the gross errors pass
    assert chosen["available_pct"] == pytest.approx(90.0) and chosen["rms_m"] < 0.05 and chosen["max_m"] < 0.2
    ok = ~over_limits(stds, limits).any(axis=(-2, -1))
    assert ok.tolist() == (~bad).tolist()
    assert limits[0][0] > 0.9 and limits[1][0] < 0.3 and chosen["na_max_std"] == calibrate_mod.limits_record(limits)
    assert len(limits) == 3  # every level recorded (null: unchecked): the localizer checks what was scored
    assert record["candidates"] == len(rules) and record["best"][0]["score"] == chosen["score"] < base["score"]
    assert record["min_available_pct"] == pytest.approx(90.0)

    flat = stds.copy()
    flat[:, 1, :2] = 0.3  # every middle level flat: no candidate both keeps 90 % and beats the coarse check
    flat[:, 0, 0] = 0.5
    flat[bad, 0, 0] = 0.9
    coarse_only = search.model_copy(update={"coarse_scales": [1.0]})
    limits, record = calibrate_mod.choose_na_limits(err, flat, coarse_only, configured)
    assert np.array_equal(limits[0], configured[0]) and np.isinf(limits[1:]).all()
    assert record["chosen"]["na_max_std"] == record["configured"]["na_max_std"]

    blank = np.full_like(stds, np.nan)  # no frame passes any rule (a broken network): configured limits
    limits, record = calibrate_mod.choose_na_limits(err, blank, search, configured)
    assert np.array_equal(limits[0], configured[0]) and record["chosen"]["available_pct"] == 0.0
    assert record["best"] == [] and record["min_available_pct"] == pytest.approx(10.0)


def test_na_rule_rows_and_grids() -> None:
    err = np.array([[0.3, 0.4, 0.0], [0.0, 1.0, 0.01], [2.0, 0.0, 0.0]])
    stds = np.array([[[0.1, 0.1, 0.1]], [[0.2, 0.2, 0.2]], [[np.nan, 0.1, 0.1]]])
    rows = na_rule_rows(err, stds, np.array([[[0.15, np.inf, np.inf]], [[np.inf] * 3], [[0.01, 1, 1]]]))
    assert rows[0]["available_pct"] == pytest.approx(100 / 3) and rows[0]["rms_m"] == pytest.approx(0.5)
    assert rows[1]["available_pct"] == pytest.approx(200 / 3)  # a NaN std fails every limit
    assert rows[1]["rms_m"] == pytest.approx(math.sqrt((0.25 + 1.0) / 2))
    assert rows[1]["yaw_rms_deg"] == pytest.approx(math.degrees(0.01 / math.sqrt(2)))
    assert rows[1]["max_m"] == pytest.approx(1.0)
    assert rows[2]["available_pct"] == 0.0 and math.isnan(rows[2]["rms_m"]) and math.isnan(rows[2]["max_m"])
    scales = AccuracyScales(rms_m=0.1, lateral_rms_m=0.1, yaw_rms_deg=1.0)
    assert scales.score(rows[1]) == pytest.approx(10 * rows[1]["rms_m"] + 10 * rows[1]["lateral_rms_m"]
                                                  + rows[1]["yaw_rms_deg"])
    assert rank_na_rules(rows, scales, 0.0) == [0, 1]  # most accurate first; row 2 keeps nothing
    assert rank_na_rules(rows, scales, 50.0) == [1]  # the only one keeping half the frames
    assert rank_na_rules(rows, scales, 90.0) == []
    assert rank_na_rules([rows[1], rows[1]], scales, 0.0) == [0, 1]  # ties: the lower index first
    with pytest.raises(ValueError, match="rules"):
        na_rule_rows(err, stds, np.ones((1, 2, 3)))
    two = NaSearchConfig(coarse_scales=[1.0], middle_m=[0.2, None], middle_yaw_deg=[None], fine_m=[0.1, None]).rules(2)
    assert two.shape == (2, 2, 3)  # no middle level: its candidates collapse
    assert np.isinf(two[:, 1, 2]).all() and sorted(two[:, 1, 0].tolist()) == [0.1, math.inf]
    with pytest.raises(ValueError):
        NaSearchConfig(middle_m=[-0.1])
    with pytest.raises(ValueError):
        NaSearchConfig(fine_m=[])
