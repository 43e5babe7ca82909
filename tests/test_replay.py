"""End to end: a short simulated clip -> map -> replay, its outputs decoded by other tools, the
metrics checked against evo, every fault of issue 5 injected once, Ctrl-C, and CLI misuse."""

from __future__ import annotations

import dataclasses
import json
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from da4ad.io.reader import LogReader
from da4ad.io.records import ImuSample
from da4ad.io.ros2_codec import encode_imu
from da4ad.replay_config import load_replay_config
from da4ad.replay import main as replay
from da4ad.sim.config import load_sim_config
from da4ad.sim.drive import main as simulate
from da4ad.sinks import FUSED_TOPIC, VISUAL_TOPIC
from da4ad.visual_meas.config import load_mapping_config
from da4ad.visual_meas.mapping import main as build_map
from log_testkit import Message, rewrite_log  # tests/log_testkit.py (importable: tests/conftest.py)

DA4AD = [sys.executable, "-m", "da4ad.cli"]


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """Mapping trial (10 s) and an online trial (14 s: it drives past the mapped stretch)."""
    root = tmp_path_factory.mktemp("replay")
    cfg = load_sim_config(None, {"route": {"length_m": 400.0}, "drive": {"start_still_s": 1.0}})
    simulate(cfg, root / "logs", trials=[0], duration_s=10.0, progress=False)
    simulate(cfg, root / "logs14", trials=[1], duration_s=14.0, progress=False)
    mapping = sorted((root / "logs").glob("00_*.mcap"))[0]
    online = sorted((root / "logs14").glob("01_*.mcap"))[0]
    map_path = build_map(load_mapping_config(), mapping, root / "map.db", progress=False)
    return {"root": root, "map": map_path, "online": online}


@pytest.fixture(scope="module")
def replayed(world):
    out = world["root"] / "out"
    cfg = load_replay_config(None, {"outputs": {"baseline": True}})
    metrics = replay(world["online"], world["map"], out, cfg, progress=False)
    return out, json.loads(metrics.read_text())


def test_outputs_exist_and_decode_with_mcap_ros2(replayed):
    out, m = replayed
    for name in ["fused.mcap", "fused_foxglove.mcap", "foxglove_layout.json", "fused.tum",
                 "measurements.csv", "metrics.json", "report.md", "trajectory.png", "errors.png",
                 "availability.png", "error_cdf.png"]:
        assert (out / name).stat().st_size > 0, name
    counts: dict[str, int] = {}
    covs = []
    with open(out / "fused.mcap", "rb") as f:
        for _schema, channel, _message, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic == FUSED_TOPIC:
                covs.append(np.array(msg.pose.covariance).reshape(6, 6))
    assert counts[FUSED_TOPIC] == m["fused_epochs"]  # an output at every IMU epoch
    assert counts[VISUAL_TOPIC] >= 10 and counts["/diagnostics"] == m["camera_epochs"]
    assert counts["/ground_truth/odometry"] > 100
    covs = np.array(covs)
    assert np.all(np.diagonal(covs, axis1=1, axis2=2)[:, :3] > 0)  # real position covariance
    np.testing.assert_allclose(covs, np.transpose(covs, (0, 2, 1)), atol=1e-12)
    layout = json.loads((out / "foxglove_layout.json").read_text())
    assert "3D!fused" in layout["configById"]
    fox = LogReader(out / "fused_foxglove.mcap").summary()
    assert {"/fox/odometry", "/fox/camera/front", "/fox/ground_truth"} <= set(fox.topics)


def test_fused_error_is_small_and_reported(replayed):
    out, m = replayed
    fused = m["table1"]["fused"]
    assert fused["horizontal_rms"] < 0.5  # loose: a 14 s clip, partly beyond the map
    assert "DA4AD (visual only)" in m["table1"] and "SIFT+PnP baseline (visual only)" in m["table1"]
    assert m["real_time_factor"] > 0 and m["latency_ms"]["total_ms"]["mean"] > 0
    report = (out / "report.md").read_text()
    assert "| fused |" in report and "real-time factor" in report


def test_prior_beyond_the_map_is_na_with_its_reason(replayed):
    _, m = replayed
    reasons = m["faults"]["na_reasons"]
    assert any("map frame" in r for r in reasons), reasons


def test_metrics_agree_with_evo_ape(replayed, world):
    evo_ape = pytest.importorskip("evo.main_ape")
    from evo.core import sync
    from evo.core.metrics import PoseRelation
    from evo.tools import file_interface

    out, m = replayed
    est = file_interface.read_tum_trajectory_file(str(out / "fused.tum"))
    truth = [p for _, p in LogReader(world["online"]).messages(["/ground_truth/odometry"])]
    ref_path = out / "truth.tum"
    with ref_path.open("w") as f:
        for p in truth:
            f.write(f"{p.stamp_ns / 1e9:.9f} {p.position[0]} {p.position[1]} 0 " + " ".join(map(str, p.orientation)) + "\n")
    ref = file_interface.read_tum_trajectory_file(str(ref_path))
    est.positions_xyz[:, 2] = 0.0  # horizontal error, as Table 1
    ref, est = sync.associate_trajectories(ref, est, max_diff=1e-4)
    result = evo_ape.ape(ref, est, PoseRelation.translation_part)
    ours = m["table1"]["fused"]["horizontal_rms"]
    assert result.stats["rmse"] == pytest.approx(ours, rel=0.05, abs=0.005)


def test_each_fault_is_counted_and_nothing_crashes(world, tmp_path):
    info = LogReader(world["online"]).summary()
    t0 = info.start_ns
    s = lambda sec: t0 + int(sec * 1e9)  # noqa: E731
    state = {"bad_image": False, "nan": False}

    def edit(m: Message) -> Message | None:
        topic, t = m.topic, m.log_time
        if topic.startswith("/camera/") and topic.endswith("compressed"):
            if s(4.0) <= t < s(5.0):
                return None  # missing camera frames
            if t >= s(6.0) and not state["bad_image"]:
                state["bad_image"] = True
                return dataclasses.replace(m, data=m.data[: len(m.data) // 3])  # an undecodable (truncated) JPEG
        if topic == "/imu/data":
            if s(7.0) <= t < s(7.3):
                return None  # an IMU gap
            if t >= s(8.0) and not state["nan"]:
                state["nan"] = True
                nan = encode_imu(ImuSample(t, np.array([np.nan, 0, 0]), np.array([0, 0, 9.8])), 0.0, 0.0)
                return dataclasses.replace(m, data=nan)
        return m

    faulty = tmp_path / "faulty.mcap"
    rewrite_log(world["online"], faulty, edit)
    metrics = json.loads(replay(faulty, world["map"], tmp_path / "out", load_replay_config(), progress=False).read_text())
    f = metrics["faults"]
    assert f["missing_camera_frames"] >= 9
    assert f["undecodable_images"] == 1
    assert f["estimator"]["imu_gaps"] >= 1 and f["estimator"]["imu_nonfinite"] == 1
    assert metrics["fused_epochs"] > 1000 and metrics["table1"]["fused"]["horizontal_rms"] < 1.0
    report = (tmp_path / "out" / "report.md").read_text()
    assert "undecodable images: 1" in report and "imu gaps" in report


def test_ctrl_c_leaves_valid_outputs(world, tmp_path, monkeypatch, capsys):
    """A real SIGINT delivered mid-replay (after 1000 log messages, so the run is deterministic
    however fast the machine): exit code 130, one line, and valid outputs of what was processed."""
    from da4ad import cli
    from da4ad.io.reader import LogReader as Reader
    original = Reader.messages

    def messages(self, *args, **kwargs):
        for k, item in enumerate(original(self, *args, **kwargs)):
            if k == 1000:
                signal.raise_signal(signal.SIGINT)  # Python's handler: KeyboardInterrupt here
            yield item

    monkeypatch.setattr(Reader, "messages", messages)
    # Python's own Ctrl-C behaviour, whatever an earlier test or library left installed
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    out = tmp_path / "out"
    try:
        rc = cli.main(["replay", str(world["online"]), "--map", str(world["map"]), "--out", str(out), "-q"])
    finally:
        signal.signal(signal.SIGINT, previous)
    assert rc == 130
    assert "interrupted" in capsys.readouterr().err
    m = json.loads((out / "metrics.json").read_text())
    assert m["info"]["interrupted"] is True and m["fused_epochs"] > 0
    assert m["log_span_s"] < 13.0  # stopped before the log's end (14 s)
    assert LogReader(out / "fused.mcap").summary().topics[FUSED_TOPIC].message_count > 0
    assert (out / "fused.tum").read_text().count("\n") > 0


@pytest.mark.parametrize("args, needle", [
    (["replay", "nope.mcap", "--map", "m.db", "--out", "o"], "nope.mcap"),
    (["replay", "{online}", "--map", "missing.db", "--out", "o"], "missing.db"),
    (["replay", "{online}", "--map", "{map}", "--out", "o", "--cameras", "rear"], "rear"),
    (["simulate", "o", "--trials", "0,x"], "trial indices"),
])
def test_cli_misuse_is_one_clear_line(world, tmp_path, args, needle):
    args = [a.format(online=world["online"], map=world["map"]) for a in args]
    proc = subprocess.run(DA4AD + args, cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    lines = [ln for ln in proc.stderr.strip().splitlines() if ln.strip()]
    assert lines and needle in lines[-1] and "Traceback" not in proc.stderr


def test_tune_on_a_log_writes_a_loadable_config(world, tmp_path):
    """`da4ad tune --keep-imu` end to end on the online clip: one DA4AD pass, the fusion-only
    search over the DA4AD inflation and gate, a tuned YAML that loads as a fusion config, keeps
    the IMU densities and carries its report as a header."""
    from da4ad.fusion.config import load_fusion_config
    out = tmp_path / "tuned.yaml"
    proc = subprocess.run(DA4AD + ["tune", str(world["online"]), "--map", str(world["map"]),
                                   "--out", str(out), "--keep-imu"], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    tuned = load_fusion_config(out)
    header = [ln for ln in out.read_text().splitlines() if ln.startswith("#")]
    assert any("NEES" in ln for ln in header) and any("RMS" in ln for ln in header)
    assert tuned.visual.inflation > 0 and 0.0 < tuned.visual.gate.probability < 1.0
    assert tuned.imu == load_fusion_config().imu


def test_smoother_override_of_the_default_preset_takes_the_smoother_preset(tmp_path):
    """`da4ad replay --estimator smoother` with the default preset: the default's correlated-error
    states are ESKF-only, so the override takes the smoother preset (white errors); a custom
    preset with them is refused in one line naming the key."""
    from da4ad.fusion.config import load_fusion_config
    from da4ad.fusion.estimator import make_estimator
    from da4ad.fusion.smoother import FixedLagSmoother
    from da4ad.io.config import packaged_config
    from da4ad.io.errors import InputError
    from da4ad.pipeline import resolve_configs
    from da4ad.replay_config import load_replay_config
    fusion, _ = resolve_configs(load_replay_config(None, {"estimator": "smoother"}))
    assert fusion == load_fusion_config(packaged_config("fusion/smoother.yaml"))
    assert not fusion.visual.error_state.enabled and not fusion.gnss.error_state.enabled
    assert isinstance(make_estimator(fusion), FixedLagSmoother)
    own = tmp_path / "mine.yaml"
    own.write_text("visual:\n  inflation: 2.0\n")  # error states on: the schema's defaults
    fusion, _ = resolve_configs(load_replay_config(None, {"estimator": "smoother", "fusion": str(own)}))
    with pytest.raises(InputError, match="visual.error_state is not supported"):
        make_estimator(fusion)
