"""A config with an unknown key is refused before the heavy libraries load.

The config modules (da4ad.visual_meas.config, da4ad.sim.config) import pydantic and numpy only,
and the CLI loads a stage's config before it imports the stage, so a bad key is one line and
exit 2 without torch, gtsam, scipy, OpenCV or matplotlib ever loading. Each check runs in a
fresh interpreter (this test process has most of them loaded already).
"""

from __future__ import annotations

import json
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest
from mcap.writer import Writer

HEAVY = ("torch", "gtsam", "scipy", "cv2", "matplotlib", "moderngl")

# Runs in a fresh interpreter: argv[1] a bad config; prints the errors and the heavy modules loaded.
_LOADERS = """
import json, sys
from da4ad.io.errors import ConfigError
from da4ad.sim.config import load_sim_config
from da4ad.visual_meas.config import (load_evaluate_config, load_localizer_config, load_mapping_config,
                                      load_train_config)
errors = []
for load in (load_localizer_config, load_mapping_config, load_train_config, load_evaluate_config, load_sim_config):
    try:
        load(sys.argv[1])
    except ConfigError as err:
        errors.append(str(err))
heavy = sorted({m.split(".")[0] for m in sys.modules} & set(sys.argv[2].split(",")))
print(json.dumps({"errors": errors, "heavy": heavy}))
"""

# Runs the CLI in a fresh interpreter: argv[1] the heavy names, then the CLI's arguments; exits with
# its code and prints the heavy modules it loaded on the last line of stdout.
_CLI = """
import sys
from da4ad.cli import main
rc = main(sys.argv[2:])
print(",".join(sorted({m.split(".")[0] for m in sys.modules} & set(sys.argv[1].split(",")))))
sys.exit(rc)
"""


def _bad_config(tmp_path: Path) -> Path:
    path = tmp_path / "bad.yaml"
    path.write_text("localizer:\n  bogus_key: 1\n")
    return path


def test_config_modules_load_and_refuse_without_heavy_imports(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("bogus_key: 1\n")  # unknown to every one of the five models
    out = subprocess.run([sys.executable, "-c", _LOADERS, str(bad), ",".join(HEAVY)], capture_output=True,
                         text=True, timeout=120, check=True)
    result = json.loads(out.stdout)
    assert result["errors"] == [f"{bad}: bogus_key: unknown key"] * 5
    assert result["heavy"] == []


def _empty_log(path: Path) -> Path:
    with path.open("wb") as f:
        writer = Writer(f)
        writer.start()
        writer.finish()
    return path


def _empty_map(path: Path) -> Path:
    with sqlite3.connect(path) as db:  # an SQLite file: what the CLI's first-bytes check asks of a map
        db.execute("CREATE TABLE t (x)")
    return path


@pytest.mark.parametrize("command", ["build-map", "simulate", "evaluate"])
def test_cli_refuses_an_unknown_key_in_one_line_before_the_stage_loads(tmp_path: Path, command: str) -> None:
    bad = _bad_config(tmp_path)
    args = {"build-map": ["build-map", str(_empty_log(tmp_path / "map.mcap")), "--out", str(tmp_path / "map.db")],
            "simulate": ["simulate", str(tmp_path / "sim")],
            "evaluate": ["evaluate", str(tmp_path), "--map", str(_empty_map(tmp_path / "in.db")),
                         "--out", str(tmp_path / "sim")]}[command] + ["--config", str(bad)]
    out = subprocess.run([sys.executable, "-c", _CLI, ",".join(HEAVY), *args], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 2, out.stderr
    # evaluate's config holds a localizer section: the key inside it is named, in this file
    key = "localizer: bogus_key" if command == "evaluate" else "localizer"
    assert out.stderr.splitlines() == [f"da4ad: error: {bad}: {key}: unknown key"]
    assert out.stdout.splitlines()[-1] == ""  # no heavy module loaded
    assert not (tmp_path / "map.db").exists() and not (tmp_path / "sim").exists()
