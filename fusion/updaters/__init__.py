"""One updater per measurement type (OpenVINS style), each exposing ``update(state, measurement)``.

An updater turns its measurement into a :class:`Linearization` (residual, Jacobian w.r.t. the
error state, measurement covariance) at the current state; :class:`Gate` decides with a
chi-square test whether to use it; :func:`apply_updates` stacks the accepted ones into one
Joseph-form EKF update (the filter applies all measurements of one epoch together).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

import numpy as np
from scipy.linalg import lapack
from scipy.stats import chi2

from ..config import CorrelatedErrorConfig, GateConfig
from ..state import State
from ..state_helper import ekf_update, spd_solve


class Outcome(IntEnum):
    """What became of one measurement."""

    ACCEPTED = 0
    REJECTED = 1  # failed the chi-square gate
    NOT_AVAILABLE = 2  # the sensor said N/A (DA4AD's check, GNSS without fix)
    INVALID = 3  # non-finite values or an impossible covariance
    SKIPPED = 4  # not applicable now (e.g. the non-holonomic constraint at standstill)


@dataclass(frozen=True, slots=True)
class UpdateResult:
    """The outcome of one measurement: kind, stamp (int ns), outcome, NIS and its dof, and the
    normalized innovation (residual_i / sqrt(S_ii) per row, for whiteness checks; () when the
    measurement was not gated)."""

    kind: str
    stamp_ns: int
    outcome: Outcome
    nis: float = math.nan
    dof: int = 0
    innovation: tuple[float, ...] = ()


@dataclass(slots=True)
class Linearization:
    """residual (m,) = z - h(x) (angles wrapped), H (m, n) w.r.t. the error state, R (m, m)."""

    kind: str
    stamp_ns: int
    residual: np.ndarray
    H: np.ndarray
    R: np.ndarray


class Gate:
    """Chi-square (Mahalanobis) gate: accept when r^T S^-1 r <= chi2.ppf(probability, m)."""

    def __init__(self, config: GateConfig) -> None:
        self.enabled = config.enabled
        self.probability = config.probability
        self._thresholds: dict[int, float] = {}

    def threshold(self, dof: int) -> float:
        """The gate for ``dof`` dimensions (cached chi2.ppf)."""
        value = self._thresholds.get(dof)
        if value is None:
            value = float(chi2.ppf(self.probability, dof))
            self._thresholds[dof] = value
        return value

    def check(self, lin: Linearization, P: np.ndarray) -> tuple[bool, float, np.ndarray]:
        """(accepted, NIS, S) for a linearization against the covariance P."""
        S = lin.H @ P @ lin.H.T + lin.R
        try:
            nis = float(lin.residual @ spd_solve(S, lin.residual))
        except np.linalg.LinAlgError:
            return False, math.inf, S
        if not math.isfinite(nis):
            return False, math.inf, S
        accepted = (not self.enabled) or nis <= self.threshold(lin.residual.shape[0])
        return accepted, nis, S


class CorrelatedError:
    """A measurement's persistent share of error (``error_state`` of its config): a factor F of
    its covariance (F F^T = C, m x m) splits into G = F sqrt(f), the map of its m unit-variance
    Gauss-Markov states (at ``offset`` in the state's ce block) into the measurement, and the
    white rest W = F (1 - f) F^T, so that G G^T + W = C (see CorrelatedErrorConfig)."""

    def __init__(self, config: CorrelatedErrorConfig, offset: int, rows: int) -> None:
        f = np.asarray(config.correlated_fraction[:rows], dtype=float)
        self.enabled = config.enabled
        self.offset, self.rows = offset, rows
        self._on, self._off = np.sqrt(f), np.sqrt(1.0 - f)

    def split(self, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(G (m, m), W (m, m)) from a factor F (m, m) of the measurement's covariance."""
        white = F * self._off
        return F * self._on, white @ white.T

    def apply(self, lin: Linearization, state: State, G: np.ndarray) -> None:
        """z = h(x) + G b + w: G into H's columns of b and G b out of the residual, in place; a
        state without these states (a filter with error_state off) takes G G^T into R."""
        k = self.offset
        if state.ce is None or len(state.ce) < k + self.rows:
            lin.R = lin.R + G @ G.T
            return
        start = state.idx_ce.start + k
        lin.H[:, start:start + self.rows] = G
        np.subtract(lin.residual, G @ state.ce[k:k + self.rows], out=lin.residual)


def floor_diagonal(R: np.ndarray, floor: tuple[float, ...] | np.ndarray) -> np.ndarray:
    """R with its diagonal raised to at least ``floor`` (so an overconfident sensor cannot
    shrink the gate until everything is rejected)."""
    m = R.shape[0]
    out = np.array(R, dtype=float)
    flat = out.reshape(-1)
    flat[::m + 1] = np.maximum(flat[::m + 1], np.asarray(floor, dtype=float)[:m])
    return out


def positive_definite(R: np.ndarray) -> bool:
    """True when the symmetric R (m, m) is positive definite (its Cholesky factor exists:
    LAPACK's dpotrf, what the updates' solves need)."""
    _, info = lapack.dpotrf(R)
    return info == 0


def normalized_innovation(residual: np.ndarray, S: np.ndarray) -> tuple[float, ...]:
    """residual_i / sqrt(S_ii) per row (nan where S_ii is not positive)."""
    return _normalized(residual.tolist(), np.diagonal(S).tolist())


def _normalized(residual: list[float], variances: list[float]) -> tuple[float, ...]:
    """normalized_innovation on plain floats (IEEE division and square root: the same values
    as numpy's)."""
    return tuple(x / math.sqrt(v) if v > 0.0 else math.nan for x, v in zip(residual, variances))


_BLOCK_MASKS: dict[tuple[int, ...], tuple[np.ndarray, list[int]]] = {}


def _block_mask(sizes: tuple[int, ...]) -> tuple[np.ndarray, list[int]]:
    """(the (m, m) mask of the diagonal blocks of ``sizes``, their start rows), cached: the
    filter's epochs repeat a few layouts."""
    hit = _BLOCK_MASKS.get(sizes)
    if hit is None:
        m = sum(sizes)
        mask = np.zeros((m, m), dtype=bool)
        starts, i = [], 0
        for k in sizes:
            mask[i:i + k, i:i + k] = True
            starts.append(i)
            i += k
        hit = _BLOCK_MASKS[sizes] = (mask, starts)
    return hit


def _block_nis(S: np.ndarray, r: np.ndarray) -> float:
    try:
        return float(r @ spd_solve(S, r))
    except np.linalg.LinAlgError:
        return math.inf


def gate_and_update(state: State, items: list[tuple["BaseUpdater", Linearization]]
                    ) -> tuple[State, list[UpdateResult]]:
    """Gate several linearizations against the same prior and apply the accepted ones as one
    stacked Joseph-form update (block-diagonal R).

    All NIS come from one solve with the block-diagonal part of S = H P H^T + R (the blocks
    decouple), the gain from S restricted to the accepted rows. Returns the updated state (a
    new object when anything was accepted, else ``state`` itself) and the results in order.
    """
    if not items:
        return state, []
    lins = [lin for _, lin in items]
    sizes = tuple(lin.residual.shape[0] for lin in lins)
    mask, starts = _block_mask(sizes)
    if len(lins) > 1:
        H = np.concatenate([lin.H for lin in lins])
        r = np.concatenate([lin.residual for lin in lins])
    else:
        H, r = lins[0].H, lins[0].residual
    m = r.shape[0]
    PHt = state.P @ H.T
    S = H @ PHt
    Rb = np.zeros((m, m))
    for lin, i, k in zip(lins, starts, sizes):
        Rb[i:i + k, i:i + k] = lin.R
    S += Rb
    Sbd = np.zeros((m, m))  # the blocks decouple: the NIS of each from one solve
    np.copyto(Sbd, S, where=mask)
    try:
        nis = np.add.reduceat(r * spd_solve(Sbd, r), starts)
    except np.linalg.LinAlgError:  # a block is not positive definite: per block, to know which
        nis = np.array([_block_nis(Sbd[i:i + k, i:i + k], r[i:i + k])
                        for i, k in zip(starts, sizes)])
    rl, dl = r.tolist(), np.diagonal(S).tolist()
    results = []
    rows: list[int] = []
    for (updater, lin), i, k, value in zip(items, starts, sizes, nis.tolist()):
        gate = updater.gate
        ok = math.isfinite(value) and (not gate.enabled or value <= gate.threshold(k))
        results.append(UpdateResult(updater.kind, lin.stamp_ns,
                                    Outcome.ACCEPTED if ok else Outcome.REJECTED, value, k,
                                    _normalized(rl[i:i + k], dl[i:i + k])))
        if ok:
            rows.extend(range(i, i + k))
    if not rows:
        return state, results
    out = state.copy()
    try:
        if len(rows) == m:
            ekf_update(out, H, r, Rb, S, PHt)
        else:
            idx = np.array(rows)
            ekf_update(out, H[idx], r[idx], Rb[np.ix_(idx, idx)], S[np.ix_(idx, idx)],
                       PHt[:, idx])
    except np.linalg.LinAlgError:  # the accepted blocks together are singular: apply none
        return state, [UpdateResult(u.kind, u.stamp_ns, Outcome.INVALID, u.nis, u.dof, u.innovation)
                       if u.outcome == Outcome.ACCEPTED else u for u in results]
    return out, results


def apply_updates(state: State, lins: list[Linearization]) -> None:
    """One EKF update with the linearizations stacked (block-diagonal R), no gating."""
    if not lins:
        return
    H = np.concatenate([lin.H for lin in lins])
    r = np.concatenate([lin.residual for lin in lins])
    m = r.shape[0]
    R = np.zeros((m, m))
    i = 0
    for lin in lins:
        k = lin.residual.shape[0]
        R[i:i + k, i:i + k] = lin.R
        i += k
    ekf_update(state, H, r, R)


class BaseUpdater:
    """Common ``update`` for updaters: linearize, gate, apply."""

    kind = "base"

    def __init__(self, gate: GateConfig) -> None:
        self.gate = Gate(gate)

    def linearize(self, state: State, measurement: Any) -> Linearization | UpdateResult:
        """The linearization at ``state``, or an UpdateResult when there is nothing to use."""
        raise NotImplementedError

    def update(self, state: State, measurement: Any) -> UpdateResult:
        """Linearize, gate and (if accepted) update ``state`` in place."""
        lin = self.linearize(state, measurement)
        if isinstance(lin, UpdateResult):
            return lin
        return self.gate_and_apply(state, lin)

    def gate_and_apply(self, state: State, lin: Linearization) -> UpdateResult:
        """Gate one linearization and apply it when accepted."""
        accepted, nis, S = self.gate.check(lin, state.P)
        dof = lin.residual.shape[0]
        innovation = normalized_innovation(lin.residual, S)
        if not accepted:
            return UpdateResult(self.kind, lin.stamp_ns, Outcome.REJECTED, nis, dof, innovation)
        ekf_update(state, lin.H, lin.residual, lin.R, S)
        return UpdateResult(self.kind, lin.stamp_ns, Outcome.ACCEPTED, nis, dof, innovation)
