"""Which datum ties a log's world frame to the globe, and estimating one from GNSS fixes.

A NavSatFix is placed in the map frame (ENU) through a datum (:class:`~.geodesy.Datum`, the
geodetic position of the frame's origin). The simulator's logs carry theirs as MCAP metadata;
another tool's log usually has none. :func:`resolve_datum` is the one place the choice is made,
in this order:

1. ``log``: the log's own ``da4ad.datum`` metadata;
2. ``profile``: the sensor profile's ``gnss.datum``;
3. ``map``: the datum the map was built with (map.db meta ``datum``, written by build-map);
4. ``first_fix``: only for a replay without a map, the first valid fix as a local origin (the
   positions are then in a local ENU frame of that run, not any map's).

:func:`estimate_datum` is the pure math build-map uses when the mapping log has no datum and the
profile gives none: the fixes' ENU about a provisional origin (the first fix) against the mapping
poses' antenna positions gives a least-squares translation (the frame is taken as ENU-aligned:
the yaw of a rigid fit is reported as a check, not applied); the datum is the provisional origin
moved by it, recomputed about the new origin until the move vanishes (so the curvature of the
earth between the two tangent planes leaves no error). :func:`datum_from_track` gathers those
pairs from a log's fixes and a pose track.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from .errors import InputError
from .geodesy import Datum, enu_to_geodetic, geodetic_to_enu
from .poses import PoseTrack
from .records import GnssFix

log = logging.getLogger(__name__)

DatumSource = Literal["log", "profile", "map", "estimated", "first_fix", "none"]

MIN_FIXES = 5  # fixes an estimate needs
YAW_WARN_DEG = 1.0  # deg: a fitted yaw beyond this (and beyond 3 sigma) says the frame is not ENU-aligned
RMS_WARN_FACTOR = 3.0  # horizontal residual RMS over this x the fixes' own: a warning
RMS_UNUSABLE_FACTOR = 10.0  # ... over this x (and over RMS_UNUSABLE_FLOOR_M): an error
RMS_UNUSABLE_FLOOR_M = 5.0  # m
_CONVERGED_M = 1e-6  # m: the origin's last move
_MAX_ITERATIONS = 8


@dataclass(frozen=True)
class DatumEstimate:
    """A datum fitted to GNSS fixes: the datum; the fixes used; the fitted yaw of the map frame
    against ENU (deg) and its 1-sigma (None where the route's extent cannot tell); the horizontal
    residual RMS (m) after the translation; the RMS the fixes' covariances predict (m; None
    where they give none); the vertical residual RMS (m)."""

    datum: Datum
    fixes: int
    yaw_deg: float | None
    yaw_std_deg: float | None
    rms_m: float
    expected_rms_m: float | None
    vertical_rms_m: float

    @property
    def yaw_significant(self) -> bool:
        return (self.yaw_deg is not None and self.yaw_std_deg is not None
                and abs(self.yaw_deg) > YAW_WARN_DEG and abs(self.yaw_deg) > 3.0 * self.yaw_std_deg)

    def warnings(self) -> list[str]:
        """One line per reason to doubt the estimate (empty: none)."""
        out = []
        if self.yaw_significant:
            out.append(f"the map frame is rotated {self.yaw_deg:+.2f} deg (1-sigma {self.yaw_std_deg:.2f}) "
                       "from ENU: the datum places GNSS by translation only (is the pose source ENU-aligned?)")
        if self.expected_rms_m is not None and self.rms_m > RMS_WARN_FACTOR * self.expected_rms_m:
            out.append(f"GNSS fixes lie {self.rms_m:.2f} m RMS from the poses after the fit, their covariance "
                       f"says {self.expected_rms_m:.2f} m (lever arm, time offset or pose source?)")
        return out

    def as_dict(self) -> dict[str, Any]:
        return {"fixes": self.fixes, "yaw_deg": self.yaw_deg, "yaw_std_deg": self.yaw_std_deg,
                "rms_m": self.rms_m, "expected_rms_m": self.expected_rms_m,
                "vertical_rms_m": self.vertical_rms_m}


@dataclass(frozen=True)
class DatumChoice:
    """The datum a command uses and why: ``source`` (see the module docstring; "estimated": by
    build-map from the fixes; "none": no datum, GNSS positions stay NaN), ``note`` one line for
    the log and the reports, ``estimate`` when fitted here."""

    datum: Datum | None
    source: DatumSource
    note: str
    estimate: DatumEstimate | None = field(default=None, compare=False)

    @property
    def local(self) -> bool:
        """Positions in a local ENU frame of this run (not the map's)."""
        return self.source == "first_fix"

    def as_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"source": self.source, "note": self.note}
        if self.datum is not None:
            d.update(lat=self.datum.lat0, lon=self.datum.lon0, h=self.datum.h0)
        if self.estimate is not None:
            d["estimate"] = self.estimate.as_dict()
        return d

    @staticmethod
    def from_dict(values: Any, what: str) -> "DatumChoice":
        """The choice a map stored (meta ``datum``); an InputError names ``what`` when it is not one."""
        try:
            datum = Datum(float(values["lat"]), float(values["lon"]), float(values["h"]))
            source = str(values.get("source", "map"))
            note = str(values.get("note", ""))
        except (KeyError, TypeError, ValueError, AttributeError, InputError) as err:
            raise InputError(f"{what}: meta datum is not a datum with lat, lon, h ({err})") from None
        if source not in ("log", "profile", "map", "estimated", "first_fix"):
            raise InputError(f"{what}: meta datum has source {source!r}")
        return DatumChoice(datum, source, note)  # type: ignore[arg-type]


def _fmt(d: Datum) -> str:
    return f"lat {d.lat0:.8f} deg, lon {d.lon0:.8f} deg, h {d.h0:.3f} m"


def first_valid_fix(fixes: Iterable[object]) -> GnssFix | None:
    """The first GnssFix with a fix (status >= 0) and finite latitude, longitude, altitude."""
    for rec in fixes:
        if isinstance(rec, GnssFix) and _valid(rec):
            return rec
    return None


def _valid(fix: GnssFix) -> bool:
    return fix.status >= 0 and all(math.isfinite(v) for v in (fix.latitude, fix.longitude, fix.altitude))


def resolve_datum(what: str, *, log_datum: Datum | None, profile_datum: Datum | None = None,
                  map_datum: DatumChoice | None = None, map_name: str = "",
                  first_fix: Callable[[], GnssFix | None] | None = None) -> DatumChoice:
    """The datum of ``what`` (the log; named in the note): the log's, else the profile's, else the
    map's (``map_datum``, as the map stored it; ``map_name`` names the map), else, when
    ``first_fix`` is given (a replay without a map), the first valid fix it returns as a local
    origin; else source "none". A log datum that differs from the map's is a warning (the log's
    is used: its own fixes are in its own frame)."""
    if log_datum is not None:
        if map_datum is not None and map_datum.datum is not None:
            off = float(np.linalg.norm(geodetic_to_enu(map_datum.datum.lat0, map_datum.datum.lon0,
                                                       map_datum.datum.h0, log_datum)))
            if off > 0.01:
                log.warning("%s: the log's datum is %.2f m from map %s's: GNSS placed by the log's",
                            what, off, map_name)
        return DatumChoice(log_datum, "log", f"the log's datum metadata ({_fmt(log_datum)})")
    if profile_datum is not None:
        return DatumChoice(profile_datum, "profile", f"the profile's gnss.datum ({_fmt(profile_datum)})")
    if map_datum is not None and map_datum.datum is not None:
        how = {"estimated": "estimated by build-map from the mapping log's fixes and poses",
               "log": "the mapping log's datum", "profile": "the mapping profile's gnss.datum"}
        return DatumChoice(map_datum.datum, "map", f"map {map_name}'s datum "
                           f"({how.get(map_datum.source, map_datum.source)}; {_fmt(map_datum.datum)})")
    if first_fix is not None:
        fix = first_fix()
        if fix is not None:
            d = Datum(fix.latitude, fix.longitude, fix.altitude)
            return DatumChoice(d, "first_fix", f"no datum in the log, the profile or a map: the first fix as "
                               f"a local origin ({_fmt(d)}): positions are in a local ENU frame, not a map's")
    return DatumChoice(None, "none", "no datum (not in the log's metadata, the profile's gnss.datum or the "
                       "map): GNSS positions are NaN")


# ---- estimating a datum -----------------------------------------------------------------------

def estimate_datum(lat: np.ndarray, lon: np.ndarray, alt: np.ndarray, positions: np.ndarray,
                   covariances: np.ndarray | None = None, what: str = "datum estimate") -> DatumEstimate:
    """The datum of an ENU-aligned frame in which the fixes (lat deg, lon deg, alt m; (N,) each)
    were taken at ``positions`` ((N, 3) m, the antenna in that frame). ``covariances`` (N, 3, 3)
    m^2 weigh each axis by its inverse variance (NaN rows, or None: equal weights). Fixes with a
    non-finite value are left out. InputError (naming ``what``) with fewer than MIN_FIXES fixes
    or residuals no datum explains (beyond RMS_UNUSABLE_FACTOR x the fixes' own and
    RMS_UNUSABLE_FLOOR_M)."""
    lat, lon, alt = (np.asarray(v, float).reshape(-1) for v in (lat, lon, alt))
    p = np.asarray(positions, float).reshape(-1, 3)
    if not len(lat) == len(lon) == len(alt) == len(p):
        raise InputError(f"{what}: {len(lat)} latitudes, {len(lon)} longitudes, {len(alt)} altitudes and "
                         f"{len(p)} positions: expected one of each per fix")
    cov = (np.full((len(p), 3, 3), np.nan) if covariances is None
           else np.asarray(covariances, float).reshape(-1, 3, 3))
    ok = np.isfinite(lat) & np.isfinite(lon) & np.isfinite(alt) & np.isfinite(p).all(axis=1)
    lat, lon, alt, p, cov = lat[ok], lon[ok], alt[ok], p[ok], cov[ok]
    if len(p) < MIN_FIXES:
        raise InputError(f"{what}: {len(p)} usable GNSS fixes with a pose, need at least {MIN_FIXES} to "
                         "estimate the datum (set gnss.datum in the profile)")
    var = np.diagonal(cov, axis1=1, axis2=2)  # (N, 3)
    known = np.isfinite(var).all(axis=1) & (var > 0).all(axis=1)
    w = np.where(known[:, None], 1.0 / np.where(known[:, None], var, 1.0), np.nan)
    # fixes without a covariance weigh as the median of the others (all equal when none has one)
    fill = np.nanmedian(w, axis=0) if known.any() else np.ones(3)
    w = np.where(np.isnan(w), fill, w)
    origin = Datum(float(lat[0]), float(lon[0]), float(alt[0]))
    for _ in range(_MAX_ITERATIONS):
        e = geodetic_to_enu(lat, lon, alt, origin)
        t = np.sum(w * (e - p), axis=0) / np.sum(w, axis=0)
        la, lo, h = enu_to_geodetic(t, origin)
        origin = Datum(float(la), float(lo), float(h))
        if float(np.linalg.norm(t)) < _CONVERGED_M:
            break
    r = geodetic_to_enu(lat, lon, alt, origin) - p
    r -= np.sum(w * r, axis=0) / np.sum(w, axis=0)
    rms = float(np.sqrt(np.mean(np.sum(r[:, :2] ** 2, axis=1))))
    expected = float(np.sqrt(np.mean(var[known, 0] + var[known, 1]))) if known.any() else None
    yaw, yaw_std = _yaw_fit(p[:, :2], (p + r)[:, :2], rms)
    est = DatumEstimate(origin, int(len(p)), yaw, yaw_std, rms, expected,
                        float(np.sqrt(np.mean(r[:, 2] ** 2))))
    limit = max(RMS_UNUSABLE_FLOOR_M, RMS_UNUSABLE_FACTOR * (expected or 0.0))
    if rms > limit:
        raise InputError(f"{what}: the GNSS fixes lie {rms:.1f} m RMS from the poses after the best translation "
                         f"(more than {limit:.1f} m): no datum places them in this frame (is the pose source in "
                         "an ENU-aligned frame? set gnss.datum in the profile)")
    return est


def _yaw_fit(m: np.ndarray, e: np.ndarray, rms: float) -> tuple[float | None, float | None]:
    """The rotation (deg) about the vertical that best takes ``m`` onto ``e`` (both (N, 2),
    centred here) and its 1-sigma from the residual RMS and the points' spread; (None, None)
    when they spread too little to tell."""
    mc, ec = m - m.mean(axis=0), e - e.mean(axis=0)
    spread = float(np.sum(mc ** 2))
    if spread <= 1e-12:
        return None, None
    s = float(np.sum(mc[:, 0] * ec[:, 1] - mc[:, 1] * ec[:, 0]))
    c = float(np.sum(mc[:, 0] * ec[:, 0] + mc[:, 1] * ec[:, 1]))
    sigma = rms / math.sqrt(2.0)  # per horizontal axis
    return math.degrees(math.atan2(s, c)), math.degrees(sigma / math.sqrt(spread))


def datum_from_track(fixes: Iterable[GnssFix], track: PoseTrack, lever_arm: np.ndarray | None,
                     what: str) -> DatumEstimate:
    """:func:`estimate_datum` from a log's fixes (those with a fix, inside the track's span) and
    the body pose track, the antenna at ``lever_arm`` (3,) m in the body frame (None: the body
    origin)."""
    use = [f for f in fixes if _valid(f) and bool(track.covers(f.stamp_ns))]
    if len(use) < MIN_FIXES:
        raise InputError(f"{what}: {len(use)} GNSS fixes with a fix inside the mapping poses' span, need at "
                         f"least {MIN_FIXES} to estimate the datum (set gnss.datum in the profile, or "
                         "gnss.topic: null for a map without GNSS)")
    pos, rot = track.interpolate(np.array([f.stamp_ns for f in use], np.int64))
    if lever_arm is not None:
        pos = pos + rot.apply(np.asarray(lever_arm, float).reshape(3))
    return estimate_datum(np.array([f.latitude for f in use]), np.array([f.longitude for f in use]),
                          np.array([f.altitude for f in use]), pos,
                          np.array([f.covariance for f in use], float), what)
