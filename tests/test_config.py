"""The shared YAML config loader: errors name the file and the key."""

from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import Field

from da4ad.io.config import StrictModel, deep_merge, load_config, packaged_config
from da4ad.io.errors import ConfigError


class Inner(StrictModel):
    sigma: float = Field(1.0, ge=0.0)  # m


class Outer(StrictModel):
    name: str = "x"
    inner: Inner = Inner()
    enabled: bool = True
    lever_arm: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "c.yaml"
    p.write_text(text)
    return p


def test_loads_and_overrides(tmp_path):
    cfg = load_config(Outer, write(tmp_path, "name: a\ninner: {sigma: 2.5}\n"), {"inner": {"sigma": 3.0}})
    assert cfg.name == "a" and cfg.inner.sigma == 3.0


@pytest.mark.parametrize("text, match", [
    ("inner: {sigmaa: 1}\n", r"c\.yaml: inner\.sigmaa: unknown key"),
    ("inner: {sigma: -1}\n", r"c\.yaml: inner\.sigma: .*greater than or equal to 0"),
    ("inner: {sigma: abc}\n", r"c\.yaml: inner\.sigma: .*'abc'"),
    # strict: a quoted number, a 1 for a boolean, NaN / inf and a date are not coerced
    ("inner: {sigma: '2.0'}\n", r"c\.yaml: inner\.sigma: Input should be a valid number"),
    ("enabled: 1\n", r"c\.yaml: enabled: Input should be a valid boolean"),
    ("enabled: 'yes'\n", r"c\.yaml: enabled: Input should be a valid boolean"),
    ("lever_arm: [0.1, .nan, 0]\n", r"c\.yaml: lever_arm\.1: Input should be a finite number"),
    ("inner: {sigma: .inf}\n", r"c\.yaml: inner\.sigma: Input should be a finite number"),
    ("inner: {sigma: 2026-12-14}\n", r"c\.yaml: inner\.sigma: Input should be a valid number"),
    ("lever_arm: [0.1, 0.2]\n", r"c\.yaml: lever_arm\.2: Field required"),
    ("- a\n- b\n", r"c\.yaml: expected a mapping"),
    ("a: [\n", r"c\.yaml: not valid YAML at line"),
])
def test_errors_name_file_and_key(tmp_path, text, match):
    with pytest.raises(ConfigError, match=match):
        load_config(Outer, write(tmp_path, text))


@pytest.mark.parametrize("text, value", [("1e-3", 1e-3), ("1e3", 1e3), ("1.5e3", 1.5e3), ("2E-2", 2e-2),
                                         (".5e1", 5.0), ("1.0e-8", 1e-8), ("3", 3.0)])
def test_exponents_without_a_dot_are_numbers(tmp_path, text, value):
    """YAML 1.2 floats: PyYAML alone (YAML 1.1) reads 1e-3 and 1.5e3 as strings, which the strict
    validation would refuse."""
    assert load_config(Outer, write(tmp_path, f"inner: {{sigma: {text}}}\n")).inner.sigma == value


def test_yaml_shapes_fill_their_types(tmp_path):
    """Strict, yet YAML's own shapes still fit: a sequence fills a tuple, an integer a float,
    and numpy values in a caller's overrides are plain numbers."""
    import numpy as np
    cfg = load_config(Outer, write(tmp_path, "lever_arm: [1, 0.5, -2]\ninner: {sigma: 3}\n"),
                      {"enabled": np.bool_(False), "name": "b"})
    assert cfg.lever_arm == (1.0, 0.5, -2.0) and isinstance(cfg.inner.sigma, float)
    assert cfg.enabled is False
    cfg = load_config(Outer, write(tmp_path, "name: a\n"), {"lever_arm": np.array([1.0, 2.0, 3.0])})
    assert cfg.lever_arm == (1.0, 2.0, 3.0)


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="cannot read config"):
        load_config(Outer, tmp_path / "nope.yaml")


def test_yaml_tags_are_not_executed(tmp_path):
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(Outer, write(tmp_path, "name: !!python/object/apply:os.system ['true']\n"))


def test_packaged_config_and_merge():
    assert packaged_config("sim/default.yaml").is_file()
    with pytest.raises(ConfigError, match="no such packaged config"):
        packaged_config("sim/nope.yaml")
    assert deep_merge({"a": {"b": 1, "c": 2}}, {"a": {"b": 3}}) == {"a": {"b": 3, "c": 2}}
