"""Road-plane pseudo-measurements that keep z, roll and pitch bounded when only 3-DoF (x, y,
yaw) measurements arrive.

Height: the body origin rides ``body_height`` above the road, h(x) = p_z - H(p_x, p_y) with H
the map's height function; dh/ddp = (-dH/dx, -dH/dy, 1). (Vertical offset, not along the
normal: on a 10 % grade with a 0.3 m body height the difference is under 2 mm.)

Level: the body's z axis is the road normal n at (p_x, p_y): with m = R^T n (the normal in the
body frame), h(x) = (m_x, m_y) = 0. For R = R_hat Exp(dtheta), m = m_hat + [m_hat]x dtheta, so
dh/ddtheta = the first two rows of [m_hat]x. The normal is taken at the predicted position and
held fixed in the Jacobian (its change with position is the road's curvature times a
centimetre-level position error: negligible, and leaving it out keeps H exact for the model).
"""

from __future__ import annotations

import math
from typing import Callable, Protocol

import numpy as np

from ..config import HeightConfig
from ..state import IDX_TH, State
from . import BaseUpdater, Linearization, Outcome, UpdateResult


class HeightMap(Protocol):
    """Road surface z = height(x, y) (world ENU, m) and its gradient (dz/dx, dz/dy)."""

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray: ...

    def gradient(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


class PlaneHeightMap:
    """A horizontal road plane at ``z0`` m."""

    def __init__(self, z0: float = 0.0) -> None:
        self.z0 = float(z0)

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return np.full(np.shape(x), self.z0)

    def gradient(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.zeros(np.shape(x)), np.zeros(np.shape(y))


class FunctionHeightMap:
    """A height map from a plain callable ``height_fn(x, y) -> z``; the gradient is a central
    difference with ``step`` m unless ``gradient_fn(x, y) -> (gx, gy)`` is given."""

    def __init__(self, height_fn: Callable[[np.ndarray, np.ndarray], np.ndarray],
                 gradient_fn: Callable[[np.ndarray, np.ndarray],
                                       tuple[np.ndarray, np.ndarray]] | None = None,
                 step: float = 0.5) -> None:
        self._height = height_fn
        self._gradient = gradient_fn
        self.step = float(step)

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return np.asarray(self._height(x, y), dtype=float)

    def gradient(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self._gradient is not None:
            gx, gy = self._gradient(x, y)
            return np.asarray(gx, dtype=float), np.asarray(gy, dtype=float)
        h = self.step
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        gx = (self.height(x + h, y) - self.height(x - h, y)) / (2 * h)
        gy = (self.height(x, y + h) - self.height(x, y - h)) / (2 * h)
        return gx, gy


def road_at(height_map: HeightMap, x: float, y: float) -> tuple[float, np.ndarray]:
    """(road height m, gradient (2,)) at one point."""
    xa, ya = np.array([x]), np.array([y])
    z = float(np.asarray(height_map.height(xa, ya)).reshape(-1)[0])
    gx, gy = height_map.gradient(xa, ya)
    return z, np.array([float(np.asarray(gx).reshape(-1)[0]), float(np.asarray(gy).reshape(-1)[0])])


class RoadModel:
    """A height map queried at one point at a time, remembering the last query (the height and
    level updaters of one epoch ask for the same point)."""

    def __init__(self, height_map: HeightMap) -> None:
        self.map = height_map
        self._key: tuple[float, float] | None = None
        self._value: tuple[float, np.ndarray] = (0.0, np.zeros(2))

    def at(self, x: float, y: float) -> tuple[float, np.ndarray]:
        """(height m, gradient (2,)) at (x, y)."""
        key = (x, y)
        if key != self._key:
            self._value = road_at(self.map, x, y)
            self._key = key
        return self._value


def road_model(config: HeightConfig, height_map: HeightMap | None) -> RoadModel:
    """The road of the height / level updaters: the map, or the configured plane."""
    return RoadModel(height_map if height_map is not None else PlaneHeightMap(config.plane_height))


class HeightUpdater(BaseUpdater):
    """p_z - H(p_x, p_y) = body_height, sigma in m."""

    kind = "height"

    def __init__(self, config: HeightConfig, height_map: HeightMap | None = None,
                 road: RoadModel | None = None) -> None:
        super().__init__(config.gate)
        self.road = road if road is not None else road_model(config, height_map)
        self.body_height = config.body_height
        self._R = np.array([[config.sigma ** 2]])

    def linearize(self, state: State, stamp_ns: int) -> Linearization | UpdateResult:
        """The height row at ``state``."""
        x, y, z = state.p.tolist()
        z_road, grad = self.road.at(x, y)
        gx, gy = grad.tolist()
        if not math.isfinite(z_road + gx + gy):
            return UpdateResult(self.kind, stamp_ns, Outcome.INVALID)
        H = np.zeros((1, state.dim))
        H[0, 0] = -gx
        H[0, 1] = -gy
        H[0, 2] = 1.0
        r = np.array([self.body_height - (z - z_road)])
        return Linearization(self.kind, stamp_ns, r, H, self._R)


class LevelUpdater(BaseUpdater):
    """The body z axis along the road normal: (R^T n)_xy = 0, sigma in rad."""

    kind = "level"

    def __init__(self, config: HeightConfig, height_map: HeightMap | None = None,
                 road: RoadModel | None = None) -> None:
        super().__init__(config.gate)
        self.road = road if road is not None else road_model(config, height_map)
        self._R = config.level_sigma ** 2 * np.eye(2)

    def linearize(self, state: State, stamp_ns: int) -> Linearization | UpdateResult:
        """The two level rows at ``state``: residual -(m_x, m_y), H = rows 0, 1 of [m]x."""
        x, y = state.p[:2].tolist()
        _, grad = self.road.at(x, y)
        gx, gy = grad.tolist()
        if not math.isfinite(gx + gy):
            return UpdateResult(self.kind, stamp_ns, Outcome.INVALID)
        n = np.array([-gx, -gy, 1.0]) / math.sqrt(gx * gx + gy * gy + 1.0)
        mx, my, mz = (state.R.T @ n).tolist()
        H = np.zeros((2, state.dim))
        t = IDX_TH.start
        # [m]x rows 0, 1: (0, -mz, my), (mz, 0, -mx)
        H[0, t + 1] = -mz
        H[0, t + 2] = my
        H[1, t] = mz
        H[1, t + 2] = -mx
        return Linearization(self.kind, stamp_ns, np.array([-mx, -my]), H, self._R)
