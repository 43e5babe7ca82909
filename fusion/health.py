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

    def observe(self, results: list[UpdateResult], config: HealthConfig,
                good_stretch: int) -> "Health":
        """The windows with this epoch's absolute outcomes added (a stood-down DA4AD result
        counts with its NIS, as not accepted); ``good_stretch`` accepted updates after a
        recovery clear the recoveries count."""
        vis, gnss = list(self.visual), list(self.gnss)
        accepted = 0
        for r in results:
            if r.kind not in ("visual", "gnss") or r.dof == 0 or r.outcome in (
                    Outcome.INVALID, Outcome.NOT_AVAILABLE):
                continue
            ok = r.outcome == Outcome.ACCEPTED
            accepted += ok
            (vis if r.kind == "visual" else gnss).append((float(r.nis), int(r.dof), ok))
        size = max(config.nis_window, config.visual_disagreement_window)
        since = self.accepted_since_recovery + accepted
        rec = self.recoveries_in_row if since < good_stretch else 0
        return replace(self, visual=tuple(vis[-size:]), gnss=tuple(gnss[-config.nis_window:]),
                       recoveries_in_row=rec, accepted_since_recovery=since)

    def inconsistent(self, kind: str, config: HealthConfig) -> bool:
        """True when the newest nis_window results of ``kind`` sum to a NIS above the
        chi-square bound of their summed dof (a full window only)."""
        window = (self.visual if kind == "visual" else self.gnss)[-config.nis_window:]
        if len(window) < config.nis_window:
            return False
        nis = sum(e[0] for e in window)
        dof = sum(e[1] for e in window)
        return nis > window_bound(dof, config.nis_probability)

    def visual_wrong(self, config: HealthConfig) -> bool:
        """DA4AD disagrees with an estimate that GNSS holds: a full window of DA4AD results with
        at most half accepted and a NIS above its bound, while the GNSS window (at least three
        fixes) is consistent and all of it accepted."""
        window = self.visual[-config.visual_disagreement_window:]
        if len(window) < config.visual_disagreement_window or len(self.gnss) < 3:
            return False
        if sum(e[2] for e in window) * 2 > len(window):
            return False
        nis = sum(e[0] for e in window)
        if nis <= window_bound(sum(e[1] for e in window), config.nis_probability):
            return False
        return all(e[2] for e in self.gnss) and not self.inconsistent("gnss", config)

    def visual_down(self, stamp_ns: int) -> bool:
        """True while DA4AD stands down at ``stamp_ns``."""
        return stamp_ns < self.visual_down_until_ns

    def stand_down_visual(self, until_ns: int) -> "Health":
        """DA4AD out until ``until_ns``; its window starts afresh (probation after)."""
        return replace(self, visual=(), visual_down_until_ns=until_ns)

    def recovered(self) -> "Health":
        """After a recovery: one more in the row, the windows cleared."""
        return replace(self, visual=(), gnss=(), recoveries_in_row=self.recoveries_in_row + 1,
                       accepted_since_recovery=0)
