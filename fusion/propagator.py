"""IMU propagation of the nominal state and of the error covariance (Sola 2017, local error).

The nominal state is integrated per IMU sample, vectorized over a block of samples: the body
rate and specific force are taken linear between samples, the rotation advances by the exact
exponential of the mid rate, and v, p integrate the world acceleration f(t) = R(t) a(t) + g
either by the midpoint rule or by Simpson's rule (what classical RK4 reduces to for this
time-only right-hand side: v1 = v + dt (f0 + 4 fm + f1) / 6, p1 = p + v dt + dt^2 (f0 + 2 fm)/6).

The transition matrix F of each step is the exact Jacobian of that discrete map with respect to
the error state (the right Jacobian Jr enters the gyro-bias column), so the numeric Jacobian of
the integrator matches it to rounding; the tests check it. The process noise comes from the
continuous densities: white acceleration noise sigma_a (m/s^2/sqrt(Hz)) gives
Q_vv = sigma_a^2 dt, Q_pv = sigma_a^2 dt^2 / 2, Q_pp = sigma_a^2 dt^3 / 3; white rate noise gives
Q_thth = sigma_g^2 dt; bias random walks give sigma_w^2 dt. The measurements' correlated errors
ce, when in the state, are unit-variance first-order Gauss-Markov processes:
b_{k+1} = exp(-dt / tau) b_k + w_k with Var(w_k) = 1 - exp(-2 dt / tau), exact at any step.

The covariance at the end of a block is what N steps of P <- F P F^T + Q give, evaluated as
P_N = Phi_{N<-0} P_0 Phi_{N<-0}^T + sum_j (Phi_{N<-j+1} L_j)(Phi_{N<-j+1} L_j)^T with the
transitions Phi from a log-depth scan of the step matrices and Q_j = L_j L_j^T in square-root form
(one large product for the whole noise sum instead of N small ones); the covariances of the
epochs inside a block run the recursion itself, on demand.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from .config import FusionConfig
from da4ad.core.so3 import exp_and_right_jacobian
from .state import (IDX_BA, IDX_BG, IDX_G, IDX_P, IDX_TH, IDX_V, NOM_BA, NOM_BG,
                    NOM_CE, NOM_G, NOM_P, NOM_R, NOM_V, NOMINAL_SIZE, State, error_dim)

_EYE3 = np.eye(3)


@dataclass(frozen=True, slots=True)
class PropagatorOptions:
    """Noise densities (see ImuNoiseConfig for units), scheme, and the error dimension;
    error_times_s: the correlation time (s) of each correlated-error state (unit variance)."""

    accelerometer_noise_density: float
    gyroscope_noise_density: float
    accelerometer_random_walk: float
    gyroscope_random_walk: float
    integration: str = "rk4"
    estimate_gravity: bool = False
    error_times_s: tuple[float, ...] = ()

    @staticmethod
    def from_config(config: FusionConfig, correlated_errors: bool = True) -> "PropagatorOptions":
        """Options from a fusion config (correlated_errors False: the ESKF's extra blocks off)."""
        imu, prop = config.imu, config.propagation
        times = tuple(tau for _, n, tau in config.correlated_errors() for _ in range(n)) \
            if correlated_errors else ()
        return PropagatorOptions(imu.accelerometer_noise_density, imu.gyroscope_noise_density,
                                 imu.accelerometer_random_walk, imu.gyroscope_random_walk,
                                 prop.integration, prop.estimate_gravity, times)

    @property
    def dim(self) -> int:
        """Error-state dimension."""
        return error_dim(self.estimate_gravity, len(self.error_times_s))


@dataclass(slots=True)
class PropagationBlock:
    """The result of propagating through N IMU steps.

    stamps (N,) int ns; P_end (n, n) the covariance after the last step; the nominal states
    come from the segment's integration (``nominal``: packed (N, 24) rows, layout NOM_*,
    built on first use); F (N, n, n) the step transition matrices. The per-epoch covariances
    are computed on demand (:meth:`covariances`) by the step recursion from the start.
    """

    stamps: np.ndarray
    P_end: np.ndarray
    propagator: "Propagator"
    start: State
    segment: "Segment"
    F: np.ndarray
    R_end: np.ndarray
    scales: np.ndarray | None = None
    _covs: np.ndarray | None = None
    _nominal: np.ndarray | None = None

    @property
    def nominal(self) -> np.ndarray:
        """(N, 24) packed nominal rows after each step (cached)."""
        if self._nominal is None:
            seg, N = self.segment, self.stamps.shape[0]
            ce = self.start.ce
            nom = np.empty((N, NOMINAL_SIZE + (0 if ce is None else len(ce))))
            if ce is not None:
                nom[:, NOM_CE] = self.propagator.error_decay(seg.t[1:]) * ce
            nom[:, NOM_P] = seg.p[1:]
            nom[:, NOM_V] = seg.v[1:]
            nom[:, NOM_R] = seg.R[1:].reshape(N, 9)
            nom[-1, NOM_R] = self.R_end.reshape(9)
            nom[:, NOM_BA] = self.start.ba
            nom[:, NOM_BG] = self.start.bg
            nom[:, NOM_G] = self.start.g
            self._nominal = nom
        return self._nominal

    def covariances(self) -> np.ndarray:
        """(N, n, n) covariance after each step (cached; the last equals P_end)."""
        if self._covs is None:
            self._covs = self.propagator.epoch_covariances(self.start.P, self.F,
                                                           self.segment.dt, self.scales)
        return self._covs

    def state(self, i: int) -> State:
        """The State after step i (copies); i = -1 is the end."""
        N = self.stamps.shape[0]
        if i < 0:
            i += N
        seg, st = self.segment, self.start
        ce = None if st.ce is None else st.ce * self.propagator.error_decay(seg.t[i + 1:i + 2])[0]
        if i == N - 1:
            return State(int(self.stamps[i]), seg.p[N].copy(), seg.v[N].copy(),
                         self.R_end.copy(), st.ba.copy(), st.bg.copy(), st.g.copy(),
                         self.P_end.copy(), ce)
        return State(int(self.stamps[i]), seg.p[i + 1].copy(), seg.v[i + 1].copy(),
                     seg.R[i + 1].copy(), st.ba.copy(), st.bg.copy(), st.g.copy(),
                     self.covariances()[i].copy(), ce)


class Propagator:
    """Propagates a :class:`State` through a block of IMU readings."""

    def __init__(self, options: PropagatorOptions) -> None:
        if options.integration not in ("midpoint", "rk4"):
            raise ValueError(f"integration must be 'midpoint' or 'rk4', got {options.integration!r}")
        self.options = options
        n = options.dim
        sa2 = options.accelerometer_noise_density ** 2
        # Q(dt) = dt Q1 + dt^2 Q2 + dt^3 Q3 (constant matrices, isotropic noise).
        Q1 = np.zeros((n, n))
        Q2 = np.zeros((n, n))
        Q3 = np.zeros((n, n))
        Q1[IDX_V, IDX_V] = sa2 * _EYE3
        Q2[IDX_P, IDX_V] = 0.5 * sa2 * _EYE3
        Q2[IDX_V, IDX_P] = 0.5 * sa2 * _EYE3
        Q3[IDX_P, IDX_P] = sa2 / 3.0 * _EYE3
        Q1[IDX_TH, IDX_TH] = options.gyroscope_noise_density ** 2 * _EYE3
        Q1[IDX_BA, IDX_BA] = options.accelerometer_random_walk ** 2 * _EYE3
        Q1[IDX_BG, IDX_BG] = options.gyroscope_random_walk ** 2 * _EYE3
        self._Q123 = np.stack([Q1, Q2, Q3]).reshape(3, n * n)
        W1 = Q1.copy()  # the white-noise part (what a degraded sample's scale multiplies)
        W1[IDX_BA, IDX_BA] = 0.0
        W1[IDX_BG, IDX_BG] = 0.0
        self._W123 = np.stack([W1, Q2, Q3]).reshape(3, n * n)
        # Square-root factor columns: sqrt(dt) * (base + dt * base_p) (see noise_factors).
        self._sqrt_base = np.zeros((1, 1, n))
        self._sqrt_base_p = np.zeros((1, 1, n))
        sa = options.accelerometer_noise_density
        self._sqrt_base_p[0, 0, IDX_P] = sa / np.sqrt(3.0)
        self._sqrt_base[0, 0, IDX_V] = 0.5 * sa
        self._sqrt_base[0, 0, IDX_TH] = options.gyroscope_noise_density
        self._sqrt_base[0, 0, IDX_BA] = options.accelerometer_random_walk
        self._sqrt_base[0, 0, IDX_BG] = options.gyroscope_random_walk
        self._mix = 0.5 * np.sqrt(3.0) * sa
        k = len(options.error_times_s)
        self._ce = slice(n - k, n) if k else None
        self._ce_idx = np.arange(n - k, n)
        self._inv_tau = 1.0 / np.asarray(options.error_times_s, dtype=float)
        c0, cm, c1, d0, dm = self._weights()
        # Rows: blocks [p,th], [p,ba], [p,bg], [v,th], [v,ba], [v,bg]; columns: the terms
        # R0 [a0]x, Rm [am]x Am, R1 [a1]x A1, Rm [am]x Bm, R1 [a1]x B1, R0, Rm, R1 (see
        # step_jacobians); the p rows are scaled by -dt^2, the v rows by -dt.
        self._block_weights = np.array([
            [d0, dm, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, 0.0, 0.0, 0.0, d0, dm, 0.0],
            [0.0, 0.0, 0.0, dm, 0.0, 0.0, 0.0, 0.0],
            [c0, cm, c1, 0.0, 0.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, 0.0, 0.0, 0.0, c0, cm, c1],
            [0.0, 0.0, 0.0, cm, c1, 0.0, 0.0, 0.0]])

    def process_noise(self, dt: np.ndarray, scales: np.ndarray | None = None) -> np.ndarray:
        """Discrete process noise Q for step lengths dt (N,) s -> (N, n, n); scales (N,)
        multiply the white-noise densities of each step (degraded samples; default 1)."""
        dt = np.asarray(dt, dtype=float)
        n = self.options.dim
        powers = dt[:, None] ** _POWERS_123
        Q = (powers @ self._Q123).reshape(dt.shape[0], n, n)
        if scales is not None and (scales != 1.0).any():
            extra = (scales ** 2 - 1.0)[:, None, None]
            Q += extra * (powers @ self._W123).reshape(dt.shape[0], n, n)
        if self._ce is not None:
            k = self._ce_idx
            Q[:, k, k] = 1.0 - self.error_decay(dt) ** 2
        return Q

    def error_decay(self, t: np.ndarray) -> np.ndarray:
        """exp(-t / tau) (N, K) for times t (N,) s: how much of each correlated error survives t."""
        return np.exp(-np.asarray(t, dtype=float)[:, None] * self._inv_tau)


    def integrate(self, state: State, dt: np.ndarray, gyro: np.ndarray,
                  accel: np.ndarray) -> "Segment":
        """Integrate the nominal state over N steps (vectorized; see the module docstring).

        state: at the time of reading 0; dt (N,) s; gyro (N+1, 3) rad/s and accel (N+1, 3)
        m/s^2 body readings at the step boundaries (reading 0 at the state's time).
        """
        N = dt.shape[0]
        dtc = dt[:, None]
        a_hat = accel - state.ba
        a_mid = 0.5 * (a_hat[:-1] + a_hat[1:])
        w = gyro - state.bg
        phi = (w[:-1] + w[1:]) * (0.5 * dtc)
        E, Jr = exp_and_right_jacobian(np.concatenate([phi, 0.5 * phi]))
        dR, dR_half = E[:N], E[N:]
        # Prefix product R_0 dR_0 ... dR_k by a Hillis-Steele scan: log2(N) batched products.
        cum = dR.copy()
        cum[0] = state.R @ dR[0]
        shift = 1
        while shift < N:
            cum[shift:] = cum[:-shift] @ cum[shift:]
            shift *= 2
        R = np.empty((N + 1, 3, 3))
        R[0] = state.R
        R[1:] = cum
        Rm = R[:-1] @ dR_half
        # R [a]x and R a at the nodes and the step middles in one product; the second is
        # the world specific force, plus g the world acceleration f.
        RSa = np.concatenate([R, Rm]) @ (np.concatenate([a_hat, a_mid]) @ _SKEW_AND_VECTOR
                                         ).reshape(2 * N + 1, 3, 4)
        RSa[:, :, 3] += state.g
        f_all, fm = RSa[:N + 1, :, 3], RSa[N + 1:, :, 3]
        c0, cm, c1, d0, dm = self._weights()
        if c0:
            dv = dtc * (c0 * (f_all[:-1] + f_all[1:]) + cm * fm)
            dp = (dtc * dtc) * (d0 * f_all[:-1] + dm * fm)
        else:
            dv = dtc * fm
            dp = (dm * dtc * dtc) * fm
        node = np.empty((N + 1, 7))
        node[:, [0, 4, 5, 6]] = _prefix(np.concatenate([dtc, dv], axis=1))  # t_n, sum of dv
        v = node[:, 4:]
        v += state.v
        # p_{k+1} = p_k + v_k dt + dp_k
        node[:, 1:4] = _prefix(v[:-1] * dtc + dp) + state.p
        return Segment(dt, node, R, Rm, dR, dR_half, Jr, RSa[:, :, :3])

    def step_jacobians(self, seg: "Segment") -> np.ndarray:
        """Per-step transition matrices F_k (N, n, n): the exact Jacobian of one integration
        step with respect to the error state (local angular error).

        With A = dR^T (the rotation of the angular error over the step), B = -Jr(phi) dt (its
        gyro-bias column; half step: -Jr(phi/2) dt/2) and the world specific force
        f = R a at the step start, middle and end, d f / d dtheta_0 = -R [a]x A and
        d f / d dbg = -R [a]x B; the quadrature weights of the scheme combine them."""
        N = seg.dt.shape[0]
        n = self.options.dim
        dt3 = seg.dt[:, None, None]
        RS = seg.RS
        R0S, R1S, RmS = RS[:N], RS[1:N + 1], RS[N + 1:]
        A1 = np.swapaxes(seg.dR, 1, 2)
        B = seg.Jr * np.concatenate([-dt3, -0.5 * dt3])  # B1 (full step), Bm (half step)
        B1 = B[:N]
        # RmS Am, R1S A1, RmS Bm, R1S B1 in one product
        prod = np.concatenate([RmS, R1S, RmS, R1S]) @ np.concatenate(
            [np.swapaxes(seg.dR_half, 1, 2), A1, B[N:], B1])
        # The six blocks [p, v] x [th, ba, bg] are fixed combinations of eight terms, scaled
        # per step by -dt^2 (p rows) or -dt (v rows): one product for all of them.
        terms = np.concatenate([R0S, prod, seg.R[:-1], seg.Rm, seg.R[1:]]).reshape(8, N * 9)
        blocks = (self._block_weights @ terms).reshape(6, N, 9)
        blocks *= -(seg.dt ** _BLOCK_POWERS)[:, :, None]
        F = _identity_stack(N, n)
        # blocks: [row block (p, v), column block (th, ba, bg), step, row, column]
        F[:, 0:6, 6:15] = blocks.reshape(2, 3, N, 3, 3).transpose(2, 0, 3, 1, 4).reshape(N, 6, 9)
        F[:, IDX_P, IDX_V] = dt3 * _EYE3
        F[:, IDX_TH, IDX_TH] = A1
        F[:, IDX_TH, IDX_BG] = B1
        if self.options.estimate_gravity:  # both schemes weigh g by dt in v and dt^2/2 in p
            F[:, IDX_V, IDX_G] = dt3 * _EYE3
            F[:, IDX_P, IDX_G] = 0.5 * (dt3 * dt3) * _EYE3
        if self._ce is not None:
            k = self._ce_idx
            F[:, k, k] = self.error_decay(seg.dt)
        return F

    def _weights(self) -> tuple[float, float, float, float, float]:
        """Quadrature weights: v += dt (c0 f0 + cm fm + c1 f1), p += v dt + dt^2 (d0 f0 + dm fm)."""
        if self.options.integration == "rk4":
            return 1.0 / 6.0, 4.0 / 6.0, 1.0 / 6.0, 1.0 / 6.0, 2.0 / 6.0
        return 0.0, 1.0, 0.0, 0.0, 0.5

    def noise_factors(self, dt: np.ndarray, scales: np.ndarray | None = None
                      ) -> tuple[np.ndarray, np.ndarray]:
        """Square-root factors of Q: Phi Q_k Phi^T = (Phi L_k)(Phi L_k)^T for any Phi; scales
        (N,) multiply the white-noise columns of each step (see process_noise).

        Returns (scale (N, 1, n), mix (N, 1, 1)) with Phi L_k = Phi * scale, plus
        mix * Phi[:, :, v] added to the p columns (the Cholesky factor of the 2x2 block
        sigma_a^2 [[dt^3/3, dt^2/2], [dt^2/2, dt]] of the position / velocity noise:
        l11 = sigma_a sqrt(dt^3/3), l21 = sigma_a sqrt(3 dt)/2, l22 = sigma_a sqrt(dt)/2)."""
        sdt = np.sqrt(dt)[:, None, None]
        scale = sdt * (self._sqrt_base + dt[:, None, None] * self._sqrt_base_p)
        mix = self._mix * sdt
        if scales is not None and (scales != 1.0).any():
            s = scales[:, None]
            scale[:, 0, IDX_P] *= s
            scale[:, 0, IDX_V] *= s
            scale[:, 0, IDX_TH] *= s
            mix = mix * s[:, :, None]
        if self._ce is not None:
            scale[:, 0, self._ce] = np.sqrt(1.0 - self.error_decay(dt) ** 2)
        return scale, mix

    def propagate(self, state: State, stamps: np.ndarray, gyro: np.ndarray,
                  accel: np.ndarray, scales: np.ndarray | None = None) -> PropagationBlock:
        """Propagate ``state`` through readings at ``stamps`` (N,) int ns (all > state time).

        gyro, accel: (N+1, 3), reading 0 at the state's own time; scales (N,): the white-noise
        scale of each step (degraded samples and gaps; None: all 1). Returns the N nominal
        states and the covariance after the last step,
            P_N = Phi_{N<-0} P_0 Phi_{N<-0}^T + sum_j Phi_{N<-j+1} Q_j Phi_{N<-j+1}^T,
        which equals N steps of the recursion P <- F P F^T + Q. The covariances of the intermediate epochs are computed on demand by
        :meth:`PropagationBlock.covariances`. ``state`` itself is not modified.
        """
        stamps = np.asarray(stamps, dtype=np.int64)
        N = stamps.shape[0]
        dt = np.empty(N)
        dt[0] = (stamps[0] - state.stamp_ns) * 1e-9
        dt[1:] = (stamps[1:] - stamps[:-1]) * 1e-9
        seg = self.integrate(state, dt, gyro, accel)
        F = self.step_jacobians(seg)
        n = state.dim
        # Suffix products Phi_{N<-j} = F_{N-1} ... F_j for all j by a Hillis-Steele scan
        # (log2(N) batched products: numpy's per-call cost dominates at these sizes).
        S = F.copy()
        shift = 1
        while shift < N:
            S[:-shift] = S[shift:] @ S[:-shift]
            shift *= 2
        after = np.concatenate([S[1:], _cached(("eye1", n), lambda: np.eye(n)[None])])  # Phi_{N<-j+1}
        if scales is not None and not (scales != 1.0).any():
            scales = None
        scale, mix = self.noise_factors(dt, scales)
        BL = after * scale
        BL[:, :, IDX_P] += after[:, :, IDX_V] * mix
        BL = BL.transpose(1, 0, 2).reshape(n, N * n)
        P = S[0] @ state.P @ S[0].T + BL @ BL.T
        P += P.T
        P *= 0.5
        R_last = seg.R[-1]
        # One orthonormalization step on the last rotation keeps rounding from accumulating.
        R_end = 1.5 * R_last - 0.5 * R_last @ R_last.T @ R_last
        return PropagationBlock(stamps, P, self, state, seg, F, R_end, scales)

    def epoch_covariances(self, P0: np.ndarray, F: np.ndarray, dt: np.ndarray,
                          scales: np.ndarray | None = None) -> np.ndarray:
        """Covariances after every step (N, n, n) by the recursion P <- F P F^T + Q."""
        Q = self.process_noise(dt, scales)
        covs = np.empty_like(Q)
        P = P0
        for k in range(dt.shape[0]):
            P = F[k] @ P @ F[k].T
            P += Q[k]
            covs[k] = P
        covs += covs.transpose(0, 2, 1)
        covs *= 0.5
        return covs


_POWERS_123 = np.arange(1.0, 4.0)
# a @ _SKEW_AND_VECTOR, reshaped (3, 4), is [[a]x | a] (skew matrix and the vector beside it).
_SKEW_AND_VECTOR = np.zeros((3, 12))
_SKEW_AND_VECTOR[[0, 0, 1, 1, 2, 2], [9, 6, 2, 8, 4, 1]] = [1.0, -1.0, 1.0, -1.0, 1.0, -1.0]
_SKEW_AND_VECTOR[[0, 1, 2], [3, 7, 11]] = 1.0
_BLOCK_POWERS = np.array([[2.0], [2.0], [2.0], [1.0], [1.0], [1.0]])  # dt^2 (p rows), dt (v)
_CACHE: dict[tuple, Any] = {}  # small constant arrays per batch size (prefix sums, I)


def _cached(key: tuple, make: Callable[[], Any]) -> Any:
    """A per-size constant, built once (bounded: batch sizes repeat)."""
    value = _CACHE.get(key)
    if value is None:
        value = make()
        if len(_CACHE) < 16384:
            _CACHE[key] = value
    return value


def _prefix(x: np.ndarray) -> np.ndarray:
    """Exclusive prefix sums over axis 0 as one matmul: (N, K) -> (N+1, K), row 0 zero.

    A strictly lower-triangular matrix of ones beats np.cumsum on these small stacked blocks
    (one BLAS call for many columns)."""
    N = x.shape[0]
    return _cached(("prefix", N), lambda: np.tril(np.ones((N + 1, N)), -1)) @ x


def _identity_stack(M: int, n: int) -> np.ndarray:
    """A fresh (M, n, n) stack of identities (copied from a cached template)."""
    return _cached(("eye", M, n), lambda: np.tile(np.eye(n), (M, 1, 1))).copy()


@dataclass(slots=True)
class Segment:
    """Nominal integration of N steps; node 0 is the start. Shapes: dt (N,) s, node (N+1, 7)
    rows (t s since node 0, p m, v m/s), R (N+1, 3, 3), Rm / dR / dR_half (N, 3, 3) (rotation
    at the step middles, step increment, half increment), Jr (2N, 3, 3) right Jacobians of the
    full then the half step rotations, RS (2N+1, 3, 3) R [a]x with the bias-corrected specific
    force a (body) at the nodes, then at the step middles."""

    dt: np.ndarray
    node: np.ndarray
    R: np.ndarray
    Rm: np.ndarray
    dR: np.ndarray
    dR_half: np.ndarray
    Jr: np.ndarray
    RS: np.ndarray

    @property
    def t(self) -> np.ndarray:
        return self.node[:, 0]

    @property
    def p(self) -> np.ndarray:
        return self.node[:, 1:4]

    @property
    def v(self) -> np.ndarray:
        return self.node[:, 4:7]
