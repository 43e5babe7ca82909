"""Shared inputs of the fault tests: the session's short simulated clip (tests/conftest.py) and
its map, made once per session."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def input_clip(sim_clip: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """3 s of the default route: trial 0 (mapping, LiDAR) and its map, trial 1 (online)."""
    from da4ad.visual_meas.config import load_mapping_config
    from da4ad.visual_meas.mapping import main as build_map

    root = tmp_path_factory.mktemp("input_clip")
    return {"root": root, "online": sim_clip["online"], "mapping": sim_clip["mapping"],
            "map": build_map(load_mapping_config(), sim_clip["mapping"], root / "map.db", progress=False)}
