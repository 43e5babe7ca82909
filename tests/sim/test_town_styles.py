"""Town styles (presets of configs/sim/towns/, ``style: random``) and map change over time (a later
trial's changes and its change mask): tiny towns (64-texel textures, an 80 m radius around a 300 m
route), a few renders at 96 x 48."""

from __future__ import annotations

import hashlib
from dataclasses import replace

import numpy as np
import pytest

from da4ad.io.errors import ConfigError
from da4ad.io.reader import LogReader
from da4ad.sim.conditions import load_condition
from da4ad.sim.config import load_sim_config
from da4ad.sim.drive import CHANGE_MASK_TOPIC, _fingerprint, build_world, simulate_trial
from da4ad.sim.render import Renderer, camera_info
from da4ad.sim.textures import LAYER
from da4ad.sim.town.build import build_town
from da4ad.sim.town.changes import FENCE_KIND
from da4ad.sim.town.config import FACADES, MapChanges, load_style, random_style, styled_town
from da4ad.sim.town.mesh import Material
from da4ad.sim.town.records import CHANGED_MAP, CHANGED_NOW
from da4ad.sim.town.scene import MapTrial
from da4ad.sim.trajectory import DriveConfig, drive

from .conftest import SMALL

PRESETS = ("old_town", "suburb", "downtown", "industrial")
TINY = {"texture_size": 64, "radius_m": 80.0}


def _sha(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()[:16]


@pytest.fixture(scope="module")
def styled(route):
    return {name: build_town(route, styled_town(name, 3, **TINY), 3) for name in PRESETS}


def _facade_share(town, families: tuple[str, ...]) -> float:
    """Share of the upper-storey facade triangles in the given families."""
    tris = town.mesh.vertices[::3]
    layers = tris[(tris[:, 9] == Material.FACADE) & (town.mesh.objects >= 0), 8].astype(int)  # not bus shelters
    upper = layers[np.isin(layers, [LAYER[f] for f in FACADES])]
    return float(np.isin(upper, [LAYER[f] for f in families]).mean())


def _height(town) -> float:
    """95th percentile of roof heights above the lowest roof (m)."""
    tris = town.mesh.vertices[::3]
    z = tris[tris[:, 9] == Material.ROOF, 2]
    return float(np.percentile(z, 95) - np.percentile(z, 1))


def test_presets_set_the_street_widths_within_their_ranges(styled):
    for name, town in styled.items():
        preset = load_style(name, 3)
        rc = town.route.config
        assert rc.lanes_per_direction == preset["lanes_per_direction"]
        lo, hi = preset["lane_width_m"]
        assert lo <= rc.lane_width_m <= hi
        lo, hi = preset["sidewalk_width_m"]
        assert lo <= rc.sidewalk_width_m <= hi
        assert town.half_width_m == rc.lanes_per_direction * rc.lane_width_m
        # The town is built on these streets: block outlines keep the half width off the centreline.
        tris = town.mesh.vertices.reshape(-1, 3, town.mesh.vertices.shape[1])
        buildings = (tris[:, 0, 9] == Material.FACADE) & (town.mesh.objects >= 0)  # not bus shelters
        facade = tris[buildings][:, :, :2].reshape(-1, 2)
        d = np.min(np.linalg.norm(facade[:, None] - town.route.xy[None], axis=2), axis=1)
        assert d.min() > town.half_width_m + rc.sidewalk_width_m - 0.5


def test_presets_differ_in_what_they_say(styled, route):
    o, s, d, i = (styled[n] for n in PRESETS)
    # Facade families: brick in the old town, plaster in the suburb, curtain walls downtown.
    brick, plaster = FACADES[:2], FACADES[2:4]
    assert _facade_share(o, brick) > max(_facade_share(t, brick) for t in (s, d))
    assert _facade_share(s, plaster) > max(_facade_share(t, plaster) for t in (o, d))
    assert _facade_share(d, ("office_windows",)) > max(_facade_share(t, ("office_windows",)) for t in (o, s))
    assert _facade_share(o, ("office_windows",)) == 0.0
    # Building heights: downtown's towers over the suburb's houses.
    assert _height(d) > _height(s) + 8.0
    # Vegetation: the leafy suburb has far more crown triangles than the industrial estate.
    assert s.stats["triangles_foliage"] > 2 * i.stats["triangles_foliage"]
    # Parked cars: the same condition parks fewer cars per spot in the suburb than in the old town.
    cond = load_condition("noon")
    share = {n: len(styled[n].trial_scene(5, cond).parked) / max(len(styled[n].parking), 1) for n in ("old_town", "suburb")}
    assert share["suburb"] < 0.75 * share["old_town"]
    # Signage: more roadside signs per intersection approach and blade signs in the old town.
    assert o.stats["signs"] / len(route.intersections) > s.stats["signs"] / len(route.intersections)
    # Textures: the old town's patched, cracked asphalt (alpha 1 - crack darkness) and its smaller slabs.
    assert o.textures.images[LAYER["asphalt"], ..., 3].mean() < s.textures.images[LAYER["asphalt"], ..., 3].mean()
    assert not np.array_equal(o.textures.images[LAYER["paving"]], s.textures.images[LAYER["paving"]])
    # Facade tint: the industrial estate's grey walls are darker than the suburb's.
    tris = lambda t: t.mesh.vertices[::3][t.mesh.vertices[::3, 9] == Material.FACADE]  # noqa: E731
    assert tris(i)[:, 10:13].mean() < tris(s)[:, 10:13].mean() - 0.05


def test_random_style_is_seeded_and_within_the_presets(route):
    a, b, c = random_style(4), random_style(4), random_style(5)
    assert a == b and a != c
    presets = [load_style(n, 0) for n in PRESETS]
    for key in ("lane_width_m", "storeys", "shop_probability", "tree_spacing_m"):
        lo = np.min([np.asarray(p[key], float) for p in presets], axis=0)
        hi = np.max([np.asarray(p[key], float) for p in presets], axis=0)
        assert np.all(lo - 1e-9 <= np.asarray(a[key], float)) and np.all(np.asarray(a[key], float) <= hi + 1e-9)
    assert isinstance(a["storeys"][0], int) and isinstance(a["lanes_per_direction"], int)
    # Same seed, same town; the loader draws the style from the town seed (seed + 1).
    t1 = build_town(route, styled_town("random", 4, **TINY), 4)
    t2 = build_town(route, styled_town("random", 4, **TINY), 4)
    assert np.array_equal(t1.mesh.vertices, t2.mesh.vertices)
    assert np.array_equal(t1.textures.images, t2.textures.images)
    assert load_sim_config(None, {"seed": 3, "town": {"style": "random"}}).town == \
        load_sim_config(None, {"seed": 3, "town": dict(random_style(4), style="random")}).town


def test_the_default_town_keeps_its_bytes(town):
    """The default style keys reproduce the town as it was before styles existed (hashes taken
    before), and the default config's trial fingerprint is the one from before."""
    assert _sha(town.mesh.vertices) == "7b76c7f7178a4302"
    assert _sha(town.mesh.ranges) == "01fea2933a883de7"
    assert _sha(town.textures.images) == "3a554799ae1c3761"
    assert _fingerprint(load_sim_config(None, {"route": {"length_m": 300.0}}), 0, ["front"], None) == "222dc33530d03fe3"
    explicit = load_sim_config(None, {"route": {"length_m": 300.0}, "town": {"courtyard_plants": [2, 6]}})
    assert _fingerprint(explicit, 0, ["front"], None) == "222dc33530d03fe3"
    styled = load_sim_config(None, {"route": {"length_m": 300.0}, "town": {"style": "suburb"}})
    assert _fingerprint(styled, 0, ["front"], None) != "222dc33530d03fe3"


def test_the_loader_rejects_unknown_style_keys_and_names(tmp_path):
    bad = tmp_path / "bad_style.yaml"
    bad.write_text("storeys: [1, 2]\nfacade_colour: [1, 0, 0]\n")
    with pytest.raises(ConfigError) as err:
        load_sim_config(None, {"town": {"style": str(bad)}})
    msg = str(err.value)
    assert "\n" not in msg and "facade_colour" in msg and "unknown key" in msg and str(bad) in msg
    with pytest.raises(ConfigError, match="town.style: unknown style 'mars'; valid: downtown, industrial, old_town, suburb, random"):
        load_sim_config(None, {"town": {"style": "mars"}})
    with pytest.raises(ConfigError, match=r"town\.lane_widht_m: unknown key"):
        load_sim_config(None, {"town": {"style": "suburb", "lane_widht_m": [3.0, 3.2]}})
    with pytest.raises(ConfigError, match=r"trials\.1\.changes\.repainted: unknown key"):
        load_sim_config(None, {"trials": [{"name": "m", "condition": "noon"},
                                          {"name": "l", "condition": "noon", "changes": {"repainted": 0.3}}]})
    with pytest.raises(ConfigError, match="storeys: expected"):
        load_sim_config(None, {"town": {"style": "suburb", "storeys": [4, 2]}})


# --------------------------------------------------------------------------- map change

CHANGES = MapChanges(repainted_facades=0.5, removed_signs=0.5, added_signs=0.5, construction_fences=4,
                     moved_parked_cars=0.5)


@pytest.fixture(scope="module")
def drives(route):
    return drive(route, DriveConfig(), 11, start_ns=0), drive(route, DriveConfig(), 12, start_ns=0)


def test_changes_are_seeded_and_keep_the_mesh_layout(town):
    a, b, c = town.changed(CHANGES, 9), town.changed(CHANGES, 9), town.changed(CHANGES, 10)
    assert np.array_equal(a.mesh.vertices, b.mesh.vertices) and a.change.counts == b.change.counts
    assert not np.array_equal(a.mesh.vertices, c.mesh.vertices)
    assert a.mesh.vertices.shape == town.mesh.vertices.shape and a.mesh.ranges is town.mesh.ranges
    counts = a.change.counts
    assert counts["repainted_buildings"] == round(0.5 * town.stats["buildings"])
    assert counts["removed_signs"] == round(0.5 * town.stats["signs"])
    assert counts["construction_fences"] == 4 and counts["added_signs"] > 0
    # Only flagged triangles differ from the map's.
    differ = (a.mesh.vertices != town.mesh.vertices).reshape(-1, 3 * town.mesh.vertices.shape[1]).any(1)
    assert differ.any() and not (differ & (a.change.map_flags == 0)).any()
    none = town.changed(MapChanges(), 9)
    assert np.array_equal(none.mesh.vertices, town.mesh.vertices) and not none.change.map_flags.any()
    with pytest.raises(Exception, match="changed one already"):
        a.changed(CHANGES, 9)


def test_parked_cars_stay_unless_re_drawn(town, drives):
    map_ego, ego = drives
    cond = load_condition("noon")
    mapped = town.trial_scene(5, cond, ego=map_ego).parked
    kept = town.changed(MapChanges(), 9).trial_scene(6, cond, ego=map_ego, map_trial=MapTrial(5, cond, map_ego))
    assert [(p.uid, p.color) for p in kept.parked] == [(p.uid, p.color) for p in mapped]
    moved = town.changed(MapChanges(moved_parked_cars=0.5), 9).trial_scene(6, cond, ego=map_ego,
                                                                         map_trial=MapTrial(5, cond, map_ego))
    gone = sum(p.changed == CHANGED_MAP for p in moved.map_parked)
    new = sum(p.changed == CHANGED_NOW for p in moved.parked)
    assert 0.25 * len(mapped) < gone < 0.75 * len(mapped) and new > 0
    assert {p.uid for p in moved.parked if p.changed == 0} == {p.uid for p in moved.map_parked if p.changed == 0}
    with pytest.raises(Exception, match="map_trial"):
        town.changed(MapChanges(), 9).trial_scene(6, cond, ego=map_ego)


def test_a_changed_trial_differs_from_the_map_exactly_where_the_mask_says(town, drives):
    """Same pose, condition (fixed exposure, no sun shadows: nothing crosses pixels) and frame seed:
    the changed town's image equals the mapped town's outside the change mask, and differs on most
    of the mask's pixels."""
    map_ego, ego = drives
    cond = load_condition("noon", {"auto_exposure": False, "shadow_strength": 0.0})
    changed = town.changed(CHANGES, 9)
    scene = changed.trial_scene(6, cond, ego=ego, map_trial=MapTrial(5, cond, map_ego))
    cams = [camera_info("front", 96, 48, 48.0)]
    r_map, r_now = Renderer(town, cams), Renderer(changed, cams)
    bits_seen = 0
    inside = differ_inside = 0
    try:
        for k, t in enumerate((4e9, 12e9, 20e9)):
            T = ego.pose_matrix(int(t))
            near = dict(near_xy=T[:2, 3], radius_m=150.0)
            now, was = scene.instances_at(int(t), **near), scene.instances_at(int(t), **near, map_world=True)
            img_now = r_now.render(T, cond, now, k)["front"][0]
            img_map = r_map.render(T, cond, [replace(p, changed=0) for p in was], k)["front"][0]
            mask = r_now.change_mask(T, cond, now, was)["front"]
            assert mask.shape == (48, 96) and mask.dtype == np.uint8 and mask.max() <= 3
            diff = (img_now != img_map).any(-1)
            assert not (diff & (mask == 0)).any()
            inside += int((mask > 0).sum())
            differ_inside += int((diff & (mask > 0)).sum())
            bits_seen |= int(np.bitwise_or.reduce(mask.ravel()))
        assert bits_seen == CHANGED_NOW | CHANGED_MAP
        assert inside > 500 and differ_inside > 0.6 * inside
        assert any(p.kind == FENCE_KIND for p in scene.parked)
    finally:
        r_map.release()
        r_now.release()


def test_simulate_writes_the_change_mask(tmp_path):
    cfg = load_sim_config(None, {"route": {"length_m": 300.0}, "town": TINY, "camera_sets": {},
                                 "cameras": [{"name": "front", "width": 64, "height": 32, "fx": 32.0, "fy": 32.0}],
                                 "trials": [{"name": "map", "condition": "noon"},
                                            {"name": "later", "condition": "overcast", "days_after_first": 30.0,
                                             "changes": dict(CHANGES.model_dump(), mask=True)}]})
    world = build_world(cfg)
    s = simulate_trial(cfg, world, 1, tmp_path / "later.mcap", duration_s=0.3, progress=False)
    assert s.changes["construction_fences"] == 4 and s.messages["change_mask"] == s.messages["camera"] == 4
    frames = [rec for _t, rec in LogReader(tmp_path / "later.mcap").messages(CHANGE_MASK_TOPIC.format(camera="front"))]
    assert len(frames) == 4 and all(f.image.shape == (32, 64, 3) for f in frames)
    assert set(np.unique(np.stack([f.image for f in frames]))) <= {0, 1, 2, 3}
    with pytest.raises(ConfigError, match="trials.0.changes"):
        bad = cfg.model_copy(update={"trials": [cfg.trials[1], cfg.trials[1]]})
        simulate_trial(bad, world, 0, tmp_path / "bad.mcap", duration_s=0.3, progress=False)


def test_map_points_on_changed_objects_are_found(town, drives):
    """The 3-D query a training stage labels map keypoints with: points on repainted facades and
    removed signs (the mapped town's triangles), inside map parked cars gone since; not 1 m in front
    of a facade, on intersections' asphalt, or inside a kept car."""
    map_ego, ego = drives
    cond = load_condition("noon")
    changed = town.changed(CHANGES, 9)
    scene = changed.trial_scene(6, cond, ego=ego, map_trial=MapTrial(5, cond, map_ego))
    tris = changed.change.map_vertices.reshape(-1, 3, town.mesh.vertices.shape[1])
    flagged = (changed.change.map_flags & CHANGED_MAP) > 0
    facade = flagged & (tris[:, 0, 9] == Material.FACADE)
    sign = flagged & (tris[:, 0, 9] == Material.SIGN)
    on = np.concatenate([tris[facade, :, :3].mean(1), tris[sign, :, :3].mean(1)])
    assert scene.map_points_changed(on).all()
    front = tris[facade, :, :3].mean(1) + tris[facade, 0, 3:6] * 1.0
    assert not scene.map_points_changed(front).any()
    road = tris[(tris[:, 0, 9] == Material.ROAD) & (tris[:, 0, 13] == 99.0), :, :3].mean(1)
    assert len(road) and not scene.map_points_changed(road + [0, 0, 0.01]).any()
    gone = [p for p in scene.map_parked if p.changed & CHANGED_MAP]
    kept = [p for p in scene.map_parked if not p.changed]
    assert gone and kept
    inside = lambda cars: np.array([(p.T_world_object @ [0.0, 0.0, 1.0, 1.0])[:3] for p in cars])  # noqa: E731
    assert scene.map_points_changed(inside(gone)).all()
    assert not scene.map_points_changed(inside(kept)).any()
