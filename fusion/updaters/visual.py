"""The DA4AD 3-DoF measurement: absolute x, y, yaw in the world.

The measurement record carries the prior pose (px, py, pyaw) the localizer searched around and
the offset (dx, dy, dyaw) it found, in the prior's body frame. The absolute pose is the prior
composed with the offset:
    x = px + cos(pyaw) dx - sin(pyaw) dy,  y = py + sin(pyaw) dx + cos(pyaw) dy,
    yaw = wrap(pyaw + dyaw),
and its covariance R = J C J^T * inflation with J = blockdiag(Rz(pyaw), 1) (the prior is a
known constant, so only the offset's uncertainty counts), then a variance floor.

The prediction is h(x) = (p_x, p_y, yaw(R)); with the local angular error R = R_hat Exp(dtheta)
the Jacobian is exact: rows e_x, e_y on dp and the yaw row of :func:`so3.yaw_jacobian` on
dtheta (not just (0, 0, 1), which holds only on level ground).

With DA4AD's correlated error b in the state (``visual.error_state``, unitless), the inflated
body-frame covariance C = L L^T (Cholesky) splits by the correlated fractions f on L's columns
(longitudinal first): the prediction is h(x) + G b with G = J L sqrt(f) (the b columns of H),
and R = J L (1 - f) L^T J^T (then the floor) covers the white rest, so R + G G^T = J C J^T.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from da4ad.io.errors import InputError
from da4ad.io.records import VisualMeasurement

from ..config import VisualConfig
from da4ad.core.so3 import wrap_angle, yaw_and_jacobian
from ..state import IDX_TH, State
from . import (BaseUpdater, CorrelatedError, Linearization, Outcome, UpdateResult, floor_diagonal,
               positive_definite)


def absolute_pose(meas: VisualMeasurement) -> tuple[np.ndarray, np.ndarray]:
    """(z (3,) = (x m, y m, yaw rad) in the world, C_world (3, 3)) of a measurement, before
    inflation and floor."""
    px, py, pyaw = (float(v) for v in meas.prior)
    dx, dy, dyaw = (float(v) for v in meas.offset)
    J = prior_rotation(pyaw)
    c, s = J[0, 0], J[1, 0]
    z = np.array([px + c * dx - s * dy, py + s * dx + c * dy, wrap_angle(pyaw + dyaw)])
    C = J @ np.asarray(meas.covariance, dtype=float) @ J.T
    return z, 0.5 * (C + C.T)


def check_shapes(meas: VisualMeasurement) -> None:
    """Raise InputError when a VisualMeasurement has wrong shapes (a programming error)."""
    if getattr(meas.prior, "shape", None) == (3,) and getattr(meas.offset, "shape", None) == (3,) \
            and getattr(meas.covariance, "shape", None) == (3, 3):
        return  # arrays of the right shapes (the usual case, without np.shape's conversions)
    for name, shape in (("prior", (3,)), ("offset", (3,)), ("covariance", (3, 3))):
        value = np.shape(getattr(meas, name))
        if value != shape:
            raise InputError(f"VisualMeasurement.{name}: expected shape {shape}, got {value}")


class VisualUpdater(BaseUpdater):
    """DA4AD absolute (x, y, yaw) update."""

    kind = "visual"

    def __init__(self, config: VisualConfig, error_offset: int = 0) -> None:
        """error_offset: where DA4AD's correlated errors sit in the state's ce block."""
        super().__init__(config.gate)
        self.inflation = config.inflation
        self.floor = np.asarray(config.variance_floor, dtype=float)
        self.error = CorrelatedError(config.error_state, error_offset, 3)
        self._last: tuple[VisualMeasurement | None, PreparedPose2 | UpdateResult | None] = \
            (None, None)  # the newest prepared measurement (the filter asks twice)

    def _measurement(self, meas: VisualMeasurement
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None] | None:
        """(z, R, G): the pose in the world, the covariance of its white error with inflation
        and floor, and the map of DA4AD's correlated error state into z (None when not in the
        state); None when not usable."""
        z, C = absolute_pose(meas)
        if not (np.isfinite(z).all() and np.isfinite(C).all()):
            return None
        G = None
        if self.error.enabled:
            try:  # the world-frame factor J L of the inflated covariance, split per body axis
                JL = prior_rotation(float(meas.prior[2])) @ np.linalg.cholesky(
                    np.asarray(meas.covariance, dtype=float) * self.inflation)
            except np.linalg.LinAlgError:
                return None
            G, C = self.error.split(JL)
        else:
            C = C * self.inflation
        R = floor_diagonal(C, self.floor)
        if not positive_definite(R):
            return None
        return z, R, G

    def prepare(self, meas: VisualMeasurement) -> "PreparedPose2 | UpdateResult":
        """Check and compose a measurement once (the filter may re-linearize it on rewinds)."""
        source, prepared = self._last
        if meas is source and prepared is not None:  # records are frozen: the same result
            return prepared
        prepared = self._prepare(meas)
        self._last = (meas, prepared)
        return prepared

    def _prepare(self, meas: VisualMeasurement) -> "PreparedPose2 | UpdateResult":
        check_shapes(meas)
        if not meas.available:
            return UpdateResult(self.kind, meas.stamp_ns, Outcome.NOT_AVAILABLE)
        zr = self._measurement(meas)
        if zr is None:
            return UpdateResult(self.kind, meas.stamp_ns, Outcome.INVALID)
        return PreparedPose2(int(meas.stamp_ns), zr[0], zr[1], meas, zr[2])

    def linearize(self, state: State, meas: "VisualMeasurement | PreparedPose2"
                  ) -> Linearization | UpdateResult:
        """Residual, Jacobian and covariance at ``state``, or the N/A / invalid outcome."""
        prepared = meas if isinstance(meas, PreparedPose2) else self.prepare(meas)
        if isinstance(prepared, UpdateResult):
            return prepared
        lin = linearize_pose2(self.kind, prepared.stamp_ns, state, prepared.z, prepared.R)
        if prepared.G is not None:
            self.error.apply(lin, state, prepared.G)
        return lin


@dataclass(frozen=True, slots=True)
class PreparedPose2:
    """A checked world-frame (x, y, yaw) measurement z (3,) with the covariance R (3, 3) of its
    white error; G (3, 3) maps DA4AD's correlated error state into z (None: not modelled)."""

    stamp_ns: int
    z: np.ndarray
    R: np.ndarray
    source: VisualMeasurement
    G: np.ndarray | None = None

    @property
    def whole_R(self) -> np.ndarray:
        """The covariance of the whole error (3, 3), the persistent part too: R + G G^T."""
        return self.R if self.G is None else self.R + self.G @ self.G.T


def prior_rotation(prior_yaw: float) -> np.ndarray:
    """J = blockdiag(Rz(prior_yaw), 1) (3, 3): body-frame (dx, dy, dyaw) -> world."""
    c, s = math.cos(prior_yaw), math.sin(prior_yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def linearize_pose2(kind: str, stamp_ns: int, state: State, z: np.ndarray,
                    R: np.ndarray) -> Linearization:
    """The (x, y, yaw) linearization of a world-frame 3-DoF pose measurement z with cov R:
    rows e_x, e_y on dp and the exact yaw row on dtheta (whose x entry is zero)."""
    yaw, jy, jz = yaw_and_jacobian(state.R)
    H = np.zeros((3, state.dim))
    H[0, 0] = 1.0
    H[1, 1] = 1.0
    H[2, IDX_TH.start + 1] = jy
    H[2, IDX_TH.start + 2] = jz
    zx, zy, zyaw = z.tolist()
    px, py = state.p[:2].tolist()
    r = np.array([zx - px, zy - py, (zyaw - yaw + math.pi) % (2.0 * math.pi) - math.pi])
    return Linearization(kind, stamp_ns, r, H, R)
