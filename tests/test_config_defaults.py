"""One source of defaults: the typed config models hold them; a packaged preset holds only its
deviations from them.

Every YAML file under configs/ loads with its own loader. For the presets whose loader is a plain
``load_config(Model, path)`` (visual_meas, fusion) each key the file sets is a deviation: taking it
out must change the loaded config (a key that repeats a default fails the test), and the test
lists the deviations each preset holds. The replay, simulator and profile presets are loaded
(their loaders resolve preset names first) and their deviations are listed, not yet enforced.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from pydantic import BaseModel

from da4ad.io.config import packaged_config, read_yaml, validate

CONFIGS = packaged_config("visual_meas/localizer.yaml").parents[1]


def _visual_meas(name: str) -> tuple[type[BaseModel], Callable[[Path], BaseModel]]:
    from da4ad.visual_meas.evaluate import EvaluateConfig, load_evaluate_config
    from da4ad.visual_meas.localizer import LocalizerConfig, load_localizer_config
    from da4ad.visual_meas.mapping import MappingConfig, load_mapping_config
    from da4ad.visual_meas.train import TrainConfig, load_train_config
    if name.startswith("localizer"):
        return LocalizerConfig, load_localizer_config
    return {"mapping": (MappingConfig, load_mapping_config), "train": (TrainConfig, load_train_config),
            "evaluate": (EvaluateConfig, load_evaluate_config)}[name]


def _fusion(name: str) -> tuple[type[BaseModel], Callable[[Path], BaseModel]]:
    from da4ad.fusion.config import FusionConfig, load_fusion_config
    return FusionConfig, load_fusion_config


# presets whose every key must be a deviation from the model's defaults, and the deviations each holds
STRICT: dict[str, list[str]] = {
    "visual_meas/localizer.yaml": [],
    "visual_meas/localizer_strict.yaml": ["na_max_std"],
    "visual_meas/mapping.yaml": [],
    "visual_meas/train.yaml": [],
    "visual_meas/evaluate.yaml": [],
    "fusion/default.yaml": [],
    "fusion/gnss_imu.yaml": ["visual.enabled", "visual.error_state.enabled", "gnss.use_z", "height.enabled"],
    "fusion/smoother.yaml": ["estimator", "visual.inflation", "visual.gate.probability", "visual.error_state.enabled",
                             "gnss.error_state.enabled", "time.processing_delay_s"],
    "fusion/gnss_imu_smoother.yaml": ["estimator", "visual.enabled", "visual.error_state.enabled", "gnss.use_z",
                                      "gnss.inflation", "gnss.error_state.enabled", "height.enabled"],
}


def _load_other(rel: str) -> BaseModel | dict[str, Any]:
    """Presets with loaders of their own (names resolved before validation)."""
    path = CONFIGS / rel
    if rel.startswith("replay/"):
        from da4ad.pipeline import load_replay_config
        return load_replay_config(path)
    if rel == "sim/default.yaml":
        from da4ad.sim.config import load_sim_config
        return load_sim_config(path)
    if rel.startswith("sim/conditions/"):
        from da4ad.sim.conditions import load_condition
        return load_condition(path)
    if rel.startswith("sim/faults/"):
        from da4ad.sim.faults import load_fault_preset
        return load_fault_preset(path.stem)
    if rel.startswith("sim/cameras/"):
        from da4ad.sim.config import load_camera_preset
        return load_camera_preset(path.stem)
    if rel.startswith("profiles/"):
        from da4ad.io.profile import load_profile
        return load_profile(path)
    raise AssertionError(f"configs/{rel}: no loader known to this test; add it")


def _leaves(data: Any, prefix: str = "") -> Iterator[str]:
    """Dotted paths of the leaves of a YAML mapping (a list or an empty mapping is one leaf)."""
    if isinstance(data, dict) and data:
        for k, v in data.items():
            yield from _leaves(v, f"{prefix}{k}.")
    elif prefix:
        yield prefix[:-1]


def _without(data: dict[str, Any], dotted: str) -> dict[str, Any]:
    """``data`` with the leaf ``dotted`` taken out (and the mappings it leaves empty)."""
    out = copy.deepcopy(data)
    parts = dotted.split(".")
    nodes = [out]
    for p in parts[:-1]:
        nodes.append(nodes[-1][p])
    del nodes[-1][parts[-1]]
    for node, key in zip(reversed(nodes[:-1]), reversed(parts[:-1])):
        if node[key] == {}:
            del node[key]
    return out


def deviations(model: type[BaseModel], path: Path) -> tuple[list[str], list[str]]:
    """(deviations, repeats) of a preset: the keys whose removal changes the loaded config, and
    those whose removal does not (they repeat a default)."""
    data = read_yaml(path, allow_empty=True)
    full = validate(model, data, str(path)).model_dump(mode="json")
    dev, rep = [], []
    for leaf in _leaves(data):
        same = validate(model, _without(data, leaf), str(path)).model_dump(mode="json") == full
        (rep if same else dev).append(leaf)
    return dev, rep


def _all_presets() -> list[str]:
    return sorted(str(p.relative_to(CONFIGS)) for p in CONFIGS.rglob("*.yaml"))


@pytest.mark.parametrize("rel", _all_presets())
def test_every_packaged_preset_loads(rel: str) -> None:
    folder, name = rel.split("/")[0], Path(rel).stem
    if folder in ("visual_meas", "fusion"):
        model, loader = (_visual_meas if folder == "visual_meas" else _fusion)(name)
        assert isinstance(loader(CONFIGS / rel), model)
    else:
        assert _load_other(rel) is not None


@pytest.mark.parametrize("rel", sorted(STRICT))
def test_preset_holds_only_deviations(rel: str) -> None:
    folder, name = rel.split("/")[0], Path(rel).stem
    model, _ = (_visual_meas if folder == "visual_meas" else _fusion)(name)
    dev, rep = deviations(model, CONFIGS / rel)
    assert not rep, f"configs/{rel} repeats model defaults (not deviations): {rep}"
    assert dev == STRICT[rel], f"configs/{rel}: deviations {dev}"


def test_every_strict_folder_preset_is_listed() -> None:
    """A new visual_meas or fusion preset is held to the rule too."""
    assert sorted(r for r in _all_presets() if r.split("/")[0] in ("visual_meas", "fusion")) == sorted(STRICT)


def test_localizer_default_config_is_the_packaged_one() -> None:
    from da4ad.visual_meas.localizer import LocalizerConfig, load_localizer_config
    assert load_localizer_config() == LocalizerConfig()
