"""Online DA4AD localization: one call per camera frame (or rig of frames) against the map.

``Localizer(map, weights, config).localize(frames, prior) -> VisualMeasurement``:

1. image check: a camera whose image is nearly constant (lens covered, black frame) or mostly
   saturated is dropped; N/A when no usable camera is left;
2. map query: the map frame nearest to the prior's position with a similar heading, one indexed
   R-tree query (:meth:`~.mapdb.MapDB.nearest_frames`); N/A when none is within
   ``max_map_distance_m``; the last few frames are cached (consecutive frames share them);
3. keypoint check: map keypoints of the usable cameras projected at the prior; N/A when fewer
   than ``min_keypoints`` land in an image at some scale;
4. LFE inference on the online images (one batch), descriptor maps only;
5. WFM cascade (reduce average online, as in the paper) -> offset (dx, dy, dyaw) in the prior's
   body frame;
6. uncertainty: per-axis variances of the final marginals (the paper) and the full 3x3 of the
   final probability volume (with correlations), plus a quantization floor (cell^2 / 12 of the
   final grid) and an optional extra floor, times the calibration factor fitted on training data
   (:mod:`.calibration`; shipped in the weights' JSON);
7. N/A when a level's marginal standard deviation exceeds its limit (the paper's check on the
   variance of P(dz)): the config's ``na_max_std``, else the limits the weights' JSON names
   (``da4ad calibrate`` with ``calibration.na_search.apply``), else
   :data:`~.config.DEFAULT_NA_MAX_STD` (the coarse level only).

Timings per stage (ms) come back in the measurement. The network and its JSON are read by
:mod:`.network`; the N/A limits and the calibration model come from :mod:`.calibration`.
"""

from __future__ import annotations

import logging
import math
import time
from collections import OrderedDict
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from da4ad.core.se2 import planar_pose
from da4ad.core.so3 import wrap_angle
from da4ad.io.errors import ConfigError, InputError, MapError
from da4ad.io.records import CameraFrame, CameraInfo, VisualMeasurement

from .calibration import calibration_from_dict, over_limits, resolve_na_limits
from .config import LocalizerConfig, load_localizer_config
from .mapdb import MapDB, MapFrame
from .matching import KeypointSet, OnlineCamera
from .model import resolve_precision
from .network import default_weights_path, file_sha256, images_to_tensor, load_network, resolve_device

log = logging.getLogger(__name__)


def image_problem(image: np.ndarray, min_std: float, max_saturated: float) -> str:
    """"" when the image is usable, else why not (nearly constant, or mostly saturated)."""
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        return f"image is not (H, W, 3) uint8 RGB ({img.shape} {img.dtype})"
    g = img[::2, ::2].mean(axis=2)  # every other pixel: enough for the statistics, 4x cheaper
    if float(g.std()) < min_std:
        return f"image nearly constant (grey std {float(g.std()):.1f} < {min_std})"
    sat = float(np.mean((g <= 2) | (g >= 253)))
    if sat > max_saturated:
        return f"image saturated ({100 * sat:.0f} % of pixels at black or white)"
    return ""


def size_problem(image: np.ndarray, info: CameraInfo) -> str:
    """"" when the image has its CameraInfo's size, else the mismatch (intrinsics for another image)."""
    shape = np.shape(image)
    if len(shape) >= 2 and tuple(shape[:2]) == (int(info.height), int(info.width)):
        return ""
    size = f"{shape[1]}x{shape[0]}" if len(shape) >= 2 else f"of shape {shape}"
    return f"image {size} does not match its camera_info ({info.width}x{info.height})"


def frame_info(frame: CameraFrame) -> CameraInfo:
    """The frame's CameraInfo (InputError when it carries none)."""
    if frame.info is None:
        raise InputError(f"localize: frame of camera {frame.camera!r} carries no CameraInfo")
    return frame.info


class Localizer:
    """DA4AD against a map database.

    map: a MapDB or its path; weights: a weights file (default: the shipped one) or a
    (LFE, WFM, sidecar) tuple from :func:`~.network.load_network`; config: a LocalizerConfig, a dict of
    overrides of the packaged default, or a YAML path.
    """

    def __init__(self, map: MapDB | str | Path, weights: str | Path | tuple | None = None,
                 config: LocalizerConfig | dict | str | Path | None = None) -> None:
        if isinstance(config, LocalizerConfig):
            self.config = config
        elif isinstance(config, dict):
            self.config = load_localizer_config(None, config)
        else:
            self.config = load_localizer_config(config)
        cfg = self.config
        self.device = resolve_device(cfg.device)
        self.lfe_precision = resolve_precision(cfg.lfe_precision, self.device, "lfe_precision")
        self.map: MapDB
        if isinstance(map, MapDB):
            self.map, self._own_map = map, False
        else:
            self.map, self._own_map = MapDB.open(map), True
        if isinstance(weights, tuple):
            self.lfe, self.wfm, self.weights_info = weights
            self.lfe, self.wfm = self.lfe.to(self.device).eval(), self.wfm.to(self.device).eval()
        else:
            path = Path(weights) if weights is not None else default_weights_path()
            self.lfe, self.wfm, self.weights_info = load_network(path, self.device)
            self._check_map_weights(path)
        missing = [s for s in (int(lv["scale"]) for lv in self.wfm.levels) if s not in self.lfe.scales]
        if missing:
            raise ConfigError(f"weights: matcher levels use scales {missing} the LFE does not output")
        if cfg.calibration_factor is not None:  # a fixed factor: no per-frame spread model
            self.calibration_factor, self.spread_model = float(cfg.calibration_factor), None
        else:
            self.calibration_factor, self.spread_model = calibration_from_dict(
                self.weights_info.get("calibration", {}))
        self.na_limits, self.na_source = resolve_na_limits(cfg.na_max_std, self.weights_info, len(self.wfm.levels))
        self._na = [np.array(s.values()) for s in self.na_limits]
        gx, gy, gyaw = self.wfm.grid(len(self.wfm.levels) - 1, torch.float64)
        cells = np.array([float(g[1] - g[0]) for g in (gx, gy, gyaw)])
        extra = np.array([v if math.isfinite(v) else 0.0 for v in cfg.extra_floor.values()])
        self.floor = cells ** 2 / 12.0 + extra ** 2  # (3,) variances: quantization + extra
        self._cache: OrderedDict[tuple, dict[int, tuple]] = OrderedDict()

    def _check_map_weights(self, path: Path) -> None:
        """The map's descriptors come from one network: localizing with another one matches
        unrelated descriptors and gives confident nonsense, so refuse it (MapError)."""
        meta = self.map.meta
        built_with = meta.get("weights_sha256")
        if built_with is not None and built_with != file_sha256(path):
            where = self.map.path
            if self._own_map:
                self.map.close()
            raise MapError(f"{where}: built with other weights ({meta.get('weights', '?')}, "
                           f"sha256 {built_with[:12]}) than {path} ({file_sha256(path)[:12]}); rebuild the "
                           f"map with `da4ad build-map ... --weights {path}`")

    @classmethod
    def from_package(cls, map: MapDB | str | Path, config: LocalizerConfig | dict | str | Path | None = None
                     ) -> "Localizer":
        """The shipped default weights and their calibration factor."""
        return cls(map, default_weights_path(), config)

    def close(self) -> None:
        """Close the map when this object opened it."""
        if self._own_map:
            self.map.close()

    def __enter__(self) -> "Localizer":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- the call ---------------------------------------------------------------------------------

    def localize(self, frames: Sequence[CameraFrame], prior: np.ndarray,
                 marginalization: str | None = None) -> VisualMeasurement:
        """Localize the body at the frames' stamp.

        frames: one CameraFrame per camera (same stamp; each with its CameraInfo); prior (4, 4)
        T_world_body, the predicted pose. Returns a VisualMeasurement with offset (3,) (dx, dy,
        dyaw) in the prior's body frame (m, m, rad), covariance (3, 3) calibrated, marginals
        {"x", "y", "yaw", "x_grid", "y_grid", "yaw_grid" (final level, absolute offsets),
        "variance" (3,) calibrated per-axis marginal variances, "covariance_raw" (3, 3),
        "std_levels" (levels, 3) raw marginal stds, "offset_levels" (levels, 3) each cascade
        level's estimate}, available + reason, timings (ms).
        """
        t_start = time.perf_counter()
        cfg = self.config
        T_prior = np.asarray(prior, dtype=np.float64)
        if T_prior.shape != (4, 4) or not np.all(np.isfinite(T_prior)):
            raise InputError(f"localize: prior must be a finite (4, 4) T_world_body, got shape {T_prior.shape}")
        frames = list(frames)
        if not frames:
            raise InputError("localize: no camera frame given")
        if cfg.cameras is not None:
            frames = [f for f in frames if f.camera in cfg.cameras]
        stamp = int(frames[0].stamp_ns) if frames else 0
        prior3 = planar_pose(T_prior)
        names = tuple(f.camera for f in frames)
        timings: dict[str, float] = {}

        def na(reason: str) -> VisualMeasurement:
            timings["total_ms"] = (time.perf_counter() - t_start) * 1e3
            return VisualMeasurement.unavailable(stamp, prior3, reason, names, timings)

        if not frames:
            return na(f"no frame of the configured cameras {cfg.cameras}")
        for f in frames:
            frame_info(f)  # each frame carries its CameraInfo
        # 1. images (each of its camera_info's size: other intrinsics would be silently wrong)
        problems = {f.camera: size_problem(f.image, frame_info(f))
                    or image_problem(f.image, cfg.min_image_std, cfg.max_saturated_fraction) for f in frames}
        usable = [f for f in frames if not problems[f.camera]]
        timings["image_check_ms"] = (time.perf_counter() - t_start) * 1e3
        if not usable:
            return na("unusable image: " + "; ".join(f"{c}: {p}" for c, p in problems.items()))
        # 2. map frame
        t = time.perf_counter()
        found = self.map.nearest_frames(float(T_prior[0, 3]), float(T_prior[1, 3]), k=1,
                                        max_distance_m=cfg.max_map_distance_m, yaw=float(prior3[2]),
                                        max_yaw_diff_rad=math.radians(cfg.max_map_yaw_diff_deg))
        timings["map_query_ms"] = (time.perf_counter() - t) * 1e3
        if not found:
            return na(f"no map frame within {cfg.max_map_distance_m:g} m and "
                      f"{cfg.max_map_yaw_diff_deg:g} deg of the prior")
        mf = found[0]
        # 3. keypoints
        t = time.perf_counter()
        kps, counts = self._keypoints(mf, usable, T_prior)
        timings["keypoints_ms"] = (time.perf_counter() - t) * 1e3
        few = {s: n for s, n in counts.items() if n < cfg.min_keypoints}
        if kps is None or few:
            shown = few or counts
            return na("too few map keypoints project into the image ("
                      + ", ".join(f"s={s}: {n}" for s, n in sorted(shown.items()))
                      + f"; need {cfg.min_keypoints})")
        # 4. LFE
        t = time.perf_counter()
        with torch.inference_mode():
            x = images_to_tensor([f.image for f in usable], self.device)
            out = self.lfe.descriptors(x, precision=self.lfe_precision)
            online = [OnlineCamera(frame_info(f), {s: out[s][i:i + 1] for s in out}) for i, f in enumerate(usable)]
            if self.device.type == "cuda":
                torch.cuda.synchronize()
            timings["lfe_ms"] = (time.perf_counter() - t) * 1e3
            # 5. matching
            t = time.perf_counter()
            T_t = torch.as_tensor(T_prior, device=self.device)[None]
            res = self.wfm(kps, online, T_t, marginalization or cfg.marginalization)
            if self.device.type == "cuda":
                torch.cuda.synchronize()
            timings["match_ms"] = (time.perf_counter() - t) * 1e3
        # 6. uncertainty
        t = time.perf_counter()
        final = res.levels[-1]
        offset = final.offset[0].double().cpu().numpy()
        offset[2] = wrap_angle(offset[2])
        cov_raw = final.covariance[0].double().cpu().numpy()
        cov_raw = 0.5 * (cov_raw + cov_raw.T)
        cov = cov_raw + np.diag(self.floor)
        k = self.calibration_factor
        if self.spread_model is not None:  # per-frame factor from the volume's spread
            k *= float(self.spread_model.scale(cov[None])[0])
        cov = k * cov
        var_marg = k * (final.marginal_variances[0].double().cpu().numpy() + self.floor)
        stds = np.stack([np.sqrt(np.maximum(lv.marginal_variances[0].double().cpu().numpy(), 0.0))
                         for lv in res.levels])
        offsets = np.stack([lv.offset[0].double().cpu().numpy() for lv in res.levels])
        marginals = {
            "x": final.marginals[0][0].double().cpu().numpy(), "y": final.marginals[1][0].double().cpu().numpy(),
            "yaw": final.marginals[2][0].double().cpu().numpy(),
            "x_grid": final.axes[0][0].double().cpu().numpy(), "y_grid": final.axes[1][0].double().cpu().numpy(),
            "yaw_grid": final.axes[2][0].double().cpu().numpy(),
            "variance": var_marg, "covariance_raw": cov_raw, "std_levels": stds,
            "offset_levels": offsets,
            "calibration_factor": k,
        }
        timings["uncertainty_ms"] = (time.perf_counter() - t) * 1e3
        timings["total_ms"] = (time.perf_counter() - t_start) * 1e3
        # 7. the paper's N/A check
        for li, (lim, over) in enumerate(zip(self._na, over_limits(stds, self._na))):
            if np.any(over):
                axes = ", ".join(f"{a} {v:.3g}{u} > {m:.3g}{u}" for a, v, m, u, o in zip(
                    ("x", "y", "yaw"), _display(stds[li]), _display(lim), ("m", "m", "deg"), over) if o)
                mm = VisualMeasurement(stamp, prior3, offset, cov, False,
                                       f"variance over the limit at level {li} ({axes})", names, marginals, timings)
                return mm
        return VisualMeasurement(stamp, prior3, offset, cov, True, "", names, marginals, timings)

    # ---- map keypoints -----------------------------------------------------------------------------

    def _keypoints(self, mf: MapFrame, frames: list[CameraFrame], T_prior: np.ndarray
                   ) -> tuple[dict[int, KeypointSet] | None, dict[int, int]]:
        """KeypointSets of the map frame for the online cameras, and per scale the number of
        keypoints that land in an online image at the prior (the N/A check's count)."""
        cfg = self.config
        names = [f.camera for f in frames]
        map_names = [c.name for c in mf.cameras]
        key = (mf.id, tuple(names))
        cached = self._cache.get(key)
        if cached is None:
            sets: dict[int, tuple] = {}
            for s, kp in mf.keypoints.items():
                # keypoints of map cameras the rig does not have are dropped; with
                # own_camera_only each one is matched in its own camera only
                map_cam = [map_names[i] for i in kp.camera_index]
                cam_idx = np.array([names.index(n) if n in names else -1 for n in map_cam], dtype=np.int64)
                keep = cam_idx >= 0 if cfg.own_camera_only else np.ones(len(kp), bool)
                sets[s] = (kp.points_world[keep], kp.descriptors[keep], kp.weights[keep], cam_idx[keep])
            cached = sets
            self._cache[key] = cached
            while len(self._cache) > cfg.map_cache_frames:
                self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(key)
        counts: dict[int, int] = {}
        out: dict[int, KeypointSet] = {}
        infos = [frame_info(f) for f in frames]
        for s in (int(lv["scale"]) for lv in self.wfm.levels):
            if s not in cached:
                counts[s] = 0
                continue
            pts, des, w, ci = cached[s]
            seen = np.zeros(len(pts), bool)
            for i, info in enumerate(infos):
                sel = ci == i if cfg.own_camera_only else np.ones(len(pts), bool)
                if np.any(sel):
                    seen[np.flatnonzero(sel)[in_image(pts[sel], T_prior, info)]] = True
            counts[s] = int(seen.sum())
            ks = KeypointSet.stack([pts], [des], [w], device=self.device)
            if cfg.own_camera_only and len(infos) > 1:
                ks.camera = torch.as_tensor(ci, device=self.device)[None]
            out[s] = ks
        if not out:
            return None, counts
        return out, counts


def in_image(points_world: np.ndarray, T_world_body: np.ndarray, camera: CameraInfo, min_depth_m: float = 0.5
             ) -> np.ndarray:
    """(N,) bool: world points (N, 3) m in front of the camera (depth > min_depth_m) and inside
    its image from the body pose T_world_body (4, 4). Plain numpy (the keypoint check runs per
    frame on a few hundred points, where torch's call overhead dominates)."""
    T_cw = np.linalg.inv(np.asarray(T_world_body, dtype=np.float64) @ np.asarray(camera.T_body_camera, dtype=np.float64))
    pc = points_world @ T_cw[:3, :3].T + T_cw[:3, 3]
    z = pc[:, 2]
    h = pc @ np.asarray(camera.K, dtype=np.float64).T
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = h[:, 0] / z, h[:, 1] / z
    return (z > min_depth_m) & (u >= -0.5) & (u < camera.width - 0.5) & (v >= -0.5) & (v < camera.height - 0.5)


def _display(v: np.ndarray) -> np.ndarray:
    """(x m, y m, yaw rad) -> (x m, y m, yaw deg) for messages."""
    return np.array([v[0], v[1], math.degrees(v[2]) if math.isfinite(v[2]) else math.inf])
