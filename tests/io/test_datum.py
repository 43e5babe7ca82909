"""io/datum.py: the datum estimate from fixes against poses, and the order the datum is chosen in."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from da4ad.io.datum import (DatumChoice, datum_from_track, estimate_datum, first_valid_fix,
                            resolve_datum)
from da4ad.io.errors import InputError
from da4ad.io.geodesy import Datum, enu_to_geodetic, geodetic_to_enu
from da4ad.io.poses import PoseTrack
from da4ad.io.records import GnssFix

TRUE = Datum(48.137154, 11.576124, 519.0)


def _route(n: int, rng: np.random.Generator, length_m: float = 600.0) -> np.ndarray:
    """A curving route of n points in the map frame (m), a few km from nothing in particular."""
    s = np.linspace(0.0, length_m, n)
    return np.column_stack([s * np.cos(s / 300.0) + 150.0, 200.0 * np.sin(s / 250.0) - 80.0,
                            2.0 * np.sin(s / 50.0) + rng.normal(0, 0.01, n)])


def _fixes_of(positions: np.ndarray, datum: Datum, sigma: np.ndarray, rng: np.random.Generator):
    noisy = positions + rng.normal(0.0, 1.0, positions.shape) * sigma
    return enu_to_geodetic(noisy, datum)


def test_exact_recovery_without_noise():
    rng = np.random.default_rng(0)
    p = _route(40, rng, 3000.0)  # km scale: the tangent planes differ, the iteration takes that out
    lat, lon, alt = enu_to_geodetic(p, TRUE)
    est = estimate_datum(lat, lon, alt, p)
    err = geodetic_to_enu(est.datum.lat0, est.datum.lon0, est.datum.h0, TRUE)
    assert np.linalg.norm(err) < 1e-5
    assert est.rms_m < 1e-5 and abs(est.yaw_deg) < 1e-6 and est.fixes == 40 and est.warnings() == []


def test_recovery_with_noise_within_a_few_cm():
    rng = np.random.default_rng(1)
    p = _route(400, rng)
    sigma = np.array([0.3, 0.3, 0.6])
    lat, lon, alt = _fixes_of(p, TRUE, sigma, rng)
    cov = np.tile(np.diag(sigma ** 2), (len(p), 1, 1))
    est = estimate_datum(lat, lon, alt, p, cov)
    err = geodetic_to_enu(est.datum.lat0, est.datum.lon0, est.datum.h0, TRUE)
    assert np.linalg.norm(err[:2]) < 0.05 and abs(err[2]) < 0.15
    assert est.expected_rms_m == pytest.approx(0.3 * np.sqrt(2), rel=1e-9)
    assert 0.8 < est.rms_m / est.expected_rms_m < 1.2
    assert est.warnings() == []  # yaw within its noise, residuals as the covariance says


def test_inverse_variance_weights_discount_bad_fixes():
    rng = np.random.default_rng(2)
    p = _route(200, rng)
    sigma = np.where(np.arange(200)[:, None] % 4 == 0, 5.0, 0.1) * np.ones((1, 3))
    noisy = p + rng.normal(0.0, 1.0, p.shape) * sigma
    lat, lon, alt = enu_to_geodetic(noisy, TRUE)
    cov = np.array([np.diag(s ** 2) for s in sigma])
    weighted = estimate_datum(lat, lon, alt, p, cov)
    err = geodetic_to_enu(weighted.datum.lat0, weighted.datum.lon0, weighted.datum.h0, TRUE)
    assert np.linalg.norm(err) < 0.05


def test_a_rotated_frame_warns_and_too_few_fixes_fail():
    rng = np.random.default_rng(3)
    p = _route(100, rng, 200.0)
    R = Rotation.from_euler("z", 2.0, degrees=True)  # the map frame 2 deg off ENU
    lat, lon, alt = _fixes_of(R.apply(p - p.mean(axis=0)) + p.mean(axis=0), TRUE, np.full(3, 0.2), rng)
    est = estimate_datum(lat, lon, alt, p, np.tile(np.eye(3) * 0.04, (100, 1, 1)))
    assert est.yaw_deg == pytest.approx(2.0, abs=0.1)
    assert any("rotated +2.0" in w for w in est.warnings())
    assert any("RMS from the poses" in w for w in est.warnings())
    with pytest.raises(InputError, match="4 usable GNSS fixes.*at least 5"):
        estimate_datum(lat[:4], lon[:4], alt[:4], p[:4])
    nan = lat.copy()
    nan[4:] = np.nan
    with pytest.raises(InputError, match="4 usable GNSS fixes"):  # non-finite fixes left out
        estimate_datum(nan, lon, alt, p)


def test_unusable_residuals_are_an_error():
    rng = np.random.default_rng(4)
    p = _route(50, rng)
    lat, lon, alt = enu_to_geodetic(p[::-1].copy(), TRUE)  # fixes against the wrong poses
    with pytest.raises(InputError, match="RMS from the poses.*no datum places them"):
        estimate_datum(lat, lon, alt, p, what="m.mcap")


def test_datum_from_track_interpolates_and_adds_the_lever_arm():
    rng = np.random.default_rng(5)
    t = np.arange(0, 20_000_000_000, 100_000_000, dtype=np.int64)  # 20 s at 10 Hz
    p = np.column_stack([10.0 * t / 1e9, 0.2 * (t / 1e9) ** 2, np.zeros(len(t))])
    yaw = np.arctan2(0.4 * t / 1e9, 10.0)
    track = PoseTrack(t, p, Rotation.from_euler("z", yaw[:, None]).as_quat())
    lever = np.array([0.5, -0.2, 1.5])
    fix_t = np.arange(50_000_000, 19_000_000_000, 1_000_000_000, dtype=np.int64)  # between poses
    pos, rot = track.interpolate(fix_t)
    lat, lon, alt = enu_to_geodetic(pos + rot.apply(lever), TRUE)
    fixes = [GnssFix(int(s), np.full(3, np.nan), np.eye(3) * 0.01, float(a), float(b), float(c), 0)
             for s, a, b, c in zip(fix_t, lat, lon, alt)]
    fixes.insert(3, GnssFix(int(fix_t[2]) + 1, np.full(3, np.nan), np.eye(3), 1.0, 2.0, 3.0, -1))  # no fix
    fixes.append(GnssFix(30_000_000_000, np.full(3, np.nan), np.eye(3), 1.0, 2.0, 3.0, 0))  # past the poses
    est = datum_from_track(fixes, track, lever, "m.mcap")
    assert est.fixes == len(fix_t)
    assert np.linalg.norm(geodetic_to_enu(est.datum.lat0, est.datum.lon0, est.datum.h0, TRUE)) < 1e-4
    without = datum_from_track(fixes, track, None, "m.mcap")  # the lever arm left out: h off by it
    assert without.datum.h0 - TRUE.h0 == pytest.approx(1.5, abs=0.01)
    with pytest.raises(InputError, match="m.mcap: 2 GNSS fixes .*gnss.datum"):
        datum_from_track(fixes[:2], track, lever, "m.mcap")
    assert first_valid_fix([object(), fixes[3], fixes[0]]) is fixes[0]


def test_the_order_of_the_sources(caplog):
    other = Datum(48.0, 11.0, 500.0)
    far = Datum(48.001, 11.0, 500.0)
    in_map = DatumChoice(far, "estimated", "")
    fix = GnssFix(1, np.full(3, np.nan), np.eye(3), 47.5, 10.5, 400.0, 0)
    calls: list[int] = []

    def first() -> GnssFix:
        calls.append(1)
        return fix

    with caplog.at_level(logging.WARNING):
        c = resolve_datum("a.mcap", log_datum=TRUE, profile_datum=other, map_datum=in_map, map_name="m.db",
                          first_fix=first)
    assert (c.datum, c.source) == (TRUE, "log") and "the log's datum is" in caplog.text
    c = resolve_datum("a.mcap", log_datum=None, profile_datum=other, map_datum=in_map, first_fix=first)
    assert (c.datum, c.source) == (other, "profile")
    c = resolve_datum("a.mcap", log_datum=None, map_datum=in_map, map_name="m.db", first_fix=first)
    assert (c.datum, c.source) == (far, "map") and "estimated by build-map" in c.note and not calls
    c = resolve_datum("a.mcap", log_datum=None, first_fix=first)
    assert c.source == "first_fix" and c.local and c.datum == Datum(47.5, 10.5, 400.0) and "local ENU" in c.note
    c = resolve_datum("a.mcap", log_datum=None, first_fix=lambda: None)
    assert (c.datum, c.source) == (None, "none") and "NaN" in c.note
    assert resolve_datum("a.mcap", log_datum=None).source == "none"  # with a map: never the first fix
    back = DatumChoice.from_dict(DatumChoice(far, "estimated", "n").as_dict(), "m.db")
    assert (back.datum, back.source) == (far, "estimated")
    with pytest.raises(InputError, match="m.db: meta datum"):
        DatumChoice.from_dict({"lat": "x"}, "m.db")
