"""Fixtures every test folder shares, and the kits beside this file (``*_testkit.py``) importable."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from log_testkit import simulated_clip  # noqa: E402  (tests/log_testkit.py)


@pytest.fixture(scope="session")
def sim_clip(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """3 s of the default route, simulated once per session: ``mapping`` (trial 0, with LiDAR) and
    ``online`` (trial 1) logs under ``root``; users put their own outputs in their own folders."""
    return simulated_clip(tmp_path_factory.mktemp("sim_clip"))
