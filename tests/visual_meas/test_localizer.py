"""Localizer: N/A reasons (blank image, saturated image, no map frame near the prior, too few
keypoints), the measurement's shape and covariance, calibration (NEES of Gaussian samples), and
the shipped weights on a held-out simulated clip."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import chi2

from da4ad.io.errors import ConfigError, InputError
from da4ad.io.records import CameraFrame
from da4ad.visual_meas.calibration import calibrate, fit_factor, nees, nees_report, over_limits, rescale
from da4ad.visual_meas.config import DEFAULT_NA_MAX_STD, LocalizerConfig
from da4ad.visual_meas.localizer import Localizer, image_problem
from da4ad.visual_meas.mapdb import MapDB, MapKeypoints
from da4ad.visual_meas.network import load_network, read_tensors
from vm_sim import fresh_weights
from vm_synthetic import camera, pose, scene_points, unit_descriptors


@pytest.fixture(scope="module")
def synthetic_map(tmp_path_factory: pytest.TempPathFactory):
    """A two-frame map (frames 100 m apart) with random keypoints in front of a camera, and
    untrained weights."""
    d = tmp_path_factory.mktemp("loc")
    rng = np.random.default_rng(3)
    cam = camera()
    path = d / "map.db"
    poses = [pose(10.0, 5.0, 0.0, 0.3), pose(110.0, 5.0, 0.0, 0.3)]
    with MapDB.create(path) as db:
        for T in poses:
            kps = {s: MapKeypoints(scene_points(T, 64, rng), unit_descriptors(64, rng),
                                   rng.uniform(0.2, 1.0, 64).astype(np.float32)) for s in (2, 4, 8)}
            db.add_frame(0, T, [cam], kps)
    weights = fresh_weights(d / "w.safetensors", calibration_factor=2.0)
    return path, weights, cam, poses


def _textured(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 255, (24, 48, 3)).astype(np.uint8)
    return np.kron(img, np.ones((8, 8, 1), np.uint8))  # 192 x 384 blocks


def test_measurement_fields_and_calibrated_covariance(synthetic_map) -> None:
    path, weights, cam, poses = synthetic_map
    with Localizer(path, weights, LocalizerConfig(na_max_std=[])) as loc:
        assert loc.calibration_factor == 2.0  # from the weights' JSON
        m = loc.localize([CameraFrame(5, "front", _textured(), cam)], poses[0])
    assert m.available and m.reason == "" and m.stamp_ns == 5 and m.cameras == ("front",)
    assert m.offset.shape == (3,) and m.covariance.shape == (3, 3)
    np.testing.assert_allclose(m.prior, [10.0, 5.0, 0.3], atol=1e-12)
    # calibrated = factor * (volume covariance + quantization floor), symmetric positive definite
    floor = loc.floor
    np.testing.assert_allclose(m.covariance, 2.0 * (m.marginals["covariance_raw"] + np.diag(floor)), rtol=1e-12)
    assert np.all(np.linalg.eigvalsh(m.covariance) > 0)
    np.testing.assert_allclose(m.marginals["variance"], np.diag(m.covariance), rtol=1e-5, atol=1e-12)
    for ax in ("x", "y", "yaw"):
        p, g = m.marginals[ax], m.marginals[ax + "_grid"]
        assert p.shape == g.shape == (11,) and p.sum() == pytest.approx(1.0, abs=1e-5)
    assert m.marginals["std_levels"].shape == m.marginals["offset_levels"].shape == (3, 3)
    np.testing.assert_allclose(m.marginals["offset_levels"][-1, :2], m.offset[:2], atol=1e-6)  # final level
    for k in ("map_query_ms", "lfe_ms", "match_ms", "total_ms"):
        assert m.timings[k] >= 0.0
    assert m.timings["total_ms"] >= m.timings["lfe_ms"] + m.timings["match_ms"]


def test_na_blank_and_saturated_image(synthetic_map) -> None:
    path, weights, cam, poses = synthetic_map
    with Localizer(path, weights) as loc:
        blank = loc.localize([CameraFrame(0, "front", np.full((192, 384, 3), 90, np.uint8), cam)], poses[0])
        white = np.full((192, 384, 3), 255, np.uint8)
        white[:5] = 0  # a little structure: not constant, but saturated
        sat = loc.localize([CameraFrame(0, "front", white, cam)], poses[0])
    assert not blank.available and "nearly constant" in blank.reason
    assert not sat.available and "saturated" in sat.reason
    assert np.all(np.isinf(blank.covariance))
    assert image_problem(_textured(), 3.0, 0.95) == ""


def test_na_no_map_frame_near(synthetic_map) -> None:
    path, weights, cam, poses = synthetic_map
    with Localizer(path, weights, LocalizerConfig(max_map_distance_m=10.0)) as loc:
        far = loc.localize([CameraFrame(0, "front", _textured(), cam)], pose(60.0, 5.0, 0.0, 0.3))
        # near in position but facing the other way: no map frame looks that way
        back = loc.localize([CameraFrame(0, "front", _textured(), cam)], pose(10.0, 5.0, 0.0, 0.3 + math.pi))
    assert not far.available and "no map frame within 10 m" in far.reason
    assert not back.available and "no map frame" in back.reason


def test_na_too_few_keypoints(synthetic_map) -> None:
    path, weights, cam, poses = synthetic_map
    # the prior 8 m ahead and turned 100 deg left: the map keypoints lie behind or beside the camera
    T = poses[0].copy()
    T = T @ pose(3.0, 0.0, 0.0, math.radians(100.0))
    with Localizer(path, weights, LocalizerConfig(max_map_yaw_diff_deg=180.0)) as loc:
        m = loc.localize([CameraFrame(0, "front", _textured(), cam)], T)
    assert not m.available and "too few map keypoints" in m.reason


def test_na_variance_threshold(synthetic_map) -> None:
    path, weights, cam, poses = synthetic_map
    tight = LocalizerConfig(na_max_std=[{"x_m": 1e-6, "y_m": 1e-6, "yaw_deg": 1e-6}])
    with Localizer(path, weights, tight) as loc:
        m = loc.localize([CameraFrame(0, "front", _textured(), cam)], poses[0])
    assert not m.available and "variance over the limit at level 0" in m.reason
    assert np.all(np.isfinite(m.covariance))  # the measurement still says what it saw


def test_bad_inputs(synthetic_map, tmp_path) -> None:
    path, weights, cam, poses = synthetic_map
    with Localizer(path, weights) as loc:
        with pytest.raises(InputError, match="prior"):
            loc.localize([CameraFrame(0, "front", _textured(), cam)], np.eye(3))
        with pytest.raises(InputError, match="no camera frame"):
            loc.localize([], poses[0])
    with pytest.raises(ConfigError, match="lfe_precision"):
        Localizer(path, weights, {"lfe_precision": "float16"})
    bad = tmp_path / "evil.safetensors"
    bad.write_bytes(b"\x80\x04\x95 a pickle that would run code")
    with pytest.raises(InputError, match="not a safetensors"):
        load_network(bad)
    with pytest.raises(InputError, match="not found"):
        read_tensors(tmp_path / "missing.safetensors")


# ---- calibration ---------------------------------------------------------------------------------

def _gaussian_samples(n: int, scale: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Errors drawn from N(0, S_i) with random SPD S_i; returns (errors, S_i / scale): covariances
    that are `scale` times too small."""
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, 3, 3)) * np.array([0.05, 0.03, 0.002])[None, :, None]
    S = A @ np.swapaxes(A, 1, 2) + np.diag([1e-4, 1e-4, 1e-7])[None]
    L = np.linalg.cholesky(S)
    e = (L @ rng.normal(size=(n, 3, 1)))[..., 0]
    return e, S / scale


@pytest.mark.parametrize("method", ["mean", "median", "quantile"])
def test_calibration_factor_on_gaussian_samples(method: str) -> None:
    e, P = _gaussian_samples(4000, 4.0, 1)
    cal = calibrate(e, P, method)
    assert cal.factor == pytest.approx(4.0, rel=0.08)
    assert cal.before.mean == pytest.approx(12.0, rel=0.1) and not cal.before.consistent
    assert cal.after.mean == pytest.approx(3.0, rel=0.08)
    assert abs(cal.after.inside_95_pct - 95.0) < 2.0 and abs(cal.after.below_gate_pct - 95.0) < 2.0
    # on fresh held-out samples of the same process, the fitted factor gives NEES ~ chi2(3)
    e2, P2 = _gaussian_samples(2000, 4.0, 2)
    rep = nees_report(nees(e2, cal.factor * P2))
    assert rep.mean == pytest.approx(3.0, rel=0.1) and abs(rep.inside_95_pct - 95.0) < 2.5


def test_spread_calibration_recovers_a_power_law_and_is_consistent_held_out() -> None:
    """Errors whose true covariance is k0 (s / s_ref)^b0 times the claimed one (the claimed
    spread too compressed, as our network's): the fit recovers k0 and b0, the calibrated NEES
    is chi2(3) on fresh samples, and a single factor is not."""
    def draw(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
        rng = np.random.default_rng(seed)
        scale = np.exp(rng.uniform(-0.6, 0.6, n))  # claimed spreads over a factor 3.3
        base = np.diag([0.06 ** 2, 0.05 ** 2, 0.002 ** 2])
        P = base[None] * (scale ** 2)[:, None, None]
        true = P * (2.0 * scale ** 3.0)[:, None, None]  # k0 = 2 at the reference, b0 = 3
        e = (np.linalg.cholesky(true) @ rng.normal(size=(n, 3, 1)))[..., 0]
        return e, P

    e, P = draw(6000, 5)
    cal = calibrate(e, P, "spread")
    ref = float(np.exp(np.mean(np.log([0.06, 0.05, 0.002]))))  # the spread at scale 1
    assert cal.spread is not None and cal.spread.slope == pytest.approx(3.0, abs=0.15)
    k_at_scale_1 = cal.factor * (ref / cal.spread.reference) ** cal.spread.slope
    assert k_at_scale_1 == pytest.approx(2.0, rel=0.1)
    assert cal.after.mean == pytest.approx(3.0, abs=1e-6)  # the likelihood fit's stationarity
    e2, P2 = draw(3000, 6)
    rep = nees_report(nees(e2, cal.factors(P2)[:, None, None] * P2))
    assert rep.consistent and abs(rep.inside_95_pct - 95.0) < 2.0
    flat = calibrate(e, P, "mean")
    flat_rep = nees_report(nees(e2, flat.factor * P2))
    assert abs(flat_rep.inside_95_pct - 95.0) > 10.0  # one factor cannot cover both ends
    # outside the fitted range the ratio is clipped: no extrapolation
    huge = P2[:1] * 1e6
    assert cal.factors(huge)[0] == pytest.approx(cal.factor * cal.spread.high ** cal.spread.slope)
    d = cal.as_dict()
    assert d["method"] == "spread" and set(d["spread"]) == {"slope", "reference", "low", "high"}

    # frames never trained on: the same shape, errors 2.5x the variance (the generalization gap);
    # rescale keeps the fitted shape and finds the new factor from 800 of them
    def unseen(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
        e_u, P_u = draw(n, seed)
        return e_u * np.sqrt(2.5), P_u

    e3, P3 = unseen(800, 7)
    re = rescale(e3, P3, cal.spread)
    assert re.spread == cal.spread and re.factor == pytest.approx(2.5 * cal.factor, rel=0.12)
    assert re.after.mean == pytest.approx(3.0, abs=1e-9)
    e4, P4 = unseen(3000, 8)
    rep = nees_report(nees(e4, re.factors(P4)[:, None, None] * P4))
    assert rep.mean == pytest.approx(3.0, rel=0.1) and abs(rep.inside_95_pct - 95.0) < 2.5
    assert nees_report(nees(e4, cal.factors(P4)[:, None, None] * P4)).mean > 6.0  # the old factor


def test_nees_matches_definition_and_bounds() -> None:
    e, P = _gaussian_samples(50, 1.0, 3)
    ref = np.array([ei @ np.linalg.solve(Pi, ei) for ei, Pi in zip(e, P)])
    np.testing.assert_allclose(nees(e, P), ref, rtol=1e-10)
    rep = nees_report(ref)
    lo, hi = rep.anees_bounds  # Bar-Shalom: M = 50, n = 3 -> [2.36, 3.72]
    assert lo == pytest.approx(2.36, abs=0.01) and hi == pytest.approx(3.72, abs=0.01)
    assert rep.sample_bounds[0] == pytest.approx(chi2.ppf(0.025, 3)) and rep.sample_bounds[1] == pytest.approx(9.348, abs=1e-3)
    with pytest.raises(InputError, match="positive definite"):
        nees(e[:1], -P[:1])
    with pytest.raises(ValueError, match="not one of"):
        fit_factor(e, P, "max")


# ---- the shipped weights on a held-out clip ---------------------------------------------------------

@pytest.fixture(scope="module")
def held_out_frames():
    """Map inputs and online frames rendered on the held-out segment (85 % of the route)."""
    from vm_sim import held_out_clip

    return held_out_clip()


@pytest.fixture(scope="module", params=["da4ad_default", "da4ad_two_towns"])
def held_out(request, held_out_frames, tmp_path_factory: pytest.TempPathFactory):
    """(map built with one of the shipped weights, online frames, those weights)."""
    from da4ad.visual_meas.network import WEIGHTS_DIR, load_network
    from da4ad.visual_meas.config import MappingConfig
    from da4ad.visual_meas.mapping import write_map

    maps, online = held_out_frames
    weights = WEIGHTS_DIR / f"{request.param}.safetensors"
    lfe, _, _ = load_network(weights)
    path = write_map(maps, MappingConfig(spacing_m=3.0, sift=False), tmp_path_factory.mktemp("held") / "map.db",
                     lfe, progress=False)
    return path, online, weights


OFFSETS = [(0.6, -0.4, math.radians(0.8)), (-0.5, 0.3, math.radians(-0.6)), (0.3, 0.5, math.radians(0.4))]


def test_shipped_weights_localize_a_held_out_clip(held_out) -> None:
    from da4ad.visual_meas.dataset import offset_transform
    from da4ad.visual_meas.network import default_weights_path

    path, online, weights = held_out
    errs = []
    loc = Localizer.from_package(path) if weights == default_weights_path() else Localizer(path, weights)
    f32 = Localizer(path, weights, {"lfe_precision": "float32"})
    bf16 = Localizer(path, weights, {"lfe_precision": "bfloat16"})
    with loc, f32, bf16:
        assert loc.calibration_factor > 0 and loc.weights_info["held_out"]["held_out_fraction"] == 0.3
        for pf, truth in zip(online, OFFSETS):
            truth = np.array(truth)
            prior = pf.T_world_body @ np.linalg.inv(offset_transform(truth))
            m = loc.localize(pf.camera_frames(), prior)
            assert m.available, m.reason
            e = m.offset - truth
            errs.append((math.hypot(e[0], e[1]), abs(math.degrees(e[2]))))
            # the LFE in bfloat16 gives the same answer as in float32 to well inside a fine cell
            # (0.03 m, 0.06 deg; on this clip at most 0.4 mm and 0.001 deg, measured; held-out
            # frames: median 0.4 mm, 99th percentile 8 mm, README)
            ma, mb = f32.localize(pf.camera_frames(), prior), bf16.localize(pf.camera_frames(), prior)
            assert ma.available and mb.available, (ma.reason, mb.reason)
            d = mb.offset - ma.offset
            assert math.hypot(d[0], d[1]) < 0.01 and abs(math.degrees(d[2])) < 0.02, d
    errs = np.array(errs)
    # loose bounds (measured: about 0.01 m and 0.03 deg): the prior errs by 0.5-0.7 m and
    # 0.4-0.8 deg, and the network must remove nearly all of it
    assert np.all(errs[:, 0] < 0.1) and np.all(errs[:, 1] < 0.25), errs


def test_over_limits_per_level_and_axis() -> None:
    stds = np.array([[[0.5, 0.7, 0.01], [0.1, 0.3, 0.01], [9.0, 9.0, 9.0]],
                     [[0.5, 0.5, 0.01], [0.1, 0.1, 0.01], [9.0, 9.0, 9.0]]])  # (2 frames, 3 levels, 3)
    limits = [np.array([0.8, 0.6, np.inf]), np.array([0.24, 0.24, np.inf])]  # the finest level unchecked
    over = over_limits(stds, limits)
    assert over.shape == (2, 2, 3)
    assert over[0].tolist() == [[False, True, False], [False, True, False]]
    assert not over[1].any()
    assert over_limits(stds[0], limits).tolist() == over[0].tolist()  # one frame
    assert over_limits(stds, []).shape == (2, 0, 3)
    nan = stds.copy()
    nan[1, 1, 0] = np.nan
    assert over_limits(nan, limits)[1].tolist() == [[False, False, False], [True, False, False]]
    with pytest.raises(ValueError, match="2 level limits for 1 cascade levels"):
        over_limits(stds[:, :1], limits)


def test_strict_preset_adds_only_the_middle_level_check() -> None:
    from da4ad.replay_config import preset_path
    from da4ad.visual_meas.config import load_localizer_config
    base = load_localizer_config()
    strict = load_localizer_config(preset_path("visual_meas", "localizer_strict"))
    assert base.na_max_std is None and len(strict.na_max_std) == 2  # the default: the weights' limits
    assert strict.na_max_std[0] == DEFAULT_NA_MAX_STD[0]
    assert strict.na_max_std[1].values()[:2] == (0.24, 0.24)
    assert strict.model_dump(exclude={"na_max_std"}) == base.model_dump(exclude={"na_max_std"})


def test_na_limits_from_config_weights_or_default(synthetic_map, tmp_path) -> None:
    """The N/A limits: an explicit config list wins; null takes the weights' JSON
    (calibration.na_max_std, chosen by da4ad calibrate); without one, DEFAULT_NA_MAX_STD; a
    malformed JSON entry is a one-line InputError."""
    from da4ad.visual_meas.network import write_sidecar
    path = synthetic_map[0]
    weights = fresh_weights(tmp_path / "w.safetensors", calibration_factor=1.0)
    with Localizer(path, weights) as loc:
        assert loc.na_source == "default" and loc.na_limits == list(DEFAULT_NA_MAX_STD)
    write_sidecar(weights, {"calibration": {"factor": 1.0, "na_max_std": [
        {"x_m": None, "y_m": None, "yaw_deg": None}, {"x_m": 0.26, "y_m": 0.26, "yaw_deg": 0.5}]}})
    with Localizer(path, weights) as loc:
        assert loc.na_source == "weights" and len(loc.na_limits) == 2
        assert loc.na_limits[0].values() == (math.inf,) * 3
        assert loc.na_limits[1].values() == pytest.approx((0.26, 0.26, math.radians(0.5)))
    with Localizer(path, weights, {"na_max_std": [{"x_m": 0.5}]}) as loc:
        assert loc.na_source == "config" and loc.na_limits[0].values()[0] == 0.5
    write_sidecar(weights, {"calibration": {"factor": 1.0, "na_max_std": [{"x_m": -1.0}]}})
    with pytest.raises(InputError, match="calibration.na_max_std"):
        Localizer(path, weights)
