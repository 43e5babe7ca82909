"""The estimate's own consistency checks and the recovery decisions that follow from them.

Pure bookkeeping over update outcomes, carried in the filter's per-record aux so that it rewinds
with the state: windows of the newest absolute measurements' NIS per kind, the recoveries made
without a good stretch since, and whether DA4AD stands down (judged wrong, e.g. a map of another
place). The filter asks three questions of it: is the estimate suspect (status capped at
NOT_STABLE), does DA4AD disagree with GNSS + IMU beyond its covariance (stand it down), and has a
recovery failed often enough to start again from scratch.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import lru_cache

from scipy.stats import chi2

from .config import HealthConfig
from .updaters import Outcome, UpdateResult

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

    def observe(self, results: list[UpdateResult], config: HealthConfig,
                good_stretch: int) -> "Health":
        """The windows with this epoch's absolute outcomes added (a stood-down DA4AD result
        counts with its NIS, as not accepted); ``good_stretch`` accepted updates after a
        recovery clear the recoveries count."""
        vis, gnss = list(self.visual), list(self.gnss)
        long = list(self.gnss_long)
        accepted = 0
        for r in results:
            if r.kind not in ("visual", "gnss") or r.dof == 0 or r.outcome in (
                    Outcome.INVALID, Outcome.NOT_AVAILABLE):
                continue
            ok = r.outcome == Outcome.ACCEPTED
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
        return replace(self, visual=tuple(vis[-size:]), gnss=tuple(gnss[-config.nis_window:]),
                       recoveries_in_row=rec, accepted_since_recovery=since,
                       gnss_long=tuple(long), visual_down_until_ns=down)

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

    def recovered(self) -> "Health":
        """After a recovery: one more in the row, the windows cleared."""
        return replace(self, visual=(), gnss=(), recoveries_in_row=self.recoveries_in_row + 1,
                       accepted_since_recovery=0)
