"""Shared inputs of the fault tests: one short simulated clip (a mapping trial with its map and
an online trial), made once per session."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def input_clip(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """3 s of the default route: trial 0 (mapping, LiDAR) and its map, trial 1 (online)."""
    from da4ad.sim.config import load_sim_config
    from da4ad.sim.drive import main as simulate
    from da4ad.visual_meas.config import load_mapping_config
    from da4ad.visual_meas.mapping import main as build_map

    root = tmp_path_factory.mktemp("input_clip")
    cfg = load_sim_config(None, {"drive": {"start_still_s": 0.0, "accel_mps2": 4.0}})
    simulate(cfg, root / "logs", [0, 1], ["front"], 3.0, progress=False)
    mapping = sorted((root / "logs").glob("00_*.mcap"))[0]
    online = sorted((root / "logs").glob("01_*.mcap"))[0]
    return {"root": root, "online": online, "mapping": mapping,
            "map": build_map(load_mapping_config(), mapping, root / "map.db", progress=False)}
