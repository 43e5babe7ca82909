"""The town's settings (:class:`TownConfig`)."""

from __future__ import annotations

from pydantic import Field

from da4ad.io.config import StrictModel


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
