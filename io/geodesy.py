"""WGS84 latitude/longitude/altitude <-> local ENU, the one place this conversion lives.

A log's world frame ("map", ENU) is tied to the globe by a datum: the geodetic position
(lat0 deg, lon0 deg, h0 m ellipsoidal height) of the ENU origin. The writer stores it as the MCAP
metadata record ``da4ad.datum`` and the reader uses it to fill ``GnssFix.position``.
pymap3d does the geodesy (WGS84 ellipsoid, exact to well below a millimetre at city scale).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pymap3d

from .errors import InputError, LogError

DATUM_METADATA = "da4ad.datum"


@dataclass(frozen=True, slots=True)
class Datum:
    """Geodetic position of the ENU origin: latitude and longitude in degrees, height in m."""

    lat0: float
    lon0: float
    h0: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lat0) and math.isfinite(self.lon0)
                and math.isfinite(self.h0)):
            raise InputError(f"datum: expected finite (lat, lon, h), got {self.as_tuple()}")
        if not -90.0 <= self.lat0 <= 90.0 or not -180.0 <= self.lon0 <= 180.0:
            raise InputError(f"datum: latitude must be in [-90, 90] and longitude in "
                             f"[-180, 180] degrees, got {self.as_tuple()}")

    def as_tuple(self) -> tuple[float, float, float]:
        return (self.lat0, self.lon0, self.h0)

    def to_metadata(self) -> dict[str, str]:
        """MCAP metadata values; repr keeps every bit of the floats."""
        return {"lat": repr(float(self.lat0)), "lon": repr(float(self.lon0)),
                "h": repr(float(self.h0))}

    @staticmethod
    def from_metadata(values: dict[str, str], source: str) -> "Datum":
        """Parse a ``da4ad.datum`` record; a missing key or bad number is a LogError."""
        try:
            return Datum(float(values["lat"]), float(values["lon"]), float(values["h"]))
        except KeyError as err:
            raise LogError(f"{source}: metadata {DATUM_METADATA} lacks key {err.args[0]!r} "
                           "(expected lat, lon, h)") from None
        except (ValueError, InputError) as err:
            raise LogError(f"{source}: metadata {DATUM_METADATA} is not a valid datum: "
                           f"{err}") from None

    @staticmethod
    def coerce(value: "Datum | tuple[float, float, float] | None") -> "Datum | None":
        """Accept a Datum, a (lat, lon, h) tuple, or None."""
        if value is None or isinstance(value, Datum):
            return value
        try:
            lat, lon, h = (float(v) for v in value)
        except (TypeError, ValueError):
            raise InputError(f"datum: expected (lat_deg, lon_deg, h_m), got {value!r}") from None
        return Datum(lat, lon, h)


def geodetic_to_enu(lat: np.ndarray | float, lon: np.ndarray | float, alt: np.ndarray | float,
                    datum: Datum) -> np.ndarray:
    """Geodetic (deg, deg, m) -> ENU (m) about the datum. Vectorized: scalars give (3,),
    arrays of shape (N,) give (N, 3)."""
    e, n, u = pymap3d.geodetic2enu(lat, lon, alt, datum.lat0, datum.lon0, datum.h0)
    return np.stack([np.asarray(e, float), np.asarray(n, float), np.asarray(u, float)], axis=-1)


def enu_to_geodetic(position: np.ndarray, datum: Datum) -> tuple[np.ndarray, np.ndarray,
                                                                 np.ndarray]:
    """ENU (m), shape (3,) or (N, 3) -> (lat deg, lon deg, alt m), each scalar-shaped or (N,)."""
    p = np.asarray(position, float)
    lat, lon, alt = pymap3d.enu2geodetic(p[..., 0], p[..., 1], p[..., 2],
                                         datum.lat0, datum.lon0, datum.h0)
    return np.asarray(lat, float), np.asarray(lon, float), np.asarray(alt, float)
