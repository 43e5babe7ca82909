"""One source of defaults: the typed config models hold them; a packaged preset holds only its
deviations from them.

Every YAML file under configs/ loads with its own loader, and every preset but the sensor profile
is held to the rule: each key it sets must be a deviation, i.e. taking it out (a copy of the file
without it, loaded by the same loader) changes what loads. A key that repeats a default fails the
test; for the top-level presets (PINNED) the test also lists the deviations each holds. Loaders
that resolve names first (the simulator's fault presets with their ``base`` and ``severities``,
camera presets, the replay's fusion and localizer presets) are run as they are, so a deviation is
judged on what a run gets.
The packaged sensor profile (configs/profiles/sim.yaml) is exempt: it is the worked example of a
profile, every key written out for a user to copy and edit.
"""

from __future__ import annotations

import copy
import json
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from pydantic import BaseModel

from da4ad.io.config import packaged_config, read_yaml, validate
from da4ad.io.errors import ConfigError

CONFIGS = packaged_config("visual_meas/localizer.yaml").parents[1]
EXEMPT = {"profiles/sim.yaml"}  # a worked example, every key written out (module docstring)


def _visual_meas(name: str) -> Callable[[Path], Any]:
    from da4ad.visual_meas.config import (load_evaluate_config, load_localizer_config, load_mapping_config,
                                          load_train_config)
    if name.startswith("localizer"):
        return load_localizer_config
    return {"mapping": load_mapping_config, "train": load_train_config, "evaluate": load_evaluate_config}[name]


def _fault_levels(path: Path) -> Callable[[Path], Any]:
    """A fault preset at every severity the packaged file has (medium and its ``severities``)."""
    from da4ad.sim.faults import SEVERITIES, load_fault_preset
    levels = read_yaml(path).get("severities", {})
    names = [lv for lv in SEVERITIES if lv == "medium" or lv in levels]
    return lambda p: [load_fault_preset(str(p), lv) for lv in names]


def _camera_preset(p: Path) -> Any:
    from da4ad.sim.config import CameraConfig, load_camera_preset
    return validate(CameraConfig, dict(load_camera_preset(str(p)), name="preset"), str(p))


def loader(rel: str) -> Callable[[Path], Any]:
    """The function that loads preset ``configs/<rel>`` (or a file like it) as a run would."""
    folder, name = rel.split("/")[0], Path(rel).stem
    if folder == "visual_meas":
        return _visual_meas(name)
    if folder == "fusion":
        from da4ad.fusion.config import load_fusion_config
        return load_fusion_config
    if folder == "replay":
        from da4ad.replay_config import load_replay_config
        return load_replay_config
    if rel == "sim/default.yaml":
        from da4ad.sim.config import load_sim_config
        return load_sim_config
    if rel.startswith("sim/conditions/"):
        from da4ad.sim.conditions import load_condition
        return load_condition
    if rel.startswith("sim/faults/"):
        return _fault_levels(CONFIGS / rel)
    if rel.startswith("sim/cameras/"):
        return _camera_preset
    if rel.startswith("sim/towns/"):
        from da4ad.sim.town.config import styled_town
        return lambda p: styled_town(str(p), 0)
    if folder == "profiles":
        from da4ad.io.profile import load_profile
        return load_profile
    raise AssertionError(f"configs/{rel}: no loader known to this test; add it")


# presets and the deviations each holds (every key of each must be one)
PINNED: dict[str, list[str]] = {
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
                                      "gnss.inflation", "gnss.error_state.enabled", "height.enabled",
                                      "smoother.gnss_independent_interval_s"],
    "replay/default.yaml": [],
    "sim/default.yaml": [],
}
# folders of presets that are nothing but their deviations (a condition, a fault class, a lens):
# every key of each must be one, what they are is not pinned here
RULE_ONLY = ("sim/conditions/", "sim/faults/", "sim/cameras/", "sim/towns/")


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


def _plain(value: Any) -> Any:
    if isinstance(value, BaseModel):
        return value.model_dump(mode="json")
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def deviations(load: Callable[[Path], Any], path: Path, scratch: Path) -> tuple[list[str], list[str]]:
    """(deviations, repeats) of the preset at ``path``: the keys whose removal changes what
    ``load`` gives (a copy of the file under ``scratch``, same name, JSON being YAML), and those
    whose removal does not (they repeat a default). A removal that makes the file fail to load
    is a deviation (the key has no default)."""
    data = read_yaml(path, allow_empty=True)
    scratch.mkdir(parents=True, exist_ok=True)
    copy_path = scratch / path.name

    def loaded(d: dict[str, Any]) -> Any:
        copy_path.write_text(json.dumps(d))
        try:
            return _plain(load(copy_path))
        except ConfigError as err:
            return ("ConfigError", str(err))

    full = loaded(data)
    assert not isinstance(full, tuple), f"{path}: {full[1]}"
    dev, rep = [], []
    for leaf in _leaves(data):
        (rep if loaded(_without(data, leaf)) == full else dev).append(leaf)
    return dev, rep


def _all_presets() -> list[str]:
    return sorted(str(p.relative_to(CONFIGS)) for p in CONFIGS.rglob("*.yaml"))


@pytest.mark.parametrize("rel", _all_presets())
def test_every_packaged_preset_loads(rel: str) -> None:
    assert loader(rel)(CONFIGS / rel) is not None


def _held_to_rule() -> list[str]:
    return sorted(set(PINNED) | {r for r in _all_presets() if r.startswith(RULE_ONLY)})


@pytest.mark.parametrize("rel", _held_to_rule())
def test_preset_holds_only_deviations(rel: str, tmp_path: Path) -> None:
    dev, rep = deviations(loader(rel), CONFIGS / rel, tmp_path)
    assert not rep, f"configs/{rel} repeats model defaults (not deviations): {rep}"
    if rel in PINNED:
        assert dev == PINNED[rel], f"configs/{rel}: deviations {dev}"


def test_every_preset_is_held_to_the_rule() -> None:
    """A new preset is held to the rule too (pinned or in a RULE_ONLY folder), unless exempt."""
    assert sorted(set(_all_presets()) - EXEMPT) == _held_to_rule()


def test_a_repeated_default_is_found(tmp_path: Path) -> None:
    """The check itself: a preset that repeats one default and changes another reports both."""
    from da4ad.sim.conditions import Condition, load_condition
    preset = tmp_path / "probe.yaml"
    preset.write_text(f"cloud_cover: {Condition().cloud_cover}\nfog_density: 0.01\n")
    assert deviations(load_condition, preset, tmp_path / "scratch") == (["fog_density"], ["cloud_cover"])


def test_localizer_default_config_is_the_packaged_one() -> None:
    from da4ad.visual_meas.config import LocalizerConfig, load_localizer_config
    assert load_localizer_config() == LocalizerConfig()
