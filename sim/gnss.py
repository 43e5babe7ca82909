"""GNSS position fixes: truth at the antenna plus a slowly wandering bias, white noise and outages.

The bias is a first-order Gauss-Markov process per axis (std ``bias_std_m``, correlation time
``bias_time_s``); outages are intervals with no fix at all, as under trees or between buildings.
:func:`simulate_gnss_track` keeps every fix time with its truth, for sim/faults.py to apply a
receiver's faults (multipath, RTK modes, long outages, over-optimistic covariances) on top.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import Field

from da4ad.io.config import StrictModel
from da4ad.io.records import GnssFix

from .trajectory import Trajectory


class GnssConfig(StrictModel):
    enabled: bool = True  # write fixes on topics.gnss
    rate_hz: float = Field(5.0, gt=0.0, le=20.0)  # Hz, fix rate (receivers give 1, 5 or 10)
    horizontal_std_m: float = Field(0.5, gt=0.0)  # white noise std per horizontal axis
    vertical_std_m: float = Field(1.0, gt=0.0)
    bias_std_m: float = Field(0.3, ge=0.0)  # Gauss-Markov bias std per axis
    bias_time_s: float = Field(60.0, gt=0.0)  # bias correlation time
    outage_rate_per_min: float = Field(0.5, ge=0.0)  # mean number of outages per minute
    outage_duration_s: tuple[float, float] = (2.0, 10.0)
    lever_arm_m: tuple[float, float, float] = (0.0, 0.0, 1.5)  # antenna in the body frame (FLU)


@dataclass(frozen=True)
class GnssTrack:
    """A receiver's fixes before the log: true times t_ns (N,), antenna truth (N, 3) ENU m,
    reported position (N, 3), reported covariance (N, 3, 3) m^2, NavSatStatus (N,), and keep
    (N,) False where the receiver gives no fix."""

    t_ns: np.ndarray
    truth: np.ndarray
    position: np.ndarray
    covariance: np.ndarray
    status: np.ndarray
    keep: np.ndarray

    def fixes(self) -> list[GnssFix]:
        """The kept fixes (ENU position and covariance; latitude/longitude filled by the writer)."""
        return [GnssFix(int(self.t_ns[k]), self.position[k], self.covariance[k].copy(), status=int(self.status[k]))
                for k in np.flatnonzero(self.keep)]


def simulate_gnss_track(traj: Trajectory, cfg: GnssConfig, seed: int) -> GnssTrack:
    """Every fix time of the drive with its truth, measurement, covariance and outage mask."""
    rng = np.random.default_rng(seed)
    period = 1.0 / cfg.rate_hz
    t_s = np.arange(0.0, traj.duration_s, period)
    t_ns = traj.start_ns + np.round(t_s * 1e9).astype(np.int64)
    s = traj.sample(t_ns)
    antenna = s.position + s.rotation.apply(np.asarray(cfg.lever_arm_m))
    phi = np.exp(-period / cfg.bias_time_s)
    bias = np.zeros((len(t_s), 3))
    b = rng.normal(0.0, cfg.bias_std_m, 3)
    for k in range(len(t_s)):  # a scalar recursion over a few hundred fixes
        b = phi * b + np.sqrt(1 - phi**2) * rng.normal(0.0, cfg.bias_std_m, 3)
        bias[k] = b
    std = np.array([cfg.horizontal_std_m, cfg.horizontal_std_m, cfg.vertical_std_m])
    meas = antenna + bias + rng.normal(0.0, 1.0, antenna.shape) * std
    keep = np.ones(len(t_s), bool)
    n_out = rng.poisson(cfg.outage_rate_per_min * traj.duration_s / 60.0)
    for start in rng.uniform(0.0, traj.duration_s, n_out):
        keep &= ~((t_s >= start) & (t_s < start + rng.uniform(*cfg.outage_duration_s)))
    cov = np.broadcast_to(np.diag(std**2 + cfg.bias_std_m**2), (len(t_s), 3, 3)).copy()
    return GnssTrack(t_ns, antenna, meas, cov, np.zeros(len(t_s), np.int64), keep)


def simulate_gnss(traj: Trajectory, cfg: GnssConfig, seed: int) -> list[GnssFix]:
    """Fixes with ENU position and covariance (latitude/longitude are filled by the log writer)."""
    return simulate_gnss_track(traj, cfg, seed).fixes()
