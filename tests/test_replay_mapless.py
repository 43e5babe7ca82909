"""Replay without a map: GNSS + IMU only (the gnss_imu preset), from the CLI and the library."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from da4ad.io.tum import read_tum
from da4ad.replay_config import load_replay_config
from da4ad.replay import main as replay
from da4ad.sim.config import load_sim_config
from da4ad.sim.drive import main as simulate

DA4AD = [sys.executable, "-m", "da4ad.cli"]


@pytest.fixture(scope="module")
def online(tmp_path_factory):
    root = tmp_path_factory.mktemp("mapless")
    cfg = load_sim_config(None, {"route": {"length_m": 400.0}, "drive": {"start_still_s": 1.0},
                                 "gnss": {"outage_rate_per_min": 0.0}})
    simulate(cfg, root / "logs", trials=[1], duration_s=20.0, progress=False)
    return root, sorted((root / "logs").glob("01_*.mcap"))[0]


def test_replay_without_a_map_fuses_gnss_and_imu(online):
    root, log = online
    out = root / "lib"
    metrics = json.loads(replay(log, None, out, load_replay_config(None), progress=False).read_text())
    est = metrics["faults"]["estimator"]
    assert est["visual_received"] == 0 and est["accepted"]["gnss"] > 50
    assert est["initializations"] == 1
    t, p, _ = read_tum(out / "fused.tum")
    assert len(t) > 1000 and np.isfinite(p).all()
    fused = metrics["table1"]["fused"]
    assert fused["horizontal_rms"] < 1.5  # GNSS-level, no map


def test_cli_replay_without_map(online):
    root, log = online
    out = root / "cli"
    run = subprocess.run([*DA4AD, "replay", str(log), "--out", str(out), "-q"],
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    assert (out / "metrics.json").is_file() and (out / "fused.mcap").is_file()
    bad = subprocess.run([*DA4AD, "replay", str(log), "--out", str(root / "x"), "--baseline"],
                         capture_output=True, text=True, timeout=600)
    assert bad.returncode == 2 and "--baseline needs --map" in bad.stderr
    assert not (root / "x").exists()


def test_imu_mounting_from_tf_static_reaches_the_fusion_config(tmp_path):
    """The IMU's mounting read by LogSensors from /tf_static (a profile whose IMU frame is the
    frame of the log's samples), applied to the fusion config unless the config gives its own."""
    from da4ad.fusion.config import load_fusion_config
    from da4ad.io.profile import load_profile
    from da4ad.io.records import ImuSample, StaticTransform
    from da4ad.io.writer import LogWriter
    from da4ad.pipeline import with_imu_mount
    from da4ad.visual_meas.frames import LogSensors

    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # upside down: 180 deg about x
    T[:3, 3] = [0.2, 0.0, 0.4]
    tfs = [StaticTransform("base_link", "lidar", np.eye(4)), StaticTransform("base_link", "imu_link", T)]

    def log(name: str, frame: str) -> object:
        path = tmp_path / name
        with LogWriter(path) as w:
            w.write_tf_static(tfs, stamp_ns=1_000_000_000)
            for k in range(3):
                w.write_imu("/imu/data", ImuSample(1_000_000_000 + k * 10_000_000, np.zeros(3),
                                                   np.array([0.0, 0.0, -9.8]), frame_id=frame), 1e-6, 1e-4)
        return path

    base = load_profile(None)
    from_messages = base.model_copy(update={"imu": base.imu.model_copy(update={"frame_id": None})})
    found = LogSensors.open(log("mounted.mcap", "imu_link"), from_messages).imu_mount()
    np.testing.assert_allclose(found, T, atol=1e-12)
    assert LogSensors.open(log("body.mcap", "base_link"), from_messages).imu_mount() is None
    cfg = with_imu_mount(load_fusion_config(), found)
    np.testing.assert_allclose(cfg.imu.rotation_rpy_deg, (180.0, 0.0, 0.0), atol=1e-9)
    np.testing.assert_allclose(cfg.imu.lever_arm, (0.2, 0.0, 0.4), atol=1e-12)
    own = load_fusion_config(overrides={"imu": {"rotation_rpy_deg": [0.0, 0.0, 90.0]}})
    assert with_imu_mount(own, found).imu.rotation_rpy_deg == (0.0, 0.0, 90.0)  # the config wins


def test_mapless_presets_resolve():
    from da4ad.pipeline import resolve_configs

    eskf, _ = resolve_configs(load_replay_config(None), mapless=True)
    assert eskf.estimator == "eskf" and not eskf.visual.enabled and not eskf.height.enabled
    smoother, _ = resolve_configs(load_replay_config(None, {"estimator": "smoother"}), mapless=True)
    assert smoother.estimator == "smoother" and not smoother.visual.enabled
    assert not smoother.gnss.error_state.enabled and smoother.gnss.inflation == 3.0
