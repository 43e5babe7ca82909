"""Typed YAML configs: ``yaml.safe_load`` into pydantic models that forbid unknown keys.

Every layer declares its config as a subclass of :class:`StrictModel`; :func:`load_config` is the
one place that turns a YAML file into such a model, and the one place that words the error.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Any, TypeVar

import yaml
from pydantic import BaseModel, ConfigDict, ValidationError

from .errors import ConfigError

M = TypeVar("M", bound=BaseModel)


class StrictModel(BaseModel):
    """Base for every config block: unknown keys and wrong types are errors, not silence."""

    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)


def packaged_config(relative: str) -> Path:
    """Path of a config shipped in the package, e.g. ``packaged_config("sim/default.yaml")``."""
    path = Path(str(resources.files("da4ad.configs").joinpath(relative)))
    if not path.is_file():
        raise ConfigError(f"{relative}: no such packaged config (looked in {path.parent})")
    return path


def read_yaml(path: str | Path) -> dict[str, Any]:
    """Read a YAML mapping with ``yaml.safe_load``; a missing file or non-mapping is a ConfigError."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        raise ConfigError(f"{path}: cannot read config ({err.strerror or err})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise ConfigError(f"{path}: not valid YAML{where}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level, got {type(data).__name__}")
    return data


def validate(model: type[M], data: dict[str, Any], source: str) -> M:
    """Validate ``data`` into ``model``; the error names the source, the dotted key and the reason."""
    try:
        return model.model_validate(data)
    except ValidationError as err:
        first = err.errors()[0]
        key = ".".join(str(part) for part in first["loc"]) or "<top level>"
        kind = first["type"]
        if kind == "extra_forbidden":
            reason = "unknown key"
        else:
            reason = first["msg"]
            if "input" in first and kind != "missing":
                reason += f" (got {first['input']!r})"
        more = f" (+{len(err.errors()) - 1} more)" if len(err.errors()) > 1 else ""
        raise ConfigError(f"{source}: {key}: {reason}{more}") from None


def load_config(model: type[M], path: str | Path, overrides: dict[str, Any] | None = None) -> M:
    """Load a YAML file into ``model``; ``overrides`` (nested dict) win over the file's values."""
    data = read_yaml(path)
    if overrides:
        data = deep_merge(data, overrides)
    return validate(model, data, str(path))


def deep_merge(base: dict[str, Any], update: dict[str, Any]) -> dict[str, Any]:
    """A new dict: ``update`` merged into ``base`` recursively (mappings merge, the rest replaces)."""
    out = dict(base)
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = value
    return out
