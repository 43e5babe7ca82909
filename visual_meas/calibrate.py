"""Pipeline stage ``calibrate``: the covariance calibration and the N/A limits of a network.

Run after training (:func:`calibration_record`, from :func:`~.train.main`) or alone on existing
weights (:func:`recalibrate`, ``da4ad calibrate``):

1. a map of the cached map frames of ``calibration.segment`` (the training segment, or the
   validation strip: the margin between the training end and the held-out start, never trained
   on, never evaluated) or of the whole route of ``calibration.data_dir`` (a data set of its own:
   another town, never trained on; WFPS, as build-map);
2. the localizer (factor 1, no N/A check) on ``calibration.frames`` fresh pairs there: errors,
   raw covariances and per-level marginal stds (:func:`calibration_samples`);
3. on frames never trained on, the N/A limits chosen (``calibration.na_search``: of a grid, the
   most accurate rule that keeps as many frames as the configured check; applied with
   ``na_search.apply``, :func:`choose_na_limits`);
4. the factor (and spread model) fitted on the frames the limits accept (the math is
   :mod:`.calibration`'s), written as the weights' JSON ``calibration`` entry.
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from da4ad.io.errors import InputError
from da4ad.io.profile import SensorProfile
from da4ad.io.records import CameraFrame

from .calibration import (calibrate, na_rule_rows, offset_errors, over_limits, rank_na_rules, rescale,
                          resolve_na_limits)
from .config import NaSearchConfig, TrainConfig, load_localizer_config
from .dataset import PairSampler, Segment, TrainingCache, build_cache
from .localizer import Localizer
from .mapdb import MapDB
from .mapping import MapInputFrame, write_map
from .matching import WFM
from .model import LFE
from .network import load_network, read_sidecar, resolve_device, write_network_files

log = logging.getLogger(__name__)



# ---- the stage --------------------------------------------------------------------------------------

def work_folder(data_dir: str | Path, out: Path, work_dir: str | Path | None) -> Path:
    """The work folder (created): ``work_dir``, default DATA_DIR/da4ad_train/<out stem>."""
    work = Path(work_dir) if work_dir is not None else Path(data_dir) / "da4ad_train" / out.stem
    work.mkdir(parents=True, exist_ok=True)
    return work


def calibration_record(lfe: LFE, wfm: WFM, data_dir: str | Path, conf: TrainConfig, work: Path,
                       device: torch.device, progress: bool = True,
                       profile: SensorProfile | None = None) -> dict[str, Any]:
    """Build (or keep) the cache of ``calibration.segment`` (or of the whole route of
    ``calibration.data_dir``), choose the N/A limits there when its frames were never trained on
    (``calibration.na_search``), fit on the frames they accept, and return the sidecar's
    ``calibration`` entry (factor, spread model, N/A limits, the frames' errors and N/A
    statistics). With calibration data and the spread method the model's shape comes from
    ``calibration.segment`` and its factor from the calibration data (:func:`~.calibration.rescale`)."""
    c = conf.calibration

    def samples(segment: Segment, source: str | Path) -> tuple[TrainingCache, np.ndarray, np.ndarray, np.ndarray]:
        if segment == "training":
            cache_dir = work / "cache"
            build_cache(source, conf.data, cache_dir, progress=progress, profile=profile)
        else:
            own = segment == "all"  # the calibration data set: its own trials, whatever data.trials says
            cache_dir = work / ("calibration_data_cache" if own else "calibration_cache")
            build_cache(source, conf.data.model_copy(update={"trials": None}) if own else conf.data,
                        cache_dir, progress=progress, segment=segment, online_spacing_m=c.spacing_m,
                        profile=profile)
        cache = TrainingCache(cache_dir)
        return (cache, *calibration_samples(lfe, wfm, cache, conf, work, device, progress))

    segment: Segment = "all" if c.data_dir is not None else c.segment
    cache, err, covs, stds = samples(segment, c.data_dir if c.data_dir is not None else data_dir)
    limits, search = _configured_na_limits(len(wfm.levels)), None
    if segment != "training" and c.na_search.enabled:  # frames never trained on choose the limits
        chosen, search = choose_na_limits(err, stds, c.na_search, limits)
        search["applied"] = c.na_search.apply
        limits = chosen if c.na_search.apply else limits
    ok = _accepted(stds, limits)
    stats = segment_statistics(err, stds, ok)
    log.info("calibration frames (%s): %s", cache.meta.get("segment", "training"), stats)
    extra: dict[str, Any] = {} if search is None else {"na_search": search}
    if segment == "all" and c.method == "spread":
        _, shape_err, shape_covs, shape_stds = samples(c.segment, data_dir)
        shape_ok = _accepted(shape_stds, limits)
        shape = calibrate(*_fit_frames(shape_err, shape_covs, shape_ok), "spread")
        if shape.spread is None:  # calibrate's "spread" method always fits one
            raise ValueError("calibrate: the spread fit returned no spread model")
        cal = rescale(*_fit_frames(err, covs, ok), shape.spread)
        extra["spread_shape"] = {"segment": c.segment, "samples": shape.samples, "factor": shape.factor,
                                 "nees_before": shape.before.as_dict(),
                                 "segment_errors": segment_statistics(shape_err, shape_stds, shape_ok)}
    else:
        cal = calibrate(*_fit_frames(err, covs, ok), c.method)
    log.info("calibration factor %.3g (%s on %d %s frames)", cal.factor, cal.method, cal.samples, segment)
    if search is not None and c.na_search.apply:  # the limits the localizer takes for these weights
        extra["na_max_std"] = limits_record(limits)
    return {**cal.as_dict(), "segment": segment, "data_dir": c.data_dir,
            "segment_m": [round(cache.meta.get("begin_m", 0.0), 1),
                          round(cache.meta.get("end_m", cache.meta["training_end_m"]), 1)],
            "segment_errors": stats, **extra}


def recalibrate(conf: TrainConfig, data_dir: str | Path, weights: str | Path, out: str | Path | None = None,
                work_dir: str | Path | None = None, command: str = "", progress: bool = True,
                profile: SensorProfile | None = None) -> Path:
    """Fit the covariance calibration of existing weights anew (``da4ad calibrate``) and write it
    into the sidecar JSON of ``out`` (default: the weights' own); the network is not changed.
    ``profile``: where the sensors and poses are in the logs (None: the simulator's)."""
    weights = Path(weights)
    out = Path(out) if out is not None else weights
    work = work_folder(data_dir, out, work_dir)
    device = resolve_device(conf.device)
    lfe, wfm, _ = load_network(weights, device)
    lfe.eval()
    wfm.eval()
    sidecar = read_sidecar(weights)
    t = time.perf_counter()
    calib = calibration_record(lfe, wfm, data_dir, conf, work, device, progress, profile)
    calib["recalibrated"] = {"command": command, "seconds": round(time.perf_counter() - t, 1),
                             "previous": {k: sidecar.get("calibration", {}).get(k)
                                          for k in ("factor", "method", "segment", "na_max_std")}}
    return write_network_files(weights if out != weights else None, out, {**sidecar, "calibration": calib},
                          command)


def calibration_samples(lfe: LFE, wfm: WFM, cache: TrainingCache, conf: TrainConfig, work: Path,
                        device: torch.device, progress: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Map of the cache's map frames, the localizer (factor 1, no N/A check) on fresh pairs of its
    online frames: the errors (N, 3) (m, m, rad), uncalibrated covariances (N, 3, 3) and raw
    marginal stds per cascade level (N, levels, 3) of every frame that reached the matcher."""
    map_path = work / "calibration_map.db"
    mconf = conf.mapping.model_copy(update={"cameras": list(cache.camera_order), "sift": False})

    def frames():
        for m in range(len(cache.map_poses)):
            cams = [cache.cameras[c] for c in cache.camera_order]
            yield MapInputFrame(int(cache.meta["map"]["stamps"][m]), cache.map_poses[m],
                                [np.asarray(cache.map_images[m, k]) for k in range(len(cams))], cams,
                                [cache.candidates(m, k) for k in range(len(cams))])

    stamps = cache.meta["map"]["stamps"]  # the bar: seconds of the map frames' log, ending at the last
    write_map(frames(), mconf, map_path, lfe, device, {"purpose": "calibration"}, progress,
              span_ns=(int(stamps[0]), int(stamps[-1])))
    sampler = PairSampler(cache, conf.sampler.model_copy(update={"brightness": 0.0, "contrast": 0.0}),
                          tuple(sorted({int(lv["scale"]) for lv in wfm.levels})),
                          conf.seed + conf.calibration.seed_offset, conf.data.cameras)
    errors, covs, level_stds = [], [], []
    with MapDB.open(map_path) as db:
        # the packaged online settings with factor 1 and no N/A check: every frame yields its raw
        # covariance; the caller applies the N/A limits
        lconf = load_localizer_config(None, {"calibration_factor": 1.0, "device": str(device), "na_max_std": []})
        loc = Localizer(db, (lfe, wfm, {}), lconf)
        for i in tqdm(range(conf.calibration.frames), desc="calibrate", disable=not progress, leave=False):
            p = sampler.pair(i)
            frame = CameraFrame(0, p.camera.name, p.online, p.camera)
            vm = loc.localize([frame], p.T_world_prior)
            if "std_levels" not in vm.marginals:  # N/A before matching (no map frame, image)
                continue
            level_stds.append(vm.marginals["std_levels"])
            errors.append(offset_errors(vm.offset[None], p.truth[None])[0])
            covs.append(vm.covariance)  # factor 1: raw volume covariance + floor
    if not errors:
        raise InputError("calibration: no calibration frame reached the matcher")
    return np.array(errors), np.array(covs), np.array(level_stds)


def _configured_na_limits(levels: int) -> list[np.ndarray]:
    """The packaged localizer config's N/A limits (its null: DEFAULT_NA_MAX_STD) as (3,) arrays;
    the JSON of the weights being calibrated is not consulted (its limits are what is chosen)."""
    limits, _ = resolve_na_limits(load_localizer_config().na_max_std, {}, levels)
    return [np.array(lim.values()) for lim in limits]


def _accepted(stds: np.ndarray, limits: list[np.ndarray]) -> np.ndarray:
    """(N,) bool: the frames whose stds (N, levels, 3) pass the N/A limits."""
    return np.asarray(~over_limits(stds, limits).any(axis=(-2, -1)))


def choose_na_limits(errors: np.ndarray, stds: np.ndarray, search: NaSearchConfig,
                     configured: list[np.ndarray]) -> tuple[list[np.ndarray], dict[str, Any]]:
    """Score the search's grid on the frames (errors (N, 3), stds (N, levels, 3)) and return the
    chosen limits, one (3,) per level (the configured ones, padded, when no candidate keeps as
    many frames, at least max(10, 10 %) of them, and is more accurate), with a record for the
    JSON: the configured and the chosen rule's figures and the most accurate candidates."""
    levels = stds.shape[1]
    base = np.full((1, levels, 3), math.inf)
    for li, lim in enumerate(configured):
        base[0, li] = lim
    rules = np.concatenate([base, search.rules(levels)])  # 0: the configured rule
    rows = na_rule_rows(errors, stds, rules)
    scales = search.scales()
    floor = max(rows[0]["available_pct"] - search.availability_slack_pct,
                100.0 * max(10, 0.1 * len(errors)) / max(len(errors), 1))  # too few frames: no fit either

    def entry(i: int) -> dict[str, Any]:
        return {"na_max_std": limits_record(list(rules[i])), "score": scales.score(rows[i]), **rows[i]}

    ranked = rank_na_rules(rows, scales, floor)  # the configured rule (0) wins ties
    if not ranked:
        log.warning("N/A search: no rule keeps %.0f %% of the %d calibration frames; keeping the configured "
                    "limits", floor, len(errors))
    pick = ranked[0] if ranked else 0
    kept = [i for i in ranked if i != 0]
    record = {"frames": int(len(errors)), "candidates": int(len(rules) - 1), "min_available_pct": floor,
              "scales": {"rms_m": search.rms_scale_m, "lateral_rms_m": search.lateral_scale_m,
                         "yaw_rms_deg": search.yaw_scale_deg},
              "configured": entry(0), "chosen": entry(pick), "best": [entry(i) for i in kept[:12]]}
    log.info("N/A search: %s", record["chosen"])
    # every level kept (null: unchecked), so the localizer checks exactly what was scored here
    return list(rules[pick]), record


def limits_record(limits: list[np.ndarray]) -> list[dict[str, float | None]]:
    """JSON form of per-level limits (m, m, rad; inf: unchecked) as StdLimit fields (m, m, deg;
    null: unchecked), to 6 significant digits."""
    def val(v: float, deg: bool = False) -> float | None:
        return float(f"{math.degrees(v) if deg else v:.6g}") if math.isfinite(v) else None
    return [{"x_m": val(lim[0]), "y_m": val(lim[1]), "yaw_deg": val(lim[2], True)} for lim in limits]


def segment_statistics(err: np.ndarray, stds: np.ndarray, ok: np.ndarray) -> dict[str, Any]:
    """Availability and errors of calibration frames (errors (N, 3), stds (N, levels, 3), ok (N,)
    the frames the N/A limits accept), with the quantiles of each level's std."""
    return {"frames": len(ok), "available_pct": float(100 * ok.mean()),
            "rms_x_m": _rms(err[ok, 0]), "rms_y_m": _rms(err[ok, 1]), "rms_yaw_deg": math.degrees(_rms(err[ok, 2])),
            "rms_x_all_m": _rms(err[:, 0]), "rms_y_all_m": _rms(err[:, 1]),
            "rms_yaw_all_deg": math.degrees(_rms(err[:, 2])),
            # quantiles (50, 90, 99 %) of each level's marginal std (m, m, deg): where the N/A
            # limits sit in the distribution
            "std_quantiles": {f"level{li}": {q: [float(v) for v in np.quantile(
                stds[:, li] * [1.0, 1.0, 180.0 / np.pi], float(q) / 100, axis=0)]
                for q in ("50", "90", "99")} for li in range(stds.shape[1])}}


def _fit_frames(err: np.ndarray, covs: np.ndarray, ok: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The frames the fit uses: those the N/A limits accept (all, with a warning, when too few)."""
    if ok.sum() < max(10, 0.1 * len(ok)):
        log.warning("calibration: only %d of %d frames pass the N/A check; fitting on all of them",
                    int(ok.sum()), len(ok))
        return err, covs
    return err[ok], covs[ok]


def _rms(v: np.ndarray) -> float:
    """Root mean square; NaN for no values."""
    return float(np.sqrt(np.mean(v ** 2))) if len(v) else math.nan
