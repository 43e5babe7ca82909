"""The estimate's own consistency checks and the recovery decisions that follow from them.

Pure bookkeeping over update outcomes, carried in the filter's per-record aux so that it rewinds
with the state: windows of the newest absolute measurements' NIS per kind, the recoveries made
without a good stretch since, whether DA4AD stands down (judged wrong, e.g. a map of another
place), the probation after a recovery or a restart (the fixes re-anchored onto are unverified:
the status stays NOT_STABLE until health.recovery_probation_s have passed or another absolute
sensor has confirmed the estimate health.probation_cross_checks times), and whether the current
GNSS rejection streak began with a jump (a constant offset of the fixes: multipath, which a
recovery must not re-anchor onto before it outlasts health.gnss_jump_hold_s). The filter asks
four questions of it: is the estimate suspect (status capped at NOT_STABLE), does DA4AD disagree
with GNSS + IMU beyond its covariance (stand it down), may a rejection streak re-anchor, and has
a recovery failed often enough to start again from scratch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np
from scipy.stats import chi2

from da4ad.io.records import GnssFix

from .config import HealthConfig
from .state import State
from .updaters import Outcome, UpdateResult
from .updaters.gnss import GnssUpdater

Entry = tuple[float, int, bool]  # (NIS, dof, accepted)


@lru_cache(maxsize=4096)
def window_bound(dof: int, probability: float) -> float:
    """chi2.ppf(probability, dof): the bound of a window's summed NIS."""
    return float(chi2.ppf(probability, dof))


@dataclass(frozen=True, slots=True)
class Health:
    """NIS windows of DA4AD and GNSS (newest last), recoveries since the last good stretch,
    accepted absolute updates since the last recovery, and the stamp (int ns) until which
    DA4AD stands down (-1: it does not)."""

    visual: tuple[Entry, ...] = ()
    gnss: tuple[Entry, ...] = ()
    recoveries_in_row: int = 0
    accepted_since_recovery: int = 0
    visual_down_until_ns: int = -1
    gnss_long: tuple[tuple[int, bool], ...] = ()  # (stamp ns, NIS above its 95 % point) of
    # the fixes of the newest health.gnss_disagreement_s
    probation_until_ns: int = -1  # the status stays NOT_STABLE before this stamp (-1: none)
    probation_kind: str = ""  # the sensor re-anchored onto ("gnss", "visual")
    cross_checks: int = 0  # accepted results of the other absolute sensor since the probation
    jump_since_ns: int = -1  # stamp of the first fix of a GNSS rejection streak that began
    # with a jump (-1: none, or the streak drifts)
    jump_offset: tuple[float, ...] = ()  # its horizontal residual (fix minus estimate), m

    def observe(self, results: list[UpdateResult], config: HealthConfig,
                good_stretch: int) -> "Health":
        """The windows with this epoch's absolute outcomes added (a stood-down DA4AD result
        counts with its NIS, as not accepted); ``good_stretch`` accepted updates after a
        recovery clear the recoveries count."""
        vis, gnss = list(self.visual), list(self.gnss)
        long = list(self.gnss_long)
        accepted = 0
        cross = 0
        for r in results:
            if r.kind not in ("visual", "gnss") or r.dof == 0 or r.outcome in (
                    Outcome.INVALID, Outcome.NOT_AVAILABLE):
                continue
            ok = r.outcome == Outcome.ACCEPTED
            if ok and r.kind != self.probation_kind:
                cross += 1
            if r.outcome == Outcome.SKIPPED:  # compared while stood down: would it agree?
                ok = float(r.nis) <= window_bound(int(r.dof), config.nis_probability)
            else:
                accepted += ok
            (vis if r.kind == "visual" else gnss).append((float(r.nis), int(r.dof), ok))
            if r.kind == "gnss":
                long.append((int(r.stamp_ns), float(r.nis) > window_bound(int(r.dof), 0.95)))
        size = max(config.nis_window, config.visual_disagreement_window,
                   config.visual_resume_window)
        since = self.accepted_since_recovery + accepted
        rec = self.recoveries_in_row if since < good_stretch else 0
        if long:
            horizon = long[-1][0] - int(config.gnss_disagreement_s * 1e9)
            long = [e for e in long if e[0] >= horizon]
        down = self.visual_down_until_ns
        newest = max((r.stamp_ns for r in results), default=-1)
        if down >= 0 and newest >= down:  # the minimum stand-down is over: resume once DA4AD
            window = vis[-config.visual_resume_window:]  # agrees for a whole window
            if len(window) >= config.visual_resume_window and \
                    sum(e[2] for e in window) >= 0.8 * len(window) and \
                    sum(e[0] for e in window) <= window_bound(sum(e[1] for e in window),
                                                              config.nis_probability):
                down = -1
        checks = self.cross_checks + cross if self.probation_until_ns >= 0 else 0
        return replace(self, visual=tuple(vis[-size:]), gnss=tuple(gnss[-config.nis_window:]),
                       recoveries_in_row=rec, accepted_since_recovery=since,
                       gnss_long=tuple(long), visual_down_until_ns=down, cross_checks=checks)

    def inconsistent(self, kind: str, config: HealthConfig,
                     probability: float | None = None, accepted_only: bool = False) -> bool:
        """True when the newest nis_window results of ``kind`` (at least three, so a fresh start
        is checked too; with ``accepted_only`` those the gate let through: rejected outliers
        aside) sum to a NIS above the chi-square bound of their summed dof (at
        ``probability``, default health.nis_probability)."""
        window = (self.visual if kind == "visual" else self.gnss)
        if accepted_only:
            window = tuple(e for e in window if e[2])
        window = window[-config.nis_window:]
        if len(window) < min(3, config.nis_window):
            return False
        nis = sum(e[0] for e in window)
        dof = sum(e[1] for e in window)
        return nis > window_bound(dof, config.nis_probability if probability is None
                                  else probability)

    def visual_wrong(self, config: HealthConfig) -> bool:
        """DA4AD disagrees with GNSS + IMU, either way round: (a) a full window of DA4AD results
        with at most half accepted and a NIS above its bound while the GNSS window (at least
        three fixes) is consistent and all of it accepted; or (b) DA4AD carries the estimate
        (most of its window accepted) while GNSS keeps disagreeing with it: over the newest
        health.gnss_disagreement_s (longer than a multipath episode) at least
        health.gnss_disagreement_share of the fixes have a NIS above their 95 % point."""
        window = self.visual[-config.visual_disagreement_window:]
        if len(window) < config.visual_disagreement_window:
            return False
        long = self.gnss_long
        if len(long) >= 5 and (long[-1][0] - long[0][0]) * 1e-9 >= \
                0.8 * config.gnss_disagreement_s and \
                sum(e[1] for e in long) >= config.gnss_disagreement_share * len(long) and \
                sum(e[2] for e in window) * 2 > len(window):
            return True
        if len(self.gnss) < 3:
            return False
        if sum(e[2] for e in window) * 2 > len(window):
            return False
        nis = sum(e[0] for e in window)
        if nis <= window_bound(sum(e[1] for e in window), config.nis_probability):
            return False
        return all(e[2] for e in self.gnss) and not self.inconsistent("gnss", config)

    def visual_down(self, stamp_ns: int) -> bool:
        """True while DA4AD stands down: its minimum time (until visual_down_until_ns) and
        after it, until a whole window of its compared results agrees with the estimate."""
        return self.visual_down_until_ns >= 0

    def stand_down_visual(self, until_ns: int) -> "Health":
        """DA4AD out until ``until_ns``; its window starts afresh (probation after)."""
        return replace(self, visual=(), visual_down_until_ns=until_ns, gnss_long=())

    def recovered(self, kind: str, stamp_ns: int, config: HealthConfig) -> "Health":
        """After a recovery onto ``kind``'s fixes at ``stamp_ns``: one more in the row, the
        windows cleared, the probation begun."""
        return replace(self.on_trial(kind, stamp_ns, config), visual=(), gnss=(),
                       recoveries_in_row=self.recoveries_in_row + 1, accepted_since_recovery=0)

    def on_trial(self, kind: str, stamp_ns: int, config: HealthConfig) -> "Health":
        """The probation begun at ``stamp_ns``: the estimate now rests on ``kind``'s fixes
        that nothing has verified (a recovery, a restart after a failure, the end of a long
        rejection streak); the jump bookkeeping cleared."""
        return replace(self, probation_until_ns=stamp_ns + int(round(
            config.recovery_probation_s * 1e9)), probation_kind=kind, cross_checks=0,
            jump_since_ns=-1, jump_offset=())

    def on_probation(self, stamp_ns: int, config: HealthConfig) -> bool:
        """True while a probation holds at ``stamp_ns``: before its end and with fewer than
        health.probation_cross_checks confirmations by the other absolute sensor."""
        return 0 <= stamp_ns < self.probation_until_ns and \
            self.cross_checks < config.probation_cross_checks

    def gnss_streak(self, first: bool, nis: float, gate: float, residual: np.ndarray,
                    sigma: float, stamp_ns: int, config: HealthConfig) -> "Health":
        """The jump bookkeeping after a rejected GNSS fix (horizontal ``residual`` (2,) m, fix
        minus estimate; ``sigma`` m the horizontal std of that residual without the jump: the
        fix's reported covariance plus the prediction's; ``first``: it begins the streak). A
        streak begins with a jump when its first NIS exceeds the gate times
        health.gnss_jump_factor (a step no drift of the estimate since the previous, accepted
        fix explains); it stays one while the residuals keep within health.gnss_jump_tolerance
        of the first (a constant offset of the fixes) or within 3 ``sigma`` (the IMU
        prediction's own covariance says it may have moved that far)."""
        r = tuple(float(x) for x in residual[:2])
        if first:
            jump = nis > gate * config.gnss_jump_factor
            return replace(self, jump_since_ns=stamp_ns if jump else -1,
                           jump_offset=r if jump else ())
        if self.jump_since_ns < 0:
            return self
        ref = self.jump_offset
        drift = math.hypot(r[0] - ref[0], r[1] - ref[1])
        if drift > max(config.gnss_jump_tolerance * math.hypot(ref[0], ref[1]), 3.0 * sigma):
            return replace(self, jump_since_ns=-1, jump_offset=())
        return self

    def jump_held(self, stamp_ns: int, config: HealthConfig) -> bool:
        """True while the rejection streak is a GNSS jump younger than
        health.gnss_jump_hold_s: a recovery must not re-anchor onto it yet."""
        return self.jump_since_ns >= 0 and \
            stamp_ns - self.jump_since_ns < int(round(config.gnss_jump_hold_s * 1e9))

    def streak_over(self) -> "Health":
        """A fix accepted: no rejection streak, no jump."""
        if self.jump_since_ns < 0:
            return self
        return replace(self, jump_since_ns=-1, jump_offset=())


def jump_check(health: Health, gnss: GnssUpdater, predicted: State, rejected: list[object],
               outcomes: list[UpdateResult], first: bool, stamp_ns: int,
               config: HealthConfig) -> Health:
    """The jump bookkeeping (:meth:`Health.gnss_streak`) after an epoch's rejected absolute
    measurements (``rejected``: their payloads, ``outcomes``: their results, in order; ``first``:
    the epoch begins the streak), GNSS fixes only, their horizontal residuals against the
    ``predicted`` antenna position."""
    for payload, r in zip(rejected, outcomes):
        if not isinstance(payload, GnssFix):
            first = False
            continue
        antenna = predicted.p + predicted.R @ gnss.lever_arm
        residual = np.asarray(payload.position, dtype=float)[:2] - antenna[:2]
        cov = np.asarray(payload.covariance, dtype=float)[:2, :2] * gnss.inflation + \
            predicted.P[:2, :2]  # the fix's and the prediction's own uncertainty
        sigma = math.sqrt(max(float(np.linalg.eigvalsh(cov)[-1]), 0.0))
        health = health.gnss_streak(first, float(r.nis), gnss.gate.threshold(int(r.dof)),
                                    residual, sigma, stamp_ns, config)
        first = False
    return health
