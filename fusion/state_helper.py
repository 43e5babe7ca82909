"""Stateless covariance math on a :class:`State` (OpenVINS's StateHelper): the EKF update in
Joseph form, injection of the error into the nominal state, the ESKF reset, symmetrization.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import lapack

from da4ad.core.so3 import exp_single, skew
from .state import IDX_BA, IDX_BG, IDX_G, IDX_P, IDX_TH, IDX_V, State


_EYE: dict[int, np.ndarray] = {}  # read-only identities by size (np.eye costs more than the math)


def _eye(n: int) -> np.ndarray:
    out = _EYE.get(n)
    if out is None:
        out = _EYE[n] = np.eye(n)
        out.flags.writeable = False
    return out


def symmetrize(P: np.ndarray) -> np.ndarray:
    """(P + P^T) / 2, in place for a (n, n) array; returns P."""
    P += P.T
    P *= 0.5
    return P


def inject(state: State, dx: np.ndarray) -> None:
    """Add the error estimate dx (n,) to the nominal state in place (R <- R Exp(dtheta))."""
    state.p = state.p + dx[IDX_P]
    state.v = state.v + dx[IDX_V]
    state.R = state.R @ exp_single(dx[IDX_TH])
    state.ba = state.ba + dx[IDX_BA]
    state.bg = state.bg + dx[IDX_BG]
    if state.has_gravity:
        state.g = state.g + dx[IDX_G]
    if state.ce is not None:
        state.ce = state.ce + dx[state.idx_ce]


def reset_jacobian(dtheta: np.ndarray, dim: int) -> np.ndarray:
    """ESKF reset Jacobian G = diag(I, I, I - [dtheta/2]x, I, I(, I)(, I)) (dim, dim) (Sola eq. 287)."""
    G = np.eye(dim)
    G[IDX_TH, IDX_TH] -= skew(0.5 * np.asarray(dtheta, dtype=float))
    return G


def apply_reset(P: np.ndarray, dtheta: np.ndarray) -> None:
    """P <- G P G^T in place, touching only the angular rows / columns (G is I elsewhere)."""
    x, y, z = (0.5 * float(d) for d in np.asarray(dtheta, dtype=float).tolist())
    Gth = np.array([[1.0, z, -y], [-z, 1.0, x], [y, -x, 1.0]])  # I - [dtheta / 2]x
    P[IDX_TH, :] = Gth @ P[IDX_TH, :]
    P[:, IDX_TH] = P[:, IDX_TH] @ Gth.T


def spd_solve(S: np.ndarray, B: np.ndarray) -> np.ndarray:
    """S^-1 B for a symmetric positive-definite S (m, m) and B (m, k) by LAPACK's Cholesky
    solve (dposv: a fraction of np.linalg.solve's overhead on these sizes); raises
    np.linalg.LinAlgError when S is not positive definite."""
    _, x, info = lapack.dposv(S, B)
    if info != 0:
        raise np.linalg.LinAlgError(f"innovation covariance not positive definite (info {info})")
    return x


def innovation_covariance(P: np.ndarray, H: np.ndarray, R: np.ndarray) -> np.ndarray:
    """S = H P H^T + R, (m, m)."""
    return H @ P @ H.T + R


def ekf_update(state: State, H: np.ndarray, residual: np.ndarray, R: np.ndarray,
               S: np.ndarray | None = None, PHt: np.ndarray | None = None) -> np.ndarray:
    """One EKF update on ``state`` in place; returns the injected error dx (n,).

    H (m, n) Jacobian of the measurement w.r.t. the error state, residual (m,) = z - h(x)
    (angles already wrapped), R (m, m) measurement covariance; S = H P H^T + R and
    PHt = P H^T may be passed when already computed. Joseph form
    (I - KH) P (I - KH)^T + K R K^T keeps P positive semi-definite under rounding; then
    injection, reset, symmetrization.
    """
    P = state.P
    if PHt is None:
        PHt = P @ H.T
    if S is None:
        S = H @ PHt + R
    K = spd_solve(S, PHt.T).T  # S symmetric positive definite: K = P H^T S^-1
    dx = K @ residual
    IKH = _eye(P.shape[0]) - K @ H
    P_new = IKH @ P @ IKH.T + K @ R @ K.T
    inject(state, dx)
    apply_reset(P_new, dx[IDX_TH])
    state.P = symmetrize(P_new)
    return dx
