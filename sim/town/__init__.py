"""The procedural town around a :class:`~da4ad.sim.route.Route`: static geometry, textures,
street lights, parking spots, and per-trial dynamic scenes (parked cars, traffic, pedestrians).

Layout (all world ENU metres, deterministic in the seed):

* Streets: every edge of the route's street grid near the route. Route edges follow the
  route's own (bent, filleted) centreline; other edges are straight. Each street is
  ``2 * lanes * lane_width`` wide (half width ``h``).
* Road surface: the terrain height field ``route.ground_height`` tessellated on a regular grid
  (``road_grid_m``), kept where a street is near; asphalt, with lane markings as decals.
* Blocks: each grid cell is a slab raised by the curb height whose outline is the set of points
  at distance ``h`` from every street centreline (rays from the cell centre are intersected
  exactly with the streets' capsules, corners are inserted where two offset lines meet). The
  slab carries a curb stone ring, the sidewalk, and a courtyard.
* Buildings line the sidewalks (varied width, depth, setback, storeys, facade style) with shop
  fronts, signs, awnings, cornices; street lights, trees, signs, traffic lights, benches, bins
  and hedges stand on the sidewalks.
* Trials: :meth:`~da4ad.sim.town.build.Town.trial_scene` draws parked cars, moving cars and
  pedestrians from a trial seed and a :class:`~da4ad.sim.conditions.Condition`.

Geometry is stored as non-indexed triangles, one row per vertex with the
:data:`~da4ad.sim.town.mesh.VERTEX_FORMAT` columns, sorted into square tiles so the renderer can
cull by distance and view.

Modules (each imports only those above it at run time; ``build`` uses them all):

* ``config``: :class:`~da4ad.sim.town.config.TownConfig`.
* ``mesh``: vertex format, materials, draw groups, shading classes, mesh chunks.
* ``streets``: streets and block outlines, polygon helpers.
* ``records``: ParkingSpot, StaticMesh, Instance.
* ``objects``: dynamic object templates (cars, pedestrians).
* ``batching``: the Collector that batches quads and template copies; static templates.
* ``blocks``: one block's curb, sidewalk, buildings and furniture.
* ``markings``: lane markings and intersection furniture.
* ``scene``: the per-trial dynamic scene.
* ``build``: Town, build_town, town_from_mesh.
"""
