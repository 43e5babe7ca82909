"""The filter state as data only (OpenVINS style): no math beyond copying and layout.

Nominal state (Sola 2017): position p (3,) m world ENU, velocity v (3,) m/s world ENU,
orientation R (3, 3) of T_world_body (body FLU; kept as a matrix because propagation composes
rotations per IMU sample, exported as a quaternion (x, y, z, w)), accelerometer bias ba (3,)
m/s^2 and gyroscope bias bg (3,) rad/s in the body frame, gravity g (3,) m/s^2 world (fixed
unless estimated), and optionally the measurements' correlated errors ce (K,): unitless
unit-variance Gauss-Markov states, DA4AD's three (longitudinal, lateral, yaw of its prior's
body frame) then GNSS's (x, y (, z)), each in units of its measurement's own std
(``visual.error_state``, ``gnss.error_state``; None when neither is on).

Error state [dp, dv, dtheta, dba, dbg (, dg) (, dce)]: 15 + 3 with gravity + K, with the local
angular error R_true = R Exp(dtheta). P is the covariance of that error state; dce, when
present, is always the last K entries.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from da4ad.io.records import FilterStatus, FusedState

from da4ad.core.so3 import quaternion_from_rotation

# Error-state layout.
IDX_P = slice(0, 3)
IDX_V = slice(3, 6)
IDX_TH = slice(6, 9)
IDX_BA = slice(9, 12)
IDX_BG = slice(12, 15)
IDX_G = slice(15, 18)
BASE_DIM = 15
GRAVITY_DIM = 18

# Layout of a packed nominal vector (history rows): p, v, R row-major, ba, bg, g.
NOM_P = slice(0, 3)
NOM_V = slice(3, 6)
NOM_R = slice(6, 15)
NOM_BA = slice(15, 18)
NOM_BG = slice(18, 21)
NOM_G = slice(21, 24)
NOM_CE = slice(24, None)  # present only when the state carries correlated errors
NOMINAL_SIZE = 24


def error_dim(estimate_gravity: bool, correlated_errors: int) -> int:
    """Error-state dimension for the optional blocks (gravity, K correlated errors)."""
    return (GRAVITY_DIM if estimate_gravity else BASE_DIM) + correlated_errors


@dataclass(slots=True)
class State:
    """Nominal state plus error covariance at one instant ``stamp_ns`` (int ns)."""

    stamp_ns: int
    p: np.ndarray
    v: np.ndarray
    R: np.ndarray
    ba: np.ndarray
    bg: np.ndarray
    g: np.ndarray
    P: np.ndarray
    ce: np.ndarray | None = None

    @property
    def dim(self) -> int:
        """Error-state dimension: 15, plus 3 when gravity is estimated, plus len(ce)."""
        return int(self.P.shape[0])

    @property
    def has_gravity(self) -> bool:
        """Whether dg is part of the error state (IDX_G)."""
        return self.dim - (0 if self.ce is None else len(self.ce)) == GRAVITY_DIM

    @property
    def idx_ce(self) -> slice:
        """The error-state slice of the correlated errors (the last len(ce); empty without)."""
        return slice(self.dim - (0 if self.ce is None else len(self.ce)), self.dim)

    def copy(self) -> "State":
        """A deep copy (arrays copied)."""
        return State(self.stamp_ns, self.p.copy(), self.v.copy(), self.R.copy(), self.ba.copy(),
                     self.bg.copy(), self.g.copy(), self.P.copy(),
                     None if self.ce is None else self.ce.copy())

    def pack(self) -> np.ndarray:
        """The nominal state as one row: (24,), or (24 + K,) with ce (layout NOM_*)."""
        parts = [self.p, self.v, self.R.reshape(9), self.ba, self.bg, self.g]
        return np.concatenate(parts if self.ce is None else parts + [self.ce])

    def to_fused(self, status: FilterStatus) -> FusedState:
        """The io record (15x15 covariance: the gravity block, if any, is left out)."""
        return FusedState(self.stamp_ns, self.p.copy(), self.v.copy(),
                          quaternion_from_rotation(self.R), self.ba.copy(), self.bg.copy(),
                          self.P[:BASE_DIM, :BASE_DIM].copy(), status)
