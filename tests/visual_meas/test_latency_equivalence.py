"""DA4AD speed work holds the localizer's results: offsets, covariances and N/A decisions of a
fixed set of frames, recorded before the speed work (tests/visual_meas/data/latency_equivalence.npz),
must come out again within 2 mm and 0.005 deg (issue 22), the N/A decisions identical.

Two sets, both with the shipped default weights, the LFE in float32:

- ``held_out``: a clip rendered on the held-out segment (vm_sim.held_out_clip: six map frames,
  three online frames, one front camera), stored as arrays (the map frames' keypoints and the
  online images), localized from priors off by up to 1.5 m / 1.5 deg, and once from a noise
  image (N/A);
- ``rig``: a synthetic three-camera frame (textured images, random 3-D keypoints whose map
  descriptors are the LFE's at the true pose), localized from four priors.

    .venv/bin/python tests/visual_meas/test_latency_equivalence.py   # rewrites the data file
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parent))

from da4ad.io.records import CameraFrame, CameraInfo  # noqa: E402
from da4ad.visual_meas.dataset import offset_transform  # noqa: E402
from da4ad.visual_meas.geometry import project_world_points, sample_at_pixels  # noqa: E402
from da4ad.visual_meas.localizer import Localizer  # noqa: E402
from da4ad.visual_meas.mapdb import MapDB, MapKeypoints  # noqa: E402
from da4ad.visual_meas.network import default_weights_path, file_sha256, images_to_tensor, load_network  # noqa: E402

DATA = Path(__file__).resolve().parent / "data" / "latency_equivalence.npz"
CONFIG = {"lfe_precision": "float32"}  # the precision the data was recorded in
TOL_XY_M = 2e-3  # m, horizontal offset (issue 22)
TOL_YAW_DEG = 5e-3  # deg
TOL_COV_REL = 1e-3  # covariances and marginal stds, relative to the largest entry of the case
HELD_OUT_OFFSETS = [(0.6, -0.4, 0.8), (-0.5, 0.3, -0.6), (1.5, -1.2, 1.5)]  # m, m, deg (truth from prior)
RIG_OFFSETS = [(0.3, -0.2, 0.3), (-0.8, 0.6, -1.0), (1.2, 1.0, 1.2), (0.05, 0.02, -0.1)]
R_BODY_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
RIG = {"front": 0.0, "front_left": 60.0, "front_right": -60.0}
CAMERA_FIELDS = ("width", "height", "K", "T_body_camera")


# ---- the frames ----------------------------------------------------------------------------------

def rig_camera(name: str, yaw_deg: float) -> CameraInfo:
    """A 384 x 192 camera (fx = 192) on the rig at a mounting yaw."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("ZY", [yaw_deg, 5.0], degrees=True).as_matrix() @ R_BODY_OPTICAL
    T[:3, 3] = (1.5, 0.0, 1.6)
    return CameraInfo(name, 384, 192, np.array([[192.0, 0, 191.5], [0, 192.0, 95.5], [0, 0, 1]]), T)


def rig_case(tmp: Path, lfe: Any, n: int = 96) -> tuple[Path, list[CameraFrame]]:
    """A one-frame three-camera map at the identity pose and its online frames (seeded)."""
    rng = np.random.default_rng(5)
    cams = [rig_camera(c, y) for c, y in RIG.items()]
    images = [np.kron(rng.integers(0, 255, (24, 48, 3)).astype(np.uint8), np.ones((8, 8, 1), np.uint8))
              for _ in cams]
    with torch.inference_mode():
        out = lfe(images_to_tensor(images), with_heat=True)
    kps: dict[int, MapKeypoints] = {}
    for s in sorted(out):
        pts, des, wts, ci = [], [], [], []
        for k, cam in enumerate(cams):
            a = math.radians(RIG[cam.name]) + rng.uniform(-0.5, 0.5, 4 * n)
            r = rng.uniform(5.0, 30.0, 4 * n)
            p = np.column_stack([r * np.cos(a), r * np.sin(a), rng.uniform(-1.0, 3.0, 4 * n)])
            uv, _, ok = project_world_points(p, np.eye(4), cam)
            p, uv = p[ok][:n], uv[ok][:n]
            with torch.inference_mode():
                d = sample_at_pixels(out[s][0][k:k + 1], torch.as_tensor(uv, dtype=torch.float32)[None],
                                     cam.width, cam.height)[0].T
                w = sample_at_pixels(out[s][1][k:k + 1], torch.as_tensor(uv, dtype=torch.float32)[None],
                                     cam.width, cam.height)[0, 0]
            pts.append(p)
            des.append(d.numpy())
            wts.append(w.numpy())
            ci.append(np.full(len(p), k))
        kps[s] = MapKeypoints(np.concatenate(pts), np.concatenate(des).astype(np.float32),
                              np.concatenate(wts).astype(np.float32), np.concatenate(ci))
    path = tmp / "rig.db"
    with MapDB.create(path, overwrite=True) as db:
        db.add_frame(0, np.eye(4), cams, kps)
    return path, [CameraFrame(0, c.name, img, c) for c, img in zip(cams, images)]


def held_out_arrays() -> dict[str, np.ndarray]:
    """The held-out clip (vm_sim.held_out_clip) as arrays: its map built with the shipped
    weights, read back frame by frame, and the online frames' images, poses and camera."""
    import tempfile

    from da4ad.visual_meas.config import MappingConfig
    from da4ad.visual_meas.mapping import write_map
    from vm_sim import held_out_clip

    maps, online = held_out_clip()
    lfe, _, _ = load_network(default_weights_path())
    arrays: dict[str, np.ndarray] = {}
    with tempfile.TemporaryDirectory() as tmp:
        path = write_map(maps, MappingConfig(spacing_m=3.0, sift=False), Path(tmp) / "map.db", lfe, progress=False)
        with MapDB.open(path) as db:
            ids = db.frame_ids()
            for i, fid in enumerate(ids):
                mf = db.frame(fid)
                assert len(mf.cameras) == 1
                arrays[f"map{i}_T"] = mf.T_world_body
                arrays[f"map{i}_stamp"] = np.int64(mf.stamp_ns)
                for s, kp in mf.keypoints.items():
                    for name in ("points_world", "descriptors", "weights", "camera_index"):
                        arrays[f"map{i}_s{s}_{name}"] = np.asarray(getattr(kp, name))
    cam = next(iter(online[0].cameras.values()))
    arrays["camera_name"] = np.array(cam.name)
    for f in CAMERA_FIELDS:
        arrays[f"camera_{f}"] = np.asarray(getattr(cam, f))
    arrays["online_images"] = np.stack([pf.images[cam.name] for pf in online])
    arrays["online_T"] = np.stack([pf.T_world_body for pf in online])
    arrays["online_stamp"] = np.array([pf.stamp_ns for pf in online], np.int64)
    arrays["map_frames"] = np.int64(len(ids))
    return arrays


def held_out_case(data: Any, tmp: Path) -> tuple[Path, CameraInfo]:
    """The held-out clip's map rebuilt from the stored arrays, and its camera."""
    cam = CameraInfo(str(data["camera_name"]), int(data["camera_width"]), int(data["camera_height"]),
                     np.asarray(data["camera_K"]), np.asarray(data["camera_T_body_camera"]))
    path = tmp / "held_out.db"
    with MapDB.create(path, overwrite=True) as db:
        for i in range(int(data["map_frames"])):
            kps = {s: MapKeypoints(*(np.asarray(data[f"map{i}_s{s}_{name}"])
                                     for name in ("points_world", "descriptors", "weights", "camera_index")))
                   for s in (2, 4, 8) if f"map{i}_s{s}_points_world" in data}
            db.add_frame(int(data[f"map{i}_stamp"]), np.asarray(data[f"map{i}_T"]), [cam], kps)
    return path, cam


def cases(data: Any, tmp: Path, lfe: Any) -> list[tuple[str, Path, list[CameraFrame], np.ndarray]]:
    """(name, map, frames, prior) of every recorded localization."""
    out = []
    path, cam = held_out_case(data, tmp)
    images, poses, stamps = data["online_images"], data["online_T"], data["online_stamp"]
    for k in range(len(images)):
        frames = [CameraFrame(int(stamps[k]), cam.name, np.asarray(images[k]), cam)]
        for j, (dx, dy, dyaw) in enumerate(HELD_OUT_OFFSETS):
            prior = poses[k] @ np.linalg.inv(offset_transform(np.array([dx, dy, math.radians(dyaw)])))
            out.append((f"held_out_{k}_{j}", path, frames, prior))
    noise = np.random.default_rng(9).integers(0, 255, images[0].shape).astype(np.uint8)
    out.append(("held_out_noise", path, [CameraFrame(int(stamps[0]), cam.name, noise, cam)], poses[0]))
    rig_path, rig_frames = rig_case(tmp, lfe)
    for j, (dx, dy, dyaw) in enumerate(RIG_OFFSETS):
        prior = np.linalg.inv(offset_transform(np.array([dx, dy, math.radians(dyaw)])))
        out.append((f"rig_{j}", rig_path, rig_frames, prior))
    return out


def outputs(loc: Localizer, frames: list[CameraFrame], prior: np.ndarray) -> dict[str, Any]:
    """What the test holds of one localization."""
    m = loc.localize(frames, prior)
    assert m.marginals is not None, m.reason  # every case gets as far as the matching
    return {"available": bool(m.available), "na": m.reason.split(" (")[0], "offset": np.asarray(m.offset),
            "covariance": np.asarray(m.covariance), "variance": np.asarray(m.marginals["variance"]),
            "std_levels": np.asarray(m.marginals["std_levels"]),
            "offset_levels": np.asarray(m.marginals["offset_levels"])}


def record(tmp: Path) -> dict[str, np.ndarray]:
    """Every array of the data file: the held-out clip and each case's outputs."""
    data = held_out_arrays()
    data["weights_sha256"] = np.array(file_sha256(default_weights_path()))
    net = load_network(default_weights_path())
    for name, path, frames, prior in cases(data, tmp, net[0]):
        with Localizer(path, net, CONFIG) as loc:
            for k, v in outputs(loc, frames, prior).items():
                data[f"{name}.{k}"] = np.asarray(v)
    return data


# ---- the test ------------------------------------------------------------------------------------

@pytest.mark.parametrize("backend", ["auto", "torch"])  # auto: the compiled loop (numba is a dependency)
def test_localizer_results_equal_the_recorded_ones(tmp_path: Path, backend: str) -> None:
    data = dict(np.load(DATA))
    assert str(data["weights_sha256"]) == file_sha256(default_weights_path()), (
        "the shipped weights changed since the data was recorded: rerun this file as a script")
    worst = {"xy_m": 0.0, "yaw_deg": 0.0, "cov_rel": 0.0}
    names = []
    net = load_network(default_weights_path())
    for name, path, frames, prior in cases(data, tmp_path, net[0]):
        names.append(name)
        with Localizer(path, net, CONFIG) as loc:
            loc.wfm.backend = backend
            got = outputs(loc, frames, prior)
        assert got["available"] == bool(data[f"{name}.available"]), name
        assert got["na"] == str(data[f"{name}.na"]), (name, got["na"])
        for key in ("offset", "offset_levels"):
            d = np.atleast_2d(got[key] - data[f"{name}.{key}"])
            xy, yaw = np.hypot(d[:, 0], d[:, 1]).max(), math.degrees(np.abs(d[:, 2]).max())
            assert xy <= TOL_XY_M and yaw <= TOL_YAW_DEG, (name, key, xy, yaw)
            worst["xy_m"], worst["yaw_deg"] = max(worst["xy_m"], xy), max(worst["yaw_deg"], yaw)
        for key in ("covariance", "variance", "std_levels"):
            ref = data[f"{name}.{key}"]
            rel = float(np.abs(got[key] - ref).max() / np.abs(ref).max())
            assert rel <= TOL_COV_REL, (name, key, rel)
            worst["cov_rel"] = max(worst["cov_rel"], rel)
    # the cases the data holds are the ones run, and they exercise both N/A decisions
    assert sorted(names) == sorted(k[:-len(".available")] for k in data if k.endswith(".available"))
    decisions = {bool(data[f"{n}.available"]) for n in names}
    assert decisions == {True, False}, decisions
    print(f"backend {backend}: largest deviations from the recorded results:", worst)


# ---- the compiled loop against the tensor ops, where the data file does not reach -------------

def test_lfe_frozen_graph_equals_forward() -> None:
    from da4ad.visual_meas.model import LFE

    lfe = LFE().eval()
    x = torch.rand(2, 3, 64, 96, generator=torch.Generator().manual_seed(1))
    with torch.inference_mode():
        ref = lfe(x, with_heat=False)
        for _ in range(2):  # traced on the first call, reused on the second
            got = lfe.descriptors(x)
            assert sorted(got) == sorted(ref)
            for s in ref:
                assert torch.allclose(got[s], ref[s][0], atol=1e-5)
        assert len(lfe.__dict__["_graphs"]) == 1
        with torch.no_grad():
            lfe.desc_heads["8"][0].bias.add_(0.5)  # new weights: traced again
        assert torch.allclose(lfe.descriptors(x)[8], lfe(x, with_heat=False)[8][0], atol=1e-5)
        assert len(lfe.__dict__["_graphs"]) == 2
        lfe.train()  # training mode (batch statistics): forward itself
        assert torch.equal(lfe.descriptors(x)[4], lfe(x, with_heat=False)[4][0])


def test_warm_up_compiles_what_a_match_calls() -> None:
    """``make install``'s warm-up compiles the one specialization a real match then uses (no
    second compile on the first localization)."""
    from da4ad.visual_meas import matching

    assert matching.warm_up() == "numba"
    kernel = matching._kernel()
    assert kernel is not None and len(kernel.signatures) == 1
    cam = rig_camera("front", 0.0)
    g = torch.Generator().manual_seed(5)
    pts = torch.stack([torch.full((30,), 110.0), torch.rand(30, generator=g) * 6 - 53, torch.rand(30, generator=g)], 1)
    kps = {s: matching.KeypointSet.stack([pts], [torch.nn.functional.normalize(torch.randn(30, 8, generator=g), dim=1)],
                                         [torch.rand(30, generator=g)]) for s in (2, 4, 8)}
    online = [matching.OnlineCamera(cam, {s: torch.randn(1, 8, 192 // s, 384 // s, generator=g) for s in (2, 4, 8)})]
    T = torch.eye(4, dtype=torch.float64)[None].clone()
    T[:, 0, 3], T[:, 1, 3] = 100.0, -50.0
    wfm = matching.WFM()
    wfm.backend = "numba"
    with torch.no_grad():
        wfm.match_level(0, kps, online, T, torch.zeros(1, 3))
    assert len(kernel.signatures) == 1, kernel.signatures


def test_cell_net_pieces_are_the_net() -> None:
    from da4ad.visual_meas.matching import WFM

    for wfm in (WFM(), load_network(default_weights_path())[1]):
        for cell in wfm.cell_nets:
            breaks, slopes, intercepts = cell.pieces()
            assert np.all(np.diff(breaks) > 0) and len(slopes) == len(intercepts) == len(breaks) + 1
            d = np.concatenate([np.linspace(-1.0, 4.0, 20001), breaks, breaks + 1e-7, breaks - 1e-7])
            k = np.searchsorted(breaks, d, side="left")
            with torch.no_grad():
                ref = cell.double()(torch.as_tensor(d)).numpy()
            cell.float()
            assert np.abs(slopes[k] * d + intercepts[k] - ref).max() < 1e-9 * max(1.0, np.abs(ref).max())


@pytest.mark.parametrize("cell_net, marginalization, shared", [("conv3d", "weighted", False),
                                                               ("identity", "reduce", True)])
def test_compiled_volume_equals_the_tensor_ops(cell_net: str, marginalization: str, shared: bool) -> None:
    """Two samples (padded keypoints), two cameras, attention weights, keypoints matched in every
    camera (shared) or in their own; and the gradient path (tensor ops) where one is recorded."""
    from da4ad.visual_meas.matching import WFM, KeypointSet, OnlineCamera

    g = torch.Generator().manual_seed(3)
    cams = [rig_camera("front", 0.0), rig_camera("front_left", 40.0)]
    pts, des, wts = [], [], []
    for n in (70, 50):
        a = torch.rand(n, generator=g) * 1.6 - 0.4
        r = 5.0 + 20.0 * torch.rand(n, generator=g)
        pts.append(torch.stack([r * torch.cos(a) + 100.0, r * torch.sin(a) - 50.0, torch.rand(n, generator=g) * 3], 1))
        des.append(torch.nn.functional.normalize(torch.randn(n, 8, generator=g), dim=1))
        wts.append(torch.rand(n, generator=g))
    kps = {s: KeypointSet.stack(pts, des, wts) for s in (2, 4, 8)}
    if not shared:
        for ks in kps.values():
            ks.camera = (torch.arange(ks.mask.shape[1])[None] % 2).repeat(2, 1)
    online = [OnlineCamera(c, {s: torch.nn.functional.normalize(torch.randn(2, 8, 192 // s, 384 // s, generator=g),
                                                                dim=1) for s in (2, 4, 8)}) for c in cams]
    T = torch.eye(4, dtype=torch.float64).repeat(2, 1, 1)
    T[:, 0, 3], T[:, 1, 3] = 100.3, -50.2
    wfm = WFM({"cell_net": cell_net, "marginalization": marginalization})
    centre = torch.tensor([[0.3, -0.2, 0.01], [-0.5, 0.4, -0.02]])
    for level in range(len(wfm.levels)):  # each level around the same centre, both ways
        with torch.no_grad():
            wfm.backend = "numba"
            a = wfm.match_level(level, kps, online, T, centre)
            wfm.backend = "torch"
            b = wfm.match_level(level, kps, online, T, centre)
        assert torch.equal(a.visible, b.visible) and int(b.visible.min()) < int(b.visible.max())
        assert torch.allclose(a.cost, b.cost, rtol=5e-5, atol=1e-4)  # the tensor ops sum in float32
        d = (a.offset - b.offset).abs()  # random descriptors: flat volumes, the float32 sums move them most
        assert float(d[:, :2].max()) < 1e-4 and float(d[:, 2].max()) < 1e-5, d
        scale = b.covariance.abs().amax((1, 2), keepdim=True)
        assert bool(((a.covariance - b.covariance).abs() <= 1e-4 * scale).all())
        centre = b.offset
    wfm.backend = "auto"  # a recorded gradient takes the tensor ops; backend numba refuses it
    kps[8].descriptors.requires_grad_(True)
    assert not wfm.uses_kernel(0, kps[8], online, T.new_zeros(2, 5, 3).float(), kps[8].mask.float())
    wfm.backend = "numba"
    with pytest.raises(Exception, match="backend numba: gradients are recorded"):
        wfm(kps, online, T)


if __name__ == "__main__":
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        arrays = record(Path(tmp))
    DATA.parent.mkdir(exist_ok=True)
    np.savez_compressed(DATA, **arrays)
    for key in sorted(arrays):
        if key.endswith(".available") or key.endswith(".na") or key.endswith(".offset"):
            print(key, arrays[key])
    print(f"{DATA}: {DATA.stat().st_size} bytes")
