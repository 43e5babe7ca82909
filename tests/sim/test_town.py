"""The procedural town, its trials' dynamic scenes, textures and condition presets."""

from __future__ import annotations

import numpy as np
import pytest

from da4ad.io.errors import ConfigError
from da4ad.sim.conditions import Condition, condition_names, kelvin_to_rgb, load_condition
from da4ad.sim.textures import LAYERS, build_textures
from da4ad.sim.town.build import build_town
from da4ad.sim.town.config import TownConfig
from da4ad.sim.town.mesh import GROUP_FOLIAGE, N_CLASSES, N_GROUPS, Material, material_class
from da4ad.sim.town.objects import CAR_KINDS, PERSON_KIND, object_templates
from da4ad.sim.town.streets import block_outline, offset_closed, points_in_polygon, polygon_area
from da4ad.sim.trajectory import DriveConfig, drive

SMALL = TownConfig(texture_size=64, radius_m=80.0)  # the town of conftest.py


def test_same_seed_same_town_other_seed_other_town(route, town):
    again = build_town(route, SMALL, 3)
    assert np.array_equal(town.mesh.vertices, again.mesh.vertices)
    assert np.array_equal(town.mesh.ranges, again.mesh.ranges)
    assert np.array_equal(town.street_lights, again.street_lights)
    spots = lambda t: np.array([[p.x, p.y, p.yaw, p.route_u, p.route_side] for p in t.parking])  # noqa: E731
    assert np.array_equal(spots(town), spots(again), equal_nan=True)
    assert np.array_equal(town.textures.images, again.textures.images)
    other = build_town(route, SMALL, 4)
    assert other.mesh.vertices.shape != town.mesh.vertices.shape or \
        not np.array_equal(other.mesh.vertices, town.mesh.vertices)


def test_town_has_every_kind_of_structure(town):
    mats = set(np.unique(town.mesh.vertices[::3, 9]).astype(int))
    for m in (Material.ROAD, Material.PAINT, Material.SIDEWALK, Material.CURB, Material.FACADE,
              Material.WALL, Material.ROOF, Material.BARK, Material.FOLIAGE, Material.METAL,
              Material.LAMP, Material.SIGN, Material.SHOP_SIGN):
        assert int(m) in mats, m.name
    assert len(town.street_lights) > 10
    assert len(town.parking) > 20
    # Facade textures come in several styles (layers) and tints.
    fac = town.mesh.vertices[town.mesh.vertices[:, 9] == Material.FACADE]
    assert len(np.unique(fac[:, 8])) >= 4
    assert len(np.unique(np.round(fac[:, 10:13], 3), axis=0)) >= 10


def test_tile_ranges_partition_the_mesh_and_bounds_hold(town):
    mesh = town.mesh
    r = mesh.ranges.reshape(-1, 2)
    r = r[r[:, 1] > 0]
    order = np.argsort(r[:, 0])
    r = r[order]
    assert r[0, 0] == 0
    assert np.array_equal(r[1:, 0], r[:-1, 0] + r[:-1, 1])  # contiguous, no overlap
    assert r[-1, 0] + r[-1, 1] == len(mesh.vertices)
    assert mesh.ranges.shape[1:] == (N_GROUPS, N_CLASSES, 2)
    for t in range(0, len(mesh.tiles), 7):
        for g in range(N_GROUPS):
            a, n = mesh.group_ranges(np.array([t]), g)[0]
            p = mesh.vertices[a:a + n, :3]
            if n:
                assert (p >= mesh.bounds[t, 0] - 1e-3).all() and (p <= mesh.bounds[t, 1] + 1e-3).all()
                mats = mesh.vertices[a:a + n:3, 9].astype(int)
                if g == GROUP_FOLIAGE:
                    assert (mats == Material.FOLIAGE).all()
            for c in range(N_CLASSES):
                a, n = mesh.ranges[t, g, c]
                assert (material_class(mesh.vertices[a:a + n:3, 9].astype(int)) == c).all()


def test_block_outline_is_exact_for_a_square_block():
    """Four straight streets around a 100 m cell: the outline is the square inset by h, with
    exact corners (inserted where two offset lines meet)."""
    h = 7.0
    c = np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 100.0], [0.0, 100.0]])
    a, b = c, np.roll(c, -1, 0)
    out = block_outline(np.array([50.0, 50.0]), a, b, h, 360)
    assert polygon_area(out) > 0  # counter-clockwise
    expected = np.array([[h, h], [100 - h, h], [100 - h, 100 - h], [h, 100 - h]])
    for e in expected:
        assert np.linalg.norm(out - e, axis=1).min() < 1e-6
    assert abs(polygon_area(out) - (100 - 2 * h) ** 2) < 1e-3
    inner = offset_closed(out, 3.0)
    assert abs(polygon_area(inner) - (100 - 2 * h - 6) ** 2) < 1e-2
    assert points_in_polygon(np.array([[50.0, 50.0], [5.0, 50.0]]), out).tolist() == [True, False]


def test_route_is_road_and_buildings_stand_off_the_road(route, town):
    """Every point of the driven lanes lies on asphalt (some road triangle covers it), and
    no building (roof corner) is closer to the route centre line than road + sidewalk."""
    v = town.mesh.vertices
    road = v[v[:, 9] == Material.ROAD].reshape(-1, 3, 14)[:, :, :2]
    lo, hi = road.min(1), road.max(1)
    s = np.arange(20.0, route.length_m - 20.0, 5.0)
    xy, _, nrm = route.at(s)
    for lat in (-5.25, -1.75, 1.75, 5.25):
        p = xy + nrm * lat
        covered = ((p[:, None, 0] >= lo[None, :, 0]) & (p[:, None, 0] <= hi[None, :, 0]) &
                   (p[:, None, 1] >= lo[None, :, 1]) & (p[:, None, 1] <= hi[None, :, 1])).any(1)
        assert covered.all()
    roof = v[v[:, 9] == Material.ROOF][:, :2]
    d = np.linalg.norm(roof[:, None] - route.xy[None, ::2], axis=-1).min(1)
    assert d.min() > route.road_half_width_m + route.config.sidewalk_width_m - 0.3


def test_textures_are_seeded_tileable_and_detailed():
    a = build_textures(5, 64).images
    assert a.shape == (len(LAYERS), 64, 64, 4) and a.dtype == np.uint8
    assert np.array_equal(a, build_textures(5, 64).images)
    assert not np.array_equal(a, build_textures(6, 64).images)
    big = build_textures(5, 256).images
    for name in ("asphalt", "paving", "brick_windows_a", "leaves", "grass"):
        img = big[LAYERS.index(name), :, :, :3].astype(float).mean(-1)
        # Real detail: strong pixel-to-pixel variation, not a flat colour.
        assert np.abs(np.diff(img, axis=1)).mean() > 1.0, name
        # Tileable: the wrap-around seam is no rougher than the roughest interior column step
        # (structured layers have edges, e.g. slab joints, inside too).
        for im in (img, img.T):
            seam = np.abs(im[:, 0] - im[:, -1]).mean()
            steps = np.abs(np.diff(im, axis=1)).mean(0)
            assert seam <= 1.25 * steps.max() + 1.0, name


def test_conditions_presets_load_and_validate(tmp_path):
    names = condition_names()
    for required in ("noon", "afternoon", "sunset", "overcast", "snow", "wet", "fog",
                     "foggy_lens", "night", "autumn"):
        assert required in names
    conds = {n: load_condition(n) for n in names}
    assert conds["noon"].name == "noon"
    assert conds["night"].night and conds["night"].sun_elevation_deg < 0
    assert conds["snow"].snow_coverage > 0.5 and conds["snow"].foliage_density == 0.0
    assert conds["fog"].fog_density > 0.02 and conds["foggy_lens"].lens_fog > 0.5
    assert conds["wet"].wet_road > 0.5
    assert conds["autumn"].foliage_density < 1.0
    with pytest.raises(ConfigError, match="valid: .*noon"):
        load_condition("tropical")
    bad = tmp_path / "bad.yaml"
    bad.write_text("sun_elevation_deg: 40\nsunshine: 3\n")
    with pytest.raises(ConfigError, match="sunshine: unknown key"):
        load_condition(bad)
    bad.write_text("fog_density: -1\n")
    with pytest.raises(ConfigError, match="fog_density"):
        load_condition(bad)
    # Sun direction: azimuth is a compass bearing, elevation above the horizon.
    d = Condition(sun_azimuth_deg=90.0, sun_elevation_deg=0.0).sun_direction
    assert np.allclose(d, [1.0, 0.0, 0.0], atol=1e-12)
    warm, cold = kelvin_to_rgb(2500.0), kelvin_to_rgb(9000.0)
    assert warm[0] > warm[2] and cold[2] > cold[0]


def test_trial_scenes_are_seeded_and_keep_the_ego_lane_free(route, town):
    cond = load_condition("rush_hour")
    ego = drive(route, DriveConfig(), 21)
    a = town.trial_scene(1, cond, ego)
    b = town.trial_scene(1, cond, ego)
    c = town.trial_scene(2, cond, ego)
    t = ego.start_ns + 20_000_000_000
    ia, ib, ic = a.instances_at(t), b.instances_at(t), c.instances_at(t)
    key = lambda lst: [(i.kind, i.uid, tuple(np.round(i.T_world_object[:3, 3], 6))) for i in lst]  # noqa: E731
    assert key(ia) == key(ib)
    assert key(ia) != key(ic)
    kinds = set(object_templates())
    assert {i.kind for i in ia} <= kinds
    assert any(i.kind in CAR_KINDS for i in ia) and any(i.kind == PERSON_KIND for i in ia)
    # No object stands where the ego drives, at any time.
    for t_ns in np.linspace(ego.start_ns, ego.end_ns, 40).astype(np.int64):
        e = ego.sample(int(t_ns)).position[0, :2]
        for inst in a.instances_at(int(t_ns)):
            if inst.kind in CAR_KINDS:
                assert np.linalg.norm(inst.T_world_object[:2, 3] - e) > 3.0
    # Pedestrians walk on the sidewalks.
    h, sw = route.road_half_width_m, route.config.sidewalk_width_m
    for inst in ia:
        if inst.kind == PERSON_KIND:
            p = inst.T_world_object[:2, 3]
            k = int(np.argmin(np.linalg.norm(route.xy - p, axis=1)))
            lat = abs(float(np.dot(p - route.xy[k], route.normal[k])))
            assert h < lat < h + sw
    # Zero densities: an empty street.
    empty = town.trial_scene(1, Condition(parked_car_density=0.0, traffic_density_per_km=0.0,
                                          pedestrian_density_per_km=0.0), ego)
    assert empty.instances_at(t) == []
    # The radius filter returns the same objects as filtering afterwards.
    near = a.instances_at(t, ego.sample(t).position[0, :2], 40.0)
    far = [i for i in ia if np.linalg.norm(i.T_world_object[:2, 3] - ego.sample(t).position[0, :2]) < 40.0]
    assert key(near) == key(far)
