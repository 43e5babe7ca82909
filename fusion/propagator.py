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
Q_thth = sigma_g^2 dt; bias random walks give sigma_w^2 dt. The covariance then runs the
recursion P <- F P F^T + Q per sample, so P is available at every IMU epoch.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from .config import ImuNoiseConfig, PropagationConfig
from .so3 import exp_and_right_jacobian, skew
from .state import (BASE_DIM, GRAVITY_DIM, IDX_BA, IDX_BG, IDX_G, IDX_P, IDX_TH, IDX_V,
                    NOM_BA, NOM_BG, NOM_G, NOM_P, NOM_R, NOM_V, NOMINAL_SIZE, State)

_EYE3 = np.eye(3)


@dataclass(frozen=True, slots=True)
class PropagatorOptions:
    """Noise densities (see ImuNoiseConfig for units), scheme, and the error dimension."""

    accelerometer_noise_density: float
    gyroscope_noise_density: float
    accelerometer_random_walk: float
    gyroscope_random_walk: float
    integration: str = "rk4"
    estimate_gravity: bool = False

    @staticmethod
    def from_config(imu: ImuNoiseConfig, prop: PropagationConfig) -> "PropagatorOptions":
        """Options from the typed config blocks."""
        return PropagatorOptions(imu.accelerometer_noise_density, imu.gyroscope_noise_density,
                                 imu.accelerometer_random_walk, imu.gyroscope_random_walk,
                                 prop.integration, prop.estimate_gravity)

    @property
    def dim(self) -> int:
        """Error-state dimension."""
        return GRAVITY_DIM if self.estimate_gravity else BASE_DIM


@dataclass(slots=True)
class PropagationBlock:
    """The result of propagating through N IMU steps.

    stamps (N,) int ns; P_end (n, n) the covariance after the last step; the nominal states
    come from the segment's integration (``nominal``: packed (N, 24) rows, layout NOM_*,
    built on first use). The per-epoch covariances are computed on demand
    (:meth:`covariances`) from the start covariance and the segment, exactly as the step
    recursion would.
    """

    stamps: np.ndarray
    P_end: np.ndarray
    propagator: "Propagator"
    start: State
    segment: "Segment"
    potentials: "Potentials"
    R_end: np.ndarray
    _covs: np.ndarray | None = None
    _nominal: np.ndarray | None = None

    @property
    def nominal(self) -> np.ndarray:
        """(N, 24) packed nominal rows after each step (cached)."""
        if self._nominal is None:
            seg, N = self.segment, self.stamps.shape[0]
            nom = np.empty((N, NOMINAL_SIZE))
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
            self._covs = self.propagator.epoch_covariances(self.start.P, self.segment,
                                                           self.potentials)
        return self._covs

    def state(self, i: int) -> State:
        """The State after step i (copies); i = -1 is the end."""
        N = self.stamps.shape[0]
        if i < 0:
            i += N
        seg, st = self.segment, self.start
        if i == N - 1:
            return State(int(self.stamps[i]), seg.p[N].copy(), seg.v[N].copy(),
                         self.R_end.copy(), st.ba.copy(), st.bg.copy(), st.g.copy(),
                         self.P_end.copy())
        return State(int(self.stamps[i]), seg.p[i + 1].copy(), seg.v[i + 1].copy(),
                     seg.R[i + 1].copy(), st.ba.copy(), st.bg.copy(), st.g.copy(),
                     self.covariances()[i].copy())


class Propagator:
    """Propagates a :class:`State` through a block of IMU readings."""

    def __init__(self, options: PropagatorOptions) -> None:
        if options.integration not in ("midpoint", "rk4"):
            raise ValueError(f"integration must be 'midpoint' or 'rk4', got {options.integration!r}")
        self.options = options
        n = options.dim
        sa2 = options.accelerometer_noise_density ** 2
        # Q(dt) = dt Q1 + dt^2 Q2 + dt^3 Q3 (constant matrices, isotropic noise).
        self._Q1 = np.zeros((n, n))
        self._Q2 = np.zeros((n, n))
        self._Q3 = np.zeros((n, n))
        self._Q1[IDX_V, IDX_V] = sa2 * _EYE3
        self._Q2[IDX_P, IDX_V] = 0.5 * sa2 * _EYE3
        self._Q2[IDX_V, IDX_P] = 0.5 * sa2 * _EYE3
        self._Q3[IDX_P, IDX_P] = sa2 / 3.0 * _EYE3
        self._Q1[IDX_TH, IDX_TH] = options.gyroscope_noise_density ** 2 * _EYE3
        self._Q1[IDX_BA, IDX_BA] = options.accelerometer_random_walk ** 2 * _EYE3
        self._Q1[IDX_BG, IDX_BG] = options.gyroscope_random_walk ** 2 * _EYE3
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
        c0, cm, c1, d0, dm = self._weights()
        self._bias_weights = np.array([[c0, cm, c1], [d0, dm, 0.0]])

    def process_noise(self, dt: np.ndarray) -> np.ndarray:
        """Discrete process noise Q for step lengths dt (N,) s -> (N, n, n)."""
        dt = np.asarray(dt, dtype=float)[:, None, None]
        return dt * self._Q1 + dt * dt * self._Q2 + dt ** 3 * self._Q3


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
        phi = (gyro[:-1] + gyro[1:] - 2.0 * state.bg) * (0.5 * dtc)
        phi2 = np.concatenate([phi, 0.5 * phi])
        E, Jr = exp_and_right_jacobian(phi2)
        dR, dR_half = E[:N], E[N:]
        # Prefix product dR_0 ... dR_k by a Hillis-Steele scan: log2(N) batched products.
        cum = dR.copy()
        shift = 1
        while shift < N:
            cum[shift:] = cum[:-shift] @ cum[shift:]
            shift *= 2
        R = np.empty((N + 1, 3, 3))
        R[0] = state.R
        R[1:] = state.R @ cum
        Rm = R[:-1] @ dR_half
        s_all = (R @ a_hat[:, :, None])[:, :, 0]  # world specific force at the nodes
        sm = (Rm @ a_mid[:, :, None])[:, :, 0]  # ... and at the step middles
        c0, cm, c1, d0, dm = self._weights()
        if c0:
            dvs = dtc * (c0 * (s_all[:-1] + s_all[1:]) + cm * sm)
            dps = (dtc * dtc) * (d0 * s_all[:-1] + dm * sm)
        else:
            dvs = dtc * sm
            dps = (dm * dtc * dtc) * sm
        g = state.g
        tv = _prefix(np.concatenate([dtc, dvs], axis=1))  # t_n and sum of dvs, (N+1, 4)
        t = tv[:, 0]
        v = tv[:, 1:] + state.v + t[:, None] * g
        node = np.empty((N + 1, 7))
        node[:, 0] = t
        node[:, 4:] = v
        # p_{k+1} = p_k + v_k dt + dps_k + g dt^2 / 2
        node[:, 1:4] = _prefix(v[:-1] * dtc + dps + (0.5 * dtc * dtc) * g) + state.p
        return Segment(dt, node, R, Rm, dR, dR_half, Jr, a_hat, a_mid, dvs, dps, g)

    def step_jacobians(self, seg: "Segment") -> np.ndarray:
        """Per-step transition matrices F_k (N, n, n): the exact Jacobian of one integration
        step with respect to the error state (reference path; propagation uses the closed
        form of their products, :meth:`transitions`)."""
        N = seg.dt.shape[0]
        n = self.options.dim
        dt3 = seg.dt[:, None, None]
        c0, cm, c1, d0, dm = self._weights()
        R0, R1, Rm = seg.R[:-1], seg.R[1:], seg.Rm
        A1 = np.swapaxes(seg.dR, 1, 2)  # dtheta_1 = dR^T dtheta_0 - Jr(phi) dt dbg
        B1 = -seg.Jr[:N] * dt3
        Am = np.swapaxes(seg.dR_half, 1, 2)
        Bm = -seg.Jr[N:] * (0.5 * dt3)
        RmS = Rm @ skew(seg.a_mid)
        R1S = R1 @ skew(seg.a_hat[1:])
        Fth_0 = -R0 @ skew(seg.a_hat[:-1])  # d f / d dtheta_0 at the step start, middle, end
        Fth_m = -RmS @ Am
        Fth_1 = -R1S @ A1
        Fbg_m = -RmS @ Bm
        Fbg_1 = -R1S @ B1
        F = np.broadcast_to(np.eye(n), (N, n, n)).copy()
        F[:, IDX_P, IDX_V] = dt3 * _EYE3
        F[:, IDX_V, IDX_TH] = dt3 * (c0 * Fth_0 + cm * Fth_m + c1 * Fth_1)
        F[:, IDX_V, IDX_BA] = -dt3 * (c0 * R0 + cm * Rm + c1 * R1)
        F[:, IDX_V, IDX_BG] = dt3 * (cm * Fbg_m + c1 * Fbg_1)
        F[:, IDX_P, IDX_TH] = dt3 * dt3 * (d0 * Fth_0 + dm * Fth_m)
        F[:, IDX_P, IDX_BA] = -dt3 * dt3 * (d0 * R0 + dm * Rm)
        F[:, IDX_P, IDX_BG] = dt3 * dt3 * dm * Fbg_m
        F[:, IDX_TH, IDX_TH] = A1
        F[:, IDX_TH, IDX_BG] = B1
        if n == GRAVITY_DIM:  # both schemes weigh g by dt in v and dt^2/2 in p
            F[:, IDX_V, IDX_G] = dt3 * _EYE3
            F[:, IDX_P, IDX_G] = 0.5 * dt3 * dt3 * _EYE3
        return F

    def _weights(self) -> tuple[float, float, float, float, float]:
        """Quadrature weights: v += dt (c0 f0 + cm fm + c1 f1), p += v dt + dt^2 (d0 f0 + dm fm)."""
        if self.options.integration == "rk4":
            return 1.0 / 6.0, 4.0 / 6.0, 1.0 / 6.0, 1.0 / 6.0, 2.0 / 6.0
        return 0.0, 1.0, 0.0, 0.0, 0.5

    def potentials(self, seg: "Segment") -> "Potentials":
        """Prefix sums over the steps from which the transition between any two nodes follows.

        With b_kj = v_k - v_j - g tau and a_kj = p_k - p_j - v_j tau - g tau^2 / 2
        (tau = t_k - t_j), the product F_{k-1} ... F_j has the blocks
            [p,v] = tau I, [p,th] = -[a]x R_j, [v,th] = -[b]x R_j, [th,th] = R_k^T R_j,
            [v,ba] = Va_k - Va_j, [p,ba] = Pa_k - Pa_j - tau Va_j, [th,bg] = R_k^T (G_k - G_j),
            [v,bg] = W_k - W_j + [b]x G_j, [p,bg] = X_k - X_j - tau W_j + [a]x G_j
        (and tau I, tau^2/2 I for gravity), where, summing over steps i < n,
            G_n = sum R_{i+1} B_i, Va_n = sum Va_i, Pa_n = sum (dt_i Va_{i} + Pa_i),
            W_n = sum (Vg_i - [dvs_i]x G_i), X_n = sum (dt_i W_i + Pg_i - [dps_i]x G_i),
        with the per-step blocks Va_i, Pa_i, Vg_i, Pg_i, B_i of :meth:`step_jacobians` and the
        specific-force increments dvs_i, dps_i. This telescoping comes from the world-frame
        form of the attitude columns: F_i's [v,th] block times R_i^T is -[dvs_i]x.
        """
        N = seg.dt.shape[0]
        dt3 = seg.dt[:, None, None]
        c0, cm, c1, d0, dm = self._weights()
        R0, R1, Rm = seg.R[:-1], seg.R[1:], seg.Rm
        B = seg.Jr * np.concatenate([-dt3, -0.5 * dt3])  # B1 (full step), Bm (half step)
        S = skew(np.concatenate([seg.a_mid, seg.dvs, seg.dps] + ([seg.a_hat[1:]] if c1 else [])))
        if c1:  # RK4 also needs the end-of-step rotation term
            Fbg = -(np.stack([Rm, R1]) @ S.reshape(4, N, 3, 3)[_MID_END]) @ B.reshape(2, N, 3, 3)[_HALF_FULL]
            Fbg_m = Fbg[0]
            Vg = dt3 * (cm * Fbg_m + c1 * Fbg[1])
            # Va = -dt (c0 R0 + cm Rm + c1 R1), Pa = -dt^2 (d0 R0 + dm Rm) in one product
            VP = (self._bias_weights @ np.stack([R0, Rm, R1]).reshape(3, N * 9)).reshape(2, N, 3, 3)
            Va = -dt3 * VP[0]
            Pa = -(dt3 * dt3) * VP[1]
        else:
            Fbg_m = -(Rm @ S[:N]) @ B[N:]
            Vg = dt3 * Fbg_m
            Va = -dt3 * Rm
            Pa = -(dm * dt3 * dt3) * Rm
        Pg = (dm * dt3 * dt3) * Fbg_m
        packed = np.empty((N + 1, 45))  # columns: G, Va, Pa, W, X (3x3 each, row-major)
        packed[:, :18] = _prefix(np.concatenate([(R1 @ B[:N]).reshape(N, 9), Va.reshape(N, 9)],
                                                axis=1))
        pot = packed.reshape(N + 1, 5, 3, 3)
        G, cVa = pot[:, 0], pot[:, 1]
        SG = S[N:3 * N].reshape(2, N, 3, 3) @ G[:-1]  # [dvs]x G, [dps]x G
        packed[:, 18:36] = _prefix(np.concatenate([(dt3 * cVa[:-1] + Pa).reshape(N, 9),
                                                   (Vg - SG[0]).reshape(N, 9)], axis=1))
        packed[:, 36:] = _prefix((dt3 * pot[:-1, 3] + Pg - SG[1]).reshape(N, 9))
        return Potentials(pot)

    def transitions(self, seg: "Segment", pot: "Potentials", k: np.ndarray,
                    j: np.ndarray) -> np.ndarray:
        """Phi_{k<-j} = F_{k-1} ... F_j for node index arrays k, j (M,) -> (M, n, n).

        Closed form of :meth:`potentials`; valid for k < j too (then it is the inverse map,
        because every block is a difference of node potentials)."""
        n = self.options.dim
        M = k.shape[0]
        nj = seg.node[j]
        d = seg.node[k] - nj  # tau, p_k - p_j, v_k - v_j
        tau = d[:, :1]
        t3 = tau[:, :, None]
        g = seg.g
        b = d[:, 4:] - tau * g
        a = d[:, 1:4] - nj[:, 4:] * tau - (0.5 * tau * tau) * g
        Sab = skew(np.concatenate([a, b]))
        Pj = pot.all[j]
        dP = pot.all[k] - Pj  # dG, dVa, dPa, dW, dX
        Rj = seg.R[j]
        # [a]x R_j, [a]x G_j, [b]x R_j, [b]x G_j in one batched product.
        prod = Sab[_quad_index(M)] @ np.concatenate([Rj, Pj[:, 0], Rj, Pj[:, 0]])
        th = seg.R[k].transpose(0, 2, 1)[_pair_stack(M)] @ np.concatenate([Rj, dP[:, 0]])
        Phi = _identity_stack(M, n)
        Phi[:, IDX_P, IDX_V] = t3 * _EYE3
        Phi[:, IDX_P, IDX_TH] = -prod[:M]
        Phi[:, IDX_V, IDX_TH] = -prod[2 * M:3 * M]
        Phi[:, IDX_TH, IDX_TH] = th[:M]
        Phi[:, IDX_V, IDX_BA] = dP[:, 1]
        Phi[:, IDX_P, IDX_BA] = dP[:, 2] - t3 * Pj[:, 1]
        Phi[:, IDX_TH, IDX_BG] = th[M:]
        Phi[:, IDX_V, IDX_BG] = dP[:, 3] + prod[3 * M:]
        Phi[:, IDX_P, IDX_BG] = dP[:, 4] - t3 * Pj[:, 3] + prod[M:2 * M]
        if n == GRAVITY_DIM:
            Phi[:, IDX_V, IDX_G] = t3 * _EYE3
            Phi[:, IDX_P, IDX_G] = (0.5 * t3 * t3) * _EYE3
        return Phi

    def noise_factors(self, dt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Square-root factors of Q: Phi Q_k Phi^T = (Phi L_k)(Phi L_k)^T for any Phi.

        Returns (scale (N, 1, n), mix (N, 1, 1)) with Phi L_k = Phi * scale, plus
        mix * Phi[:, :, v] added to the p columns (the Cholesky factor of the 2x2 block
        sigma_a^2 [[dt^3/3, dt^2/2], [dt^2/2, dt]] of the position / velocity noise:
        l11 = sigma_a sqrt(dt^3/3), l21 = sigma_a sqrt(3 dt)/2, l22 = sigma_a sqrt(dt)/2)."""
        sdt = np.sqrt(dt)[:, None, None]
        scale = sdt * (self._sqrt_base + dt[:, None, None] * self._sqrt_base_p)
        return scale, self._mix * sdt

    def propagate(self, state: State, stamps: np.ndarray, gyro: np.ndarray,
                  accel: np.ndarray) -> PropagationBlock:
        """Propagate ``state`` through readings at ``stamps`` (N,) int ns (all > state time).

        gyro, accel: (N+1, 3), reading 0 at the state's own time. Returns the N nominal
        states and the covariance after the last step,
            P_N = Phi_{N<-0} P_0 Phi_{N<-0}^T + sum_j Phi_{N<-j+1} Q_j Phi_{N<-j+1}^T,
        which equals N steps of the recursion P <- F P F^T + Q (evaluated as one batch instead
        of a loop). The covariances of the intermediate epochs are computed on demand by
        :meth:`PropagationBlock.covariances`. ``state`` itself is not modified.
        """
        stamps = np.asarray(stamps, dtype=np.int64)
        N = stamps.shape[0]
        dt = np.empty(N)
        dt[0] = (stamps[0] - state.stamp_ns) * 1e-9
        dt[1:] = (stamps[1:] - stamps[:-1]) * 1e-9
        seg = self.integrate(state, dt, gyro, accel)
        pot = self.potentials(seg)
        k_idx, j_idx = _end_pairs(N)
        Phi = self.transitions(seg, pot, k_idx, j_idx)  # Phi_{N<-0}, then Phi_{N<-j+1}
        n = state.dim
        scale, mix = self.noise_factors(dt)
        BL = Phi[1:] * scale
        BL[:, :, IDX_P] += Phi[1:, :, IDX_V] * mix
        BL = BL.transpose(1, 0, 2).reshape(n, N * n)
        P = Phi[0] @ state.P @ Phi[0].T + BL @ BL.T
        P += P.T
        P *= 0.5
        R_last = seg.R[-1]
        # One orthonormalization step on the last rotation keeps rounding from accumulating.
        R_end = 1.5 * R_last - 0.5 * R_last @ R_last.T @ R_last
        return PropagationBlock(stamps, P, self, state, seg, pot, R_end)

    def epoch_covariances(self, P0: np.ndarray, seg: "Segment", pot: "Potentials") -> np.ndarray:
        """Covariances after every step (N, n, n):
            P_k = Phi_{k<-0} (P_0 + sum_{j<k} Phi_{0<-j+1} Q_j Phi_{0<-j+1}^T) Phi_{k<-0}^T."""
        N = seg.dt.shape[0]
        n = P0.shape[0]
        nodes, zeros = _pair_indices(N)
        both = self.transitions(seg, pot, np.concatenate([nodes, zeros]),
                                np.concatenate([zeros, nodes]))
        fwd, back = both[:N], both[N:]
        scale, mix = self.noise_factors(seg.dt)
        BL = back * scale
        BL[:, :, IDX_P] += back[:, :, IDX_V] * mix
        noise = BL @ BL.transpose(0, 2, 1)
        noise = _prefix(noise.reshape(N, n * n))[1:].reshape(N, n, n) + P0
        covs = fwd @ noise @ fwd.transpose(0, 2, 1)
        covs += covs.transpose(0, 2, 1)
        covs *= 0.5
        return covs


_MID_END = np.array([0, 3])  # rows a_mid and a_hat[1:] of the stacked skew matrices
_HALF_FULL = np.array([1, 0])  # Bm then B1
_CACHE: dict[tuple, Any] = {}  # small constant arrays per batch size (index sets, L, I)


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


def _quad_index(M: int) -> np.ndarray:
    """Rows [0..M, 0..M, M..2M, M..2M] of a (2M, ...) stack."""
    return _cached(("quad", M), lambda: np.r_[0:M, 0:M, M:2 * M, M:2 * M])


def _pair_stack(M: int) -> np.ndarray:
    """Rows [0..M, 0..M] of an (M, ...) stack."""
    return _cached(("pair", M), lambda: np.r_[0:M, 0:M])


def _identity_stack(M: int, n: int) -> np.ndarray:
    """A fresh (M, n, n) stack of identities (copied from a cached template)."""
    return _cached(("eye", M, n), lambda: np.tile(np.eye(n), (M, 1, 1))).copy()


def _end_pairs(N: int) -> tuple[np.ndarray, np.ndarray]:
    """Node pairs (N, 0), (N, 1), ..., (N, N): the transitions to the end of a segment."""
    return _cached(("end", N), lambda: (np.full(N + 1, N), np.arange(N + 1)))


def _pair_indices(N: int) -> tuple[np.ndarray, np.ndarray]:
    """(1..N, zeros(N)) node indices: transitions from the start, and back to it."""
    return _cached(("start", N), lambda: (np.arange(1, N + 1), np.zeros(N, dtype=np.int64)))


@dataclass(slots=True)
class Segment:
    """Nominal integration of N steps; node 0 is the start. Shapes: dt (N,) s, node (N+1, 7)
    rows (t s since node 0, p m, v m/s), R (N+1, 3, 3), Rm / dR / dR_half (N, 3, 3) (rotation
    at the step middles, step increment, half increment), Jr (2N, 3, 3) right Jacobians of the
    full then the half step rotations, a_hat (N+1, 3) and a_mid (N, 3) bias-corrected
    specific force (body), dvs / dps (N, 3) the world specific-force parts of the velocity and
    position increments, g (3,)."""

    dt: np.ndarray
    node: np.ndarray
    R: np.ndarray
    Rm: np.ndarray
    dR: np.ndarray
    dR_half: np.ndarray
    Jr: np.ndarray
    a_hat: np.ndarray
    a_mid: np.ndarray
    dvs: np.ndarray
    dps: np.ndarray
    g: np.ndarray

    @property
    def t(self) -> np.ndarray:
        return self.node[:, 0]

    @property
    def p(self) -> np.ndarray:
        return self.node[:, 1:4]

    @property
    def v(self) -> np.ndarray:
        return self.node[:, 4:7]


@dataclass(slots=True)
class Potentials:
    """Node potentials of :meth:`Propagator.potentials`, packed: all (N+1, 5, 3, 3) holds
    G, Va, Pa, W, X per node."""

    all: np.ndarray

    @property
    def G(self) -> np.ndarray:
        return self.all[:, 0]

    @property
    def Va(self) -> np.ndarray:
        return self.all[:, 1]

    @property
    def Pa(self) -> np.ndarray:
        return self.all[:, 2]

    @property
    def W(self) -> np.ndarray:
        return self.all[:, 3]

    @property
    def X(self) -> np.ndarray:
        return self.all[:, 4]
