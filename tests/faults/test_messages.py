"""Error messages that name a list stay one readable line: the first few items, then how many
more (da4ad.io.errors.listing), whatever the list's length."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from da4ad.io.config import load_config
from da4ad.io.errors import LISTED, ConfigError, LogError, listing
from da4ad.io.reader import LogReader
from da4ad.io.records import ImuSample
from da4ad.io.writer import LogWriter
from da4ad.replay_config import ReplayConfig


def test_listing_caps_a_long_list() -> None:
    assert listing([]) == ""
    assert listing(["a", "b"]) == "a, b"
    assert listing(range(LISTED)) == ", ".join(str(i) for i in range(LISTED))
    text = listing(f"/camera/c{i}" for i in range(10_000))
    assert text.startswith("/camera/c0, /camera/c1, ") and text.endswith(f"... and {10_000 - LISTED} more")
    assert text.count("/camera/") == LISTED and len(text) < 200
    assert listing(range(5), limit=2, sep=" | ") == "0 | 1 | ... and 3 more"


def _tiny_log(path: Path) -> Path:
    with LogWriter(path, datum=(39.9, 116.4, 50.0)) as w:
        for k in range(20):
            w.write_imu("/imu/data", ImuSample(1_000_000_000 + k * 5_000_000, np.zeros(3),
                                               np.array([0.0, 0.0, 9.81])), 1e-6, 1e-4)
    return path


def test_many_missing_topics_are_one_short_line(tmp_path: Path) -> None:
    log = _tiny_log(tmp_path / "tiny.mcap")
    wanted = [f"/camera/c{i}/image" for i in range(10_000)]
    with pytest.raises(LogError) as info:
        list(LogReader(log).messages(wanted))
    msg = str(info.value)
    assert "\n" not in msg and len(msg) < 400, msg[:500]
    assert str(log) in msg and "/camera/c0/image" in msg and f"and {10_000 - LISTED} more" in msg
    assert "/imu/data" in msg  # what the log has


def test_a_camera_listed_many_times_is_one_short_line(tmp_path: Path) -> None:
    cfg = tmp_path / "replay.yaml"
    cfg.write_text("cameras: [" + ", ".join(f"c{i % 3000}" for i in range(9000)) + "]\n")
    with pytest.raises(ConfigError) as info:
        load_config(ReplayConfig, cfg)
    msg = str(info.value)
    assert "\n" not in msg and len(msg) < 600, msg[:700]
    assert str(cfg) in msg and "camera 'c0' listed 3 times" in msg and f"and {3000 - LISTED} more" in msg
