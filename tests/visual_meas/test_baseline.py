"""The SIFT + PnP baseline on rendered data: map features with LiDAR 3-D stored in the map file,
a known prior offset recovered on the mapping image itself and on another trial's image, the
covariance, and its N/A reasons."""

from __future__ import annotations

import math

import numpy as np
import pytest

from da4ad.io.errors import MapError
from da4ad.io.records import CameraFrame
from da4ad.visual_meas.baseline import SiftBaseline
from da4ad.visual_meas.dataset import offset_transform
from da4ad.visual_meas.frames import posed_frames
from da4ad.visual_meas.geometry import project_world_points
from da4ad.visual_meas.mapdb import MapDB

TRUTH = np.array([0.45, -0.3, math.radians(1.2)])


@pytest.fixture(scope="module")
def sift(sim_map) -> SiftBaseline:
    return SiftBaseline.load(sim_map)


@pytest.fixture(scope="module")
def frames(sim_data) -> dict[str, list]:
    return {"map": list(posed_frames(sim_data / "00_map_noon.mcap", ["front"], spacing_m=2.0, with_lidar=True)),
            "online": list(posed_frames(sim_data / "01_afternoon.mcap", ["front"], spacing_m=2.0))}


def _prior(T_true: np.ndarray, truth: np.ndarray = TRUTH) -> np.ndarray:
    return T_true @ np.linalg.inv(offset_transform(truth))


def test_map_features_have_lidar_3d(sift, sim_map) -> None:
    with MapDB.open(sim_map) as db:
        assert len(sift.frames) == len(db)
        for f in sift.frames[:3]:
            mf = db.frame(f.frame_id)
            np.testing.assert_allclose(f.position, mf.T_world_body[:3, 3])
            assert f.descriptors.shape == (len(f.points_world), 128) and f.descriptors.dtype == np.uint8
            assert len(f.points_world) > 30
            # every feature's 3-D point is a LiDAR point the map camera saw: in front, in the image
            _, depth, ok = project_world_points(f.points_world.astype(float), mf.T_world_body, mf.cameras[0])
            assert ok.all() and np.all(depth > 0.5)


def test_recovers_offset_on_the_mapping_image(sift, frames) -> None:
    pf = frames["map"][1]
    m = sift.localize(pf.camera_frames(), _prior(pf.T_world_body))
    assert m.available, m.reason
    err = m.offset - TRUTH
    assert np.hypot(err[0], err[1]) < 0.08 and abs(math.degrees(err[2])) < 0.2
    assert m.covariance.shape == (3, 3) and np.all(np.linalg.eigvalsh(m.covariance) > 0)
    assert m.timings["total_ms"] > 0


def test_recovers_offset_on_another_trial(sift, frames) -> None:
    # another condition and lane: SIFT finds fewer good matches and sometimes a wrong consistent
    # set (repeated facades), so the bound is on the typical frame, not on every one
    errs = []
    for pf in frames["online"][:4]:
        m = sift.localize(pf.camera_frames(), _prior(pf.T_world_body))
        if m.available:
            e = m.offset - TRUTH
            errs.append(np.hypot(e[0], e[1]))
    assert len(errs) >= 2 and float(np.median(errs)) < 0.5, errs


def test_not_available(sift, frames) -> None:
    pf = frames["online"][0]
    far = pf.T_world_body.copy()
    far[0, 3] += 500.0
    m = sift.localize(pf.camera_frames(), far)
    assert not m.available and "no map frame" in m.reason and np.all(np.isinf(m.covariance))
    blank = CameraFrame(pf.stamp_ns, "front", np.full_like(pf.images["front"], 100), pf.cameras["front"])
    m = sift.localize([blank], pf.T_world_body)
    assert not m.available and "too few inliers" in m.reason


def test_load_errors(tmp_path) -> None:
    with pytest.raises(MapError, match="no such map"):
        SiftBaseline.load(tmp_path / "missing.db")
    (tmp_path / "x.db").write_bytes(b"")
    with pytest.raises(MapError, match="no SIFT baseline table"):
        SiftBaseline.load(tmp_path / "x.db")
    with pytest.raises(ValueError, match="unknown baseline option"):
        SiftBaseline({"nfeat": 3})
