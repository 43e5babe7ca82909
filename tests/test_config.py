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
    ("- a\n- b\n", r"c\.yaml: expected a mapping"),
    ("a: [\n", r"c\.yaml: not valid YAML at line"),
])
def test_errors_name_file_and_key(tmp_path, text, match):
    with pytest.raises(ConfigError, match=match):
        load_config(Outer, write(tmp_path, text))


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
