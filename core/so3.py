"""Small SO(3) helpers the library does not offer, vectorized over leading axes.

Rotations themselves (exp, log, quaternions) go through ``scipy.spatial.transform.Rotation``
(imported where used: wrap and yaw load without scipy.spatial, so configs validate quickly);
what lives here is the algebra around them: the skew matrix, the right Jacobian, yaw and its
exact derivative with respect to a local (body-side) angular error ``R = R_hat Exp(dtheta)``.
"""

from __future__ import annotations

import math

import numpy as np

TWO_PI = 2.0 * np.pi
_EYE3 = np.eye(3)


def wrap_angle(angle: np.ndarray | float) -> np.ndarray | float:
    """Wrap radians into [-pi, pi)."""
    out = np.mod(np.asarray(angle, dtype=float) + np.pi, TWO_PI) - np.pi
    return float(out) if out.ndim == 0 else out


# skew(v).reshape(9) == v @ _SKEW_BASIS: one small matmul instead of six scattered writes.
_SKEW_BASIS = np.zeros((3, 9))
_SKEW_BASIS[0, 7], _SKEW_BASIS[0, 5] = 1.0, -1.0
_SKEW_BASIS[1, 2], _SKEW_BASIS[1, 6] = 1.0, -1.0
_SKEW_BASIS[2, 3], _SKEW_BASIS[2, 1] = 1.0, -1.0


def skew(v: np.ndarray) -> np.ndarray:
    """[v]x for v (..., 3) -> (..., 3, 3), so that skew(a) @ b = cross(a, b)."""
    v = np.asarray(v, dtype=float)
    return (v @ _SKEW_BASIS).reshape(v.shape[:-1] + (3, 3))


def exp_so3(phi: np.ndarray) -> np.ndarray:
    """Exp(phi) for rotation vectors phi (..., 3) rad -> rotation matrices (..., 3, 3)."""
    phi = np.asarray(phi, dtype=float)
    from scipy.spatial.transform import Rotation

    flat = Rotation.from_rotvec(phi.reshape(-1, 3)).as_matrix()
    return flat.reshape(phi.shape[:-1] + (3, 3))


def exp_single(phi: np.ndarray) -> np.ndarray:
    """Exp of one rotation vector (3,) -> (3, 3) by Rodrigues' formula (the EKF injection's
    hot path; scipy's per-call overhead is ten times the arithmetic). Same result as
    :func:`exp_so3` to rounding (tested)."""
    x, y, z = phi.tolist()
    t2 = x * x + y * y + z * z
    K = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    if t2 < 1.0e-4:  # series, no 0/0; error below 2e-16 here
        a = 1.0 - t2 / 6.0 + t2 * t2 / 120.0
        b = 0.5 - t2 / 24.0 + t2 * t2 / 720.0
    else:
        t = math.sqrt(t2)
        a = math.sin(t) / t
        b = (1.0 - math.cos(t)) / t2
    out = b * (K @ K) + a * K
    out += _EYE3
    return out


def log_so3(R: np.ndarray) -> np.ndarray:
    """Log(R) for rotation matrices (..., 3, 3) -> rotation vectors (..., 3) rad."""
    R = np.asarray(R, dtype=float)
    from scipy.spatial.transform import Rotation

    flat = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec()
    return flat.reshape(R.shape[:-2] + (3,))


def right_jacobian(phi: np.ndarray) -> np.ndarray:
    """Right Jacobian Jr(phi) of SO(3), (..., 3) -> (..., 3, 3).

    Exp(phi + d) = Exp(phi) Exp(Jr(phi) d) to first order in d.
    Jr = I - c1 [phi]x + c2 [phi]x^2, c1 = (1 - cos t)/t^2, c2 = (t - sin t)/t^3. Below
    0.05 rad (every IMU step) the Taylor series to t^6 is exact to rounding and has no 0/0.
    """
    phi = np.asarray(phi, dtype=float)
    t2 = np.einsum("...i,...i->...", phi, phi)
    if t2.size == 0 or t2.max() < 0.05 ** 2:
        c1 = 0.5 + t2 * (-1.0 / 24.0 + t2 * (1.0 / 720.0 - t2 / 40320.0))
        c2 = 1.0 / 6.0 + t2 * (-1.0 / 120.0 + t2 * (1.0 / 5040.0 - t2 / 362880.0))
    else:
        small = t2 < 0.05 ** 2
        t = np.sqrt(np.where(small, 1.0, t2))
        c1 = np.where(small, 0.5 + t2 * (-1.0 / 24.0 + t2 * (1.0 / 720.0 - t2 / 40320.0)),
                      (1.0 - np.cos(t)) / (t * t))
        c2 = np.where(small, 1.0 / 6.0 + t2 * (-1.0 / 120.0 + t2 * (1.0 / 5040.0 - t2 / 362880.0)),
                      (t - np.sin(t)) / (t * t * t))
    K = skew(phi)
    return np.eye(3) - c1[..., None, None] * K + c2[..., None, None] * (K @ K)


# Taylor coefficients in t^2 (t = |phi|) of Exp = I + x K + y K^2 and Jr = I + x' K + y' K^2:
# columns sinc t, (1 - cos t)/t^2, -(1 - cos t)/t^2, (t - sin t)/t^3; rows the powers t^0..t^6.
_SERIES = np.array([[1.0, 0.5, -0.5, 1.0 / 6.0],
                    [-1.0 / 6.0, -1.0 / 24.0, 1.0 / 24.0, -1.0 / 120.0],
                    [1.0 / 120.0, 1.0 / 720.0, -1.0 / 720.0, 1.0 / 5040.0],
                    [-1.0 / 5040.0, -1.0 / 40320.0, 1.0 / 40320.0, -1.0 / 362880.0]])
_POWERS = np.arange(4.0)
_EYE_FLAT = np.eye(3).reshape(9)
_ONES3 = np.ones(3)


def exp_and_right_jacobian(phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exp(phi) and Jr(phi) together for rotation vectors phi (N, 3) -> two (N, 3, 3).

    Both are I + x [phi]x + y [phi]x^2 with shared coefficients (Exp: x = sin t / t,
    y = (1 - cos t)/t^2; Jr: x = -(1 - cos t)/t^2, y = (t - sin t)/t^3), so one skew matrix and
    one square serve both; IMU steps (t < 0.05 rad) use the Taylor series to t^6 (exact to
    rounding, no 0/0), all four coefficients from one small product. Larger angles go through
    scipy's exponential and :func:`right_jacobian`.
    """
    phi = np.asarray(phi, dtype=float)
    N = phi.shape[0]
    t2 = np.square(phi) @ _ONES3
    if N and t2.max() >= 0.05 ** 2:
        return exp_so3(phi), right_jacobian(phi)
    K = skew(phi)
    KK = np.concatenate([K.reshape(N, 1, 9), (K @ K).reshape(N, 1, 9)], axis=1)
    coef = (t2[:, None] ** _POWERS) @ _SERIES  # (N, 4): the (x, y) pairs of Exp and Jr
    out = coef.reshape(N, 2, 2) @ KK  # (N, 2, 9)
    out += _EYE_FLAT
    return out[:, 0].reshape(N, 3, 3), out[:, 1].reshape(N, 3, 3)


def yaw_of(R: np.ndarray) -> np.ndarray:
    """Yaw (ZYX Euler, rad) of T_world_body rotation matrices (..., 3, 3) -> (...) (0-d for one)."""
    R = np.asarray(R)
    return np.asarray(np.arctan2(R[..., 1, 0], R[..., 0, 0]))


def yaw_jacobian(R: np.ndarray) -> np.ndarray:
    """d yaw / d dtheta for R = R_hat Exp(dtheta): (..., 3, 3) -> (..., 3).

    yaw = atan2(R10, R00). With R = R_hat (I + [dtheta]x), the first column changes by
    R_hat (0, dtheta_z, -dtheta_y), so dR_i0 = R_i1 dtheta_z - R_i2 dtheta_y and
    d yaw = (R00 dR10 - R10 dR00) / (R00^2 + R10^2):
        d yaw / d dtheta = (0, R10 R02 - R00 R12, R00 R11 - R10 R01) / (R00^2 + R10^2).
    On level ground this is (0, 0, 1); with roll / pitch it is exact, not the small-angle row.
    """
    R = np.asarray(R, dtype=float)
    r00, r10 = R[..., 0, 0], R[..., 1, 0]
    den = r00 * r00 + r10 * r10
    out = np.zeros(R.shape[:-2] + (3,))
    out[..., 1] = (r10 * R[..., 0, 2] - r00 * R[..., 1, 2]) / den
    out[..., 2] = (r00 * R[..., 1, 1] - r10 * R[..., 0, 1]) / den
    return out


def yaw_and_jacobian(R: np.ndarray) -> tuple[float, float, float]:
    """(yaw, d yaw/d dtheta_y, d yaw/d dtheta_z) of one rotation matrix (3, 3), in plain floats
    (the per-measurement hot path; same formula as :func:`yaw_jacobian`, whose x entry is 0)."""
    (r00, r01, r02), (r10, r11, r12) = R[0].tolist(), R[1].tolist()
    den = r00 * r00 + r10 * r10
    return (math.atan2(r10, r00), (r10 * r02 - r00 * r12) / den, (r00 * r11 - r10 * r01) / den)


def rotation_from_quaternion(q: np.ndarray) -> np.ndarray:
    """Quaternion(s) (..., 4) as (x, y, z, w) -> rotation matrices (..., 3, 3)."""
    q = np.asarray(q, dtype=float)
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat(q.reshape(-1, 4)).as_matrix().reshape(q.shape[:-1] + (3, 3))


def quaternion_from_rotation(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> quaternions (..., 4) (x, y, z, w), w >= 0.

    Small batches (a filter's per-epoch outputs) of matrices that scipy's
    ``Rotation.from_matrix`` takes as orthogonal (the Gram matrix isclose to the identity, atol
    1e-12) with a positive determinant go through scipy's arithmetic (Markley's method, then the
    canonical sign) in plain floats, bit for bit and without scipy's per-call overhead; any other
    batch goes through scipy itself (orthogonalized, or its error)."""
    R = np.asarray(R, dtype=float)
    M = R.reshape(-1, 3, 3)
    if 0 < M.shape[0] <= _SCALAR_QUATERNIONS:
        quats = [_markley_scalar(m) for m in M.reshape(-1, 9).tolist()]
        if None not in quats:
            return np.array(quats).reshape(R.shape[:-2] + (4,))
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(M).as_quat(canonical=True)
    return q.reshape(R.shape[:-2] + (4,))


_SCALAR_QUATERNIONS = 32  # batches up to this many matrices: plain floats per matrix
_DIAG_TOL = 1e-12 + 1e-5  # np.isclose(x, 1.0, atol=1e-12): atol + rtol * 1


def _markley_scalar(m: list[float]) -> list[float] | None:
    """scipy's from_matrix + as_quat(canonical=True) of one orthogonal row-major matrix (x, y, z,
    w), the same operations in the same order; None when scipy must judge it (not orthogonal to
    its tolerance, not finite, or det <= 0)."""
    a, b, c, d, e, f, g, h, i = m
    # the Gram matrix against the identity as np.isclose(atol=1e-12, rtol=1e-5) (NaN fails)
    if not (abs(a * a + b * b + c * c - 1.0) <= _DIAG_TOL and
            abs(d * d + e * e + f * f - 1.0) <= _DIAG_TOL and
            abs(g * g + h * h + i * i - 1.0) <= _DIAG_TOL and
            abs(a * d + b * e + c * f) <= 1e-12 and abs(a * g + b * h + c * i) <= 1e-12 and
            abs(d * g + e * h + f * i) <= 1e-12):
        return None
    if not a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g) > 0.0:
        return None
    tr = a + e + i
    if a >= e and a >= i and a >= tr:  # argmax: the first of equal maxima
        q = [1.0 - tr + 2.0 * a, d + b, g + c, h - f]
    elif e >= i and e >= tr:
        q = [d + b, 1.0 - tr + 2.0 * e, h + f, c - g]
    elif i >= tr:
        q = [g + c, h + f, 1.0 - tr + 2.0 * i, d - b]
    else:
        q = [h - f, c - g, d - b, 1.0 + tr]
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    x, y, z, w = q[0] / n, q[1] / n, q[2] / n, q[3] / n
    if w < 0 or (w == 0 and (x < 0 or (x == 0 and (y < 0 or (y == 0 and z < 0))))):
        return [-x, -y, -z, -w]
    return [x, y, z, w]


def rotation_from_rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """T_world_body rotation from ZYX Euler angles (rad): R = Rz(yaw) Ry(pitch) Rx(roll)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()


def rpy_of(R: np.ndarray) -> np.ndarray:
    """(roll, pitch, yaw) rad of a rotation matrix (3, 3) (ZYX Euler)."""
    from scipy.spatial.transform import Rotation

    yaw, pitch, roll = Rotation.from_matrix(R).as_euler("ZYX")
    return np.array([roll, pitch, yaw])
