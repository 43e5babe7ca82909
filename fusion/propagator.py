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

    stamps (N,) int ns; nominal (N, 24) rows (layout NOM_*); P_end (n, n) the covariance after
    the last step. The per-epoch covariances are computed on demand (:meth:`covariances`) from
    the start covariance and the segment's integration, exactly as the step recursion would.
    """

    stamps: np.ndarray
    nominal: np.ndarray
    P_end: np.ndarray
    propagator: "Propagator"
    P_start: np.ndarray
    segment: "Segment"
    potentials: "Potentials"
    _covs: np.ndarray | None = None

    def covariances(self) -> np.ndarray:
        """(N, n, n) covariance after each step (cached; the last equals P_end)."""
        if self._covs is None:
            self._covs = self.propagator.epoch_covariances(self.P_start, self.segment,
                                                           self.potentials)
        return self._covs

    def state(self, i: int) -> State:
        """The State after step i (copies); i = -1 is the end."""
        P = self.P_end if i in (-1, len(self.stamps) - 1) else self.covariances()[i]
        return State.unpack(int(self.stamps[i]), self.nominal[i], P)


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
        # p_{k+1} = p_k + v_k dt + dps_k + g dt^2 / 2
        p = _prefix(v[:-1] * dtc + dps + (0.5 * dtc * dtc) * g) + state.p
        return Segment(dt, t, p, v, R, Rm, dR, dR_half, Jr, a_hat, a_mid, dvs, dps, g)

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
            Fbg = -(np.concatenate([Rm, R1]) @ np.concatenate([S[:N], S[3 * N:]])) @ np.concatenate([B[N:], B[:N]])
            Fbg_m, Fbg_1 = Fbg[:N], Fbg[N:]
            Vg = dt3 * (cm * Fbg_m + c1 * Fbg_1)
            Va = -dt3 * (cm * Rm + c0 * (R0 + R1))
            Pa = -(dt3 * dt3) * (d0 * R0 + dm * Rm)
        else:
            Fbg_m = -(Rm @ S[:N]) @ B[N:]
            Vg = dt3 * Fbg_m
            Va = -dt3 * Rm
            Pa = -(dm * dt3 * dt3) * Rm
        Pg = (dm * dt3 * dt3) * Fbg_m
        level1 = _prefix(np.concatenate([(R1 @ B[:N]).reshape(N, 9), Va.reshape(N, 9)], axis=1))
        G = level1[:, :9].reshape(N + 1, 3, 3)
        cVa = level1[:, 9:].reshape(N + 1, 3, 3)
        SG = np.concatenate([S[N:2 * N], S[2 * N:3 * N]]) @ np.concatenate([G[:-1], G[:-1]])
        level2 = _prefix(np.concatenate([(dt3 * cVa[:-1] + Pa).reshape(N, 9),
                                         (Vg - SG[:N]).reshape(N, 9)], axis=1))
        cPa = level2[:, :9].reshape(N + 1, 3, 3)
        W = level2[:, 9:].reshape(N + 1, 3, 3)
        X = _prefix((dt3 * W[:-1] + Pg - SG[N:]).reshape(N, 9)).reshape(N + 1, 3, 3)
        return Potentials(G, cVa, cPa, W, X)

    def transitions(self, seg: "Segment", pot: "Potentials", k: np.ndarray,
                    j: np.ndarray) -> np.ndarray:
        """Phi_{k<-j} = F_{k-1} ... F_j for node index arrays k, j (M,) -> (M, n, n).

        Closed form of :meth:`potentials`; valid for k < j too (then it is the inverse map,
        because every block is a difference of node potentials)."""
        n = self.options.dim
        M = k.shape[0]
        tau = seg.t[k] - seg.t[j]
        tc = tau[:, None]
        t3 = tau[:, None, None]
        g = seg.g
        vj = seg.v[j]
        b = seg.v[k] - vj - tc * g
        a = seg.p[k] - seg.p[j] - vj * tc - (0.5 * tc * tc) * g
        Sab = skew(np.concatenate([a, b]))
        Rj, Gj, Wj, Vaj = seg.R[j], pot.G[j], pot.W[j], pot.Va[j]
        RkT = seg.R[k].transpose(0, 2, 1)
        # [a]x R_j, [a]x G_j, [b]x R_j, [b]x G_j in one batched product.
        prod = Sab[_quad_index(M)] @ np.concatenate([Rj, Gj, Rj, Gj])
        Phi = _identity_stack(M, n)
        Phi[:, IDX_P, IDX_V] = t3 * _EYE3
        Phi[:, IDX_P, IDX_TH] = -prod[:M]
        Phi[:, IDX_V, IDX_TH] = -prod[2 * M:3 * M]
        Phi[:, IDX_TH, IDX_TH] = RkT @ Rj
        Phi[:, IDX_V, IDX_BA] = pot.Va[k] - Vaj
        Phi[:, IDX_P, IDX_BA] = pot.Pa[k] - pot.Pa[j] - t3 * Vaj
        Phi[:, IDX_TH, IDX_BG] = RkT @ (pot.G[k] - Gj)
        Phi[:, IDX_V, IDX_BG] = pot.W[k] - Wj + prod[3 * M:]
        Phi[:, IDX_P, IDX_BG] = pot.X[k] - pot.X[j] - t3 * Wj + prod[M:2 * M]
        if n == GRAVITY_DIM:
            Phi[:, IDX_V, IDX_G] = t3 * _EYE3
            Phi[:, IDX_P, IDX_G] = (0.5 * t3 * t3) * _EYE3
        return Phi

    def noise_factors(self, dt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Square-root factors of Q: Phi Q_k Phi^T = (Phi L_k)(Phi L_k)^T for any Phi.

        Returns (scale (N, 1, n), mix (N, 1, 1)) with Phi L_k = Phi * scale, plus
        mix * Phi[:, :, v] added to the p columns (the Cholesky factor of the 2x2 block
        sigma_a^2 [[dt^3/3, dt^2/2], [dt^2/2, dt]] of the position / velocity noise)."""
        o = self.options
        n = o.dim
        sdt = np.sqrt(dt)
        scale = np.zeros((dt.shape[0], 1, n))
        sa = o.accelerometer_noise_density
        scale[:, 0, IDX_P] = (sa / np.sqrt(3.0) * dt * sdt)[:, None]  # l11 = sqrt(dt^3/3)
        scale[:, 0, IDX_V] = (0.5 * sa * sdt)[:, None]  # l22 = sqrt(dt - l21^2) = sqrt(dt)/2
        scale[:, 0, IDX_TH] = (o.gyroscope_noise_density * sdt)[:, None]
        scale[:, 0, IDX_BA] = (o.accelerometer_random_walk * sdt)[:, None]
        scale[:, 0, IDX_BG] = (o.gyroscope_random_walk * sdt)[:, None]
        mix = (0.5 * np.sqrt(3.0) * sa * sdt)[:, None, None]  # l21 = (dt^2/2) / l11
        return scale, mix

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
        nominal = np.empty((N, NOMINAL_SIZE))
        nominal[:, NOM_P] = seg.p[1:]
        nominal[:, NOM_V] = seg.v[1:]
        nominal[:, NOM_R] = seg.R[1:].reshape(N, 9)
        R_last = seg.R[-1]
        # One orthonormalization step on the last rotation keeps rounding from accumulating.
        nominal[-1, NOM_R] = (1.5 * R_last - 0.5 * R_last @ R_last.T @ R_last).reshape(9)
        nominal[:, NOM_BA] = state.ba
        nominal[:, NOM_BG] = state.bg
        nominal[:, NOM_G] = state.g
        return PropagationBlock(stamps, nominal, P, self, state.P, seg, pot)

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


_PREFIX_CACHE: dict[int, np.ndarray] = {}
_PAIR_CACHE: dict[int, tuple[np.ndarray, np.ndarray]] = {}
_QUAD_CACHE: dict[int, np.ndarray] = {}
_END_CACHE: dict[int, tuple[np.ndarray, np.ndarray]] = {}
_EYE_CACHE: dict[tuple[int, int], np.ndarray] = {}


def _prefix(x: np.ndarray) -> np.ndarray:
    """Exclusive prefix sums over axis 0 as one matmul: (N, K) -> (N+1, K), row 0 zero.

    A strictly lower-triangular matrix of ones beats np.cumsum on these small stacked blocks
    (one BLAS call for many columns)."""
    N = x.shape[0]
    L = _PREFIX_CACHE.get(N)
    if L is None:
        L = np.tril(np.ones((N + 1, N)), -1)
        if len(_PREFIX_CACHE) < 4096:
            _PREFIX_CACHE[N] = L
    return L @ x


def _quad_index(M: int) -> np.ndarray:
    """Rows [0..M, 0..M, M..2M, M..2M] of a (2M, ...) stack."""
    idx = _QUAD_CACHE.get(M)
    if idx is None:
        idx = np.r_[0:M, 0:M, M:2 * M, M:2 * M]
        if len(_QUAD_CACHE) < 4096:
            _QUAD_CACHE[M] = idx
    return idx


def _identity_stack(M: int, n: int) -> np.ndarray:
    """A fresh (M, n, n) stack of identities (copied from a cached template)."""
    eye = _EYE_CACHE.get((M, n))
    if eye is None:
        eye = np.tile(np.eye(n), (M, 1, 1))
        if len(_EYE_CACHE) < 1024:
            _EYE_CACHE[(M, n)] = eye
    return eye.copy()


def _end_pairs(N: int) -> tuple[np.ndarray, np.ndarray]:
    """Node pairs (N, 0), (N, 1), ..., (N, N): the transitions to the end of a segment."""
    pair = _END_CACHE.get(N)
    if pair is None:
        pair = (np.full(N + 1, N), np.arange(N + 1))
        if len(_END_CACHE) < 4096:
            _END_CACHE[N] = pair
    return pair


def _pair_indices(N: int) -> tuple[np.ndarray, np.ndarray]:
    """(1..N, zeros(N)) node indices, cached per N."""
    pair = _PAIR_CACHE.get(N)
    if pair is None:
        pair = (np.arange(1, N + 1), np.zeros(N, dtype=np.int64))
        if len(_PAIR_CACHE) < 4096:
            _PAIR_CACHE[N] = pair
    return pair


@dataclass(slots=True)
class Segment:
    """Nominal integration of N steps; node 0 is the start. Shapes: dt (N,) s, t (N+1,) s since
    node 0, p, v (N+1, 3), R (N+1, 3, 3), Rm / dR / dR_half (N, 3, 3) (rotation at the step
    middles, step increment, half increment), Jr (2N, 3, 3) right Jacobians of the full then the
    half step rotations, a_hat (N+1, 3) and a_mid (N, 3)
    bias-corrected specific force (body), dvs / dps (N, 3) the world specific-force parts of
    the velocity and position increments, g (3,)."""

    dt: np.ndarray
    t: np.ndarray
    p: np.ndarray
    v: np.ndarray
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


@dataclass(slots=True)
class Potentials:
    """Node potentials (N+1, 3, 3) of :meth:`Propagator.potentials`."""

    G: np.ndarray
    Va: np.ndarray
    Pa: np.ndarray
    W: np.ndarray
    X: np.ndarray
