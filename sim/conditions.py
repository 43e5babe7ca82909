"""Appearance conditions of one trial: light, weather, season, traffic, camera effects.

A :class:`Condition` is plain data (a pydantic StrictModel): the renderer reads the lighting,
weather and lens fields, the town's :meth:`~da4ad.sim.town.build.Town.trial_scene` reads the densities
of parked cars, moving traffic and pedestrians. Presets live one per file in
``configs/sim/conditions/<name>.yaml`` and are loaded with :func:`load_condition`.

Conventions: sun azimuth is a compass bearing (0 = north, 90 = east, clockwise seen from above)
in degrees, elevation above the horizon in degrees (negative = below, i.e. night); colours are
linear RGB in [0, 1]; intensities are linear radiance multipliers (1.0 = a white diffuse surface
lit at normal incidence reads about 1.0 before exposure).
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import numpy as np
from pydantic import Field

from da4ad.io.config import StrictModel, deep_merge, packaged_config, read_yaml, validate
from da4ad.io.errors import ConfigError

RGB = tuple[float, float, float]

_PRESET_DIR = "sim/conditions"


class Condition(StrictModel):
    """Everything that changes the look of a trial (the static town stays the same)."""

    name: str = "custom"

    # Sun and sky.
    sun_azimuth_deg: float = Field(200.0, ge=-360.0, le=360.0)  # compass bearing of the sun
    sun_elevation_deg: float = Field(55.0, ge=-90.0, le=90.0)  # above the horizon
    sun_color_temperature_k: float = Field(5600.0, ge=1000.0, le=15000.0)  # K, sun colour
    sun_intensity: float = Field(3.0, ge=0.0)  # linear irradiance multiplier of direct sun
    ambient_intensity: float = Field(0.55, ge=0.0)  # sky (hemisphere) light multiplier
    ambient_color: RGB = (0.75, 0.85, 1.0)  # linear RGB of the sky light
    sky_zenith_color: RGB = (0.18, 0.36, 0.80)  # linear RGB radiance of the sky overhead
    sky_horizon_color: RGB = (0.62, 0.74, 0.92)  # linear RGB radiance at the horizon
    cloud_cover: float = Field(0.2, ge=0.0, le=1.0)  # fraction of sky with clouds
    shadow_strength: float = Field(1.0, ge=0.0, le=1.0)  # 1 = sharp full shadows, 0 = none

    # Weather.
    fog_density: float = Field(0.0, ge=0.0, le=0.2)  # 1/m extinction (visibility ~ 3/density)
    fog_color: RGB = (0.7, 0.72, 0.75)  # linear RGB radiance of the fog
    snow_coverage: float = Field(0.0, ge=0.0, le=1.0)  # 0 none .. 1 everything upward is white
    wet_road: float = Field(0.0, ge=0.0, le=1.0)  # 0 dry .. 1 soaked (dark, specular, puddles)

    # Night.
    night: bool = False  # street lights, lit windows and headlights on
    street_light_intensity: float = Field(6.0, ge=0.0)  # linear radiance at 1 m from a lamp
    street_light_color_temperature_k: float = Field(3000.0, ge=1000.0, le=15000.0)  # K
    headlight_intensity: float = Field(40.0, ge=0.0)  # ego headlights, radiance at 1 m on axis
    window_light_fraction: float = Field(0.35, ge=0.0, le=1.0)  # lit windows at night

    # Season.
    foliage_density: float = Field(1.0, ge=0.0, le=1.0)  # 1 full crowns, 0 bare branches
    foliage_colors: list[RGB] = Field(  # per-tree leaf colours (linear RGB), one drawn per tree
        default_factory=lambda: [(0.16, 0.30, 0.08), (0.20, 0.34, 0.09), (0.12, 0.26, 0.07)],
        min_length=1)

    # Traffic and people (read by Town.trial_scene).
    parked_car_density: float = Field(0.45, ge=0.0, le=1.0)  # fraction of parking spots used
    traffic_density_per_km: float = Field(6.0, ge=0.0)  # moving cars per km of road per direction
    pedestrian_density_per_km: float = Field(20.0, ge=0.0)  # pedestrians per km of sidewalk pair

    # Camera.
    exposure_ev: float = Field(0.0, ge=-10.0, le=10.0)  # stops added to the exposure
    auto_exposure: bool = True  # scale exposure so the mean brightness hits the target
    auto_exposure_target: float = Field(0.40, gt=0.0, lt=1.0)  # mean display brightness target
    lens_fog: float = Field(0.0, ge=0.0, le=1.0)  # condensation on the lens: blur and veil
    vignetting: float = Field(0.25, ge=0.0, le=1.0)  # corner darkening strength
    sensor_noise_std: float = Field(0.006, ge=0.0, le=0.5)  # std of pixel noise (0..1 scale)

    @property
    def sun_direction(self) -> np.ndarray:
        """(3,) unit vector from the scene towards the sun, world ENU."""
        az, el = np.radians(self.sun_azimuth_deg), np.radians(self.sun_elevation_deg)
        return np.array([np.sin(az) * np.cos(el), np.cos(az) * np.cos(el), np.sin(el)])

    @property
    def sun_color(self) -> np.ndarray:
        """(3,) linear RGB of the sun (unit max) from its colour temperature."""
        return kelvin_to_rgb(self.sun_color_temperature_k)

    @property
    def street_light_color(self) -> np.ndarray:
        """(3,) linear RGB (unit max) of the street lamps."""
        return kelvin_to_rgb(self.street_light_color_temperature_k)


def kelvin_to_rgb(temperature_k: float) -> np.ndarray:
    """Linear RGB (max channel 1) of a black body at ``temperature_k`` (1000..15000 K).

    Uses Tanner Helland's fit of the CIE black-body locus (an sRGB-encoded fit), then linearizes
    with a 2.2 gamma; good to a few percent, which is all a renderer's light colour needs.
    """
    t = float(np.clip(temperature_k, 1000.0, 15000.0)) / 100.0
    if t <= 66:
        r = 255.0
        g = 99.4708025861 * np.log(t) - 161.1195681661
        b = 0.0 if t <= 19 else 138.5177312231 * np.log(t - 10) - 305.0447927307
    else:
        r = 329.698727446 * (t - 60) ** -0.1332047592
        g = 288.1221695283 * (t - 60) ** -0.0755148492
        b = 255.0
    srgb = np.clip(np.array([r, g, b]) / 255.0, 0.0, 1.0)
    lin = srgb**2.2
    return lin / lin.max()


def preset_names(folder: str) -> list[str]:
    """Names of the packaged presets ``configs/<folder>/*.yaml``, sorted."""
    root = resources.files("da4ad.configs").joinpath(folder)
    return sorted(Path(str(p)).stem for p in root.iterdir() if str(p).endswith(".yaml"))


def preset_path(folder: str, name_or_path: str | Path, what: str) -> Path:
    """The file of a packaged preset by name (``configs/<folder>/<name>.yaml``) or a YAML file
    by path; an unknown name is a ConfigError starting with ``what`` and listing the valid ones."""
    text = str(name_or_path)
    if text.endswith((".yaml", ".yml")) or "/" in text:
        return Path(text)
    valid = preset_names(folder)
    if text not in valid:
        raise ConfigError(f"{what}: unknown preset; valid: {', '.join(valid)}")
    return packaged_config(f"{folder}/{text}.yaml")


def condition_names() -> list[str]:
    """Names of the packaged presets (``configs/sim/conditions/*.yaml``), sorted."""
    return preset_names(_PRESET_DIR)


def load_condition(name_or_path: str | Path, overrides: dict | None = None) -> Condition:
    """A packaged preset by name (e.g. ``"noon"``) or a YAML file by path.

    The preset's ``name`` field defaults to the preset name. Unknown names raise ConfigError
    listing the valid ones; bad keys/values raise ConfigError naming the file and key.
    """
    path = preset_path(_PRESET_DIR, name_or_path, f"condition {str(name_or_path)!r}")
    data = read_yaml(path)
    data.setdefault("name", path.stem)
    if overrides:
        data = deep_merge(data, overrides)
    return validate(Condition, data, str(path))
