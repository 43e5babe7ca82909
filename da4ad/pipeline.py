"""The library object a host stack runs in its loop: IMU samples, camera frames and GNSS fixes
in; fused states and DA4AD measurements out.

    pipe = Pipeline.from_config("configs/replay/default.yaml", map_path="map.db")
    pipe.on_state(lambda s: ...)            # a FusedState per IMU epoch
    pipe.on_measurement(lambda m: ...)      # a VisualMeasurement per camera epoch
    pipe.subscribe(sink)                    # or an object's on_imu / on_gnss / on_state / on_measurement / on_epoch
    for each sensor message: pipe.feed_imu(sample) / pipe.feed_frames([frame, ...]) / pipe.feed_gnss(fix)
    pipe.close()

The replay's outputs are such subscribers (da4ad/sinks.py), fed from a log by
:class:`da4ad.source.LogSource`; the pipeline itself writes nothing.

Each camera epoch: the estimator's predicted pose at the frame time is DA4AD's prior; the
measurement is handed to the estimator only once the IMU stream has passed frame time plus its
processing latency (fixed by default: the weights' measured figure or the config's; measured
per frame as an option), as it would on a car, and the estimator applies
it at the frame time (rewinding its history). Before the estimator is initialized the prior is
bootstrapped from the newest GNSS fix (x, y) and the nearest map frame (heading, height, roll,
pitch): a car on a mapped road points along it. No global state; logging through ``logging``.
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from da4ad.core.se2 import body_to_world_covariance, compose_offset, planar_pose, pose_matrix
from da4ad.fusion.config import FusionConfig, load_fusion_config
from da4ad.fusion.estimator import Estimator, make_estimator
from da4ad.io.errors import ConfigError, InputError
from da4ad.io.records import CameraFrame, FusedState, GnssFix, ImuSample, VisualMeasurement
from da4ad.io.profile import SensorProfile
from da4ad.io.rectify import Rectifier
from da4ad.runtime import configure_process
from da4ad.visual_meas.config import LocalizerConfig, load_localizer_config
from da4ad.visual_meas.frames import ImageCheck, mismatch_reason, network_rectifier, same_calibration
from da4ad.visual_meas.localizer import Localizer

from .replay_config import ReplayConfig, fixed_latency_ms, load_replay_config, preset_path

log = logging.getLogger(__name__)


MAPLESS_FUSION = "gnss_imu"  # the fusion preset of a replay without a map (GNSS + IMU)


def with_imu_mount(config: FusionConfig, T_body_imu: np.ndarray) -> FusionConfig:
    """``config`` with the IMU mounting of a transform T_body_imu (4, 4) (rotation as ZYX
    Euler angles, lever arm), unless the config gives a mounting of its own (kept, logged)."""
    imu = config.imu
    if any(imu.rotation_rpy_deg) or any(imu.lever_arm):
        log.info("IMU mounting from the fusion config (imu.rotation_rpy_deg / lever_arm); the "
                 "log's /tf_static transform is not used")
        return config
    T = np.asarray(T_body_imu, dtype=float)
    yaw, pitch, roll = Rotation.from_matrix(T[:3, :3]).as_euler("ZYX", degrees=True)
    rpy = tuple(0.0 if abs(a) < 1e-9 else float(a) for a in (roll, pitch, yaw))
    arm = tuple(float(v) for v in T[:3, 3])
    if not any(rpy) and not any(arm):
        return config
    log.info("IMU mounting from /tf_static: rpy %s deg, lever arm %s m", rpy, arm)
    return config.model_copy(update={"imu": imu.model_copy(
        update={"rotation_rpy_deg": rpy, "lever_arm": arm})})


def with_gnss_lever_arm(config: FusionConfig, lever_arm: np.ndarray) -> FusionConfig:
    """``config`` with the GNSS antenna at ``lever_arm`` (3,) m in the body frame (from tf),
    unless the config gives a lever arm of its own (kept, logged)."""
    gnss = config.gnss
    if any(gnss.lever_arm):
        log.info("GNSS lever arm from the fusion config (gnss.lever_arm); the log's tf is not used")
        return config
    arm = tuple(float(v) for v in np.asarray(lever_arm, dtype=float))
    if not any(arm):
        return config
    log.info("GNSS lever arm from tf: %s m", arm)
    return config.model_copy(update={"gnss": gnss.model_copy(update={"lever_arm": arm})})


def resolve_configs(config: ReplayConfig, mapless: bool = False,
                    profile: SensorProfile | None = None) -> tuple[FusionConfig, LocalizerConfig]:
    """The fusion and localizer configs a replay config names (estimator override applied; the
    smoother over the default preset takes the smoother preset, its white-error twin: the
    default's correlated-error states are ESKF-only). ``mapless``: no map, so the default
    preset becomes the GNSS + IMU one (MAPLESS_FUSION, or its smoother twin). ``profile``: its
    noise and mounting overrides go on top of the fusion config."""
    overrides = dict(profile.fusion_overrides()) if profile is not None else {}
    if config.estimator:
        overrides["estimator"] = config.estimator
    name = "smoother" if config.estimator == "smoother" and config.fusion == "default" else config.fusion
    if mapless and config.fusion == "default":
        name = MAPLESS_FUSION + ("_smoother" if config.estimator == "smoother" else "")
    fusion = load_fusion_config(preset_path("fusion", name), overrides or None)
    return fusion, load_localizer_config(preset_path("visual_meas", config.localizer))


def measured_pose(meas: VisualMeasurement) -> np.ndarray:
    """(x, y, yaw) world of an available measurement: prior composed with the offset."""
    return compose_offset(meas.prior, meas.offset)


def world_covariance(meas: VisualMeasurement) -> np.ndarray:
    """The measurement's (x, y, yaw) covariance rotated from the prior's body frame into the world."""
    return body_to_world_covariance(meas.covariance, float(meas.prior[2]))


def _prior3(prior: np.ndarray | None) -> np.ndarray:
    """(x, y, yaw) of a prior T_world_body (zeros when there is none)."""
    if prior is None:
        return np.zeros(3)
    return planar_pose(prior)


class MapHeightMap:
    """Road height from the map: a plane fitted to the body positions of the nearest map frames
    (the mapping car rode on the road), its slope as the gradient. Satisfies fusion's HeightMap."""

    def __init__(self, positions: np.ndarray, neighbours: int = 6) -> None:
        """positions: (N, 3) world body positions of the map frames, N >= 3."""
        if len(positions) < 3:
            raise InputError(f"map height: need at least 3 map frames, the map has {len(positions)}")
        self._xyz = np.asarray(positions, float)
        self._tree = cKDTree(self._xyz[:, :2])
        self._k = min(neighbours, len(positions))

    @classmethod
    def from_map(cls, mapdb) -> "MapHeightMap":
        return cls(np.array([mapdb.frame(i).T_world_body[:3, 3] for i in mapdb.frame_ids()]))

    def _plane(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """(N, 3) plane coefficients (a, b, c) of z = a (x - x0) + b (y - y0) + c around each query."""
        q = np.column_stack([np.ravel(x), np.ravel(y)])
        _, idx = self._tree.query(q, k=self._k)
        nb = self._xyz[idx]  # (N, k, 3)
        A = np.concatenate([nb[..., :2] - q[:, None, :], np.ones(nb.shape[:2] + (1,))], axis=-1)
        # Ridge term: frames along a straight road leave the cross slope unobserved -> level.
        AtA = np.einsum("nki,nkj->nij", A, A) + np.diag([1.0, 1.0, 0.0]) * 1e-1
        Atz = np.einsum("nki,nk->ni", A, nb[..., 2])
        return np.linalg.solve(AtA, Atz[..., None])[..., 0]

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return self._plane(x, y)[:, 2].reshape(np.shape(x))

    def gradient(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c = self._plane(x, y)
        return c[:, 0].reshape(np.shape(x)), c[:, 1].reshape(np.shape(y))


@dataclass
class PipelineCounters:
    """Events of a run, for the report."""

    camera_epochs: int = 0
    missing_camera_frames: int = 0  # frames absent from the stream (gaps) or from a rig epoch
    undecodable_images: int = 0
    image_mismatches: int = 0  # frames skipped: size, encoding or colour unlike their camera_info / stream
    no_prior: int = 0  # camera epochs before any prior existed (no GNSS fix yet, no estimate)
    prior_errors: int = 0  # the estimator could not give a prior at the frame time
    na_reasons: dict[str, int] = field(default_factory=dict)


@dataclass(frozen=True)
class CameraEpoch:
    """One camera epoch as the pipeline took it: ``frames`` as fed (raw calibration, the
    mismatched ones included); ``localized`` the usable frames rectified into the network's
    view that DA4AD localized from ``prior`` (T_world_body (4, 4)), empty when it did not run
    (no usable frame or no prior); ``measurement`` DA4AD's result."""

    frames: list[CameraFrame]
    localized: list[CameraFrame]
    prior: np.ndarray | None
    measurement: VisualMeasurement


# What a Pipeline emits, by the method name a subscriber defines to receive it (:meth:`Pipeline.subscribe`)
EVENTS = ("on_imu", "on_gnss", "on_state", "on_measurement", "on_epoch")


class Pipeline:
    """DA4AD + estimator for one vehicle. Build with :meth:`from_config` or from parts."""

    def __init__(self, localizer: Localizer | None, estimator: Estimator, config: ReplayConfig) -> None:
        self.localizer = localizer
        self.estimator = estimator
        self.config = config
        self.counters = PipelineCounters()
        self._pending: deque[tuple[int, VisualMeasurement]] = deque()
        self._meas_callbacks: list[Callable[[VisualMeasurement], None]] = []
        self._epoch_callbacks: list[Callable[[CameraEpoch], None]] = []
        self._imu_callbacks: list[Callable[[ImuSample], None]] = []
        self._gnss_callbacks: list[Callable[[GnssFix], None]] = []
        self._last_gnss: GnssFix | None = None
        self._first_gnss_ns: int | None = None
        self._last_frame_ns: int | None = None
        self._period_ns: int | None = None
        self._newest_imu_ns: int | None = None
        self._check = ImageCheck()  # the frames' size, encoding and colour against their camera
        self.latency_ms, self.latency_source = self._latency()  # mode fixed: its delay (ms)
        self._rectifiers: dict[str, Rectifier] = {}  # camera -> its rectifier into the network's view

    @classmethod
    def from_config(cls, config: ReplayConfig | str | Path | None, map_path: str | Path | None,
                    weights: str | Path | None = None,
                    T_body_imu: np.ndarray | None = None,
                    gnss_lever_arm: np.ndarray | None = None,
                    profile: SensorProfile | None = None) -> "Pipeline":
        """A pipeline for the config; ``map_path`` None: no map, so no DA4AD and no road
        height (the GNSS + IMU preset unless the config names another fusion preset).
        ``T_body_imu`` (4, 4): the IMU's mounting from the log's tf, used unless the fusion
        config (or the profile) sets imu.rotation_rpy_deg / imu.lever_arm itself;
        ``gnss_lever_arm`` (3,) m: the antenna from tf, likewise unless gnss.lever_arm is set;
        ``profile``: its noise and mounting overrides go on top of the fusion config."""
        cfg = config if isinstance(config, ReplayConfig) else load_replay_config(config)
        fusion_cfg, loc_cfg = resolve_configs(cfg, mapless=map_path is None, profile=profile)
        if T_body_imu is not None:
            fusion_cfg = with_imu_mount(fusion_cfg, T_body_imu)
        if gnss_lever_arm is not None:
            fusion_cfg = with_gnss_lever_arm(fusion_cfg, gnss_lever_arm)
        if map_path is None:
            if fusion_cfg.visual.enabled:
                raise ConfigError(f"fusion preset {cfg.fusion!r}: visual.enabled is true but no "
                                  f"map was given (replay without --map fuses GNSS + IMU only)")
            return cls(None, make_estimator(fusion_cfg, None), cfg)
        configure_process(loc_cfg.num_threads)  # the localizer's torch CPU threads (da4ad/runtime.py)
        localizer = Localizer(map_path, weights, loc_cfg)
        height = MapHeightMap.from_map(localizer.map)
        return cls(localizer, make_estimator(fusion_cfg, height), cfg)

    # ---- outputs --------------------------------------------------------------------------------
    def on_state(self, callback: Callable[[FusedState], None]) -> None:
        """``callback(FusedState)`` once per fused IMU epoch, in time order."""
        self.estimator.add_callback(callback)

    def on_measurement(self, callback: Callable[[VisualMeasurement], None]) -> None:
        """``callback(VisualMeasurement)`` once per camera epoch (N/A ones included)."""
        self._meas_callbacks.append(callback)

    def on_epoch(self, callback: Callable[[CameraEpoch], None]) -> None:
        """``callback(CameraEpoch)`` once per camera epoch fed with frames, after its measurement
        went to the ``on_measurement`` callbacks."""
        self._epoch_callbacks.append(callback)

    def on_imu(self, callback: Callable[[ImuSample], None]) -> None:
        """``callback(ImuSample)`` once per IMU sample, after the estimator took it."""
        self._imu_callbacks.append(callback)

    def on_gnss(self, callback: Callable[[GnssFix], None]) -> None:
        """``callback(GnssFix)`` once per GNSS fix fed (the ones the estimator did not take included)."""
        self._gnss_callbacks.append(callback)

    def subscribe(self, subscriber: Any) -> None:
        """Register each of ``subscriber``'s methods named in :data:`EVENTS` (a sink defines only
        the events it writes)."""
        for name in EVENTS:
            method = getattr(subscriber, name, None)
            if method is not None:
                getattr(self, name)(method)

    # ---- inputs ---------------------------------------------------------------------------------
    def feed_imu(self, sample: ImuSample) -> None:
        self.estimator.feed_imu(sample)
        if self._newest_imu_ns is None or sample.stamp_ns > self._newest_imu_ns:
            self._newest_imu_ns = sample.stamp_ns
        self._release(self._newest_imu_ns)
        for cb in self._imu_callbacks:
            cb(sample)

    def feed_gnss(self, fix: GnssFix) -> None:
        self._take_gnss(fix)
        for cb in self._gnss_callbacks:
            cb(fix)

    def _take_gnss(self, fix: GnssFix) -> None:
        unknown = int(fix.covariance_type) == 0  # no covariance: the estimator's configured default
        if not (np.all(np.isfinite(fix.position)) and (unknown or np.all(np.isfinite(fix.covariance)))):
            self.counters.na_reasons["gnss fix with NaN"] = self.counters.na_reasons.get("gnss fix with NaN", 0) + 1
            return
        self._last_gnss = fix
        if self._first_gnss_ns is None:
            self._first_gnss_ns = fix.stamp_ns
        waiting = (self.localizer is not None and self.estimator.latest() is None and
                   fix.stamp_ns - self._first_gnss_ns < self.config.gnss_init_after_s * 1e9)
        if self.config.gnss and not waiting:
            self.estimator.feed_gnss(fix)

    def feed_frames(self, frames: list[CameraFrame], missing: int = 0) -> VisualMeasurement:
        """One camera epoch (one frame per camera, same stamp). ``missing``: cameras of the rig
        that did not deliver (counted). Returns the measurement (also sent to the callbacks and,
        after its latency, to the estimator)."""
        if not frames:
            raise InputError("feed_frames: no frame given")
        if self.localizer is None:
            raise InputError("feed_frames: this pipeline has no map (GNSS + IMU only)")
        stamp = int(frames[0].stamp_ns)
        self.counters.camera_epochs += 1
        self._count_gaps(stamp)
        self.counters.missing_camera_frames += missing
        problems = [(f, self._image_mismatch(f)) for f in frames]
        bad = {f.camera: why for f, why in problems if why}
        self.counters.image_mismatches += len(bad)
        usable = [self._rectified(f) for f, why in problems if not why]
        prior, why = self._prior(stamp)
        localized: list[CameraFrame] = []
        if not usable:
            meas = VisualMeasurement.unavailable(stamp, _prior3(prior), mismatch_reason(bad),
                                                 tuple(f.camera for f, _ in problems))
        elif prior is None:
            meas = VisualMeasurement.unavailable(stamp, np.zeros(3), why, tuple(f.camera for f in usable))
        else:
            meas = self.localizer.localize(usable, prior)
            localized = usable
        self._emit(meas)
        if self._epoch_callbacks:
            epoch = CameraEpoch(list(frames), localized, prior, meas)
            for cb in self._epoch_callbacks:
                cb(epoch)
        return meas

    def feed_unusable_frame(self, stamp_ns: int, reason: str) -> VisualMeasurement:
        """A camera epoch whose image could not be used at all (e.g. undecodable): N/A."""
        self.counters.camera_epochs += 1
        self.counters.undecodable_images += 1
        self._count_gaps(stamp_ns)
        prior, _ = self._prior(stamp_ns)
        meas = VisualMeasurement.unavailable(stamp_ns, _prior3(prior), reason)
        self._emit(meas)
        return meas

    def flush(self) -> None:
        """Hand every pending measurement to the estimator and process everything buffered."""
        self._release(None)
        self.estimator.flush()

    def close(self) -> None:
        self.flush()
        if self.localizer is not None:
            self.localizer.close()

    # ---- internals ------------------------------------------------------------------------------
    def _latency(self) -> tuple[float | None, str]:
        """(ms, source) of mode fixed (:func:`fixed_latency_ms`); (None, mode) otherwise."""
        lat = self.config.latency
        if lat.mode != "fixed":
            return None, lat.mode
        info = self.localizer.weights_info if self.localizer is not None else {}
        ms, source = fixed_latency_ms(lat, info, len(self.config.cameras))
        log.info("DA4AD latency: fixed %.1f ms (%s)", ms, source)
        return ms, source

    def _rectified(self, frame: CameraFrame) -> CameraFrame:
        """The frame (checked against its raw CameraInfo) rectified into the network's view, the
        virtual pinhole's CameraInfo in place of the raw one (remap tables built once per camera
        and calibration; the identity for a camera that already is that pinhole)."""
        info = frame.info
        assert info is not None  # _image_mismatch passed it
        rect = self._rectifiers.get(frame.camera)
        if rect is None or not same_calibration(rect.source, info):
            rect = self._rectifiers[frame.camera] = network_rectifier(info)
        out = rect.frame(frame)
        if out.info is not None and out.info.T_body_camera is not info.T_body_camera:
            out = replace(out, info=replace(out.info, T_body_camera=info.T_body_camera))
        return out

    def _image_mismatch(self, frame: CameraFrame) -> str:
        """"" when the frame may be used with its raw CameraInfo, else why not
        (:class:`~da4ad.visual_meas.frames.ImageCheck`, the check ``da4ad localize`` makes too)."""
        return self._check(frame)

    def _count_gaps(self, stamp: int) -> None:
        """Missing frames: gaps over max_camera_gap_factor x the camera period (the smallest
        interval seen so far)."""
        if self._last_frame_ns is not None:
            dt = stamp - self._last_frame_ns
            if dt > 0 and (self._period_ns is None or dt < self._period_ns):
                self._period_ns = dt
            elif self._period_ns and dt > self.config.max_camera_gap_factor * self._period_ns:
                self.counters.missing_camera_frames += int(round(dt / self._period_ns)) - 1
        self._last_frame_ns = stamp

    def _prior(self, stamp: int) -> tuple[np.ndarray | None, str]:
        if self.estimator.latest() is not None:
            try:
                s = self.estimator.state_at(stamp)
                return pose_matrix(s.position, s.orientation), ""
            except InputError as err:
                self.counters.prior_errors += 1
                log.debug("no prior from the estimator at %d: %s", stamp, err)
        fix = self._last_gnss
        if fix is None:
            self.counters.no_prior += 1
            return None, "no prior: the estimator is not initialized and no GNSS fix arrived yet"
        if self.localizer is None:
            self.counters.no_prior += 1
            return None, "no prior: the estimator is not initialized and there is no map"
        frames = self.localizer.map.nearest_frames(float(fix.position[0]), float(fix.position[1]), k=1,
                                                   max_distance_m=self.config.bootstrap_max_distance_m)
        if not frames:
            self.counters.no_prior += 1
            return None, "no prior: no map frame near the first GNSS fix"
        T = np.array(frames[0].T_world_body, dtype=float)
        T[:2, 3] = fix.position[:2]
        return T, ""

    def _emit(self, meas: VisualMeasurement) -> None:
        if not meas.available:
            key = meas.reason.split(" (")[0]
            self.counters.na_reasons[key] = self.counters.na_reasons.get(key, 0) + 1
        for cb in self._meas_callbacks:
            cb(meas)
        lat = self.config.latency
        if lat.mode == "none":
            delay_ns = 0
        elif lat.mode == "fixed":
            delay_ns = int(round((self.latency_ms or 0.0) * 1e6))
        else:
            delay_ns = int(meas.timings.get("total_ms", 0.0) * lat.scale * 1e6)
        self._pending.append((meas.stamp_ns + delay_ns, meas))
        if self._newest_imu_ns is not None:
            self._release(self._newest_imu_ns)

    def _release(self, until_ns: int | None) -> None:
        while self._pending and (until_ns is None or self._pending[0][0] <= until_ns):
            _, meas = self._pending.popleft()
            self.estimator.feed_visual(meas)

