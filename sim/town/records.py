"""Public records of the town: parking spots, the tiled static mesh, dynamic-object instances."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Change-mask bits (sim/town/changes.py): a surface the map did not see; a surface the map saw that
# has changed or gone since.
CHANGED_NOW = 1
CHANGED_MAP = 2


@dataclass(frozen=True)
class ParkingSpot:
    """A kerbside spot: centre (x, y) world m, yaw rad (parked facing the near lane's flow),
    route_u: arc length of the nearest route point (nan off-route), route_side: +1 left of the
    route, -1 right, 0 off-route."""

    x: float
    y: float
    yaw: float
    route_u: float
    route_side: int


@dataclass(frozen=True)
class StaticMesh:
    """The town's static triangles sorted by tile, draw group and shading class. vertices:
    (V, 14) float32 (VERTEX_FORMAT). tiles: (T, 2) int tile coordinates; bounds: (T, 2, 3)
    AABB min/max (m); ranges: (T, N_GROUPS, N_CLASSES, 2) int (first vertex, vertex count)
    per tile, group (GROUP_*) and class (CLASS_*); a tile's classes are contiguous within a
    group, so (ranges[t, g, 0, 0], ranges[t, g, :, 1].sum()) is the whole group. objects:
    (V/3,) int32 per triangle, the id of the object it belongs to (buildings' facades and sign
    posts, see :attr:`Town.objects <da4ad.sim.town.build.Town.objects>`), -1 for the rest.
    """

    vertices: np.ndarray
    tiles: np.ndarray
    bounds: np.ndarray
    ranges: np.ndarray
    objects: np.ndarray | None = None

    def group_ranges(self, tiles: np.ndarray, group: int) -> np.ndarray:
        """(len(tiles), 2) (first vertex, count) of whole groups of the given tiles."""
        r = self.ranges[tiles, group]
        return np.stack([r[:, 0, 0], r[:, :, 1].sum(1)], -1)

    @property
    def triangles(self) -> int:
        return len(self.vertices) // 3


@dataclass(frozen=True)
class Instance:
    """A dynamic or per-trial object at one time.

    kind: template name (see :func:`~da4ad.sim.town.objects.object_templates`); T_world_object:
    (4,4) object frame (x forward, y left, z up, origin on the ground) to world; color / color2:
    linear RGB (car paint; shirt and trousers); phase: walk cycle (rad); lights: lamps lit; uid:
    stable id; changed: change-mask bits of the object (CHANGED_NOW: not in the map, CHANGED_MAP: in the map,
    gone since; 0 otherwise).
    """

    kind: str
    T_world_object: np.ndarray
    color: tuple[float, float, float]
    color2: tuple[float, float, float] = (0.2, 0.2, 0.25)
    phase: float = 0.0
    lights: bool = False
    uid: int = 0
    changed: int = 0
