"""Typed YAML configs: YAML read with a safe loader into pydantic models that forbid unknown keys.

Every layer declares its config as a subclass of :class:`StrictModel`; :func:`load_config` is the
one place that turns a YAML file into such a model, and the one place that words the error.

YAML is read with ``yaml.safe_load``'s loader plus YAML 1.2's float syntax (PyYAML follows
YAML 1.1, where ``1e-8`` without a dot, or ``1.0e8`` without an exponent sign, is a string),
then validated in pydantic's strict JSON mode: a sequence fills a tuple and an integer a float,
but a quoted number, a 1 for a boolean, a float where a count belongs (``iterations: 2.0e4``)
and a NaN or infinity are errors instead of being coerced (``inflation: "2.0"`` is a typo the
user should hear about, not a silent float).
"""

from __future__ import annotations

import datetime
import json
import re
from importlib import resources
from pathlib import Path
from typing import Any, TypeVar

import yaml
from pydantic import BaseModel, ConfigDict, ValidationError

from .errors import ConfigError

M = TypeVar("M", bound=BaseModel)


class StrictModel(BaseModel):
    """Base for every config block: unknown keys and wrong types are errors, not silence."""

    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True,
                              allow_inf_nan=False)


class _Loader(yaml.SafeLoader):
    """``yaml.safe_load``'s loader (no tags that build objects), with YAML 1.2 floats."""


_Loader.add_implicit_resolver(  # what YAML 1.1's float pattern misses: 1e-8, 1.0e8, 2E3
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$"),
    list("-+0123456789."))


def packaged_config(relative: str) -> Path:
    """Path of a config shipped in the package, e.g. ``packaged_config("sim/default.yaml")``."""
    path = Path(str(resources.files("da4ad.configs").joinpath(relative)))
    if not path.is_file():
        raise ConfigError(f"{relative}: no such packaged config (looked in {path.parent})")
    return path


def read_yaml(path: str | Path) -> dict[str, Any]:
    """Read a YAML mapping (safe loader, YAML 1.2 floats); a missing file or non-mapping is a ConfigError."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        raise ConfigError(f"{path}: cannot read config ({err.strerror or err})") from None
    try:
        data = yaml.load(text, Loader=_Loader)  # noqa: S506 (a SafeLoader subclass)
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
    """Validate ``data`` (YAML-shaped: mappings, sequences, scalars) into ``model`` strictly (see
    the module docstring); the error names the source, the dotted key and the reason."""
    try:
        text = json.dumps(data, default=_json_value)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"{source}: {err}") from None
    try:
        return model.model_validate_json(text, strict=True)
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


def _json_value(value: Any) -> Any:
    """JSON form of the few non-JSON scalars a config may hold: YAML dates (kept as their text,
    so a date where a number belongs is an error) and numpy values from a caller's overrides."""
    if isinstance(value, (datetime.date, datetime.datetime)):
        return value.isoformat()
    if hasattr(value, "tolist"):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"{type(value).__name__} value {value!r} is not a YAML scalar")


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
