"""Typed YAML configs: YAML read with a safe loader into pydantic models that forbid unknown keys.

Every layer declares its config as a subclass of :class:`StrictModel`; :func:`load_config` is the
one place that turns a YAML file into such a model, and the one place that words the error.

YAML is read with ``yaml.safe_load``'s loader plus YAML 1.2's float syntax (PyYAML follows
YAML 1.1, where ``1e-8`` without a dot, or ``1.0e8`` without an exponent sign, is a string),
then validated in pydantic's strict JSON mode: a sequence fills a tuple and an integer a float,
but a quoted number, a 1 for a boolean, a float where a count belongs (``iterations: 2.0e4``)
and a NaN or infinity are errors instead of being coerced (``inflation: "2.0"`` is a typo the
user should hear about, not a silent float).

Untrusted text is bounded before anything is built from it: the file's size
(:data:`MAX_CONFIG_BYTES`), its nesting depth (:data:`MAX_DEPTH`) and the number of values it
stands for once every alias is expanded (:data:`MAX_EXPANDED_NODES`: an alias bomb is a few
hundred bytes that expand to billions of values; it is refused from the composed node graph,
where aliases are still shared, before anything expands them). Invalid UTF-8 is an error naming
its byte offset; a key given twice in one mapping is an error (PyYAML alone keeps the last); an
empty file (or one holding only comments) is an error unless the caller allows it. A camera
list (the value of a key in :data:`CAMERA_LIST_KEYS`, or a named set under ``camera_sets``)
must name at least one camera, and each camera once.
"""

from __future__ import annotations

import datetime
import json
import re
from collections import Counter
from importlib import resources
from pathlib import Path
from typing import Any, TypeVar

import yaml
from pydantic import BaseModel, ConfigDict, ValidationError

from .errors import ConfigError, listing

M = TypeVar("M", bound=BaseModel)

MAX_CONFIG_BYTES = 128 << 10  # bytes: ten times the largest real config; bounds the parse time
# (PyYAML's pure-Python parser reads dense flow lists at about 10-75 us per byte)
MAX_EXPANDED_NODES = 100_000  # values a document stands for with every alias expanded
MAX_DEPTH = 64  # nesting levels of mappings and sequences
# Keys whose value lists cameras (names, or mappings with a ``name``); ``camera_sets`` holds
# named lists of camera names.
CAMERA_LIST_KEYS = frozenset({"cameras", "default_cameras", "rig"})
_MERGE_TAG = "tag:yaml.org,2002:merge"


class StrictModel(BaseModel):
    """Base for every config block: unknown keys and wrong types are errors, not silence."""

    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True,
                              allow_inf_nan=False)


class _ConfigProblem(Exception):
    """A problem found while composing or constructing; worded with the path by read_yaml."""


class _Loader(yaml.SafeLoader):
    """``yaml.safe_load``'s loader (no tags that build objects), with YAML 1.2 floats; a key
    given twice in one mapping is refused instead of silently keeping the last."""

    def construct_mapping(self, node: yaml.Node, deep: bool = False) -> dict[Any, Any]:
        if isinstance(node, yaml.MappingNode):
            first_line: dict[Any, int] = {}
            for key_node, _ in node.value:
                if key_node.tag == _MERGE_TAG:  # `<<: *base` keys may be overridden: YAML's merge
                    continue
                key = self.construct_object(key_node, deep=False)
                line = key_node.start_mark.line + 1
                try:
                    if key in first_line:
                        raise _ConfigProblem(f"key {key!r} given twice (line {first_line[key]} "
                                             f"and line {line})")
                    first_line[key] = line
                except TypeError:  # an unhashable key: SafeConstructor words that error below
                    pass
        return super().construct_mapping(node, deep=deep)

    # Nesting is bounded while scanning: PyYAML's scanner and composer take time quadratic in the
    # depth (1600 nested brackets: 6 s) and recurse once per level.
    def fetch_flow_collection_start(self, TokenClass: type) -> None:
        if self.flow_level >= MAX_DEPTH:
            raise _ConfigProblem(f"nested deeper than {MAX_DEPTH} levels (line {self.get_mark().line + 1})")
        super().fetch_flow_collection_start(TokenClass)

    def add_indent(self, column: int) -> bool:
        if len(self.indents) >= MAX_DEPTH:
            raise _ConfigProblem(f"nested deeper than {MAX_DEPTH} levels (line {self.get_mark().line + 1})")
        return super().add_indent(column)


_Loader.add_implicit_resolver(  # what YAML 1.1's float pattern misses: 1e-8, 1.0e8, 2E3
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$"),
    list("-+0123456789."))


def _check_expansion(root: yaml.Node) -> None:
    """Refuse a node graph nested deeper than MAX_DEPTH, holding a cycle (an alias inside its own
    anchor), or standing for more than MAX_EXPANDED_NODES values with every alias expanded.
    Shared (aliased) nodes are counted once per use but visited once: linear in the graph."""
    size: dict[int, int] = {}
    on_path: set[int] = set()
    shared = False  # a node reached twice: an alias
    # iterative post-order walk: (node, depth, children pushed?)
    stack: list[tuple[yaml.Node, int, bool]] = [(root, 1, False)]
    while stack:
        node, depth, expanded = stack.pop()
        key = id(node)
        if expanded:
            on_path.discard(key)
            total = 1 + sum(size[id(c)] for c in _children(node))
            if total > MAX_EXPANDED_NODES:
                what = ("expands to more than {} values through its aliases (an alias bomb?)" if shared
                        else "holds more than {} values, too many for a config")
                raise _ConfigProblem(what.format(MAX_EXPANDED_NODES) + f"; refused (line {node.start_mark.line + 1})")
            size[key] = total
            continue
        if key in size:
            shared = True
            continue
        if key in on_path:
            raise _ConfigProblem(f"an alias refers to its own anchor (line {node.start_mark.line + 1})")
        if depth > MAX_DEPTH:
            raise _ConfigProblem(f"nested deeper than {MAX_DEPTH} levels (line {node.start_mark.line + 1})")
        children = _children(node)
        if not children:
            size[key] = 1
            continue
        on_path.add(key)
        stack.append((node, depth, True))
        for c in children:
            if id(c) in size:
                shared = True
            else:
                stack.append((c, depth + 1, False))


def _children(node: yaml.Node) -> list[yaml.Node]:
    if isinstance(node, yaml.SequenceNode):
        return list(node.value)
    if isinstance(node, yaml.MappingNode):
        return [n for pair in node.value for n in pair]
    return []


def packaged_config(relative: str) -> Path:
    """Path of a config shipped in the package, e.g. ``packaged_config("sim/default.yaml")``."""
    path = Path(str(resources.files("da4ad.configs").joinpath(relative)))
    if not path.is_file():
        raise ConfigError(f"{relative}: no such packaged config (looked in {path.parent})")
    return path


def is_packaged(path: str | Path) -> bool:
    """Whether ``path`` is one of the configs shipped in the package (configs/)."""
    root = Path(str(resources.files("da4ad.configs"))).resolve()
    return Path(path).resolve().is_relative_to(root)


def read_yaml(path: str | Path, allow_empty: bool = False) -> dict[str, Any]:
    """Read a YAML mapping (safe loader, YAML 1.2 floats, the bounds of the module docstring).
    A missing, oversized, non-UTF-8, invalid or non-mapping file is a ConfigError naming it; so
    is an empty one unless ``allow_empty`` (then it reads as ``{}``: every default)."""
    path = Path(path)
    try:
        with path.open("rb") as f:
            raw = f.read(MAX_CONFIG_BYTES + 1)
    except OSError as err:
        raise ConfigError(f"{path}: cannot read config ({err.strerror or err})") from None
    if len(raw) > MAX_CONFIG_BYTES:
        raise ConfigError(f"{path}: config larger than {MAX_CONFIG_BYTES} bytes; refused")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise ConfigError(f"{path}: not valid UTF-8 at byte {err.start} ({err.reason})") from None
    data = _parse(text, path)
    if data is None:
        if allow_empty:
            return {}
        raise ConfigError(f"{path}: empty config (no settings; pass no config file to use the defaults)")
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level, got {type(data).__name__}")
    return data


def _parse(text: str, path: Path) -> Any:
    """One YAML document of ``text``: composed, bounded, then constructed."""
    loader: _Loader | None = None
    try:
        loader = _Loader(text)  # the reader checks the characters here already
        node = loader.get_single_node()
        if node is None:
            return None
        _check_expansion(node)
        return loader.construct_document(node)
    except _ConfigProblem as err:
        raise ConfigError(f"{path}: {err}") from None
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise ConfigError(f"{path}: not valid YAML{where}") from None
    except RecursionError:
        raise ConfigError(f"{path}: nested too deeply to read") from None
    except (ValueError, OverflowError) as err:  # a scalar the constructor cannot build (2026-13-45)
        raise ConfigError(f"{path}: not valid YAML ({str(err).splitlines()[0] if str(err) else err!r})") from None
    finally:
        if loader is not None:
            loader.dispose()


def check_camera_lists(data: Any, source: str, where: str = "") -> None:
    """Every camera list in YAML-shaped ``data`` names at least one camera, each once;
    ConfigError naming the source and the dotted key otherwise."""
    if isinstance(data, dict):
        for key, value in data.items():
            dotted = f"{where}.{key}" if where else str(key)
            if key in CAMERA_LIST_KEYS and isinstance(value, (list, tuple)):
                _check_camera_list(value, source, dotted)
            elif key == "camera_sets" and isinstance(value, dict):
                for name, names in value.items():
                    if isinstance(names, (list, tuple)):
                        _check_camera_list(names, source, f"{dotted}.{name}")
            else:
                check_camera_lists(value, source, dotted)
    elif isinstance(data, (list, tuple)):
        for i, value in enumerate(data):
            check_camera_lists(value, source, f"{where}.{i}" if where else str(i))


def _check_camera_list(values: list[Any] | tuple[Any, ...], source: str, key: str) -> None:
    if not values:
        raise ConfigError(f"{source}: {key}: empty camera list (name at least one camera)")
    counts = Counter(n for n in (v.get("name") if isinstance(v, dict) else v for v in values)
                     if isinstance(n, str))
    repeated = [n for n, count in counts.items() if count > 1]
    if repeated:
        raise ConfigError(f"{source}: {key}: " + listing(f"camera {n!r} listed {counts[n]} times"
                                                         for n in repeated) + " (name each camera once)")


def validate(model: type[M], data: dict[str, Any], source: str) -> M:
    """Validate ``data`` (YAML-shaped: mappings, sequences, scalars) into ``model`` strictly (see
    the module docstring); the error names the source, the dotted key and the reason."""
    check_camera_lists(data, source)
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


def load_config(model: type[M], path: str | Path, overrides: dict[str, Any] | None = None,
                allow_empty: bool = False) -> M:
    """Load a YAML file into ``model``; ``overrides`` (nested dict) win over the file's values.
    ``allow_empty``: an empty file means every default (else it is a ConfigError)."""
    data = read_yaml(path, allow_empty=allow_empty)
    if overrides:
        data = deep_merge(data, overrides)
    return validate(model, data, str(path))


def read_preset(path: str | Path | None, preset: str) -> tuple[Path, dict[str, Any]]:
    """The file a loader reads and its mapping: the user's ``path``, or the packaged preset
    ``preset`` (e.g. ``"replay/default.yaml"``) when no ``path`` is given. A packaged preset may be
    empty (presets hold only their deviations from the models' defaults, often none), also when
    a user names one; an empty file of the user's own is a ConfigError (to use the defaults, the
    user names no file)."""
    source = Path(path) if path else packaged_config(preset)
    return source, read_yaml(source, allow_empty=is_packaged(source))


def load_preset(model: type[M], path: str | Path | None, preset: str,
                overrides: dict[str, Any] | None = None) -> M:
    """``model`` from the user's ``path`` or, when none is given, the packaged ``preset``
    (:func:`read_preset`: only a packaged preset may be empty); ``overrides`` win over both."""
    source, data = read_preset(path, preset)
    return validate(model, deep_merge(data, overrides) if overrides else data, str(source))


def deep_merge(base: dict[str, Any], update: dict[str, Any]) -> dict[str, Any]:
    """A new dict: ``update`` merged into ``base`` recursively (mappings merge, the rest replaces)."""
    out = dict(base)
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = value
    return out
