"""The town's settings (:class:`TownConfig`), town styles (presets of its keys in
``configs/sim/towns/``, or a seeded mix of them: ``style: random``) and a later trial's map changes
(:class:`MapChanges`, applied by sim/town/changes.py). Light imports: the sim config loads it."""

from __future__ import annotations

from typing import Any

import numpy as np
from pydantic import Field, model_validator

from da4ad.io.config import StrictModel, read_yaml, validate
from da4ad.io.errors import ConfigError

from ..conditions import preset_names, preset_path

RGB = tuple[float, float, float]

STYLE_DIR = "sim/towns"  # configs/sim/towns/<name>.yaml: town styles (keys of TownConfig)
RANDOM_STYLE = "random"  # style drawn from the town seed: a random mix of the presets

# Keys that came with town styles: left out of the trial fingerprint while at their defaults (the
# default config's logs keep their bytes).
STYLE_KEYS = ("style", "facade_weights", "facade_tint", "road_tint", "sidewalk_tint", "lane_width_m",
              "lanes_per_direction", "sidewalk_width_m", "courtyard_plants", "parked_car_share",
              "sign_probability", "blade_sign_probability", "asphalt_cracks", "asphalt_patches",
              "paving_slabs", "brick_colors")

FACADES = ("brick_windows_a", "brick_windows_b", "plaster_windows_a", "plaster_windows_b", "office_windows")


class TownConfig(StrictModel):
    """How the town is furnished (metres unless noted)."""

    radius_m: float = Field(170.0, gt=20.0)  # grid cells whose centre is this close to the route are built
    tile_m: float = Field(16.0, gt=4.0)  # culling tile edge
    texture_size: int = Field(512, ge=64, le=2048)  # texels per layer edge (power of two)
    road_grid_m: float = Field(8.0, gt=0.5)  # road surface tessellation
    skirt_grid_m: float = Field(25.0, gt=1.0)  # tessellation of the ground outside the blocks
    skirt_margin_m: float = Field(250.0, ge=0.0)  # how far the open ground reaches past the town
    contour_rays: int = Field(720, ge=90)  # rays per block outline before simplification
    curb_stone_m: float = Field(0.25, gt=0.0)  # width of the curb stone ring
    storeys: tuple[int, int] = (2, 6)  # upper storeys range (above the ground floor)
    ground_floor_m: float = Field(4.0, gt=2.0)  # ground-floor height
    storey_m: float = Field(3.2, gt=2.0)  # upper-storey height
    building_width_m: tuple[float, float] = (9.0, 24.0)
    building_depth_m: tuple[float, float] = (10.0, 18.0)
    setback_m: tuple[float, float] = (0.0, 3.5)  # facade distance behind the sidewalk
    gap_probability: float = Field(0.25, ge=0.0, le=1.0)  # chance of a gap after a building
    gap_m: tuple[float, float] = (3.0, 14.0)
    shop_probability: float = Field(0.55, ge=0.0, le=1.0)  # ground floor is a shop
    street_light_spacing_m: float = Field(28.0, gt=5.0)
    tree_spacing_m: float = Field(11.0, gt=3.0)
    tree_lined_probability: float = Field(0.7, ge=0.0, le=1.0)  # per block side
    parking_spacing_m: float = Field(6.3, gt=4.5)  # parking spot pitch along curbs
    traffic_light_probability: float = Field(0.4, ge=0.0, le=1.0)  # per intersection
    furniture_per_100m: float = Field(4.0, ge=0.0)  # benches, bins, bollards, hydrants

    # Style. A preset of configs/sim/towns/ (old_town, suburb, downtown, industrial), "random" (a
    # seeded mix of the presets, drawn from the town seed) or a YAML path: the loader fills every key
    # the town does not give itself from it (a key given here wins); None: the keys as given.
    style: str | None = None
    # relative weights (unitless) of the upper-storey facade families, in FACADES order: brick a,
    # brick b, plaster a, plaster b, office curtain wall
    facade_weights: tuple[float, float, float, float, float] = (0.22, 0.18, 0.25, 0.2, 0.15)
    facade_tint: RGB = (1.0, 1.0, 1.0)  # unitless multiplier of every facade's wall colour
    road_tint: RGB = (1.0, 1.0, 1.0)  # unitless multiplier of the asphalt texture
    sidewalk_tint: RGB = (1.0, 1.0, 1.0)  # unitless multiplier of the sidewalk paving
    lane_width_m: tuple[float, float] | None = None  # m, range the town's lane width is drawn from (None: the route's)
    lanes_per_direction: int | None = Field(None, ge=1, le=3)  # lanes each way (None: the route's)
    sidewalk_width_m: tuple[float, float] | None = None  # m, range of the sidewalk width (None: the route's)
    courtyard_plants: tuple[int, int] = (2, 6)  # range of trees and bushes tried per block interior
    parked_car_share: float = Field(1.0, ge=0.0, le=1.0)  # unitless multiplier of a condition's parked_car_density
    sign_probability: float = Field(0.25, ge=0.0, le=1.0)  # extra sign (speed, warning, parking) per approach
    blade_sign_probability: float = Field(0.3, ge=0.0, le=1.0)  # projecting sign per shop
    asphalt_cracks: int = Field(5, ge=0, le=40)  # cracks per 4 m asphalt texture tile
    asphalt_patches: int = Field(1, ge=0, le=6)  # repaired rectangles per asphalt tile
    paving_slabs: int = Field(8, ge=2, le=32)  # sidewalk slabs per 4 m paving tile edge
    brick_colors: tuple[RGB, RGB] = ((0.55, 0.24, 0.16), (0.72, 0.6, 0.42))  # sRGB-ish base of the two brick facades

    @model_validator(mode="after")
    def _check_ranges(self) -> "TownConfig":
        for key in ("storeys", "building_width_m", "building_depth_m", "setback_m", "gap_m", "lane_width_m",
                    "sidewalk_width_m", "courtyard_plants"):
            value = getattr(self, key)
            if value is not None and value[0] > value[1]:
                raise ValueError(f"{key}: expected (low, high) with low <= high, got {value}")
        if self.lane_width_m is not None and self.lane_width_m[0] <= 2.0:
            raise ValueError(f"lane_width_m: lanes narrower than 2 m, got {self.lane_width_m}")
        if self.sidewalk_width_m is not None and self.sidewalk_width_m[0] < 0.0:
            raise ValueError(f"sidewalk_width_m: expected >= 0 m, got {self.sidewalk_width_m}")
        if sum(self.facade_weights) <= 0 or min(self.facade_weights) < 0:
            raise ValueError(f"facade_weights: expected weights >= 0 with a positive sum, got {self.facade_weights}")
        return self

    @property
    def facade_p(self) -> np.ndarray:
        """The facade families' probabilities (FACADES order)."""
        w = np.array(self.facade_weights, float)
        return w if self.facade_weights == TownConfig.model_fields["facade_weights"].default else w / w.sum()


def style_names() -> list[str]:
    """The packaged town styles (``configs/sim/towns/*.yaml``) and ``random``."""
    return preset_names(STYLE_DIR) + [RANDOM_STYLE]


def load_style(name_or_path: str, seed: int, where: str = "town.style") -> dict[str, Any]:
    """The TownConfig keys of a style: a packaged preset by name, a YAML file by path, or ``random``
    (a seeded mix of every packaged preset, :func:`random_style`). A preset's keys are validated
    as TownConfig keys: an unknown or bad key is a ConfigError naming the file and the key."""
    if name_or_path == RANDOM_STYLE:
        return random_style(seed)
    is_path = name_or_path.endswith((".yaml", ".yml")) or "/" in name_or_path
    if not is_path and name_or_path not in style_names():
        raise ConfigError(f"{where}: unknown style {name_or_path!r}; valid: {', '.join(style_names())} or a YAML path")
    path = preset_path(STYLE_DIR, name_or_path, f"{where} {name_or_path!r}")
    data = read_yaml(path)
    if "style" in data:
        raise ConfigError(f"{path}: style: a town style holds TownConfig keys, not another style")
    validate(TownConfig, data, str(path))
    return data


def random_style(seed: int) -> dict[str, Any]:
    """A town style drawn from ``seed``: a convex mix of the packaged presets (Dirichlet weights,
    concentration 0.5: most draws lean on one or two presets). Every number lies within the presets'
    range; counts are rounded; keys a preset leaves out count at TownConfig's defaults."""
    names = preset_names(STYLE_DIR)
    presets = [load_style(n, seed) for n in names]
    keys = sorted({k for p in presets for k in p})
    w = np.random.default_rng([seed, 43]).dirichlet(np.full(len(presets), 0.5))
    defaults = TownConfig().model_dump(mode="json")
    out: dict[str, Any] = {}
    for key in keys:
        values = [p.get(key, defaults[key]) for p in presets]
        if any(v is None for v in values):  # e.g. the route's lane width in one preset: mix those that set it
            given = [(wk, v) for wk, v in zip(w, values) if v is not None]
            if sum(wk for wk, _ in given) < 0.5 * sum(w):
                continue
            wsum = sum(wk for wk, _ in given)
            arr = sum(wk * np.asarray(v, float) for wk, v in given) / wsum
        else:
            arr = sum(wk * np.asarray(v, float) for wk, v in zip(w, values))
        integral = all(_integral(v) for v in values if v is not None)
        val = np.rint(arr).astype(int) if integral else arr
        out[key] = val.tolist() if np.ndim(val) else (int(val) if integral else float(val))
    return out


def _integral(value: Any) -> bool:
    """True if ``value`` (a number or nested lists of numbers) holds only integers."""
    if isinstance(value, (list, tuple)):
        return all(_integral(v) for v in value)
    return isinstance(value, int) and not isinstance(value, bool)


def resolve_town_style(data: dict[str, Any], source: str, seed: int) -> dict[str, Any]:
    """The sim config mapping ``data`` with ``town.style`` resolved: the style's keys fill those the
    town does not give itself. ``seed``: the town seed (``random`` is drawn from it)."""
    town = data.get("town")
    if not isinstance(town, dict) or town.get("style") is None:
        return data
    name = town["style"]
    if not isinstance(name, str):
        raise ConfigError(f"{source}: town.style: expected a style name ({', '.join(style_names())}) "
                          f"or a YAML path, got {name!r}")
    return dict(data, town={**load_style(name, seed, f"{source}: town.style"), **town})


def styled_town(style: str, seed: int, **keys: Any) -> TownConfig:
    """A TownConfig of a style (as the loader resolves ``town.style``) with ``keys`` on top."""
    return validate(TownConfig, {**load_style(style, seed), "style": style, **keys}, f"town style {style}")


class MapChanges(StrictModel):
    """How a later trial's town differs from the mapping trial's (shares are unitless, 0..1)."""

    repainted_facades: float = Field(0.0, ge=0.0, le=1.0)  # share of buildings with repainted facades
    removed_signs: float = Field(0.0, ge=0.0, le=1.0)  # share of the map's sign posts taken away
    added_signs: float = Field(0.0, ge=0.0, le=2.0)  # new roadside sign posts, as a share of the map's count
    construction_fences: int = Field(0, ge=0)  # fences, each closing a parking spot of the route's left kerb
    moved_parked_cars: float = Field(0.0, ge=0.0, le=1.0)  # share of parking spots whose car this trial re-draws
    # write /camera/<name>/change_mask (sensor_msgs/Image mono8, the bits CHANGED_NOW | CHANGED_MAP per pixel)
    mask: bool = False
