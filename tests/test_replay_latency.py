"""Replay latency (mode fixed by default: the weights' measured figure, or the config's), the
profile's GNSS sigma for fixes of unknown covariance, and --profile on every command that reads
a log (the library gets the SensorProfile object)."""

from __future__ import annotations

import sqlite3
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from da4ad.io.errors import InputError
from da4ad.io.profile import SensorProfile, load_profile
from da4ad.pipeline import Pipeline, resolve_configs
from da4ad.replay_config import (DEFAULT_LATENCY_MS, LatencyConfig, ReplayConfig, fixed_latency_ms,
                                 load_replay_config)

MEASURED = {"latency": {"total_ms": {"1": 31.5, "3": 88.0}}}


def test_the_packaged_replay_config_is_the_model_and_fixed():
    assert load_replay_config() == ReplayConfig()
    assert ReplayConfig().latency.mode == "fixed"
    assert load_replay_config(None, {"latency": {"mode": "measured"}}).latency.mode == "measured"


@pytest.mark.parametrize("config, info, cameras, expected", [
    (LatencyConfig(), {}, 1, (DEFAULT_LATENCY_MS, "default")),
    (LatencyConfig(), MEASURED, 1, (31.5, "weights")),
    (LatencyConfig(), MEASURED, 3, (88.0, "weights")),
    (LatencyConfig(scale=2.0), MEASURED, 1, (63.0, "weights")),  # a slower target computer
    (LatencyConfig(), MEASURED, 2, (DEFAULT_LATENCY_MS, "default")),  # no figure for 2 cameras
    (LatencyConfig(fixed_ms=20.0, scale=2.0), MEASURED, 1, (20.0, "config")),  # the config wins
])
def test_fixed_latency_comes_from_the_config_the_weights_or_the_default(config, info, cameras, expected):
    assert fixed_latency_ms(config, info, cameras) == expected


@pytest.mark.parametrize("entry, key", [
    ({"total_ms": 30.0}, "latency.total_ms"),
    ({"total_ms": {"1": -1.0}}, "latency.total_ms.1"),
    ({"total_ms": {"1": "fast"}}, "latency.total_ms.1"),
    ({"total_ms": {"1": float("nan")}}, "latency.total_ms.1"),
])
def test_a_malformed_weights_latency_is_one_line_naming_the_key(entry, key):
    with pytest.raises(InputError) as err:
        fixed_latency_ms(LatencyConfig(), {"latency": entry}, 1, "w.json")
    assert str(err.value).startswith(f"w.json: {key}") and "\n" not in str(err.value)


def _pipeline(config: ReplayConfig, info: dict) -> Pipeline:
    """A pipeline around a stand-in localizer (only its weights' JSON is read) and a recorder
    of what reaches the estimator."""
    fed: list = []
    estimator = SimpleNamespace(feed_visual=fed.append, latest=lambda: None, add_callback=lambda cb: None)
    pipe = Pipeline(SimpleNamespace(weights_info=info), estimator, config)  # type: ignore[arg-type]
    pipe.fed = fed  # type: ignore[attr-defined]
    return pipe


def test_fixed_mode_delays_every_result_by_the_same_figure_whatever_it_took():
    from da4ad.io.records import VisualMeasurement

    pipe = _pipeline(ReplayConfig(), MEASURED)
    assert (pipe.latency_ms, pipe.latency_source) == (31.5, "weights")
    slow = VisualMeasurement.unavailable(1_000_000_000, np.zeros(3), "x", timings={"total_ms": 900.0})
    pipe._emit(slow)
    pipe._release(1_000_000_000 + 31_000_000)
    assert not pipe.fed  # not yet: 31.5 ms after the frame
    pipe._release(1_000_000_000 + 31_500_000)
    assert pipe.fed == [slow]
    measured = _pipeline(ReplayConfig(latency=LatencyConfig(mode="measured")), MEASURED)
    assert measured.latency_ms is None
    measured._emit(slow)
    measured._release(1_000_000_000 + 899_000_000)
    assert not measured.fed  # measured: the 900 ms it took


def test_profile_gnss_sigma_of_unknown_fixes_reaches_the_fusion_config():
    assert SensorProfile().gnss.unknown_covariance_sigma_m is None  # the fusion config's
    assert load_profile(None).fusion_overrides() == {}
    base, _ = resolve_configs(ReplayConfig(), profile=load_profile(None))
    prof = SensorProfile.model_validate({"gnss": {"unknown_covariance_sigma_m": [2.0, 2.5, 7.0]}})
    assert prof.fusion_overrides() == {"gnss": {"unknown_covariance_sigma": [2.0, 2.5, 7.0]}}
    fusion, _ = resolve_configs(ReplayConfig(), profile=prof)
    assert fusion.gnss.unknown_covariance_sigma == (2.0, 2.5, 7.0) != base.gnss.unknown_covariance_sigma
    one = SensorProfile.model_validate({"gnss": {"unknown_covariance_sigma_m": 4.0}})
    assert resolve_configs(ReplayConfig(), profile=one)[0].gnss.unknown_covariance_sigma == (4.0, 4.0, 4.0)


def test_profile_reaches_every_command_that_reads_a_log(tmp_path, monkeypatch):
    """--profile goes to evaluate, visualize, tune, train and calibrate as the SensorProfile
    object (profile=); without it nothing is passed (the library's default)."""
    import da4ad.tune
    import da4ad.visual_meas.calibrate
    import da4ad.visual_meas.evaluate
    import da4ad.visual_meas.train
    import da4ad.visual_meas.visualize
    from da4ad.cli import main as cli
    from da4ad.io.writer import LogWriter

    log = tmp_path / "a.mcap"
    with LogWriter(log) as w:
        w.write_metadata("x", {"y": "z"})
    mapdb = tmp_path / "m.db"  # an SQLite file: the CLI checks a map's first bytes before any stage
    with sqlite3.connect(mapdb) as db:
        db.execute("CREATE TABLE t (x)")
    data = tmp_path / "data"
    data.mkdir()
    weights = tmp_path / "w.safetensors"
    weights.write_bytes(b"")
    seen: dict[str, dict] = {}

    class Stop(Exception):
        pass

    def spy(name: str):
        def call(*args: object, **kwargs: object) -> None:
            seen[name] = kwargs
            raise Stop
        return call

    monkeypatch.setattr(da4ad.visual_meas.evaluate, "main", spy("evaluate"))
    monkeypatch.setattr(da4ad.visual_meas.visualize, "main", spy("visualize"))
    monkeypatch.setattr(da4ad.tune, "main", spy("tune"))
    monkeypatch.setattr(da4ad.visual_meas.train, "main", spy("train"))
    monkeypatch.setattr(da4ad.visual_meas.calibrate, "recalibrate", spy("calibrate"))
    prof_path = tmp_path / "p.yaml"
    prof_path.write_text("tf_static_topic: null\nimu: {required: false}\ncameras: null\n")
    expected = load_profile(prof_path)
    out = str(tmp_path / "o")
    runs = {"evaluate": ["evaluate", str(data), "--map", str(mapdb), "--out", out],
            "visualize": ["visualize", str(log), "--map", str(mapdb), "--out", out],
            "tune": ["tune", str(log), "--map", str(mapdb), "--out", str(tmp_path / "t.yaml")],
            "train": ["train", str(data), "--out", str(tmp_path / "w2.safetensors")],
            "calibrate": ["calibrate", str(data), "--weights", str(weights)]}
    for name, argv in runs.items():
        with pytest.raises(Stop):
            cli([*argv, "--profile", str(prof_path)])
        assert seen[name].get("profile") == expected, name
        with pytest.raises(Stop):
            cli(argv)
        assert "profile" not in seen[name] and "topics" not in seen[name], name
