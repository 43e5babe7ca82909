"""The replay config models are light: a config with a wrong key is refused with its one-line error
before torch, scipy, gtsam, cv2 or matplotlib load (da4ad/replay_config.py, fusion's lazy package)."""

from __future__ import annotations

import json
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

HEAVY = ("torch", "scipy", "gtsam", "cv2", "matplotlib")

# Runs in a fresh interpreter: what a bad config loads, and the error it gives.
CHILD = f"""
import json, sys
mode, arg = sys.argv[1], sys.argv[2:]
error, rc = "", None
if mode == "load":
    from da4ad.io.errors import ConfigError
    from da4ad.replay_config import ReplayConfig, load_replay_config
    import da4ad.fusion.config
    assert load_replay_config() == ReplayConfig()  # the packaged preset loads light too
    try:
        load_replay_config(arg[0])
    except ConfigError as err:
        error = str(err)
else:
    import contextlib, io
    from da4ad.cli import main
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        rc = main(arg)
    error = err.getvalue()
print(json.dumps({{"error": error, "rc": rc, "heavy": [m for m in {HEAVY!r} if m in sys.modules]}}))
"""


def _child(*args: str) -> dict:
    done = subprocess.run([sys.executable, "-c", CHILD, *args], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.fixture()
def bad(tmp_path: Path) -> Path:
    path = tmp_path / "bad.yaml"
    path.write_text("fusion: default\nbogus_key: 1  # not a ReplayConfig key\n")
    return path


def test_loading_a_bad_replay_config_imports_nothing_heavy(bad):
    got = _child("load", str(bad))
    assert got["error"].startswith(f"{bad}: bogus_key") and "\n" not in got["error"]
    assert got["heavy"] == []


@pytest.mark.parametrize("command", ["replay", "tune"])
def test_the_cli_refuses_a_bad_config_before_any_stage_loads(command, bad, tmp_path):
    log = tmp_path / "log.mcap"
    log.write_bytes(b"\x89MCAP0\r\n" + bytes(64))  # the magic is all the argument check reads
    db = tmp_path / "map.db"
    sqlite3.connect(db).execute("CREATE TABLE t (x)").connection.close()
    out = tmp_path / ("out" if command == "replay" else "tuned.yaml")
    got = _child("cli", command, str(log), "--map", str(db), "--out", str(out), "--config", str(bad))
    assert got["rc"] == 2
    lines = got["error"].strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"da4ad: error: {bad}: bogus_key"), got["error"]
    assert got["heavy"] == [] and not out.exists()
