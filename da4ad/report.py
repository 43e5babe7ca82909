"""Scoring and reporting of a replay: metrics.json, report.md and the plots (pure: a
:class:`ReplayRecord` of plain arrays and values in, files out; no estimator, no pipeline).

Without ground truth a report holds what a run knows by itself: DA4AD availability and the N/A
reasons, NIS per sensor against its chi-square band (per result, windowed and overall), the
normalized innovations' statistics and whiteness, GNSS residuals against the fused track, the
covariance over time, the status timeline with the estimator's events, and the agreement of
DA4AD and GNSS within their covariances. With ground truth it adds accuracy, the paper's
Table 1 (da4ad.core.metrics) for the DA4AD measurements alone (at camera epochs) and for the fused
output (at every IMU epoch), and the NEES of the fused (x, y, yaw), errors and covariance both in
the world frame (da4ad.core.consistency.pose2_nees).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.stats import chi2

from da4ad.core.consistency import nis_summary, pose2_nees, whiteness
from da4ad.io.outputs import SIGINT_GUARD, AtomicFile, Outputs, as_outputs, interrupt_name, sigint_noted
from da4ad.io.poses import PoseTrack
from da4ad.io.records import FilterStatus
from da4ad.core.metrics import AccuracyRow, accuracy_row, body_frame_errors, markdown_table
from da4ad.core.so3 import yaw_of

from . import plots

NIS_PROBABILITY = 0.95  # two-sided band of every NIS figure in the report
NIS_WINDOW = 10  # consecutive results per NIS window
WHITENESS_LAGS = 5  # lags (in results) of the innovation whiteness check
AGREEMENT_MAX_DT_S = 0.1  # s: a GNSS fix and a DA4AD result this close in time are compared
REPORT_EVENTS = 40  # estimator events listed in report.md (all of them in metrics.json)


def _empty(*shape: int, dtype: Any = float) -> np.ndarray:
    """An empty array with trailing ``shape``."""
    return np.zeros((0, *shape), dtype)


@dataclass
class ReplayRecord:
    """Everything a report needs, as plain arrays and values (times int ns, world frame)."""

    t: np.ndarray  # (N,) fused epochs
    est: np.ndarray  # (N, 3) x m, y m, yaw rad
    cov3: np.ndarray  # (N, 3, 3) (x, y, yaw) covariance, world
    status: np.ndarray  # (N,) FilterStatus values
    est_z: np.ndarray = field(default_factory=lambda: _empty())  # (N,) fused height m
    meas_t: np.ndarray = field(default_factory=lambda: _empty(dtype=np.int64))  # (M,) camera epochs
    meas_est: np.ndarray = field(default_factory=lambda: _empty(3))  # (M, 3), NaN where N/A
    meas_available: np.ndarray = field(default_factory=lambda: _empty(dtype=bool))  # (M,)
    meas_accepted: np.ndarray = field(default_factory=lambda: _empty(dtype=bool))  # (M,) fused
    meas_nis: np.ndarray = field(default_factory=lambda: _empty())  # (M,)
    meas_cov: np.ndarray = field(default_factory=lambda: _empty(3, 3))  # (M, 3, 3) world, NaN where N/A
    meas_reason: tuple[str, ...] = ()  # (M,) "" when available
    timings: dict[str, np.ndarray] = field(default_factory=dict)  # stage -> (M,) ms
    truth: PoseTrack | None = None
    # every update the estimator gated: kind, stamp ns, Outcome value, NIS, dof, normalized
    # innovation (U, 3), NaN-padded past the dof
    upd_kind: tuple[str, ...] = ()
    upd_t: np.ndarray = field(default_factory=lambda: _empty(dtype=np.int64))
    upd_outcome: np.ndarray = field(default_factory=lambda: _empty(dtype=int))
    upd_nis: np.ndarray = field(default_factory=lambda: _empty())
    upd_dof: np.ndarray = field(default_factory=lambda: _empty(dtype=int))
    upd_innovation: np.ndarray = field(default_factory=lambda: _empty(3))
    gnss_t: np.ndarray = field(default_factory=lambda: _empty(dtype=np.int64))  # (G,) fixes read
    gnss_xyz: np.ndarray = field(default_factory=lambda: _empty(3))  # (G, 3) antenna, world ENU m
    gnss_cov: np.ndarray = field(default_factory=lambda: _empty(3, 3))  # (G, 3, 3) m^2
    gnss_status: np.ndarray = field(default_factory=lambda: _empty(dtype=int))  # (G,) -1: no fix
    gnss_lever_arm: np.ndarray = field(default_factory=lambda: np.zeros(3))  # m, body frame
    counters: dict[str, Any] = field(default_factory=dict)
    diagnostics: dict[str, Any] = field(default_factory=dict)  # the estimator's, event_log included
    wall_s: float = 0.0
    log_span_s: float = 0.0
    info: dict[str, Any] = field(default_factory=dict)
    baseline_t: np.ndarray = field(default_factory=lambda: _empty(dtype=np.int64))
    baseline_est: np.ndarray = field(default_factory=lambda: _empty(3))  # NaN where N/A
    baseline_available: np.ndarray = field(default_factory=lambda: _empty(dtype=bool))


def _truth3(track: PoseTrack, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(mask of stamps inside the truth, truth (x, y, yaw) at those stamps)."""
    ok = track.covers(t)
    if not ok.any():
        return ok, np.zeros((0, 3))
    p, r = track.interpolate(t[ok])
    R = r.as_matrix()
    return ok, np.column_stack([p[:, :2], yaw_of(R)])


def _stats(x: np.ndarray) -> dict[str, float]:
    x = x[np.isfinite(x)]
    if not len(x):
        return {"mean": float("nan"), "p50": float("nan"), "p95": float("nan"), "max": float("nan")}
    return {"mean": float(x.mean()), "p50": float(np.percentile(x, 50)),
            "p95": float(np.percentile(x, 95)), "max": float(x.max())}


def _interp_track(r: ReplayRecord, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(mask of stamps inside the fused span, fused (x, y, yaw, z) there (K, 4): linear, yaw
    unwrapped; z NaN when the record has no heights)."""
    t = np.asarray(t, np.int64)
    if len(r.t) < 2:
        return np.zeros(len(t), bool), np.zeros((0, 4))
    ok = (t >= r.t[0]) & (t <= r.t[-1])
    q = (t[ok] - r.t[0]) * 1e-9
    ts = (r.t - r.t[0]) * 1e-9
    z = np.interp(q, ts, r.est_z) if len(r.est_z) == len(r.t) else np.full(len(q), np.nan)
    return ok, np.column_stack([np.interp(q, ts, r.est[:, 0]), np.interp(q, ts, r.est[:, 1]),
                                np.interp(q, ts, np.unwrap(r.est[:, 2])), z])


def _lever_world(trk: np.ndarray, lever_arm: np.ndarray) -> np.ndarray:
    """The body-frame lever arm (3,) in the world (K, 3) at poses (x, y, yaw, z) (yaw only:
    the road is near level)."""
    c, s = np.cos(trk[:, 2]), np.sin(trk[:, 2])
    la = np.asarray(lever_arm, dtype=float)
    return np.column_stack([c * la[0] - s * la[1], s * la[0] + c * la[1], np.full(len(trk), la[2])])


def availability(r: ReplayRecord) -> dict[str, Any]:
    """DA4AD's camera epochs: available, N/A (with the reasons counted), fused, gated out."""
    n = len(r.meas_t)
    na = ~r.meas_available
    reasons: dict[str, int] = {}
    for k in np.flatnonzero(na):
        reason = r.meas_reason[k] if k < len(r.meas_reason) and r.meas_reason[k] else "unspecified"
        reasons[reason] = reasons.get(reason, 0) + 1
    pct = (lambda x: float(100.0 * np.mean(x))) if n else (lambda x: float("nan"))
    return {"camera_epochs": n, "available": int(r.meas_available.sum()), "na": int(na.sum()),
            "na_pct": pct(na), "fused": int(r.meas_accepted.sum()), "fused_pct": pct(r.meas_accepted),
            "not_fused_available": int((r.meas_available & ~r.meas_accepted).sum()),
            "na_reasons": dict(sorted(reasons.items(), key=lambda kv: -kv[1]))}


def nis_by_sensor(r: ReplayRecord) -> dict[str, dict[str, Any]]:
    """Per measurement kind: the NIS summary of every gated result (accepted and rejected)
    against chi-square, with the accepted / rejected counts."""
    out: dict[str, dict[str, Any]] = {}
    kinds = np.asarray(r.upd_kind, dtype=object)
    for kind in dict.fromkeys(r.upd_kind):
        sel = (kinds == kind) & (r.upd_dof > 0) & np.isfinite(r.upd_nis)
        if not sel.any():
            continue
        s = nis_summary(r.upd_nis[sel], r.upd_dof[sel], NIS_PROBABILITY, NIS_WINDOW).as_dict()
        s["accepted"] = int((r.upd_outcome[sel] == 0).sum())
        s["rejected"] = int((r.upd_outcome[sel] == 1).sum())
        out[str(kind)] = s
    return out


def innovation_stats(r: ReplayRecord) -> dict[str, dict[str, Any]]:
    """Per measurement kind: mean and std of each normalized innovation row (0 and 1 when
    consistent and unbiased) and the whiteness of the sequence (lags 1..WHITENESS_LAGS)."""
    out: dict[str, dict[str, Any]] = {}
    kinds = np.asarray(r.upd_kind, dtype=object)
    for kind in dict.fromkeys(r.upd_kind):
        sel = (kinds == kind) & (r.upd_dof > 0)
        if not sel.any():
            continue
        dof = int(r.upd_dof[sel].max())
        v = r.upd_innovation[sel][:, :dof]
        v = v[np.isfinite(v).all(axis=1)]
        if not len(v):
            continue
        w = whiteness(v, WHITENESS_LAGS, NIS_PROBABILITY)
        out[str(kind)] = {"count": int(len(v)), "mean": [float(x) for x in v.mean(axis=0)],
                          "std": [float(x) for x in v.std(axis=0)], "whiteness": w.as_dict()}
    return out


def gnss_residuals(r: ReplayRecord) -> dict[str, Any] | None:
    """GNSS fixes (with a fix) minus the fused antenna position at their stamps: per-axis
    mean / std (east, north, up m), the horizontal RMS and 95th percentile, and the squared
    Mahalanobis distance of the horizontal residual under the fix's own covariance (per dof:
    about 1 when the receiver's covariance is honest and the fused track much better)."""
    fix = np.flatnonzero(r.gnss_status >= 0)
    ok, trk = _interp_track(r, r.gnss_t[fix])
    idx = fix[ok]
    if not len(idx):
        return None
    d = r.gnss_xyz[idx] - (trk[:, [0, 1, 3]] + _lever_world(trk, r.gnss_lever_arm))
    h = np.hypot(d[:, 0], d[:, 1])
    m2 = _mahalanobis2(d[:, :2], r.gnss_cov[idx][:, :2, :2])
    return {"fixes": int(len(r.gnss_t)), "no_fix": int(len(r.gnss_t) - len(fix)),
            "compared": int(len(idx)), "mean_enu_m": [float(x) for x in np.nanmean(d, axis=0)],
            "std_enu_m": [float(x) for x in np.nanstd(d, axis=0)],
            "horizontal_rms_m": float(np.sqrt(np.mean(h ** 2))),
            "horizontal_p95_m": float(np.percentile(h, 95)),
            "mahalanobis2_per_dof": float(np.nanmean(m2) / 2.0) if np.isfinite(m2).any() else float("nan")}


def _mahalanobis2(d: np.ndarray, C: np.ndarray) -> np.ndarray:
    out = np.full(len(d), np.nan)
    good = np.isfinite(d).all(axis=1) & np.isfinite(C).all(axis=(1, 2))
    for i in np.flatnonzero(good):
        try:
            out[i] = float(d[i] @ np.linalg.solve(C[i], d[i]))
        except np.linalg.LinAlgError:
            pass
    return out


def da4ad_gnss_agreement(r: ReplayRecord) -> dict[str, Any] | None:
    """Each GNSS fix against the nearest available DA4AD result within AGREEMENT_MAX_DT_S: the
    horizontal difference (GNSS moved to the body origin by the lever arm, the DA4AD position
    carried to the fix's stamp along the fused track), its squared Mahalanobis distance under
    the sum of the two covariances, and the share inside the chi2(2) 95 % bound (about 95 %
    when both covariances are honest)."""
    vt = r.meas_t[r.meas_available]
    fix = np.flatnonzero(r.gnss_status >= 0)
    if not len(vt) or not len(fix) or len(r.t) < 2:
        return None
    vz, vC = r.meas_est[r.meas_available], r.meas_cov[r.meas_available]
    gt = r.gnss_t[fix]
    hi = np.clip(np.searchsorted(vt, gt), 0, len(vt) - 1)
    lo = np.maximum(hi - 1, 0)
    j = np.where(np.abs(vt[lo] - gt) <= np.abs(vt[hi] - gt), lo, hi)  # the nearest DA4AD result
    close = np.abs(vt[j] - gt) <= AGREEMENT_MAX_DT_S * 1e9
    okg, _ = _interp_track(r, gt)
    okv, _ = _interp_track(r, vt[j])
    sel = close & okg & okv
    if not sel.any():
        return None
    _, tg = _interp_track(r, gt[sel])
    _, tv = _interp_track(r, vt[j[sel]])
    g_body = r.gnss_xyz[fix[sel], :2] - _lever_world(tg, r.gnss_lever_arm)[:, :2]
    v = vz[j[sel], :2] + (tg[:, :2] - tv[:, :2])  # DA4AD carried to the fix's stamp
    d = g_body - v
    m2 = _mahalanobis2(d, vC[j[sel]][:, :2, :2] + r.gnss_cov[fix[sel]][:, :2, :2])
    bound = float(chi2.ppf(0.95, 2))
    good = np.isfinite(m2)
    return {"pairs": int(sel.sum()), "max_dt_s": AGREEMENT_MAX_DT_S,
            "difference_mean_m": [float(x) for x in d.mean(axis=0)],
            "difference_rms_m": float(np.sqrt(np.mean(np.sum(d ** 2, axis=1)))),
            "mahalanobis2_mean": float(np.mean(m2[good])) if good.any() else float("nan"),
            "mahalanobis2_p50": float(np.median(m2[good])) if good.any() else float("nan"),
            "bound_95pct": bound, "expected_mean": 2.0,
            "inside_95pct_pct": float(100.0 * np.mean(m2[good] <= bound)) if good.any() else float("nan")}


def covariance_stats(r: ReplayRecord) -> dict[str, Any]:
    """The fused covariance over time: per-axis sigma (x, y m world, yaw deg), the horizontal
    trace and the larger horizontal sigma (sqrt of the larger eigenvalue): stats and last."""
    if not len(r.t):
        return {}
    P = r.cov3
    ev = np.linalg.eigvalsh(0.5 * (P[:, :2, :2] + np.transpose(P[:, :2, :2], (0, 2, 1))))[:, -1]
    sig = {"sigma_x_m": np.sqrt(np.maximum(P[:, 0, 0], 0)), "sigma_y_m": np.sqrt(np.maximum(P[:, 1, 1], 0)),
           "sigma_yaw_deg": np.degrees(np.sqrt(np.maximum(P[:, 2, 2], 0))),
           "horizontal_trace_m2": P[:, 0, 0] + P[:, 1, 1],
           "horizontal_sigma_max_m": np.sqrt(np.maximum(ev, 0))}
    return {k: {**_stats(v), "last": float(v[-1])} for k, v in sig.items()}


def status_timeline(r: ReplayRecord) -> dict[str, Any]:
    """Runs of one status (start / end s after the first epoch) and the estimator's logged
    events (kind, time s, message) in order."""
    segments: list[dict[str, Any]] = []
    if len(r.t):
        t0 = int(r.t[0])
        cut = np.flatnonzero(np.diff(r.status) != 0) + 1
        starts = np.concatenate([[0], cut])
        ends = np.concatenate([cut, [len(r.t)]])
        for a, b in zip(starts, ends):
            segments.append({"status": FilterStatus(int(r.status[a])).name,
                             "start_s": (int(r.t[a]) - t0) / 1e9, "end_s": (int(r.t[b - 1]) - t0) / 1e9})
    t0 = int(r.t[0]) if len(r.t) else 0
    events = [{"t_s": None if e.get("stamp_ns") is None else (int(e["stamp_ns"]) - t0) / 1e9,
               "kind": e.get("kind"), "message": e.get("message")}
              for e in r.diagnostics.get("event_log", [])]
    return {"segments": segments, "events": events,
            "event_counts": dict(r.diagnostics.get("events", {}))}


def compute_metrics(r: ReplayRecord) -> tuple[dict[str, Any], dict[str, AccuracyRow], dict[str, np.ndarray]]:
    """(metrics dict for JSON, Table 1 rows, arrays for the plots)."""
    rows: dict[str, AccuracyRow] = {}
    arrays: dict[str, np.ndarray] = {}
    avail = availability(r)
    diag = {k: v for k, v in r.diagnostics.items() if k != "event_log"}
    m: dict[str, Any] = {"info": r.info, "real_time_factor": r.log_span_s / max(r.wall_s, 1e-9),
                         "wall_s": r.wall_s, "log_span_s": r.log_span_s,
                         "ground_truth": r.truth is not None,
                         "fused_epochs": int(len(r.t)), "camera_epochs": int(len(r.meas_t)),
                         "visual_na_pct": avail["na_pct"], "visual_used_pct": avail["fused_pct"],
                         "availability": avail,
                         "latency_ms": {k: _stats(v) for k, v in r.timings.items()},
                         "status_pct": {s.name: float(100 * np.mean(r.status == int(s))) if len(r.status) else 0.0
                                        for s in FilterStatus},
                         "faults": {**r.counters, "estimator": diag}}
    nis = r.meas_nis[np.isfinite(r.meas_nis)]
    m["visual_nis"] = {"mean": float(nis.mean()) if len(nis) else float("nan"), "count": int(len(nis)),
                       "expected_mean": 3.0}
    m["nis"] = nis_by_sensor(r)
    m["innovation"] = innovation_stats(r)
    m["gnss_residual"] = gnss_residuals(r)
    m["da4ad_gnss_agreement"] = da4ad_gnss_agreement(r)
    m["covariance"] = covariance_stats(r)
    m["status_timeline"] = status_timeline(r)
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
        # Sigmas in the truth's body frame (the errors' frame): the horizontal covariance
        # rotated by the truth yaw.
        c, s = np.cos(tr[:, 2]), np.sin(tr[:, 2])
        Rt = np.stack([np.stack([c, s], -1), np.stack([-s, c], -1)], 1)  # world -> body
        Pb = np.einsum("nij,njk,nlk->nil", Rt, r.cov3[ok][:, :2, :2], Rt)
        sig = np.column_stack([np.sqrt(Pb[:, 0, 0]), np.sqrt(Pb[:, 1, 1]), np.sqrt(r.cov3[ok][:, 2, 2])])
        nees = pose2_nees(r.est[ok], tr, r.cov3[ok])  # world-frame errors, world covariance
        lo, hi = chi2.ppf([0.025, 0.975], 3)
        good = np.isfinite(nees) & valid
        m["fused_nees"] = {"mean": float(nees[good].mean()) if good.any() else float("nan"),
                           "expected_mean": 3.0, "inside_95pct_bounds_pct":
                               float(100 * np.mean((nees[good] > lo) & (nees[good] < hi))) if good.any() else float("nan"),
                           "bounds": [float(lo), float(hi)], "epochs": int(good.sum())}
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
    if isinstance(o, np.bool_):
        return bool(o)
    return o


REPORT_FILES = ("metrics.json", "report.md")
# in the order they are drawn; trajectory, errors and error_cdf only when truth exists
PLOT_FILES = ("trajectory.png", "errors.png", "availability.png", "error_cdf.png", "covariance.png",
              "nis.png")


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
        if plots_enabled and len(r.t):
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
    return (f"interrupted ({interrupt_name()}) during {stage}: {fused_epochs} fused epochs over "
            f"{log_span_s:.1f} s of log were processed"
            + ("; the plots not finished are absent" if stage == "plots" else ""))


def _nis_series(r: ReplayRecord, t0: int) -> dict[str, tuple[np.ndarray, np.ndarray, int]]:
    """kind -> (time s, NIS, dof) of the gated results of kinds with one dof throughout."""
    out: dict[str, tuple[np.ndarray, np.ndarray, int]] = {}
    kinds = np.asarray(r.upd_kind, dtype=object)
    for kind in dict.fromkeys(r.upd_kind):
        sel = (kinds == kind) & (r.upd_dof > 0) & np.isfinite(r.upd_nis)
        dofs = set(r.upd_dof[sel].tolist())
        if sel.any() and len(dofs) == 1:
            out[str(kind)] = ((r.upd_t[sel] - t0) / 1e9, r.upd_nis[sel], int(dofs.pop()))
    return out


def _write_plots(outputs: Outputs, r: ReplayRecord, arrays: dict[str, np.ndarray],
                 map_xy: np.ndarray | None) -> tuple[list[str], bool]:
    """The plots, each committed when whole (the truth's only when truth exists); (names
    written, stopped by Ctrl-C). Ctrl-C raises at once in here (also one noted before: then no
    plot is drawn)."""
    done: list[str] = []
    target: AtomicFile | None = None
    try:
        with SIGINT_GUARD.interruptible():
            t0 = int(r.t[0])
            meas_t = (r.meas_t - t0) / 1e9
            jobs: list[tuple[str, Any, tuple[Any, ...]]] = []
            if "fused_t" in arrays:
                curves = {"fused": np.hypot(*arrays["fused_err"][:, :2].T)}
                if "meas_err" in arrays:
                    curves["DA4AD (visual only)"] = np.hypot(*arrays["meas_err"][:, :2].T)
                if "baseline_err" in arrays:
                    curves["SIFT+PnP baseline (visual only)"] = np.hypot(*arrays["baseline_err"][:, :2].T)
                jobs += [
                    ("trajectory.png", plots.trajectory_plot,
                     (arrays["truth_xy"], arrays["fused_xy"], r.meas_est[r.meas_available][:, :2], map_xy)),
                    ("errors.png", plots.error_plot,
                     ((arrays["fused_t"] - t0) / 1e9, arrays["fused_err"], arrays["fused_sig"], meas_t,
                      arrays.get("meas_err"))),
                    ("error_cdf.png", plots.cdf_plot, (curves,)),
                ]
            sig = np.sqrt(np.maximum(np.diagonal(r.cov3, axis1=1, axis2=2), 0.0))
            jobs += [
                ("availability.png", plots.availability_plot,
                 (meas_t, r.meas_available, r.meas_accepted, (r.t - t0) / 1e9, r.status)),
                ("covariance.png", plots.covariance_plot, ((r.t - t0) / 1e9, sig)),
                ("nis.png", plots.nis_plot, (_nis_series(r, t0), NIS_PROBABILITY)),
            ]
            jobs.sort(key=lambda job: PLOT_FILES.index(job[0]))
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


def _f(x: Any, fmt: str = ".2f") -> str:
    return "n/a" if x is None or (isinstance(x, float) and not np.isfinite(x)) else format(x, fmt)


def _no_truth_sections(m: dict[str, Any]) -> list[str]:
    """The report's sections that need no ground truth."""
    lines = ["## NIS per sensor (needs no truth)", "",
             f"Two-sided {100 * NIS_PROBABILITY:.0f} % chi-square bands; windows of {NIS_WINDOW} "
             "consecutive results summed against the band of their summed dof.", "",
             "| sensor | results | accepted | rejected | dof | mean NIS / dof | band of the mean |"
             " inside own band % | below % | above % | windows inside % |",
             "|---|---:|---:|---:|---|---:|---|---:|---:|---:|---:|"]
    for kind, s in m["nis"].items():
        lines.append(f"| {kind} | {s['count']} | {s['accepted']} | {s['rejected']} | "
                     f"{','.join(str(d) for d in s['dof'])} | {_f(s['mean_per_dof'])} | "
                     f"[{_f(s['mean_band'][0])}, {_f(s['mean_band'][1])}] | {_f(s['inside_pct'], '.1f')} | "
                     f"{_f(s['below_pct'], '.1f')} | {_f(s['above_pct'], '.1f')} | "
                     f"{_f(s['windows_inside_pct'], '.1f')} ({s['windows']}) |")
    if not m["nis"]:
        lines.append("| (no gated measurement) | | | | | | | | | | |")
    lines += ["", "## Innovations", "",
              "Normalized innovations (residual / sqrt(S_ii)): mean 0 and std 1 when consistent; "
              f"autocorrelation at lags 1..{WHITENESS_LAGS} against +-1.96 / sqrt(N).", "",
              "| sensor | N | mean | std | max abs autocorrelation | bound | outside % (allowed) | white |",
              "|---|---:|---|---|---:|---:|---:|---|"]
    for kind, s in m["innovation"].items():
        w = s["whiteness"]
        rho = np.abs(np.asarray(w["autocorrelation"], dtype=float))
        lines.append(f"| {kind} | {s['count']} | {', '.join(_f(x) for x in s['mean'])} | "
                     f"{', '.join(_f(x) for x in s['std'])} | "
                     f"{_f(float(np.nanmax(rho)) if rho.size else None)} | {_f(w['bound'], '.3f')} | "
                     f"{_f(w['outside_pct'], '.0f')} ({_f(w['allowed_pct'], '.0f')}) | "
                     f"{'yes' if w['white'] else 'no'} |")
    g = m["gnss_residual"]
    lines += ["", "## GNSS residuals (fix minus fused antenna position)", ""]
    if g is None:
        lines.append("(no GNSS fix inside the fused span)")
    else:
        lines += [f"- {g['compared']} of {g['fixes']} fixes compared ({g['no_fix']} without a fix)",
                  "- mean east / north / up: " + " / ".join(_f(x, ".3f") for x in g["mean_enu_m"]) + " m; "
                  "std " + " / ".join(_f(x, ".3f") for x in g["std_enu_m"]) + " m",
                  f"- horizontal RMS {_f(g['horizontal_rms_m'], '.3f')} m, 95th percentile "
                  f"{_f(g['horizontal_p95_m'], '.3f')} m; squared Mahalanobis distance under the "
                  f"fix's covariance per dof {_f(g['mahalanobis2_per_dof'])}"]
    a = m["da4ad_gnss_agreement"]
    lines += ["", "## DA4AD and GNSS agreement", ""]
    if a is None:
        lines.append("(no DA4AD result within "
                     f"{AGREEMENT_MAX_DT_S:g} s of a GNSS fix)")
    else:
        lines.append(f"- {a['pairs']} pairs (within {a['max_dt_s']:g} s): horizontal difference RMS "
                     f"{_f(a['difference_rms_m'], '.3f')} m; squared Mahalanobis distance under the "
                     f"sum of both covariances mean {_f(a['mahalanobis2_mean'])} (expected 2), "
                     f"{_f(a['inside_95pct_pct'], '.1f')} % inside the chi2(2) 95 % bound "
                     f"{a['bound_95pct']:.2f}")
    c = m["covariance"]
    lines += ["", "## Covariance over time", ""]
    if c:
        lines += ["| quantity | mean | p50 | p95 | max | last |", "|---|---:|---:|---:|---:|---:|"]
        for k, s in c.items():
            lines.append(f"| {k.replace('_', ' ')} | {_f(s['mean'], '.4f')} | {_f(s['p50'], '.4f')} | "
                         f"{_f(s['p95'], '.4f')} | {_f(s['max'], '.4f')} | {_f(s['last'], '.4f')} |")
    tl = m["status_timeline"]
    lines += ["", "## Status timeline", ""]
    lines += [f"- {s['start_s']:.2f}-{s['end_s']:.2f} s: {s['status']}" for s in tl["segments"]]
    if tl["events"]:
        lines += ["", f"Estimator events ({len(tl['events'])} kept"
                  + (f", the first {REPORT_EVENTS} here" if len(tl["events"]) > REPORT_EVENTS else "")
                  + "; counts: " + ", ".join(f"{k} {v}" for k, v in tl["event_counts"].items()) + "):", ""]
        lines += [f"- {_f(e['t_s'], '.2f')} s [{e['kind']}] {e['message']}"
                  for e in tl["events"][:REPORT_EVENTS]]
    return lines


def report_markdown(m: dict[str, Any], rows: dict[str, AccuracyRow]) -> str:
    """The human-readable report of a replay."""
    info = m["info"]
    av = m["availability"]
    lines = [f"# Replay report: {Path(info['log']).name}", "",
             f"map `{info['map'] or '(none: GNSS + IMU)'}`, cameras {', '.join(info['cameras'])}, "
             f"estimator {info['estimator']}, latency {info['latency_mode']}, "
             f"LFE {info.get('lfe_precision') or 'n/a'}"
             + (f" — **incomplete**: {m.get('reason') or 'interrupted'} (partial results)"
                if info["interrupted"] else ""), ""]
    if info.get("datum"):
        lines += [f"GNSS datum ({info['datum']['source']}): {info['datum']['note']}", ""]
    if not m["ground_truth"]:
        lines += [f"**No ground truth** in the log ({info.get('truth_source', 'no truth topic')}): "
                  "accuracy and NEES cannot be scored; everything below is what the run knows "
                  "without truth.", ""]
    lines += ["## Accuracy (Table 1 columns)", "",
              markdown_table(rows) if rows else "(no ground truth: not scored)", "", "## Consistency", ""]
    if "fused_nees" in m:
        n = m["fused_nees"]
        lines.append(f"- fused NEES over (x, y, yaw), world frame: mean {_f(n['mean'])} (expected 3.0), "
                     f"{_f(n['inside_95pct_bounds_pct'], '.1f')} % of epochs inside the chi2(3) 95 % bounds "
                     f"[{n['bounds'][0]:.3f}, {n['bounds'][1]:.2f}]")
    nis = m["visual_nis"]
    lines += [f"- DA4AD NIS: mean {_f(nis['mean'])} over {nis['count']} updates (expected 3.0)",
              f"- DA4AD N/A: {_f(av['na_pct'], '.1f')} % of {av['camera_epochs']} camera epochs; used by the "
              f"filter: {_f(av['fused_pct'], '.1f')} %; available but not fused: {av['not_fused_available']}"]
    lines += [f"- N/A reason: {reason}: {n}" for reason, n in av["na_reasons"].items()]
    lines += [""] + _no_truth_sections(m)
    lines += ["", "## Speed", "", f"- real-time factor: **{m['real_time_factor']:.2f}x** "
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
