"""Scoring and reporting of a replay: metrics.json, report.md and the plots.

Accuracy is the paper's Table 1 (da4ad.metrics) for the DA4AD measurements alone (at camera
epochs) and for the fused output (at every IMU epoch), against ground truth interpolated at the
same stamps. Consistency: NEES of the fused (x, y, yaw) with its own covariance, NIS of the DA4AD
updates. Plus latency per stage, the real-time factor, the status shares and every fault counted.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.stats import chi2

from da4ad.io.outputs import SIGINT_GUARD, AtomicFile, Outputs, as_outputs, sigint_noted
from da4ad.io.poses import PoseTrack
from da4ad.io.records import FilterStatus, PoseStamped
from da4ad.metrics import AccuracyRow, accuracy_row, body_frame_errors, markdown_table

from . import plots

if TYPE_CHECKING:
    from .pipeline import Pipeline, ReplayConfig
    from .replay import Recorder


@dataclass
class ReplayRecord:
    """Everything a report needs, as arrays (times in ns)."""

    t: np.ndarray  # (N,) fused epochs
    est: np.ndarray  # (N, 3) x, y, yaw
    cov3: np.ndarray  # (N, 3, 3)
    status: np.ndarray  # (N,)
    meas_t: np.ndarray  # (M,)
    meas_est: np.ndarray  # (M, 3), NaN where N/A
    meas_available: np.ndarray  # (M,)
    meas_accepted: np.ndarray  # (M,) used by the estimator
    meas_nis: np.ndarray  # (M,)
    timings: dict[str, np.ndarray]  # stage -> (M,) ms
    truth: PoseTrack | None
    counters: dict[str, Any]
    diagnostics: dict[str, Any]
    wall_s: float
    log_span_s: float
    info: dict[str, Any] = field(default_factory=dict)
    baseline_t: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    baseline_est: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # NaN where N/A
    baseline_available: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))

    @classmethod
    def build(cls, rec: "Recorder", truth: list[PoseStamped], pipe: "Pipeline", wall_s: float,
              log_span_s: float, log_path: str, map_path: str, interrupted: bool,
              config: "ReplayConfig") -> "ReplayRecord":
        from .pipeline import measured_pose

        meas = rec.meas
        meas_t = np.array([m.stamp_ns for m in meas], np.int64)
        avail = np.array([m.available for m in meas], bool)
        est = np.array([measured_pose(m) if m.available else [np.nan] * 3 for m in meas]).reshape(-1, 3)
        results = {r.stamp_ns: r for r in pipe.estimator.update_results() if r.kind == "visual"}
        accepted = np.array([m.stamp_ns in results and results[m.stamp_ns].outcome.name == "ACCEPTED"
                             for m in meas], bool)
        nis = np.array([results[m.stamp_ns].nis if m.stamp_ns in results else np.nan for m in meas])
        stages = sorted({k for m in meas for k in m.timings})
        timings = {k: np.array([m.timings.get(k, np.nan) for m in meas]) for k in stages}
        track = PoseTrack.from_poses(truth) if len(truth) >= 2 else None
        counters = {k: v for k, v in vars(pipe.counters).items()}
        base = pipe.baseline_measurements
        base_est = np.array([measured_pose(b) if b.available else [np.nan] * 3 for b in base]).reshape(-1, 3)
        return cls(np.array(rec.t, np.int64), np.column_stack([np.array(rec.xyz).reshape(-1, 3)[:, :2],
                                                               np.array(rec.yaw)]) if rec.t else np.zeros((0, 3)),
                   np.array(rec.cov3).reshape(-1, 3, 3), np.array(rec.status, int), meas_t, est, avail,
                   accepted, nis, timings, track, counters, pipe.estimator.diagnostics.as_dict(),
                   wall_s, log_span_s,
                   {"log": log_path, "map": map_path, "interrupted": interrupted,
                    "cameras": config.cameras, "estimator": pipe.estimator.__class__.__name__,
                    "latency_mode": config.latency.mode, "lfe_precision": pipe.localizer.lfe_precision if pipe.localizer else None},
                   np.array([b.stamp_ns for b in base], np.int64), base_est,
                   np.array([b.available for b in base], bool))


def _truth3(track: PoseTrack, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(mask of stamps inside the truth, truth (x, y, yaw) at those stamps)."""
    ok = track.covers(t)
    if not ok.any():
        return ok, np.zeros((0, 3))
    p, r = track.interpolate(t[ok])
    R = r.as_matrix()
    return ok, np.column_stack([p[:, :2], np.arctan2(R[:, 1, 0], R[:, 0, 0])])


def _stats(x: np.ndarray) -> dict[str, float]:
    x = x[np.isfinite(x)]
    if not len(x):
        return {"mean": float("nan"), "p50": float("nan"), "p95": float("nan"), "max": float("nan")}
    return {"mean": float(x.mean()), "p50": float(np.percentile(x, 50)),
            "p95": float(np.percentile(x, 95)), "max": float(x.max())}


def compute_metrics(r: ReplayRecord) -> tuple[dict[str, Any], dict[str, AccuracyRow], dict[str, np.ndarray]]:
    """(metrics dict for JSON, Table 1 rows, arrays for the plots)."""
    rows: dict[str, AccuracyRow] = {}
    arrays: dict[str, np.ndarray] = {}
    m: dict[str, Any] = {"info": r.info, "real_time_factor": r.log_span_s / max(r.wall_s, 1e-9),
                         "wall_s": r.wall_s, "log_span_s": r.log_span_s,
                         "fused_epochs": int(len(r.t)), "camera_epochs": int(len(r.meas_t)),
                         "visual_na_pct": float(100 * np.mean(~r.meas_available)) if len(r.meas_t) else float("nan"),
                         "visual_used_pct": float(100 * np.mean(r.meas_accepted)) if len(r.meas_t) else float("nan"),
                         "latency_ms": {k: _stats(v) for k, v in r.timings.items()},
                         "status_pct": {s.name: float(100 * np.mean(r.status == int(s))) if len(r.status) else 0.0
                                        for s in FilterStatus},
                         "faults": {**r.counters, "estimator": r.diagnostics}}
    nis = r.meas_nis[np.isfinite(r.meas_nis)]
    m["visual_nis"] = {"mean": float(nis.mean()) if len(nis) else float("nan"), "count": int(len(nis)),
                       "expected_mean": 3.0}
    if r.truth is not None and len(r.meas_t):
        ok, tr = _truth3(r.truth, r.meas_t)
        rows["DA4AD (visual only)"] = accuracy_row(np.nan_to_num(r.meas_est[ok]), tr, r.meas_available[ok])
        err = np.full((len(r.meas_t), 3), np.nan)
        sel = ok & r.meas_available
        err[sel] = body_frame_errors(r.meas_est[sel], _truth3(r.truth, r.meas_t[sel])[1])
        arrays["meas_err"] = err
    if r.truth is not None and len(r.baseline_t):
        ok, tr = _truth3(r.truth, r.baseline_t)
        rows["SIFT+PnP baseline (visual only)"] = accuracy_row(np.nan_to_num(r.baseline_est[ok]), tr,
                                                               r.baseline_available[ok])
        sel = r.baseline_available[ok]  # the error CDF's baseline curve (answered frames)
        arrays["baseline_err"] = body_frame_errors(r.baseline_est[ok][sel], tr[sel])
    if r.truth is not None and len(r.t):
        ok, tr = _truth3(r.truth, r.t)
        valid = r.status[ok] != int(FilterStatus.NOT_INIT)
        rows["fused"] = accuracy_row(r.est[ok], tr, valid)
        e = body_frame_errors(r.est[ok], tr)
        # Sigmas in the truth's body frame: rotate the horizontal covariance by the truth yaw.
        c, s = np.cos(tr[:, 2]), np.sin(tr[:, 2])
        Rt = np.stack([np.stack([c, s], -1), np.stack([-s, c], -1)], 1)  # world -> body
        Pb = np.einsum("nij,njk,nlk->nil", Rt, r.cov3[ok][:, :2, :2], Rt)
        sig = np.column_stack([np.sqrt(Pb[:, 0, 0]), np.sqrt(Pb[:, 1, 1]), np.sqrt(r.cov3[ok][:, 2, 2])])
        ev = np.column_stack([e[:, :2], e[:, 2]])
        try:
            nees = np.einsum("ni,ni->n", ev, np.linalg.solve(r.cov3[ok], ev[..., None])[..., 0])
        except np.linalg.LinAlgError:
            nees = np.full(len(ev), np.nan)
        lo, hi = chi2.ppf([0.025, 0.975], 3)
        good = np.isfinite(nees) & valid
        m["fused_nees"] = {"mean": float(nees[good].mean()) if good.any() else float("nan"),
                           "expected_mean": 3.0, "inside_95pct_bounds_pct":
                               float(100 * np.mean((nees[good] > lo) & (nees[good] < hi))) if good.any() else float("nan"),
                           "bounds": [float(lo), float(hi)]}
        arrays.update(fused_t=r.t[ok], fused_err=e, fused_sig=sig,
                      truth_xy=tr[:, :2], fused_xy=r.est[ok][:, :2])
    m["table1"] = {k: v.as_dict() for k, v in rows.items()}
    return m, rows, arrays


def _json_safe(o: Any) -> Any:
    if isinstance(o, dict):
        return {str(k): _json_safe(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_json_safe(v) for v in o]
    if isinstance(o, (np.floating, float)):
        return None if not np.isfinite(o) else float(o)
    if isinstance(o, (np.integer,)):
        return int(o)
    return o


REPORT_FILES = ("metrics.json", "report.md")
PLOT_FILES = ("trajectory.png", "errors.png", "availability.png", "error_cdf.png")


def write_report(out: Path | Outputs, r: ReplayRecord, plots_enabled: bool = True,
                 map_xy: np.ndarray | None = None) -> Path:
    """The PNG plots (optionally), then metrics.json and report.md into ``out`` (a folder, or the
    run's OutputSet, where they are staged for its commit); returns metrics.json's path.

    Interruptions. A Ctrl-C while the plots are drawn stops the plotting (the plot being drawn is
    absent, never truncated; one before the plots skips them), marks the run interrupted at stage
    "plots", still writes metrics.json and report.md (a Ctrl-C while the numbers are computed or
    the files are written does not cut them short: it acts after them), and then raises
    KeyboardInterrupt.
    ``r.info["interrupted"]`` / ``["interrupted_stage"]`` set by the caller (a replay interrupted
    while it processed the log) are reported the same way, without raising: metrics.json has
    ``complete``, ``interrupted``, ``interrupted_stage`` and ``reason`` at its top level."""
    outputs = as_outputs(out)
    with sigint_noted() as note:
        metrics, rows, arrays = compute_metrics(r)
        stopped = False
        if plots_enabled and "fused_t" in arrays:
            metrics["plots"], stopped = _write_plots(outputs, r, arrays, map_xy)
        info = metrics["info"]
        if stopped and not info.get("interrupted"):
            info["interrupted"] = True
            info["interrupted_stage"] = "plots"
        interrupted = bool(info.get("interrupted"))
        stage = info.get("interrupted_stage") or ("processing" if interrupted else None)
        metrics.update(complete=not interrupted, interrupted=interrupted, interrupted_stage=stage,
                       reason=interruption_reason(stage, metrics["fused_epochs"], r.log_span_s))
        outputs.write_json("metrics.json", _json_safe(metrics))
        outputs.write_text("report.md", report_markdown(metrics, rows))
    if stopped or note.received:  # a Ctrl-C that came while the files were written acts now
        raise KeyboardInterrupt
    return outputs.path("metrics.json")


def interruption_reason(stage: str | None, fused_epochs: int, log_span_s: float) -> str:
    """What metrics.json says of an interrupted run ("" for a complete one)."""
    if stage is None:
        return ""
    return (f"interrupted (SIGINT) during {stage}: {fused_epochs} fused epochs over "
            f"{log_span_s:.1f} s of log were processed"
            + ("; the plots not finished are absent" if stage == "plots" else ""))


def _write_plots(outputs: Outputs, r: ReplayRecord, arrays: dict[str, np.ndarray],
                 map_xy: np.ndarray | None) -> tuple[list[str], bool]:
    """The four plots, each committed when whole; (names written, stopped by Ctrl-C). Ctrl-C
    raises at once in here (also one noted before: then no plot is drawn)."""
    done: list[str] = []
    target: AtomicFile | None = None
    try:
        with SIGINT_GUARD.interruptible():
            t0 = arrays["fused_t"][0]
            meas_t = (r.meas_t - t0) / 1e9
            curves = {"fused": np.hypot(*arrays["fused_err"][:, :2].T)}
            if "meas_err" in arrays:
                curves["DA4AD (visual only)"] = np.hypot(*arrays["meas_err"][:, :2].T)
            if "baseline_err" in arrays:
                curves["SIFT+PnP baseline (visual only)"] = np.hypot(*arrays["baseline_err"][:, :2].T)
            jobs = [
                ("trajectory.png", plots.trajectory_plot,
                 (arrays["truth_xy"], arrays["fused_xy"], r.meas_est[r.meas_available][:, :2], map_xy)),
                ("errors.png", plots.error_plot,
                 ((arrays["fused_t"] - t0) / 1e9, arrays["fused_err"], arrays["fused_sig"], meas_t,
                  arrays.get("meas_err"))),
                ("availability.png", plots.availability_plot,
                 (meas_t, r.meas_available, r.meas_accepted, (r.t - t0) / 1e9, r.status)),
                ("error_cdf.png", plots.cdf_plot, (curves,)),
            ]
            for name, plot, args in jobs:
                target = outputs.open(name, "wb")
                plot(target, *args)
                done.append(name)
                target = None
    except KeyboardInterrupt:
        if target is not None:
            target.abort()
        return done, True
    except BaseException:
        if target is not None:
            target.abort()
        raise
    return done, False


def report_markdown(m: dict[str, Any], rows: dict[str, AccuracyRow]) -> str:
    """The human-readable report of a replay."""
    info = m["info"]
    lines = [f"# Replay report: {Path(info['log']).name}", "",
             f"map `{info['map']}`, cameras {', '.join(info['cameras'])}, estimator {info['estimator']},"
             f" latency {info['latency_mode']}, LFE {info.get('lfe_precision', 'float32')}"
             + (f" — **incomplete**: {m.get('reason') or 'interrupted'} (partial results)"
                if info["interrupted"] else ""),
             "", "## Accuracy (Table 1 columns)", "", markdown_table(rows) if rows else "(no ground truth in the log)",
             "", "## Consistency", ""]
    if "fused_nees" in m:
        n = m["fused_nees"]
        lines.append(f"- fused NEES over (x, y, yaw): mean {n['mean']:.2f} (expected 3.0), "
                     f"{n['inside_95pct_bounds_pct']:.1f} % of epochs inside the chi2(3) 95 % bounds "
                     f"[{n['bounds'][0]:.3f}, {n['bounds'][1]:.2f}]")
    nis = m["visual_nis"]
    lines += [f"- DA4AD NIS: mean {nis['mean']:.2f} over {nis['count']} updates (expected 3.0)",
              f"- DA4AD N/A: {m['visual_na_pct']:.1f} % of {m['camera_epochs']} camera epochs; used by the "
              f"filter: {m['visual_used_pct']:.1f} %", "",
              "## Speed", "", f"- real-time factor: **{m['real_time_factor']:.2f}x** "
              f"({m['log_span_s']:.1f} s of log in {m['wall_s']:.1f} s)", "",
              "| stage | mean ms | p50 | p95 | max |", "|---|---:|---:|---:|---:|"]
    for k, s in m["latency_ms"].items():
        lines.append(f"| {k} | {s['mean']:.1f} | {s['p50']:.1f} | {s['p95']:.1f} | {s['max']:.1f} |")
    lines += ["", "## Status", "", " · ".join(f"{k} {v:.1f} %" for k, v in m["status_pct"].items()),
              "", "## Events and faults", ""]
    f = m["faults"]
    for k, v in f.items():
        if k in ("estimator", "na_reasons"):
            continue
        lines.append(f"- {k.replace('_', ' ')}: {v}")
    for reason, n in f.get("na_reasons", {}).items():
        lines.append(f"- N/A: {reason}: {n}")
    est = f["estimator"]
    for k in ("imu_nonfinite", "imu_duplicates", "imu_out_of_order", "imu_gaps", "time_jumps",
              "rewinds", "measurements_too_old", "reinitializations", "divergence_resets"):
        if k in est:
            lines.append(f"- estimator {k.replace('_', ' ')}: {est[k]}")
    for table in ("accepted", "rejected"):
        if table in est:
            lines.append(f"- {table} updates: " + ", ".join(f"{k} {v}" for k, v in est[table].items()))
    if "plots" in m:
        lines += ["", "## Plots", ""] + [f"![{p}]({p})" for p in m["plots"]]
    return "\n".join(lines) + "\n"
