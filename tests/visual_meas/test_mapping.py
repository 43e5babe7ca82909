"""build-map: the LiDAR z-buffer, and a map built from a simulated clip (frames, keypoints whose
world points are visible LiDAR points reprojecting onto their pixels, descriptors as the LFE
samples them, the SIFT table, the size report, skipping work already done)."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

from da4ad.io.errors import InputError, MapError
from da4ad.visual_meas.baseline import SiftBaseline
from da4ad.visual_meas.frames import posed_frames
from da4ad.visual_meas.geometry import project_world_points
from da4ad.visual_meas.network import images_to_tensor, load_network
from da4ad.visual_meas.mapdb import MapDB
from da4ad.visual_meas.config import MappingConfig, VisibilityConfig
from da4ad.visual_meas.mapping import main, read_report, sample_features, visible_lidar_points
from vm_synthetic import camera, pose


def _body_to_world(T: np.ndarray, pb: np.ndarray) -> np.ndarray:
    return pb @ T[:3, :3].T + T[:3, 3]


def test_zbuffer_drops_points_behind_an_occluder() -> None:
    cam = camera(t_body=(1.5, 0.0, 1.4))
    T = pose(50.0, 20.0, 0.3, 0.4)
    # a wall 20 m ahead sampled densely, and a pole 6 m ahead in front of its middle; the LiDAR,
    # mounted elsewhere, saw the wall behind the pole too
    yy, zz = np.meshgrid(np.arange(-6.0, 6.0, 0.05), np.arange(-1.0, 4.0, 0.1))
    wall = np.column_stack([np.full(yy.size, 21.5), yy.ravel(), zz.ravel()])
    pz = np.arange(-1.0, 4.0, 0.1)
    py = np.arange(-0.3, 0.3, 0.03)
    PY, PZ = np.meshgrid(py, pz)
    pole = np.column_stack([np.full(PY.size, 7.5), PY.ravel(), PZ.ravel()])
    pts = _body_to_world(T, np.concatenate([wall, pole]))
    uv, kept, depth = visible_lidar_points(pts, T, cam)
    is_wall = depth > 10.0
    # the pole's image footprint: its projected columns (plus the z-buffer's window)
    pole_uv, _, _ = project_world_points(_body_to_world(T, pole), T, cam)
    u_lo, u_hi = pole_uv[:, 0].min(), pole_uv[:, 0].max()
    v_lo, v_hi = pole_uv[:, 1].min(), pole_uv[:, 1].max()
    inside = (uv[:, 0] > u_lo + 1) & (uv[:, 0] < u_hi - 1) & (uv[:, 1] > v_lo + 1) & (uv[:, 1] < v_hi - 1)
    assert not np.any(is_wall & inside), "wall points behind the pole survived"
    assert np.any(~is_wall & inside), "the pole itself must stay"
    # every pixel of the wall well away from the pole keeps a wall point
    all_uv, _, ok = project_world_points(_body_to_world(T, wall), T, cam)
    far_cols = ok & ((all_uv[:, 0] < u_lo - 12) | (all_uv[:, 0] > u_hi + 12))
    wall_pixels = {tuple(p) for p in np.floor(all_uv[far_cols] + 0.5).astype(int)}
    kept_pixels = {tuple(p) for p in np.floor(uv[is_wall] + 0.5).astype(int)}
    assert len(wall_pixels) > 3000 and wall_pixels <= kept_pixels
    # every survivor is a projected input point and is unique per pixel
    pix = np.floor(uv + 0.5).astype(int)
    assert len(np.unique(pix, axis=0)) == len(pix)
    uv2, d2, ok2 = project_world_points(kept, T, cam)
    assert ok2.all() and np.allclose(uv2, uv) and np.allclose(d2, depth)


def test_zbuffer_edges() -> None:
    cam = camera()
    T = pose(0.0, 0.0, 0.0, 0.0)
    uv, pw, d = visible_lidar_points(np.zeros((0, 3)), T, cam)
    assert uv.shape == (0, 2) and pw.shape == (0, 3) and d.shape == (0,)
    behind = _body_to_world(T, np.array([[-5.0, 0.0, 1.0], [0.2, 0.0, 1.4], [200.0, 0.0, 1.0]]))
    assert len(visible_lidar_points(behind, T, cam, VisibilityConfig(max_depth_m=80.0))[0]) == 0
    with pytest.raises(InputError, match=r"\(N, 3\)"):
        visible_lidar_points(np.zeros((4, 2)), T, cam)


# ---- a map of a simulated clip --------------------------------------------------------------------

@pytest.fixture(scope="module")
def built_map(sim_data, sim_map):
    """The session map (conftest.sim_map) with the settings it was built with."""
    conf = MappingConfig(spacing_m=1.0, keypoints_per_scale=32, num_candidates=512, sift_features=300)
    return sim_map, conf, sim_data / "00_map_noon.mcap"


def test_map_round_trip(built_map, fresh_weights_file) -> None:
    out, conf, log = built_map
    lfe, _, _ = load_network(fresh_weights_file)
    frames = list(posed_frames(log, ["front"], spacing_m=conf.spacing_m, with_lidar=True))
    with MapDB.open(out) as db:
        ids = db.frame_ids()
        assert len(ids) == len(frames) >= 3
        for fid, pf in zip(ids, frames):
            mf = db.frame(fid)
            np.testing.assert_allclose(mf.T_world_body, pf.T_world_body, atol=1e-9)
            cam = mf.cameras[0]
            assert cam.name == "front" and cam.width == 384
            uv_vis, pw_vis, _ = visible_lidar_points(pf.lidar_world, pf.T_world_body, cam, conf.visibility)
            with torch.inference_mode():
                out_lfe = lfe(images_to_tensor([pf.images["front"]]))
            for s in (2, 4, 8):
                kp = mf.keypoints[s]
                assert len(kp) == conf.keypoints_per_scale
                # world points are visible LiDAR points (float32 storage relative to the frame)
                d = np.linalg.norm(kp.points_world[:, None] - pw_vis[None], axis=2)
                j = d.argmin(1)
                assert d.min(1).max() < 1e-3
                # ...and reproject onto those points' pixels
                uv, _, ok = project_world_points(kp.points_world, mf.T_world_body, cam)
                assert ok.all() and np.abs(uv - uv_vis[j]).max() < 0.05
                # descriptors and weights: the LFE's maps sampled there (float16 storage)
                des, w = sample_features(out_lfe, s, torch.as_tensor(uv_vis[j], dtype=torch.float32)[None], 384, 192)
                np.testing.assert_allclose(kp.descriptors, des[0].numpy(), atol=3e-3)
                np.testing.assert_allclose(kp.weights, w[0].numpy(), atol=2e-3)
                # WFPS spreads keypoints: no two picks on one pixel
                assert len(np.unique(np.round(uv_vis[j]), axis=0)) == len(j)
        # the nearest-frame query finds each frame at its own pose
        T = frames[1].T_world_body
        hit = db.nearest_frames(T[0, 3], T[1, 3], k=1)
        assert hit and hit[0].id == ids[1] and hit[0].distance_m < 1e-6
        assert db.meta["complete"] is True and db.meta["config"]["keypoints"] == "wfps"
    sift = SiftBaseline.load(out)
    assert len(sift.frames) == len(ids) and sum(len(f.points_world) for f in sift.frames) > 50


def test_map_report_and_skip(built_map, fresh_weights_file) -> None:
    out, conf, log = built_map
    rep = read_report(out)
    assert rep.frames >= 3 and rep.route_length_m > 2.0
    assert 0 < rep.bytes_da4ad < rep.bytes_total and rep.bytes_sift > 0
    assert rep.mb_per_km_da4ad == pytest.approx(rep.bytes_da4ad / 1e6 / (rep.route_length_m / 1e3))
    assert "MB/km" in rep.text()
    before = os.stat(out).st_mtime_ns
    main(conf, log, out, fresh_weights_file, progress=False)  # same settings: kept
    assert os.stat(out).st_mtime_ns == before
    out.with_name("other.db").write_bytes(b"not a map")
    with pytest.raises(MapError, match="not a DA4AD map"):
        main(conf, log, out.with_name("other.db"), fresh_weights_file, progress=False)
    with pytest.raises(InputError, match="not found"):
        main(conf, log.with_name("missing.mcap"), out, fresh_weights_file, progress=False)


def test_localizer_refuses_a_map_built_with_other_weights(sim_map, fresh_weights_file, tmp_path) -> None:
    """The map's descriptors come from one network: another network's localizer is refused with
    a one-line MapError naming the map and the fix; the map's own weights load."""
    from da4ad.visual_meas.localizer import Localizer
    Localizer(sim_map, fresh_weights_file, {"num_threads": 1}).close()
    other = tmp_path / "other.safetensors"
    other.write_bytes(fresh_weights_file.read_bytes())
    side = fresh_weights_file.with_suffix(".json")
    if side.exists():
        other.with_suffix(".json").write_text(side.read_text())
    Localizer(sim_map, other, {"num_threads": 1}).close()  # same bytes: same network
    with pytest.raises(MapError, match=r"built with other weights.*rebuild the map") as err:
        Localizer(sim_map, None, {"num_threads": 1})  # the shipped weights
    assert str(sim_map) in str(err.value) and "\n" not in str(err.value)
