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

from typing import Callable, Protocol

import numpy as np

from ..config import HeightConfig
from ..so3 import skew
from ..state import IDX_P, IDX_TH, State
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


class HeightUpdater(BaseUpdater):
    """p_z - H(p_x, p_y) = body_height, sigma in m."""

    kind = "height"

    def __init__(self, config: HeightConfig, height_map: HeightMap | None = None) -> None:
        super().__init__(config.gate)
        self.map = height_map if height_map is not None else PlaneHeightMap(config.plane_height)
        self.body_height = config.body_height
        self.variance = config.sigma ** 2

    def linearize(self, state: State, stamp_ns: int) -> Linearization | UpdateResult:
        """The height row at ``state``."""
        z_road, grad = road_at(self.map, float(state.p[0]), float(state.p[1]))
        if not (np.isfinite(z_road) and np.isfinite(grad).all()):
            return UpdateResult(self.kind, stamp_ns, Outcome.INVALID)
        H = np.zeros((1, state.dim))
        H[0, IDX_P] = (-grad[0], -grad[1], 1.0)
        r = np.array([self.body_height - (float(state.p[2]) - z_road)])
        return Linearization(self.kind, stamp_ns, r, H, np.array([[self.variance]]))


class LevelUpdater(BaseUpdater):
    """The body z axis along the road normal: (R^T n)_xy = 0, sigma in rad."""

    kind = "level"

    def __init__(self, config: HeightConfig, height_map: HeightMap | None = None) -> None:
        super().__init__(config.gate)
        self.map = height_map if height_map is not None else PlaneHeightMap(config.plane_height)
        self.variance = config.level_sigma ** 2

    def linearize(self, state: State, stamp_ns: int) -> Linearization | UpdateResult:
        """The two level rows at ``state``."""
        _, grad = road_at(self.map, float(state.p[0]), float(state.p[1]))
        if not np.isfinite(grad).all():
            return UpdateResult(self.kind, stamp_ns, Outcome.INVALID)
        n = np.array([-grad[0], -grad[1], 1.0])
        n /= np.linalg.norm(n)
        m = state.R.T @ n
        H = np.zeros((2, state.dim))
        H[:, IDX_TH] = skew(m)[:2]
        return Linearization(self.kind, stamp_ns, -m[:2], H, self.variance * np.eye(2))
