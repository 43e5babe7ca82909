"""Pipeline stages ``evaluate`` (the paper's Tables 1 and 2 on our held-out data) and ``localize``
(a visual-only run over one log with a drifting prior).

evaluate: ``main(conf, data_dir, map_path, out_dir) -> Path`` reads the held-out segment (the
last 30 % of the route by arc length, the split of the weights' JSON) of trials 1..n, every
``frame_stride``-th camera frame, gives each frame a prior (by default ground truth composed
with a seeded uniform offset inside the coarse search range, the same for every method; or the
paper's protocol: each method's previous estimate moved by the ground-truth increment plus
noise; :class:`PriorConfig`) and runs

- DA4AD with one camera and with three cameras (when the map and logs hold the rig),
- the SIFT + PnP baseline with one and three cameras (the paper's HFNet++SIFT row),
- Table 2: WFPS / FPS maps x weighted / reduce marginalization, one camera (the FPS map is
  built from the mapping log unless given).

It writes ``evaluation.json`` (every row, per condition and overall, NEES before/after
calibration, latency per stage, map sizes), ``evaluation.md`` (the tables) and one CSV of
per-frame results per method, and returns the JSON's path. Errors are split into longitudinal
and lateral in the ground truth's body frame (:mod:`da4ad.core.metrics`).

localize: :func:`localize_log` runs the localizer over every camera frame of a log with a prior
from ground truth plus a drifting error (a Gauss-Markov / random-walk process, like integrated
IMU increments; or the paper's chained prior: the previous estimate plus the noisy ground-truth
increment) and writes ``localize.csv`` and ``summary.json``.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from da4ad.io.errors import InputError
from da4ad.io.outputs import AtomicFile, atomic_write_text
from da4ad.io.records import VisualMeasurement
from da4ad.io.profile import SensorProfile
from da4ad.io.progress import SpanBar, along_log
from da4ad.io.topics import TopicConfig
from da4ad.core.metrics import AccuracyRow, accuracy_row, markdown_table
from da4ad.core.se2 import compose_offset_matrix, planar_pose
from da4ad.core.so3 import yaw_of

from .calibration import nees, nees_report
from .config import DriftConfig, EvaluateConfig, PriorConfig, SplitConfig, load_localizer_config, load_mapping_config
from .dataset import RouteCoordinate, first_stamp_at, offset_transform, read_manifest, weights_split
from .frames import ImageCheck, LogSensors, PosedFrame, ground_truth_track, mismatch_reason, posed_frames
from .localizer import Localizer
from .mapdb import MapDB
from .network import default_weights_path, read_sidecar

log = logging.getLogger(__name__)


# ---- per-frame records --------------------------------------------------------------------------

@dataclass
class FrameResult:
    """One method on one frame: world (x, y, yaw) estimate and truth, the measurement, NEES."""

    trial: int
    condition: str
    stamp_ns: int
    truth: np.ndarray
    prior: np.ndarray
    truth_offset: np.ndarray
    m: VisualMeasurement
    estimate: np.ndarray
    nees: float = float("nan")


@dataclass
class MethodRun:
    """Every frame of one method."""

    name: str
    results: list[FrameResult] = field(default_factory=list)

    def rows(self) -> dict[str, AccuracyRow]:
        """Table 1 rows: one per condition (in trial order) and "overall"."""
        out: dict[str, AccuracyRow] = {}
        conds = list(dict.fromkeys(r.condition for r in self.results))
        for c in conds + ["overall"]:
            sel = [r for r in self.results if c == "overall" or r.condition == c]
            out[c] = accuracy_row(np.array([r.estimate for r in sel]), np.array([r.truth for r in sel]),
                                  np.array([r.m.available for r in sel]))
        return out

    def latency(self) -> dict[str, dict[str, float]]:
        """median / mean / p95 (ms) per timing key over frames where the stage ran."""
        keys = sorted({k for r in self.results for k in r.m.timings})
        out = {}
        for k in keys:
            v = np.array([r.m.timings[k] for r in self.results if k in r.m.timings])
            out[k] = {"median": float(np.median(v)), "mean": float(np.mean(v)), "p95": float(np.quantile(v, 0.95)),
                      "n": int(v.size)}
        return out

    def na_reasons(self) -> dict[str, int]:
        """N/A frames per reason (numbers stripped so that reasons group)."""
        c = Counter(r.m.reason.split(" (")[0] for r in self.results if not r.m.available)
        return dict(c.most_common())


def frame_result(trial: int, condition: str, T_true: np.ndarray, T_prior: np.ndarray, truth_offset: np.ndarray,
                 m: VisualMeasurement) -> FrameResult:
    """Estimate and NEES of one measurement against the truth."""
    est = planar_pose(compose_offset_matrix(T_prior, m.offset)) if m.available else planar_pose(T_prior)
    r = FrameResult(trial, condition, int(m.stamp_ns), planar_pose(T_true), planar_pose(T_prior), truth_offset, m, est)
    if m.available and np.all(np.isfinite(m.covariance)):
        e = m.offset - truth_offset
        e[2] = (e[2] + math.pi) % (2 * math.pi) - math.pi
        try:
            r.nees = float(nees(e[None], m.covariance[None])[0])
        except InputError:
            r.nees = float("nan")
    return r


CSV_FIELDS = ["trial", "condition", "stamp_ns", "available", "reason", "x", "y", "yaw", "gt_x", "gt_y", "gt_yaw",
              "prior_x", "prior_y", "prior_yaw", "dx", "dy", "dyaw", "true_dx", "true_dy", "true_dyaw",
              "err_long_m", "err_lat_m", "err_yaw_deg", "std_x_m", "std_y_m", "std_yaw_deg", "corr_xy", "corr_xyaw",
              "corr_yyaw", "nees", "lfe_ms", "match_ms", "total_ms"]


def level_fields(levels: int) -> list[str]:
    """CSV columns of each cascade level (coarse first): its estimate (dx, dy m, dyaw rad, in
    the prior's body frame, yaw wrapped) and raw marginal stds (m, m, deg)."""
    return [f"level{i}_{k}" for i in range(levels)
            for k in ("dx", "dy", "dyaw", "std_x_m", "std_y_m", "std_yaw_deg")]


def write_csv(path: Path, results: list[FrameResult]) -> None:
    """Per-frame results as CSV (errors in the truth's body frame), with each cascade level's
    estimate and raw stds where the frame reached the matcher."""
    from da4ad.core.metrics import body_frame_errors

    levels = max((len(r.m.marginals["std_levels"]) for r in results if "std_levels" in r.m.marginals), default=0)
    with AtomicFile(path, "w", newline="") as f:  # temp name, fsync, rename (da4ad.io.outputs)
        w = csv.DictWriter(f, CSV_FIELDS + level_fields(levels), restval="")
        w.writeheader()
        for r in results:
            e = body_frame_errors(r.estimate[None], r.truth[None])[0]
            C = r.m.covariance
            sd = np.sqrt(np.abs(np.diag(C))) if np.all(np.isfinite(C)) else np.full(3, np.nan)
            corr = lambda i, j: C[i, j] / (sd[i] * sd[j]) if np.all(np.isfinite(sd)) and sd[i] * sd[j] > 0 else float("nan")  # noqa: E731
            w.writerow({
                "trial": r.trial, "condition": r.condition, "stamp_ns": r.stamp_ns, "available": int(r.m.available),
                "reason": r.m.reason, "x": r.estimate[0], "y": r.estimate[1], "yaw": r.estimate[2],
                "gt_x": r.truth[0], "gt_y": r.truth[1], "gt_yaw": r.truth[2], "prior_x": r.prior[0],
                "prior_y": r.prior[1], "prior_yaw": r.prior[2], "dx": r.m.offset[0], "dy": r.m.offset[1],
                "dyaw": r.m.offset[2], "true_dx": r.truth_offset[0], "true_dy": r.truth_offset[1],
                "true_dyaw": r.truth_offset[2], "err_long_m": e[0], "err_lat_m": e[1],
                "err_yaw_deg": math.degrees(e[2]), "std_x_m": sd[0], "std_y_m": sd[1],
                "std_yaw_deg": math.degrees(sd[2]), "corr_xy": corr(0, 1), "corr_xyaw": corr(0, 2),
                "corr_yyaw": corr(1, 2), "nees": r.nees, "lfe_ms": r.m.timings.get("lfe_ms", ""),
                "match_ms": r.m.timings.get("match_ms", ""), "total_ms": r.m.timings.get("total_ms", ""),
                **_level_values(r.m.marginals)})


def _level_values(marginals: dict[str, np.ndarray]) -> dict[str, float]:
    """The :func:`level_fields` values of one frame's marginals ({} when it never reached the
    matcher)."""
    if "std_levels" not in marginals:
        return {}
    sd, off = marginals["std_levels"], marginals["offset_levels"].copy()
    off[:, 2] = (off[:, 2] + math.pi) % (2 * math.pi) - math.pi
    rows = np.column_stack([off, sd[:, :2], np.degrees(sd[:, 2:])])
    return dict(zip(level_fields(len(sd)), rows.ravel().tolist()))


# ---- held-out frames ------------------------------------------------------------------------------

def held_out_frames(log_path: Path, cameras: list[str], route: RouteCoordinate, split: SplitConfig,
                    stride: int, max_frames: int | None, topics: TopicConfig = TopicConfig(),
                    profile: SensorProfile | None = None, progress: bool = False, desc: str = "held-out frames"
                    ) -> Iterator[PosedFrame]:
    """Every stride-th frame of a log inside the held-out segment (arc length >= its start),
    posed by the profile's truth_pose. ``progress``: a bar over the seconds of log read, from the
    segment's start to the end of the log's truth, ending there once the frames are done."""
    s0 = route.held_out_start_m(split)
    start = first_stamp_at(log_path, route, s0, topics, profile)  # frames are read from there on
    if start is None:
        return
    end = ground_truth_track(log_path, topics, profile=profile).end_ns if progress else start
    frames = posed_frames(log_path, cameras, topics, 0.0, start_ns=start, profile=profile, poses="truth")
    n = 0
    with SpanBar(desc, start, end, progress) as bar:  # left by return or the end: at its total
        for k, pf in enumerate(frames):
            bar.at(pf.stamp_ns)
            if k % stride:
                continue
            T = pf.T_world_body
            if route.arc_length(T[None, :2, 3], [float(yaw_of(T[:3, :3]))])[0] < s0:
                continue
            yield pf
            n += 1
            if max_frames is not None and n >= max_frames:
                return


def draw_prior(T_true: np.ndarray, rng: np.random.Generator, conf: PriorConfig) -> tuple[np.ndarray, np.ndarray]:
    """(T_world_prior, truth offset (3,)) with T_true = T_prior @ T(truth), truth uniform."""
    d = np.array([rng.uniform(-conf.range_m, conf.range_m), rng.uniform(-conf.range_m, conf.range_m),
                  math.radians(rng.uniform(-conf.range_deg, conf.range_deg))])
    return T_true @ np.linalg.inv(offset_transform(d)), d


def increment_noise(dt: float, sigma_m: float, sigma_deg: float, rng: np.random.Generator) -> np.ndarray:
    """White noise (dx m, dy m, dyaw rad) over dt seconds for densities sigma_m (m/sqrt(s)) and
    sigma_deg (deg/sqrt(s))."""
    q = np.array([sigma_m, sigma_m, math.radians(sigma_deg)])
    return rng.normal(size=3) * q * math.sqrt(max(dt, 0.0))


def chained_prior(T_estimate: np.ndarray, T_true_before: np.ndarray, T_true: np.ndarray,
                  noise: np.ndarray) -> np.ndarray:
    """The paper's prior (4x4 T_world_prior): the previous estimate moved by the ground-truth
    increment since then, times a noise offset (dx, dy, dyaw) in the prior's body frame."""
    return T_estimate @ np.linalg.inv(T_true_before) @ T_true @ offset_transform(noise)


def map_cameras(map_path: str | Path) -> list[str]:
    """Camera names of a map's first frame."""
    with MapDB.open(map_path) as db:
        ids = db.frame_ids()
        if not ids:
            raise InputError(f"{map_path}: the map has no frames")
        return [c.name for c in db.frame(ids[0]).cameras]


# ---- evaluate ---------------------------------------------------------------------------------------

def main(conf: EvaluateConfig, data_dir: str | Path, map_path: str | Path, out_dir: str | Path,
         weights: str | Path | None = None, map_fps: str | Path | None = None,
         topics: TopicConfig = TopicConfig(), progress: bool = True, route_log: str | Path | None = None,
         profile: SensorProfile | None = None) -> Path:
    """Run every method on the held-out frames; write evaluation.json / .md and per-method CSVs.

    route_log: the log whose mapping poses define the route's arc length (default: the data's
    trial 0). Data simulated for a part of the route only (``da4ad simulate --segment``) must
    name the full route's mapping log here, or the held-out share would be taken of the part.
    profile: where the sensors and poses are in the logs (None: the simulator's, renamed by
    ``topics``); the online trials are scored against its truth_pose."""
    from .baseline import SiftBaseline
    from .mapping import read_report, report_dict
    from .mapping import main as build_map

    data_dir, map_path, out_dir = Path(data_dir), Path(map_path), Path(out_dir)
    weights = Path(weights) if weights is not None else default_weights_path()
    info = read_sidecar(weights)
    split = conf.split or weights_split(info)
    manifest, trials = read_manifest(data_dir)
    route_ref = Path(route_log) if route_log is not None else [t for t in trials if t.index == 0][0].path
    route = RouteCoordinate(ground_truth_track(route_ref, topics, profile=profile, kind="mapping"))
    online = [t for t in trials if t.index != 0 and (conf.trials is None or t.index in conf.trials)]
    if not online:
        raise InputError(f"{data_dir}: no online trial to evaluate (trials {conf.trials})")
    log_cams = list(manifest.get("cameras", [conf.one_camera]))
    mcams = map_cameras(map_path)
    has_rig = all(c in log_cams for c in conf.rig) and all(c in mcams for c in conf.rig)
    methods = [m for m in conf.methods if has_rig or not m.endswith("3cam")]
    skipped = [m for m in conf.methods if m not in methods]
    if skipped:
        log.warning("no three-camera rig in the logs/map: %s skipped", skipped)
    read_cams = conf.rig if has_rig else [conf.one_camera]

    lconf = load_localizer_config(None, conf.localizer)
    runs: dict[str, MethodRun] = {}
    locs: dict[str, tuple[Localizer, list[str], str | None]] = {}
    db = MapDB.open(map_path)
    if "da4ad_1cam" in methods:
        locs["da4ad_1cam"] = (Localizer(db, weights, lconf.model_copy(update={"cameras": [conf.one_camera]})),
                              [conf.one_camera], None)
    if "da4ad_3cam" in methods:
        locs["da4ad_3cam"] = (Localizer(db, weights, lconf.model_copy(update={"cameras": list(conf.rig)})),
                              list(conf.rig), None)
    sift = SiftBaseline.load(map_path, conf.baseline) if any(m.startswith("sift") for m in methods) else None
    out_dir.mkdir(parents=True, exist_ok=True)  # only once every input has been read and checked
    fps_db = None
    if conf.table2:
        if map_fps is None:
            mapping_log = [t for t in trials if t.index == 0][0].path
            with MapDB.open(map_path) as mdb:
                mconf = dict(mdb.meta.get("config", {}))
            mconf.update({"keypoints": "fps", "cameras": [conf.one_camera], "sift": False})
            map_fps = build_map(load_mapping_config(None, mconf), mapping_log, out_dir / "map_fps.db", weights,
                                topics, progress=progress, profile=profile)
        fps_db = MapDB.open(map_fps)
        base = lconf.model_copy(update={"cameras": [conf.one_camera]})
        one = locs.get("da4ad_1cam", (Localizer(db, weights, base), [conf.one_camera], None))[0]
        fps_loc = Localizer(fps_db, weights, base)
        locs["table2_wfps_reduce"] = (one, [conf.one_camera], "reduce")
        locs["table2_wfps_weighted"] = (one, [conf.one_camera], "weighted")
        locs["table2_fps_reduce"] = (fps_loc, [conf.one_camera], "reduce")
        locs["table2_fps_weighted"] = (fps_loc, [conf.one_camera], "weighted")
    for name in [*methods, *(k for k in locs if k.startswith("table2"))]:
        runs[name] = MethodRun(name)

    t_start = time.perf_counter()
    total = 0
    pc = conf.prior
    for t in online:
        frames = held_out_frames(t.path, read_cams, route, split, conf.frame_stride, conf.max_frames_per_trial,
                                 topics, profile, progress, f"evaluate trial {t.index} {t.name}")
        last_estimate: dict[str, np.ndarray] = {}  # method -> its estimate (T_world_body) at the previous frame
        last_truth, last_ns = None, 0
        for k, pf in enumerate(frames):
            rng = np.random.default_rng([conf.seed, t.index, k])
            T_true = pf.T_world_body
            T_uniform, d_uniform = draw_prior(T_true, rng, pc)
            # drawn on every frame, so the noise is the same for every method
            noise = increment_noise((pf.stamp_ns - last_ns) * 1e-9, pc.sigma_m, pc.sigma_deg, rng)

            def prior_of(name: str) -> tuple[np.ndarray, np.ndarray]:
                if pc.mode == "uniform" or name not in last_estimate or last_truth is None:
                    return T_uniform, d_uniform
                T_prior = chained_prior(last_estimate[name], last_truth, T_true, noise)
                return T_prior, planar_pose(np.linalg.inv(T_prior) @ T_true)

            def record(name: str, localize: Callable[[np.ndarray], VisualMeasurement]) -> None:
                T_prior, d = prior_of(name)
                m = localize(T_prior)
                runs[name].results.append(frame_result(t.index, t.condition, T_true, T_prior, d, m))
                last_estimate[name] = compose_offset_matrix(T_prior, m.offset) if m.available else T_prior

            cf = {f.camera: f for f in pf.camera_frames()}
            for name, (loc, cams, marg) in locs.items():
                if name in ("table2_wfps_reduce",) and "da4ad_1cam" in runs:
                    continue  # the same run as da4ad_1cam (filled in below)
                record(name, lambda T: loc.localize([cf[c] for c in cams], T, marg))  # called at once: no late binding
            for name in ("sift_1cam", "sift_3cam"):
                if name in runs and sift is not None:
                    sift_cams = [conf.one_camera] if name == "sift_1cam" else list(conf.rig)
                    record(name, lambda T: sift.localize([cf[c] for c in sift_cams], T))
            last_truth, last_ns = T_true, int(pf.stamp_ns)
            total += 1
    if "table2_wfps_reduce" in runs and "da4ad_1cam" in runs:
        runs["table2_wfps_reduce"].results = runs["da4ad_1cam"].results
    wall = time.perf_counter() - t_start
    db.close()
    if fps_db is not None:
        fps_db.close()
    if total == 0:
        raise InputError(f"{data_dir}: no held-out frame found (held-out segment from "
                         f"{route.held_out_start_m(split):.0f} m of {route.length_m:.0f} m)")

    # ---- outputs ----
    for name, run in runs.items():
        write_csv(out_dir / f"frames_{name}.csv", run.results)
    k_cal = float(info.get("calibration", {}).get("factor", 1.0)) if lconf.calibration_factor is None \
        else float(lconf.calibration_factor)
    result: dict[str, Any] = {
        "data_dir": str(data_dir), "map": str(map_path), "map_fps": str(map_fps) if map_fps else None,
        "weights": str(weights), "config": conf.model_dump(mode="json"),
        "held_out": {"start_m": route.held_out_start_m(split), "route_length_m": route.length_m,
                     "split": split.model_dump(), "route_log": str(route_ref)},
        "frames": total, "wall_s": wall, "calibration_factor": k_cal, "skipped_methods": skipped,
        "maps": {"main": report_dict(read_report(map_path))}, "methods": {}}
    if map_fps:
        result["maps"]["fps"] = report_dict(read_report(map_fps))
    if locs:  # the N/A limits the DA4AD rows ran with, and where they came from (config, weights, default)
        loc0 = next(iter(locs.values()))[0]
        result["na_check"] = {"na_max_std": [lim.model_dump() for lim in loc0.na_limits], "source": loc0.na_source}
        result["lfe_precision"] = loc0.lfe_precision  # float32 or bfloat16 (lfe_precision auto resolved)
    for name, run in runs.items():
        used = [r for r in run.results if r.m.available and np.isfinite(r.nees)]
        v = np.array([r.nees for r in used])
        # per-frame factors (the spread model); a fixed factor where the localizer gave none
        k_frames = np.array([float(r.m.marginals.get("calibration_factor", k_cal)) for r in used])
        entry = {"rows": {c: row.as_dict() for c, row in run.rows().items()}, "latency_ms": run.latency(),
                 "na_reasons": run.na_reasons()}
        if name.startswith(("da4ad", "table2")):
            entry["nees_calibrated"] = nees_report(v).as_dict()
            entry["nees_uncalibrated"] = nees_report(v * k_frames).as_dict()
        else:
            entry["nees"] = nees_report(v).as_dict()
        result["methods"][name] = entry
    json_path = out_dir / "evaluation.json"
    md = markdown_report(result, runs)
    atomic_write_text(out_dir / "evaluation.md", md)
    atomic_write_text(json_path, json.dumps(result, indent=2, default=_json_default))
    print(md)
    return json_path


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o).__name__)


LABELS = {"da4ad_1cam": "DA4AD, 1 camera", "da4ad_3cam": "DA4AD, 3 cameras", "sift_1cam": "SIFT + PnP, 1 camera",
          "sift_3cam": "SIFT + PnP, 3 cameras", "table2_wfps_reduce": "WFPS + reduce",
          "table2_wfps_weighted": "WFPS + weighted", "table2_fps_reduce": "FPS + reduce",
          "table2_fps_weighted": "FPS + weighted"}


def markdown_report(result: dict, runs: dict[str, MethodRun]) -> str:
    """The tables as markdown: Table 1 overall, Table 1 per condition per method, Table 2,
    NEES and latency."""
    lines = [f"# DA4AD evaluation on the held-out segment ({result['frames']} frames, route from "
             f"{result['held_out']['start_m']:.0f} m of {result['held_out']['route_length_m']:.0f} m)", ""]
    main_rows = {LABELS[n]: r.rows()["overall"] for n, r in runs.items() if not n.startswith("table2")}
    lines += ["## Table 1: overall", "", markdown_table(main_rows), ""]
    for n, r in runs.items():
        if n.startswith("table2"):
            continue
        lines += [f"### {LABELS[n]}, per condition", "", markdown_table(r.rows()), ""]
    t2 = {LABELS[n]: r.rows()["overall"] for n, r in runs.items() if n.startswith("table2")}
    if t2:
        lines += ["## Table 2: keypoint selection x marginalization (1 camera)", "", markdown_table(t2), ""]
    lines += ["## Consistency (NEES of the calibrated 3x3 covariance, chi2(3))", "",
              "| method | frames | mean NEES | 95 % bounds of the mean | median | inside [0.216, 9.35] % | "
              "under 7.81 % | mean NEES uncalibrated |", "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for n, e in result["methods"].items():
        rep = e.get("nees_calibrated") or e.get("nees")
        unc = e.get("nees_uncalibrated", {}).get("mean", float("nan"))
        lo, hi = rep["anees_bounds"]
        lines.append(f"| {LABELS[n]} | {rep['n']} | {rep['mean']:.2f} | {lo:.2f}..{hi:.2f} | {rep['median']:.2f} | "
                     f"{rep['inside_95_pct']:.1f} | {rep['below_gate_pct']:.1f} | {unc:.2f} |")
    lines += ["", "## Latency per frame (ms, median / p95)", "",
              f"LFE in {result.get('lfe_precision', 'float32')}.", "", "| method | LFE | matching | total |",
              "|---|---:|---:|---:|"]
    for n, e in result["methods"].items():
        lat = e["latency_ms"]
        cell = lambda k: f"{lat[k]['median']:.1f} / {lat[k]['p95']:.1f}" if k in lat else "-"  # noqa: E731
        lines.append(f"| {LABELS[n]} | {cell('lfe_ms')} | {cell('match_ms')} | {cell('total_ms')} |")
    maps = result.get("maps", {})
    if maps:
        lines += ["", "## Maps", ""]
        for k, m in maps.items():
            lines.append(f"- {k}: {m['frames']} frames over {m['route_length_m']:.0f} m; DA4AD "
                         f"{m['mb_per_km_da4ad']:.2f} MB/km, SIFT table {m['mb_per_km_sift']:.2f} MB/km, "
                         f"file {m['bytes_total'] / 1e6:.2f} MB")
    return "\n".join(lines) + "\n"


# ---- localize ---------------------------------------------------------------------------------------


def drift_step(e: np.ndarray, dt: float, conf: DriftConfig, rng: np.random.Generator) -> np.ndarray:
    """One step of the prior error (dx, dy, dyaw) process over dt seconds."""
    w = increment_noise(dt, conf.sigma_m, conf.sigma_deg, rng)
    if conf.tau_s is None:
        return e + w
    a = math.exp(-dt / conf.tau_s)
    # exact discretization of a first-order Gauss-Markov process with the same short-term density
    return a * e + w * math.sqrt((1 - a * a) * conf.tau_s / (2 * max(dt, 1e-9))) if dt > 0 else e


def localize_log(log_path: str | Path, map_path: str | Path, out_dir: str | Path, cameras: list[str] | None = None,
                 drift: DriftConfig = DriftConfig(), config: dict | str | Path | None = None,
                 weights: str | Path | None = None, stride: int = 1, topics: TopicConfig = TopicConfig(),
                 progress: bool = True, profile: SensorProfile | None = None) -> Path:
    """Visual-only localization over a log; writes localize.csv and summary.json into out_dir and
    returns the summary's path. ``profile``: where the cameras and the truth poses are in the log
    (None: the simulator's, renamed by ``topics``)."""
    log_path, out_dir = Path(log_path), Path(out_dir)
    cams = cameras or map_cameras(map_path)[:1]
    sensors = LogSensors.open(log_path, profile, topics=topics)
    sensors.check_cameras(cams)
    loc = Localizer(map_path, weights, config)
    rng = np.random.default_rng(drift.seed)
    e = np.array([rng.normal() * drift.initial_m, rng.normal() * drift.initial_m,
                  math.radians(rng.normal() * drift.initial_deg)])
    results: list[FrameResult] = []
    last_t: int | None = None
    last_T: np.ndarray | None = None
    last_est: np.ndarray | None = None
    # the frames' size, encoding and colour checked as a replay checks them (Pipeline)
    frames = posed_frames(log_path, cams, topics, poses="truth", sensors=sensors, check=ImageCheck())
    span = sensors.pose_track("truth")  # the bar: seconds of the log's truth, ending at its end
    for k, pf in enumerate(along_log(frames, f"localize {log_path.name}", span.start_ns, span.end_ns, progress)):
        if k % stride:
            continue
        T_true = pf.T_world_body
        dt = 0.0 if last_t is None else (pf.stamp_ns - last_t) / 1e9
        if drift.mode == "random_walk" or last_T is None or last_est is None:
            if last_t is not None:
                e = drift_step(e, dt, drift, rng)
            T_prior = T_true @ np.linalg.inv(offset_transform(e))
        else:
            # chained: the previous estimate moved by the ground-truth increment plus noise
            noise = increment_noise(dt, drift.sigma_m, drift.sigma_deg, rng)
            T_prior = chained_prior(last_est, last_T, T_true, noise)
        d = planar_pose(np.linalg.inv(T_prior) @ T_true)
        if pf.images:
            m = loc.localize(pf.camera_frames(), T_prior)
        else:  # every camera's frame rejected: N/A, as a replay has it
            m = VisualMeasurement.unavailable(pf.stamp_ns, planar_pose(T_prior), mismatch_reason(pf.rejected),
                                              tuple(pf.rejected))
        results.append(frame_result(0, "", T_true, T_prior, d, m))
        last_t, last_T = pf.stamp_ns, T_true
        last_est = compose_offset_matrix(T_prior, m.offset) if m.available else T_prior
    loc.close()
    if not results:
        raise InputError(f"{log_path}: no frames of cameras {cams}")
    out_dir.mkdir(parents=True, exist_ok=True)  # only once the log has been read
    write_csv(out_dir / "localize.csv", results)
    run = MethodRun("localize", results)
    v = np.array([r.nees for r in results if r.m.available and np.isfinite(r.nees)])
    summary = {"log": str(log_path), "map": str(map_path), "cameras": cams, "drift": drift.model_dump(),
               "frames": len(results), "accuracy": run.rows()["overall"].as_dict(), "nees": nees_report(v).as_dict(),
               "latency_ms": run.latency(), "na_reasons": run.na_reasons(),
               "prior_error_rms_m": float(np.sqrt(np.mean([np.sum(r.truth_offset[:2] ** 2) for r in results])))}
    path = out_dir / "summary.json"
    atomic_write_text(path, json.dumps(summary, indent=2, default=_json_default))
    return path
