"""Non-holonomic pseudo-measurement: a point on the rear axle does not slip sideways or jump.

The velocity of the body point l (body frame) is u = R^T v + w x l with w = w_m - b_g the
bias-corrected body rate; the constraint is u_y = u_z = 0. With R = R_hat Exp(dtheta):
du/ddv = R^T, du/ddtheta = [R^T v]x, du/ddbg = [l]x (since w x l = -[l]x w).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..config import NonholonomicConfig
from da4ad.core.so3 import skew
from ..state import IDX_BG, IDX_TH, IDX_V, State
from . import BaseUpdater, Linearization, Outcome, UpdateResult


@dataclass(frozen=True, slots=True)
class BodyRate:
    """The pseudo-measurement's input: the raw gyro reading (3,) rad/s at ``stamp_ns``."""

    stamp_ns: int
    gyro: np.ndarray


class NonholonomicUpdater(BaseUpdater):
    """Zero lateral and vertical velocity of the constrained point."""

    kind = "nonholonomic"

    def __init__(self, config: NonholonomicConfig) -> None:
        super().__init__(config.gate)
        self.lever_arm = np.asarray(config.lever_arm, dtype=float)
        self.R = np.diag([config.sigma_lateral ** 2, config.sigma_vertical ** 2])
        self.min_speed = config.min_speed
        self._skew_l = skew(self.lever_arm)

    def linearize(self, state: State, rate: BodyRate) -> Linearization | UpdateResult:
        """The two constraint rows at ``state``."""
        v = state.v
        if self.min_speed > 0.0 and float(np.sqrt(v @ v)) < self.min_speed:
            return UpdateResult(self.kind, rate.stamp_ns, Outcome.SKIPPED)
        Rt = state.R.T
        u_rot = Rt @ v
        # w x l = -[l]x w, w = w_m - b_g
        u = u_rot - self._skew_l @ (np.asarray(rate.gyro, dtype=float) - state.bg)
        ux, uy, uz = u_rot.tolist()
        H = np.zeros((2, state.dim))
        H[:, IDX_V] = Rt[1:]
        t = IDX_TH.start
        # [u_rot]x rows 1, 2: (uz, 0, -ux), (-uy, ux, 0)
        H[0, t] = uz
        H[0, t + 2] = -ux
        H[1, t] = -uy
        H[1, t + 1] = ux
        H[:, IDX_BG] = self._skew_l[1:]
        return Linearization(self.kind, rate.stamp_ns, -u[1:], H, self.R)
