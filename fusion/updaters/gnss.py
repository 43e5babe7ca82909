"""GNSS position (x, y, optionally z) in the world, with the antenna lever arm.

h(x) = p + R l (l: antenna position in the body frame); with R = R_hat Exp(dtheta),
dh/ddp = I and dh/ddtheta = -R [l]x. The fix's own covariance (ENU, m^2) times the inflation,
floored, is R (a fix without one, NavSatFix covariance_type 0, takes
``gnss.unknown_covariance_sigma``: :func:`with_known_covariance`); with the receiver's correlated error in the state (``gnss.error_state``) its
persistent share moves into the state (:class:`CorrelatedError`) and R keeps the white rest.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from da4ad.io.errors import InputError
from da4ad.io.records import GnssFix

from ..config import GnssConfig
from da4ad.core.so3 import skew
from ..state import IDX_P, IDX_TH, State
from . import (BaseUpdater, CorrelatedError, Linearization, Outcome, UpdateResult, floor_diagonal,
               positive_definite)


COVARIANCE_UNKNOWN = 0  # sensor_msgs/NavSatFix position_covariance_type


def with_known_covariance(fix: GnssFix, config: GnssConfig) -> GnssFix:
    """``fix`` itself, or, when its covariance is unknown (covariance_type 0), a copy carrying
    the configured default: diag(unknown_covariance_sigma^2) m^2 ENU."""
    if int(fix.covariance_type) != COVARIANCE_UNKNOWN:
        return fix
    sigma = np.asarray(config.unknown_covariance_sigma, dtype=float)
    return replace(fix, covariance=np.diag(sigma**2))


class GnssUpdater(BaseUpdater):
    """GNSS position update."""

    kind = "gnss"

    def __init__(self, config: GnssConfig, error_offset: int = 0) -> None:
        """error_offset: where the receiver's correlated errors sit in the state's ce block."""
        super().__init__(config.gate)
        self.rows = 3 if config.use_z else 2
        self.lever_arm = np.asarray(config.lever_arm, dtype=float)
        self.inflation = config.inflation
        self.floor = np.asarray(config.variance_floor, dtype=float)
        self.error = CorrelatedError(config.error_state, error_offset, self.rows)

    def linearize(self, state: State, fix: GnssFix) -> Linearization | UpdateResult:
        """Residual, Jacobian and covariance at ``state``, or the no-fix / invalid outcome."""
        pos = np.asarray(fix.position, dtype=float)
        cov = np.asarray(fix.covariance, dtype=float)
        if pos.shape != (3,) or cov.shape != (3, 3):
            raise InputError(f"GnssFix: expected position (3,) and covariance (3, 3), got "
                             f"{pos.shape} and {cov.shape}")
        if fix.status < 0:
            return UpdateResult(self.kind, fix.stamp_ns, Outcome.NOT_AVAILABLE)
        m = self.rows
        C = 0.5 * (cov[:m, :m] + cov[:m, :m].T) * self.inflation
        G = None
        if self.error.enabled and np.isfinite(C).all():
            try:
                G, C = self.error.split(np.linalg.cholesky(C))
            except np.linalg.LinAlgError:
                return UpdateResult(self.kind, fix.stamp_ns, Outcome.INVALID)
        R = floor_diagonal(C, self.floor)
        R = 0.5 * (R + R.T)
        if not (np.isfinite(pos[:m]).all() and np.isfinite(R).all()) or not positive_definite(R):
            return UpdateResult(self.kind, fix.stamp_ns, Outcome.INVALID)
        Rl = state.R @ self.lever_arm
        H = np.zeros((m, state.dim))
        H[:, IDX_P] = np.eye(3)[:m]
        H[:, IDX_TH] = (-state.R @ skew(self.lever_arm))[:m]
        r = pos[:m] - (state.p + Rl)[:m]
        lin = Linearization(self.kind, fix.stamp_ns, r, H, R)
        if G is not None:
            self.error.apply(lin, state, G)
        return lin
