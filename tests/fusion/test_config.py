"""Fusion configs: the packaged presets load; bad keys, types and variances name key and file."""

from __future__ import annotations

from pathlib import Path

import pytest
from da4ad.fusion.config import FusionConfig, load_fusion_config
from da4ad.fusion.estimator import make_estimator
from da4ad.io.config import packaged_config
from da4ad.io.errors import ConfigError

PRESETS = ["fusion/default.yaml", "fusion/smoother.yaml"]


@pytest.mark.parametrize("preset", PRESETS)
def test_presets_load(preset):
    """The packaged presets load (each holds only deviations from the model's defaults:
    tests/test_config_defaults.py)."""
    assert isinstance(load_fusion_config(packaged_config(preset)), FusionConfig)


def test_default_preset_is_the_model_defaults():
    assert load_fusion_config() == FusionConfig()


def test_noise_fields_have_units_in_comments():
    """The defaults live in fusion/config.py: its noise and time fields carry their units."""
    import da4ad.fusion.config as config_module
    lines = Path(config_module.__file__).read_text().splitlines()
    for i, line in enumerate(lines):
        name, _, rest = line.strip().partition(":")
        value = rest.partition(" = ")[2]
        noise_or_time = name.endswith("_s") or any(k in name for k in ("noise_density", "random_walk", "sigma"))
        if line.startswith("    ") and value and not value[:1].isupper() and noise_or_time:
            assert "#" in line or lines[i - 1].strip().startswith("#"), line  # on it or just above


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "fusion.yaml"
    p.write_text(text)
    return p


@pytest.mark.parametrize("text, key", [
    ("imu:\n  accelerometer_noise_densty: 1.0e-3\n", "imu.accelerometer_noise_densty"),
    ("imu:\n  gyroscope_noise_density: -1.0e-4\n", "imu.gyroscope_noise_density"),
    ("visual:\n  variance_floor: [1.0e-4, -1.0, 1.0e-6]\n", "visual.variance_floor.1"),
    ("height:\n  sigma: 0.0\n", "height.sigma"),
    ("visual:\n  gate: {probability: 1.5}\n", "visual.gate.probability"),
    ("propagation:\n  integration: euler\n", "propagation.integration"),
    ("propagation:\n  batch_size: many\n", "propagation.batch_size"),
    ("time:\n  history_s: 0.5\n  max_measurement_delay_s: 1.0\n", "time"),
    ("estimator: ukf\n", "estimator"),
    # wrong types are not coerced, and a NaN or an infinity is no lever arm or height
    ("visual:\n  inflation: '2.0'\n", "visual.inflation"),
    ("visual:\n  enabled: 'yes'\n", "visual.enabled"),
    ("propagation:\n  estimate_gravity: 1\n", "propagation.estimate_gravity"),
    ("gnss:\n  lever_arm: [0.0, .nan, 1.5]\n", "gnss.lever_arm.1"),
    ("height:\n  body_height: .inf\n", "height.body_height"),
    ("init:\n  initial_height: .nan\n", "init.initial_height"),
])
def test_bad_values_name_key_and_file(tmp_path, text, key):
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as err:
        load_fusion_config(path)
    msg = str(err.value)
    assert str(path) in msg and f": {key}:" in msg, msg


def test_retired_key_of_old_tuned_configs_is_ignored(tmp_path, caplog):
    """height.gradient_step (never read) is gone; a tuned config an earlier da4ad tune wrote
    still loads, with a warning naming the key."""
    cfg = load_fusion_config(write(tmp_path, "height:\n  gradient_step: 0.5\n  sigma: 0.07\n"))
    assert cfg.height.sigma == 0.07 and "gradient_step" not in cfg.height.model_dump()
    assert "height.gradient_step" in caplog.text


def test_missing_file_and_overrides(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_fusion_config(tmp_path / "nope.yaml")
    cfg = load_fusion_config(overrides={"visual": {"inflation": 2.5}})
    assert cfg.visual.inflation == 2.5
    # The schema's defaults are the default file's values.
    assert load_fusion_config() == FusionConfig()


def test_factory_picks_the_estimator():
    from da4ad.fusion.eskf import Eskf
    assert isinstance(make_estimator(load_fusion_config()), Eskf)
