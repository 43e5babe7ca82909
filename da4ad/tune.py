"""Pipeline stage: ``da4ad tune LOG... --map MAP.db --out CONFIG``.

Each log (with ground truth) is streamed once through the pipeline with the base config to get
its DA4AD measurements (priors from the filter, as in a replay); then the fusion-only search of
:func:`da4ad.fusion.tuning.tune` (R inflation, IMU densities, gate) runs on those recorded inputs
many times, minimizing horizontal error while keeping NEES consistent, and the tuned fusion config
is written with a short report as its header.

``da4ad tune LOG... --no-truth --map MAP.db --out CONFIG [--check LOG...]``: the logs need no
ground truth (any truth they hold is not read); the same parameters are searched from each
sensor's NIS and the whiteness of its innovations alone
(:func:`da4ad.fusion.tuning.tune_no_truth`, seeded), and the tuned model is scored against the
truth of the ``--check`` logs (horizontal RMS and NEES, base config vs tuned).

``--latency`` (either form) first estimates a constant camera latency (exposure to stamp) from
the recorded DA4AD measurements re-stamped by each candidate
(:func:`da4ad.fusion.tuning.estimate_latency`), the noise search then runs on the re-stamped
measurements; ``--profile-out PROFILE.yaml`` writes a copy of the sensor profile (the given one,
or the simulator's) with the cameras' ``latency_s`` moved by the estimate
(:func:`write_latency_profile`).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import yaml

from da4ad.fusion.config import load_fusion_config
from da4ad.fusion.dataset import Dataset, Truth
from da4ad.fusion.tuning import (LatencyEstimate, LatencySearch, NoTruthReport, TuneReport, TuneSpace,
                                 save_config, tune, tune_no_truth)
from da4ad.io.errors import InputError, LogError, MapError
from da4ad.io.outputs import atomic_write_text
from da4ad.io.profile import SensorProfile
from da4ad.io.records import GnssFix, ImuSample, PoseStamped, VisualMeasurement
from da4ad.visual_meas.frames import resolve_profile

from .pipeline import MapHeightMap, Pipeline
from .replay_config import ReplayConfig, preset_path
from .source import LogSource

log = logging.getLogger(__name__)


def record_dataset(log_path: Path, map_path: Path, config: ReplayConfig,
                   weights: str | Path | None = None, start_s: float | None = None,
                   end_s: float | None = None, truth: bool = True,
                   profile: SensorProfile | None = None) -> Dataset:
    """One log's IMU, GNSS, ground truth and DA4AD measurements (from a streaming pass) in the
    window [start_s, end_s) s after its first message (default: all of it). truth False: the
    ground truth is neither needed nor read (the dataset's truth is None). ``profile``: where
    the sensors and the truth poses are in the log (None: the simulator's, renamed by
    ``config.topics``)."""
    source = LogSource.open(log_path, config, map_path, profile, start_s=start_s, end_s=end_s, truth=truth)
    if truth and source.truth is None:
        raise LogError(f"{log_path}: tuning needs ground truth ({source.no_truth_reason()}; or --no-truth: "
                       f"tune from NIS alone)")
    pipe = Pipeline.from_config(config, map_path, weights, T_body_imu=source.sensors.imu_mount(),
                                gnss_lever_arm=source.sensors.gnss_lever_arm(), profile=source.profile)
    imu: list[ImuSample] = []
    gnss: list[GnssFix] = []
    poses: list[PoseStamped] = []
    meas: list[VisualMeasurement] = []
    pipe.on_measurement(meas.append)
    pipe.on_imu(imu.append)
    pipe.on_gnss(gnss.append)
    source.feed(pipe, on_truth=poses.append)
    if not imu or (truth and not poses):
        pipe.close()
        raise LogError(f"{log_path}: no IMU{' or ground truth' if truth else ''} in the window "
                       f"{start_s}..{end_s} s")
    if pipe.localizer is None:  # from_config localizes against map_path: never without it
        pipe.close()
        raise MapError(f"{map_path}: the pipeline opened no map")
    height = MapHeightMap.from_map(pipe.localizer.map)  # before close() shuts the map
    pipe.close()
    return Dataset(imu, meas, Truth.from_poses(poses) if truth else None, gnss if config.gnss else [], height,
                   visual_delay_ns=_visual_delay_ns(pipe, meas), name=log_path.name)


def _visual_delay_ns(pipe: Pipeline, meas: list[VisualMeasurement]) -> int:
    """DA4AD's delay in the tuning runs, as the replay config has it (``latency.mode``): the
    fixed figure, the mean of the measured times (times scale), or none."""
    lat = pipe.config.latency
    if lat.mode == "fixed":
        return int(round((pipe.latency_ms or 0.0) * 1e6))
    delays = [m.timings.get("total_ms", 0.0) for m in meas]
    return int(np.mean(delays) * lat.scale * 1e6) if delays and lat.mode == "measured" else 0


def main(logs: list[Path], map_path: Path, out_path: Path, config: ReplayConfig,
         weights: str | Path | None = None, start_s: float | None = None,
         end_s: float | None = None, keep_imu: bool = False,
         error_state: bool = False, no_truth: bool = False, check: list[Path] | None = None,
         seed: int = 0, profile: SensorProfile | None = None, latency: bool = False,
         profile_out: Path | None = None) -> tuple[Path, TuneReport | NoTruthReport]:
    """Tune the fusion config named by ``config.fusion`` on ``logs`` (each in the window
    [start_s, end_s) s after its first message); write it to ``out_path``. keep_imu: search
    only the DA4AD inflation and gate, the IMU densities stay the base config's; error_state:
    search DA4AD's and GNSS's correlated-error states too (each one's fraction, 0 = off, and
    correlation time: :meth:`~da4ad.fusion.tuning.TuneSpace.with_error_state`); no_truth: tune
    from NIS and innovation whiteness without reading any truth (``seed`` orders the search),
    then score base and tuned config on the ``check`` logs' truth; profile: where the sensors
    are in every log (None: the simulator's, renamed by ``config.topics``); latency: estimate
    a constant camera latency first (:class:`~da4ad.fusion.tuning.LatencySearch`'s defaults);
    profile_out: with latency, write the profile with the estimate there."""
    if check and not no_truth:
        raise InputError("--check goes with --no-truth (a tune with truth scores its own logs)")
    if profile_out is not None and not latency:
        raise InputError("--profile-out goes with --latency (it writes the estimated camera latency)")
    if profile_out is not None and not Path(profile_out).parent.is_dir():
        raise InputError(f"--profile-out {profile_out}: no folder {Path(profile_out).parent}")
    if profile_out is not None and Path(profile_out).resolve() == Path(out_path).resolve():
        raise InputError(f"--profile-out {profile_out} is the tuned config --out as well")
    base = load_fusion_config(preset_path("fusion", config.fusion))
    datasets = []
    for path in logs:
        log.info("recording DA4AD measurements of %s", path)
        datasets.append(record_dataset(Path(path), map_path, config, weights, start_s, end_s,
                                       truth=not no_truth, profile=profile))
    space = TuneSpace().keeping_imu() if keep_imu else TuneSpace()
    space = space.with_error_state() if error_state else space
    report: TuneReport | NoTruthReport
    if no_truth:
        checks = [record_dataset(Path(p), map_path, config, weights, start_s, end_s, profile=profile)
                  for p in check or []]
        tuned, report = tune_no_truth(datasets, base, space, seed=seed, check=checks,
                                      latency=LatencySearch() if latency else None)
    else:
        tuned, report = tune(datasets, base, space, latency=LatencySearch() if latency else None)
    out = save_config(tuned, out_path, header=report.text())
    if profile_out is not None and report.latency is not None:
        write_latency_profile(resolve_profile(profile, config.topics), report.latency, config.cameras,
                              Path(profile_out), [Path(p).name for p in logs])
    return out, report


def latency_profile(profile: SensorProfile, latency_s: float, cameras: Sequence[str]) -> SensorProfile:
    """``profile`` with ``latency_s`` (s) added to the ``latency_s`` of each camera entry that
    ``cameras`` use (by name, or the pattern entry that stands for them): the measurements
    were recorded with the profile's latencies taken off, so the estimate is on top of them."""
    used = set(cameras)
    entries = []
    for c in profile.cameras or []:
        if c.is_pattern or c.name in used:
            c = c.model_copy(update={"latency_s": round((c.latency_s or 0.0) + latency_s, 6)})
        entries.append(c)
    return profile.model_copy(update={"cameras": entries if profile.cameras is not None else None})


def write_latency_profile(profile: SensorProfile, estimate: LatencyEstimate, cameras: Sequence[str],
                          path: Path, logs: Sequence[str] = ()) -> Path:
    """Write ``profile`` with the adopted camera latency (:func:`latency_profile`; a latency
    not adopted leaves the latencies as they were, and the header says why) as YAML, atomically;
    it loads with :func:`~da4ad.io.profile.load_profile`."""
    out = latency_profile(profile, estimate.applied_s, cameras)
    head = [f"Sensor profile written by da4ad tune --latency{' on ' + ', '.join(logs) if logs else ''}; "
            f"keys and units as in da4ad.io.profile.SensorProfile (configs/profiles/sim.yaml).",
            *estimate.text().splitlines(),
            "cameras[].latency_s: the given latency plus the adopted estimate (s)."]
    text = "".join(f"# {line}\n" for line in head)
    text += yaml.safe_dump(out.model_dump(mode="json"), sort_keys=False)
    return atomic_write_text(path, text)
