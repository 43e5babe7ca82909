"""visual_meas tests: make the shared synthetic-scene helpers (vm_synthetic.py) importable and
keep torch to the 2 cores the project targets."""

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
torch.set_num_threads(2)


# ---- session data for the stage tests (mapping, training, localizer, baseline, evaluation) ----
import pytest  # noqa: E402


@pytest.fixture(scope="session")
def sim_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 3 s simulated clip of trials 0 (mapping, LiDAR) and 1, front camera (vm_sim.sim_clip)."""
    from vm_sim import sim_clip

    return sim_clip(tmp_path_factory.mktemp("sim"))


@pytest.fixture(scope="session")
def fresh_weights_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Untrained seeded DA4AD weights (vm_sim.fresh_weights)."""
    from vm_sim import fresh_weights

    return fresh_weights(tmp_path_factory.mktemp("weights") / "fresh.safetensors")


@pytest.fixture(scope="session")
def sim_map(sim_data: Path, fresh_weights_file: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A map (WFPS, 32 keypoints per scale, a frame per metre, SIFT table) of the clip's trial 0,
    built with the untrained weights."""
    from da4ad.visual_meas.config import MappingConfig
    from da4ad.visual_meas.mapping import main

    conf = MappingConfig(spacing_m=1.0, keypoints_per_scale=32, num_candidates=512, sift_features=300)
    return main(conf, sim_data / "00_map_noon.mcap", tmp_path_factory.mktemp("simmap") / "map.db",
                fresh_weights_file, progress=False)
