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

That is the numpy path. When numba is installed (``backend`` "auto" or "numba") the whole block
(the same integration, the same F and Q, the recursion P <- F P F^T + Q at every step, with the
rows of F that are not the identity only) runs as one compiled loop instead: one call per
block, every epoch's covariance included. Both give the per-sample recursion's result to
rounding (tested); "loops" runs that loop as plain Python (slow: for the tests).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from da4ad.io.errors import ConfigError

from .config import FusionConfig
from da4ad.core.so3 import exp_and_right_jacobian
from .state import (IDX_BA, IDX_BG, IDX_G, IDX_P, IDX_TH, IDX_V, NOM_BA, NOM_BG,
                    NOM_CE, NOM_G, NOM_P, NOM_R, NOM_V, NOMINAL_SIZE, State, error_dim)

_EYE3 = np.eye(3)


@dataclass(frozen=True, slots=True)
class PropagatorOptions:
    """Noise densities (see ImuNoiseConfig for units), scheme, and the error dimension;
    error_times_s: the correlation time (s) of each correlated-error state (unit variance);
    backend: "auto" (the compiled loop when numba is installed, else numpy), "numba", "numpy"
    or "loops" (the compiled loop's source run as plain Python; see the module docstring)."""

    accelerometer_noise_density: float
    gyroscope_noise_density: float
    accelerometer_random_walk: float
    gyroscope_random_walk: float
    integration: str = "rk4"
    estimate_gravity: bool = False
    error_times_s: tuple[float, ...] = ()
    backend: str = "auto"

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
    F: np.ndarray | None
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
            assert self.F is not None  # the compiled path fills _covs itself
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
        if options.backend not in _BACKENDS:
            raise ConfigError(f"propagator backend must be one of {_BACKENDS}, got "
                              f"{options.backend!r}")
        self.options = options
        self._kernel = _kernel(options.backend)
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
        self._coef = np.array([c0, cm, c1, d0, dm, options.accelerometer_noise_density,
                               options.gyroscope_noise_density,
                               options.accelerometer_random_walk, options.gyroscope_random_walk,
                               1.0 if options.estimate_gravity else 0.0])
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
        assert RS is not None and seg.dR is not None and seg.dR_half is not None and \
            seg.Jr is not None and seg.Rm is not None, "a segment of integrate()"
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
        stamps = np.ascontiguousarray(stamps, dtype=np.int64)
        if scales is not None and not (scales != 1.0).any():
            scales = None
        if self._kernel is not None:
            return self._propagate_compiled(self._kernel, state, stamps, gyro, accel, scales)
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
        scale, mix = self.noise_factors(dt, scales)
        BL = after * scale
        BL[:, :, IDX_P] += after[:, :, IDX_V] * mix
        BL = BL.transpose(1, 0, 2).reshape(n, N * n)
        P = S[0] @ state.P @ S[0].T + BL @ BL.T
        P += P.T
        P *= 0.5
        return PropagationBlock(stamps, P, self, state, seg, F, _orthonormalized(seg.R[-1]),
                                scales)

    def _propagate_compiled(self, kernel: Callable[..., None], state: State, stamps: np.ndarray,
                            gyro: np.ndarray, accel: np.ndarray, scales: np.ndarray | None) -> PropagationBlock:
        """propagate() by the one-call loop (``kernel``, this propagator's ``self._kernel``): every
        epoch's covariance."""
        N = stamps.shape[0]
        n = state.P.shape[0]
        node = np.empty((N + 1, 7))
        R = np.empty((N + 1, 3, 3))
        covs = np.empty((N, n, n))
        R_end = np.empty((3, 3))
        c = np.ascontiguousarray
        s = _cached(("ones", N), lambda: np.ones(N)) if scales is None else \
            c(scales, dtype=float)
        kernel(state.pack(), c(state.P, dtype=float), int(state.stamp_ns), stamps,
                     c(gyro, dtype=float), c(accel, dtype=float), s, self._coef,
                     self._inv_tau, node, R, covs, R_end)
        dt = np.empty(N)
        dt[0] = (stamps[0] - state.stamp_ns) * 1e-9
        dt[1:] = (stamps[1:] - stamps[:-1]) * 1e-9
        return PropagationBlock(stamps, covs[-1], self, state, Segment(dt, node, R), None,
                                R_end, scales, covs)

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
    Rm: np.ndarray | None = None  # the rest: numpy path only (what step_jacobians reads)
    dR: np.ndarray | None = None
    dR_half: np.ndarray | None = None
    Jr: np.ndarray | None = None
    RS: np.ndarray | None = None

    @property
    def t(self) -> np.ndarray:
        return self.node[:, 0]

    @property
    def p(self) -> np.ndarray:
        return self.node[:, 1:4]

    @property
    def v(self) -> np.ndarray:
        return self.node[:, 4:7]


def _orthonormalized(R: np.ndarray) -> np.ndarray:
    """One orthonormalization step on a block's last rotation (keeps rounding from
    accumulating over blocks)."""
    return 1.5 * R - 0.5 * R @ R.T @ R


_BACKENDS = ("auto", "numba", "numpy", "loops")
_COMPILED: dict[str, Any] = {}


def _kernel(backend: str) -> Callable[..., None] | None:
    """The one-call block loop for ``backend`` (None: the numpy path); numba compiles it on
    first use (cached on disk beside this module where it can write)."""
    if backend == "numpy":
        return None
    if backend == "loops":
        return _propagate_loops
    if "numba" not in _COMPILED:
        try:
            import numba
        except ImportError:
            _COMPILED["numba"] = None
        else:
            _COMPILED["numba"] = numba.njit(cache=True, nogil=True)(_propagate_loops)
    kernel = _COMPILED["numba"]
    if kernel is None and backend == "numba":
        raise ConfigError("propagator backend 'numba' asked for, but numba is not installed "
                          "(pip install numba, or backend 'auto' / 'numpy')")
    return kernel


def _propagate_loops(x0: np.ndarray, P0: np.ndarray, t0: int, stamps: np.ndarray,
                     gyro: np.ndarray, accel: np.ndarray, scales: np.ndarray, coef: np.ndarray,
                     inv_tau: np.ndarray, node: np.ndarray, R: np.ndarray, covs: np.ndarray,
                     R_end: np.ndarray) -> None:
    """The whole block in plain loops (compiled by numba when installed; also runs as plain
    Python): from the packed nominal x0 (layout NOM_*) and P0 at t0 (int ns) through readings
    at stamps (N,) int ns, the nominal integration into node (N+1, 7) and R (N+1, 3, 3), the
    orthonormalized last rotation into R_end (3, 3), and the covariance recursion
    P <- F P F^T + Q into covs (N, n, n) (each stored symmetrized; the recursion goes on with
    the product itself, as Propagator.epoch_covariances does). F P takes the nine rows of F
    that are not the identity, skipping its zeros; the inner loops run along rows (the same
    sums in the same order as a dot product, but vectorizable). coef: c0, cm, c1, d0, dm,
    sigma_a, sigma_g, sigma_wa, sigma_wg, gravity (1.0 when dg is in the error state);
    inv_tau (K,) 1 / correlation times."""
    N = stamps.shape[0]
    n = P0.shape[0]
    K = inv_tau.shape[0]
    c0, cm, c1, d0, dm = coef[0], coef[1], coef[2], coef[3], coef[4]
    sa2, sg2 = coef[5] * coef[5], coef[6] * coef[6]
    swa2, swg2 = coef[7] * coef[7], coef[8] * coef[8]
    gravity = coef[9] > 0.5
    E = np.empty((2, 3, 3))  # Exp of the full and the half step
    J = np.empty((2, 3, 3))  # Jr of the full and the half step
    Kx = np.empty((3, 3))
    KK = np.empty((3, 3))
    S0 = np.empty((3, 3))  # R_k [a_k]x, R_{k+1} [a_{k+1}]x, R_m [a_m]x
    S1 = np.empty((3, 3))
    Sm = np.empty((3, 3))
    Rm = np.empty((3, 3))
    T1 = np.empty((3, 3))
    T2 = np.empty((3, 3))
    T3 = np.empty((3, 3))
    T4 = np.empty((3, 3))
    F = np.zeros((9, n))  # the rows of F that are not the identity (p, v, theta)
    Ft = np.zeros((n, 9))  # the same, transposed
    M = np.empty((n, n))
    work = np.empty((2, n, n))  # the recursion's P (unsymmetrized), alternating
    decay = np.empty(K)
    a0 = np.empty(3)
    a1 = np.empty(3)
    am = np.empty(3)
    ph = np.empty(3)
    f0 = np.empty(3)
    f1 = np.empty(3)
    fm = np.empty(3)
    ba = x0[15:18]
    bg = x0[18:21]
    g = x0[21:24]
    for i in range(3):
        for j in range(3):
            R[0, i, j] = x0[6 + 3 * i + j]
    node[0, 0] = 0.0
    for i in range(3):
        node[0, 1 + i] = x0[i]
        node[0, 4 + i] = x0[3 + i]
    P = P0
    prev = t0
    for k in range(N):
        h = (stamps[k] - prev) * 1e-9
        prev = stamps[k]
        s2 = scales[k] * scales[k]
        for i in range(3):
            a0[i] = accel[k, i] - ba[i]
            a1[i] = accel[k + 1, i] - ba[i]
            am[i] = 0.5 * (a0[i] + a1[i])
            ph[i] = ((gyro[k, i] - bg[i]) + (gyro[k + 1, i] - bg[i])) * (0.5 * h)
        for half in range(2):
            x, y, z = ph[0], ph[1], ph[2]
            if half == 1:
                x, y, z = 0.5 * x, 0.5 * y, 0.5 * z
            t2 = x * x + y * y + z * z
            if t2 < 0.0025:  # the Taylor series to t^6 (exact to rounding, no 0/0)
                ex = 1.0 + t2 * (-1.0 / 6.0 + t2 * (1.0 / 120.0 - t2 / 5040.0))
                ey = 0.5 + t2 * (-1.0 / 24.0 + t2 * (1.0 / 720.0 - t2 / 40320.0))
                jx = -ey
                jy = 1.0 / 6.0 + t2 * (-1.0 / 120.0 + t2 * (1.0 / 5040.0 - t2 / 362880.0))
            else:
                t = math.sqrt(t2)
                ex = math.sin(t) / t
                ey = (1.0 - math.cos(t)) / t2
                jx = -ey
                jy = (t - math.sin(t)) / (t2 * t)
            Kx[0, 0], Kx[0, 1], Kx[0, 2] = 0.0, -z, y
            Kx[1, 0], Kx[1, 1], Kx[1, 2] = z, 0.0, -x
            Kx[2, 0], Kx[2, 1], Kx[2, 2] = -y, x, 0.0
            for i in range(3):
                for j in range(3):
                    KK[i, j] = Kx[i, 0] * Kx[0, j] + Kx[i, 1] * Kx[1, j] + Kx[i, 2] * Kx[2, j]
            for i in range(3):
                for j in range(3):
                    eye = 1.0 if i == j else 0.0
                    E[half, i, j] = eye + ex * Kx[i, j] + ey * KK[i, j]
                    J[half, i, j] = eye + jx * Kx[i, j] + jy * KK[i, j]
        # rotations: R_{k+1} = R_k dR, R_m = R_k dR_half
        for i in range(3):
            for j in range(3):
                acc1 = 0.0
                accm = 0.0
                for l in range(3):
                    acc1 += R[k, i, l] * E[0, l, j]
                    accm += R[k, i, l] * E[1, l, j]
                R[k + 1, i, j] = acc1
                Rm[i, j] = accm
        # R [a]x (column j of R [a]x is R (e_j x a)... written out) and R a + g
        for i in range(3):
            r0, r1, rm = R[k, i], R[k + 1, i], Rm[i]
            S0[i, 0] = r0[1] * a0[2] - r0[2] * a0[1]
            S0[i, 1] = r0[2] * a0[0] - r0[0] * a0[2]
            S0[i, 2] = r0[0] * a0[1] - r0[1] * a0[0]
            S1[i, 0] = r1[1] * a1[2] - r1[2] * a1[1]
            S1[i, 1] = r1[2] * a1[0] - r1[0] * a1[2]
            S1[i, 2] = r1[0] * a1[1] - r1[1] * a1[0]
            Sm[i, 0] = rm[1] * am[2] - rm[2] * am[1]
            Sm[i, 1] = rm[2] * am[0] - rm[0] * am[2]
            Sm[i, 2] = rm[0] * am[1] - rm[1] * am[0]
            f0[i] = r0[0] * a0[0] + r0[1] * a0[1] + r0[2] * a0[2] + g[i]
            f1[i] = r1[0] * a1[0] + r1[1] * a1[1] + r1[2] * a1[2] + g[i]
            fm[i] = rm[0] * am[0] + rm[1] * am[1] + rm[2] * am[2] + g[i]
        node[k + 1, 0] = node[k, 0] + h
        for i in range(3):
            dv = h * (c0 * (f0[i] + f1[i]) + cm * fm[i])
            dp = (h * h) * (d0 * f0[i] + dm * fm[i])
            node[k + 1, 1 + i] = node[k, 1 + i] + node[k, 4 + i] * h + dp
            node[k + 1, 4 + i] = node[k, 4 + i] + dv
        # the terms of F: Sm dRh^T, S1 dR^T, Sm Bm, S1 B1 (B = -Jr dt, half: -Jr(phi/2) dt/2)
        for i in range(3):
            for j in range(3):
                u1 = 0.0
                u2 = 0.0
                u3 = 0.0
                u4 = 0.0
                for l in range(3):
                    u1 += Sm[i, l] * E[1, j, l]
                    u2 += S1[i, l] * E[0, j, l]
                    u3 += Sm[i, l] * J[1, l, j]
                    u4 += S1[i, l] * J[0, l, j]
                T1[i, j] = u1
                T2[i, j] = u2
                T3[i, j] = u3 * (-0.5 * h)
                T4[i, j] = u4 * (-h)
        hh = h * h
        for i in range(3):
            for j in range(3):
                F[i, 6 + j] = -hh * (d0 * S0[i, j] + dm * T1[i, j])
                F[i, 9 + j] = -hh * (d0 * R[k, i, j] + dm * Rm[i, j])
                F[i, 12 + j] = -hh * (dm * T3[i, j])
                F[3 + i, 6 + j] = -h * (c0 * S0[i, j] + cm * T1[i, j] + c1 * T2[i, j])
                F[3 + i, 9 + j] = -h * (c0 * R[k, i, j] + cm * Rm[i, j] + c1 * R[k + 1, i, j])
                F[3 + i, 12 + j] = -h * (cm * T3[i, j] + c1 * T4[i, j])
                F[6 + i, 6 + j] = E[0, j, i]
                F[6 + i, 12 + j] = -h * J[0, i, j]
                F[i, 3 + j] = h if i == j else 0.0
                F[i, j] = 1.0 if i == j else 0.0
                F[3 + i, 3 + j] = 1.0 if i == j else 0.0
                if gravity:
                    F[3 + i, 15 + j] = h if i == j else 0.0
                    F[i, 15 + j] = 0.5 * hh if i == j else 0.0
        for j in range(K):
            decay[j] = math.exp(-h * inv_tau[j])
        for i in range(9):
            for j in range(n):
                Ft[j, i] = F[i, j]
        # M = F P: the first nine rows from F, the others P's rows (the ce rows decayed)
        for i in range(9):
            for j in range(n):
                M[i, j] = 0.0
            for l in range(n):
                f = F[i, l]
                if f != 0.0:
                    for j in range(n):
                        M[i, j] += f * P[l, j]
        for i in range(9, n):
            d = decay[i - n + K] if i >= n - K else 1.0
            for j in range(n):
                M[i, j] = d * P[i, j]
        # Pn = M F^T: the first nine columns from F, the others M's columns (decayed)
        Pn = work[k % 2]
        for i in range(n):
            for j in range(9):
                Pn[i, j] = 0.0
            for l in range(n):
                m = M[i, l]
                for j in range(9):
                    Pn[i, j] += m * Ft[l, j]
            for j in range(9, n):
                d = decay[j - n + K] if j >= n - K else 1.0
                Pn[i, j] = M[i, j] * d
        # + Q: white acceleration (p, v), rate, bias random walks, the ce's exact discrete noise
        qa = s2 * sa2
        for i in range(3):
            Pn[i, i] += qa * hh * h / 3.0
            Pn[i, 3 + i] += qa * hh * 0.5
            Pn[3 + i, i] += qa * hh * 0.5
            Pn[3 + i, 3 + i] += qa * h
            Pn[6 + i, 6 + i] += s2 * sg2 * h
            Pn[9 + i, 9 + i] += swa2 * h
            Pn[12 + i, 12 + i] += swg2 * h
        for j in range(K):
            Pn[n - K + j, n - K + j] += 1.0 - decay[j] * decay[j]
        out = covs[k]
        for i in range(n):
            for j in range(n):
                out[i, j] = (Pn[i, j] + Pn[j, i]) * 0.5
        P = Pn
    # one orthonormalization step on the last rotation: 1.5 R - 0.5 R R^T R
    for i in range(3):
        for j in range(3):
            KK[i, j] = R[N, 0, i] * R[N, 0, j] + R[N, 1, i] * R[N, 1, j] + R[N, 2, i] * R[N, 2, j]
    for i in range(3):
        for j in range(3):
            R_end[i, j] = 1.5 * R[N, i, j] - 0.5 * (R[N, i, 0] * KK[0, j] + R[N, i, 1] * KK[1, j]
                                                    + R[N, i, 2] * KK[2, j])


def warm_up() -> str:
    """Compile the one-call loop into numba's on-disk cache (``__pycache__`` beside this module,
    or ``NUMBA_CACHE_DIR``) by propagating one short block, so that the first replay after an
    install loads the compiled loop instead of compiling it (``make install`` runs this once).
    Returns the backend a replay's "auto" gets: "numba", or "numpy" where numba is missing."""
    if _kernel("auto") is None:
        return "numpy"
    options = PropagatorOptions(2e-3, 1.7e-4, 3e-4, 2e-5)
    state = State(0, np.zeros(3), np.zeros(3), np.eye(3), np.zeros(3), np.zeros(3),
                  np.array([0.0, 0.0, -9.81]), np.eye(options.dim) * 1e-4)
    stamps = np.arange(1, 5, dtype=np.int64) * 5_000_000  # 200 Hz, the arguments' types of a replay
    accel = np.tile([0.0, 0.0, 9.81], (5, 1))
    Propagator(options).propagate(state, stamps, np.zeros((5, 3)), accel)
    return "numba"
