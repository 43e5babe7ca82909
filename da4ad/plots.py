"""Replay plots (PNG): pure functions of arrays, no estimator inside.

Each figure is a :class:`matplotlib.figure.Figure` drawn on its own Agg canvas (no pyplot, no
backend switch, no global state). ``*_figure`` functions build and return the figure (tests and
notebooks use them); ``*_plot`` functions build it and write it as PNG through
:class:`~da4ad.io.outputs.AtomicFile` (``path``: a final name, or a staged file of an OutputSet
opened "wb"): an interrupted or failed savefig leaves no PNG under the final name.

Times are seconds since the start of the replay; errors are in the ground truth's body frame
(longitudinal, lateral) and degrees for yaw; positions are world ENU metres.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from da4ad.io.errors import OutputError
from da4ad.io.outputs import AtomicFile, as_atomic

DPI = 110  # dots per inch of every PNG
ROAD_GAP_M = 10.0  # m: consecutive map frames further apart than this are drawn as separate road pieces
INSET_MIN_HALF_WIDTH_M = 0.5  # m: the zoomed inset shows at least +-this around its centre
INSET_ERROR_FACTOR = 6.0  # the inset's half-width is this many times the largest fused error
CLIP_PERCENTILE = 99.5  # errors.png: the y range covers 3x this percentile of the fused |error| ...
CLIP_BAND_MARGIN = 1.1  # ... and this times the same percentile of the 3-sigma bound
INSET_LABEL = "zoom"  # the inset axes' label (tests look for it)
CLIPPED_LABEL = "clipped"  # the prefix of the legend entry of clipped-point markers


def new_figure(width_in: float, height_in: float) -> Figure:
    """A Figure with its own Agg canvas (no pyplot state)."""
    fig = Figure(figsize=(width_in, height_in))
    FigureCanvasAgg(fig)
    return fig


def save_png(fig: Figure, path: Path | AtomicFile) -> Path:
    """Save ``fig`` as PNG through an AtomicFile (committed when saved, removed when savefig
    fails or is interrupted); returns the final path."""
    target = as_atomic(path, "wb")
    with target:
        try:
            if target.file is None:
                raise OutputError(f"{target.path}: no open stream to save the figure to (staged without a mode)")
            fig.savefig(target.file, format="png", dpi=DPI)
        except OSError as err:
            raise target.fail(err) from None
    return target.path


def _road_pieces(map_xy: np.ndarray) -> list[np.ndarray]:
    """The map frames' positions (in stamp order) split where two neighbours are over ROAD_GAP_M apart."""
    if len(map_xy) < 2:
        return [map_xy] if len(map_xy) else []
    gaps = np.flatnonzero(np.hypot(*np.diff(map_xy, axis=0).T) > ROAD_GAP_M) + 1
    return [p for p in np.split(map_xy, gaps) if len(p)]


def _draw_layers(ax: Axes, truth_xy: np.ndarray, fused_xy: np.ndarray, meas_xy: np.ndarray | None,
                 map_xy: np.ndarray | None, map_keypoints_xy: np.ndarray | None, legend: bool) -> None:
    if map_xy is not None and len(map_xy):
        for k, piece in enumerate(_road_pieces(np.asarray(map_xy, float))):
            ax.plot(piece[:, 0], piece[:, 1], "-", c="0.85", lw=9, solid_capstyle="round", zorder=1,
                    label="mapped road (map frames)" if legend and k == 0 else None)
    if map_keypoints_xy is not None and len(map_keypoints_xy):
        ax.scatter(map_keypoints_xy[:, 0], map_keypoints_xy[:, 1], s=1, c="0.55", lw=0, zorder=1.5,
                   label="map keypoints" if legend else None)
    ax.plot(truth_xy[:, 0], truth_xy[:, 1], "k-", lw=2.5, alpha=0.5, zorder=2,
            label="ground truth" if legend else None)
    ax.plot(fused_xy[:, 0], fused_xy[:, 1], "-", c="tab:blue", lw=1.0, zorder=3,
            label="fused" if legend else None)
    if meas_xy is not None and len(meas_xy):
        ax.scatter(meas_xy[:, 0], meas_xy[:, 1], s=3, c="tab:orange", zorder=4,
                   label="DA4AD" if legend else None)


def trajectory_figure(truth_xy: np.ndarray, fused_xy: np.ndarray, meas_xy: np.ndarray | None = None,
                      map_xy: np.ndarray | None = None, title: str = "",
                      map_keypoints_xy: np.ndarray | None = None) -> Figure:
    """Top-down view: the mapped road (map frames, when a map is given) and its keypoints,
    ground truth, fused track and visual measurements, with an inset zoomed on the epoch of the
    largest fused error (truth_xy and fused_xy are (N, 2) at the same epochs)."""
    truth_xy, fused_xy = np.asarray(truth_xy, float), np.asarray(fused_xy, float)
    fig = new_figure(9, 8)
    ax = fig.add_subplot()
    _draw_layers(ax, truth_xy, fused_xy, meas_xy, map_xy, map_keypoints_xy, legend=True)
    ax.set_aspect("equal", adjustable="datalim")  # a square box: a long straight track leaves room
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_title(title or "trajectory")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    ax.apply_aspect()
    corners = _emptiest_corners(ax, truth_xy)
    ax.legend(loc=corners[1][1], fontsize=8)
    n = min(len(truth_xy), len(fused_xy))
    if n:
        err = np.hypot(*(fused_xy[:n] - truth_xy[:n]).T)
        worst = int(np.nanargmax(err)) if np.isfinite(err).any() else 0
        centre = truth_xy[worst]
        half = max(INSET_MIN_HALF_WIDTH_M, INSET_ERROR_FACTOR * float(np.nan_to_num(err[worst])))
        inset = ax.inset_axes(corners[0][0], label=INSET_LABEL)
        _draw_layers(inset, truth_xy, fused_xy, meas_xy, map_xy, map_keypoints_xy, legend=False)
        inset.set_xlim(centre[0] - half, centre[0] + half)
        inset.set_ylim(centre[1] - half, centre[1] + half)
        inset.set_aspect("equal")
        inset.tick_params(labelsize=6)
        inset.locator_params(nbins=4)
        inset.set_title(f"zoom: largest fused error, {err[worst]:.3f} m", fontsize=7)
        inset.grid(alpha=0.3)
        ax.indicate_inset_zoom(inset, edgecolor="0.3")
    return fig


INSET_SIZE = 0.36  # the inset's side as a fraction of the main axes
Corner = Literal["lower right", "lower left", "upper right", "upper left"]  # a legend loc
_CORNERS: tuple[tuple[tuple[float, float], Corner], ...] = (
    ((0.62, 0.02), "lower right"), ((0.02, 0.02), "lower left"),
    ((0.62, 0.62), "upper right"), ((0.02, 0.62), "upper left"))


def _emptiest_corners(ax: Axes, xy: np.ndarray) -> list[tuple[tuple[float, float, float, float], Corner]]:
    """The axes' four corner boxes ordered by how few of ``xy`` they cover (in axes fractions)."""
    pts = ax.transAxes.inverted().transform(ax.transData.transform(xy)) if len(xy) else np.zeros((0, 2))
    ranked = []
    for (x0, y0), loc in _CORNERS:
        inside = ((pts[:, 0] > x0 - 0.02) & (pts[:, 0] < x0 + INSET_SIZE + 0.02)
                  & (pts[:, 1] > y0 - 0.02) & (pts[:, 1] < y0 + INSET_SIZE + 0.02))
        ranked.append((int(inside.sum()), (x0, y0, INSET_SIZE, INSET_SIZE), loc))
    ranked.sort(key=lambda r: r[0])
    return [(box, loc) for _, box, loc in ranked]


def trajectory_plot(path: Path | AtomicFile, truth_xy: np.ndarray, fused_xy: np.ndarray,
                    meas_xy: np.ndarray | None = None, map_xy: np.ndarray | None = None,
                    title: str = "", map_keypoints_xy: np.ndarray | None = None) -> Path:
    """:func:`trajectory_figure` written as PNG."""
    return save_png(trajectory_figure(truth_xy, fused_xy, meas_xy, map_xy, title, map_keypoints_xy), path)


def _mark_clipped(ax: Axes, t: np.ndarray, y: np.ndarray, lim: float, color: str, name: str) -> int:
    """Triangles at the axis edge where ``y`` lies outside +-lim; returns how many."""
    up, down = np.isfinite(y) & (y > lim), np.isfinite(y) & (y < -lim)
    n = int(up.sum() + down.sum())
    label = f"{CLIPPED_LABEL}: {name} ({n})"
    for mask, marker, edge in ((up, "^", lim), (down, "v", -lim)):
        if mask.any():
            ax.plot(t[mask], np.full(int(mask.sum()), 0.97 * edge), marker, ms=4, c=color, ls="none",
                    mec="k", mew=0.3, label=label, zorder=5)
            label = "_nolegend_"
    return n


def error_figure(t: np.ndarray, errors: np.ndarray, sigmas: np.ndarray,
                 meas_t: np.ndarray | None = None, meas_errors: np.ndarray | None = None) -> Figure:
    """Longitudinal, lateral (m) and yaw (deg) errors over time with the +-3 sigma band.
    errors, sigmas: (N, 3) with yaw in radians; meas_*: the visual measurements' errors.
    The y range follows the fused error and its band; points beyond it are drawn as triangles at
    the edge and counted in the legend, and each panel says where it clips."""
    fig = new_figure(10, 8.5)
    axes = fig.subplots(3, 1, sharex=True)
    labels = ["longitudinal [m]", "lateral [m]", "yaw [deg]"]
    has_meas = meas_t is not None and meas_errors is not None and len(meas_t) > 0
    for k, ax in enumerate(axes):
        scale = float(np.degrees(1.0)) if k == 2 else 1.0
        e = errors[:, k] * scale
        band = 3 * sigmas[:, k] * scale
        fin_e, fin_b = np.abs(e[np.isfinite(e)]), band[np.isfinite(band)]
        lim = max(3 * float(np.percentile(fin_e, CLIP_PERCENTILE)) if len(fin_e) else 0.0,
                  CLIP_BAND_MARGIN * float(np.percentile(fin_b, CLIP_PERCENTILE)) if len(fin_b) else 0.0,
                  1e-6)
        if has_meas:
            assert meas_t is not None and meas_errors is not None
            ax.plot(meas_t, meas_errors[:, k] * scale, ".", ms=2, c="tab:orange", label="DA4AD")
        ax.plot(t, e, "-", c="tab:blue", lw=0.8, label="fused")
        ax.fill_between(t, -band, band, color="tab:blue", alpha=0.15, label="fused ±3σ")
        clipped = _mark_clipped(ax, t, e, lim, "tab:blue", "fused")
        if has_meas:
            assert meas_t is not None and meas_errors is not None
            clipped += _mark_clipped(ax, meas_t, meas_errors[:, k] * scale, lim, "tab:orange", "DA4AD")
        band_out = float(100 * np.mean(band > lim)) if len(band) else 0.0
        note = f"y clipped at ±{lim:.3g}"
        if clipped:
            note += f": {clipped} point{'s' if clipped > 1 else ''} outside (▲▼ at the edge)"
        if band_out > 0:
            note += f"; the ±3σ band exceeds it on {band_out:.1f} % of epochs"
        ax.text(0.005, 0.97, note, transform=ax.transAxes, va="top", fontsize=7,
                bbox={"fc": "white", "ec": "0.7", "alpha": 0.8})
        ax.set_ylim(-lim, lim)
        ax.set_ylabel(labels[k])
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", ncol=5, fontsize=7)
    axes[-1].set_xlabel("time [s]")
    fig.tight_layout()
    return fig


def error_plot(path: Path | AtomicFile, t: np.ndarray, errors: np.ndarray, sigmas: np.ndarray,
               meas_t: np.ndarray | None = None, meas_errors: np.ndarray | None = None) -> Path:
    """:func:`error_figure` written as PNG."""
    return save_png(error_figure(t, errors, sigmas, meas_t, meas_errors), path)


def availability_figure(meas_t: np.ndarray, available: np.ndarray, accepted: np.ndarray,
                        status_t: np.ndarray, status: np.ndarray) -> Figure:
    """DA4AD availability (available / N/A / rejected by the gate) and the filter status."""
    fig = new_figure(10, 3.5)
    a0, a1 = fig.subplots(2, 1, sharex=True)
    cls = np.where(~available, 0, np.where(accepted, 2, 1))
    colors = np.array(["tab:red", "tab:orange", "tab:green"])
    a0.scatter(meas_t, cls, c=colors[cls], s=6, marker="|")
    a0.set_yticks([0, 1, 2], ["N/A", "rejected", "used"])
    a0.set_ylim(-0.5, 2.5)
    a0.set_title("DA4AD availability")
    a1.step(status_t, status, where="post", c="k", lw=1)
    a1.set_yticks([0, 1, 2, 3], ["NOT_INIT", "NOT_STABLE", "OK", "VALID"])
    a1.set_ylim(-0.5, 3.5)
    a1.set_xlabel("time [s]")
    for a in (a0, a1):
        a.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def availability_plot(path: Path | AtomicFile, meas_t: np.ndarray, available: np.ndarray, accepted: np.ndarray,
                      status_t: np.ndarray, status: np.ndarray) -> Path:
    """:func:`availability_figure` written as PNG."""
    return save_png(availability_figure(meas_t, available, accepted, status_t, status), path)


def cdf_figure(curves: dict[str, np.ndarray], xlabel: str = "horizontal error [m]") -> Figure:
    """Empirical CDFs of error magnitudes, one curve per name (N/A epochs, NaN, left out)."""
    fig = new_figure(6, 4)
    ax = fig.add_subplot()
    for name, err in curves.items():
        e = np.sort(np.abs(err[np.isfinite(err)]))
        if len(e):
            ax.plot(e, np.arange(1, len(e) + 1) / len(e), label=f"{name} ({len(e)})")
    for x in (0.1, 0.2, 0.3):
        ax.axvline(x, c="0.7", lw=0.8, ls="--")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("fraction of epochs (answered)")
    ax.set_xlim(left=0)
    ax.set_ylim(0, 1.01)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    return fig


def cdf_plot(path: Path | AtomicFile, curves: dict[str, np.ndarray], xlabel: str = "horizontal error [m]") -> Path:
    """:func:`cdf_figure` written as PNG."""
    return save_png(cdf_figure(curves, xlabel), path)


def covariance_figure(t: np.ndarray, sigmas: np.ndarray) -> Figure:
    """The fused estimate's own sigmas over time (needs no truth): x and y (m, world) and yaw
    (deg); sigmas (N, 3) with yaw in radians; a log scale (they span decades)."""
    fig = Figure(figsize=(10, 5))
    FigureCanvasAgg(fig)
    a0, a1 = fig.subplots(2, 1, sharex=True)
    a0.semilogy(t, sigmas[:, 0], c="tab:blue", lw=0.9, label="σx (east)")
    a0.semilogy(t, sigmas[:, 1], c="tab:green", lw=0.9, label="σy (north)")
    a0.set_ylabel("position σ [m]")
    a0.legend(loc="upper right", ncol=2)
    a1.semilogy(t, np.degrees(sigmas[:, 2]), c="tab:purple", lw=0.9)
    a1.set_ylabel("yaw σ [deg]")
    a1.set_xlabel("time [s]")
    a0.set_title("fused covariance over time")
    for a in (a0, a1):
        a.grid(alpha=0.3, which="both")
    fig.tight_layout()
    return fig


def covariance_plot(path: Path | AtomicFile, t: np.ndarray, sigmas: np.ndarray) -> Path:
    """:func:`covariance_figure` written as PNG."""
    return save_png(covariance_figure(t, sigmas), path)


def nis_figure(series: dict[str, tuple[np.ndarray, np.ndarray, int]], probability: float = 0.95) -> Figure:
    """NIS over time per sensor (kind -> (time s, NIS, dof)) with its two-sided chi-square band
    at ``probability`` and the expected value (the dof); a log scale (outliers span decades)."""
    from scipy.stats import chi2

    fig = Figure(figsize=(10, 2.2 * max(len(series), 1) + 0.6))
    FigureCanvasAgg(fig)
    axes = fig.subplots(max(len(series), 1), 1, sharex=True, squeeze=False)[:, 0]
    for ax, (kind, (t, nis, dof)) in zip(axes, series.items()):
        lo, hi = chi2.ppf([0.5 * (1 - probability), 0.5 * (1 + probability)], dof)
        ax.semilogy(t, np.maximum(nis, 1e-6), ".", ms=2.5, c="tab:blue", label=f"{kind} NIS")
        ax.axhspan(lo, hi, color="tab:green", alpha=0.12, label=f"{100 * probability:.0f} % band")
        ax.axhline(dof, c="tab:green", lw=0.8, ls="--", label=f"dof {dof}")
        ax.set_ylabel(f"{kind} NIS")
        ax.legend(loc="upper right", ncol=3, fontsize=8)
        ax.grid(alpha=0.3)
    if not series:
        axes[0].text(0.5, 0.5, "no gated measurement", ha="center", va="center",
                     transform=axes[0].transAxes)
    axes[-1].set_xlabel("time [s]")
    fig.tight_layout()
    return fig


def nis_plot(path: Path | AtomicFile, series: dict[str, tuple[np.ndarray, np.ndarray, int]],
             probability: float = 0.95) -> Path:
    """:func:`nis_figure` written as PNG."""
    return save_png(nis_figure(series, probability), path)
