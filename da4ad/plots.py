"""Replay plots (PNG, matplotlib Agg): pure functions of arrays, no estimator inside.

Times are seconds since the start of the replay; errors are in the ground truth's body frame
(longitudinal, lateral) and degrees for yaw. Each figure is written through
:class:`~da4ad.io.outputs.AtomicFile` (``path``: a final name, or a staged file of an OutputSet
opened "wb"): an interrupted or failed savefig leaves no PNG under the final name.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from da4ad.io.outputs import AtomicFile, as_atomic  # noqa: E402

DPI = 110  # dots per inch of every PNG


def save_png(fig: Figure, path: Path | AtomicFile) -> Path:
    """Save ``fig`` as PNG through an AtomicFile (committed when saved, removed when savefig
    fails or is interrupted) and close it; returns the final path."""
    target = as_atomic(path, "wb")
    try:
        with target:
            try:
                fig.savefig(target.file, format="png", dpi=DPI)
            except OSError as err:
                raise target.fail(err) from None
    finally:
        plt.close(fig)
    return target.path


def trajectory_plot(path: Path | AtomicFile, truth_xy: np.ndarray, fused_xy: np.ndarray,
                    meas_xy: np.ndarray | None = None, map_xy: np.ndarray | None = None,
                    title: str = "") -> Path:
    """Top-down view: map frames (grey), ground truth, fused track, visual measurements."""
    fig, ax = plt.subplots(figsize=(8, 8))
    if map_xy is not None and len(map_xy):
        ax.scatter(map_xy[:, 0], map_xy[:, 1], s=4, c="0.8", label="map frames", zorder=1)
    ax.plot(truth_xy[:, 0], truth_xy[:, 1], "k-", lw=2.5, alpha=0.5, label="ground truth", zorder=2)
    ax.plot(fused_xy[:, 0], fused_xy[:, 1], "-", c="tab:blue", lw=1.0, label="fused", zorder=3)
    if meas_xy is not None and len(meas_xy):
        ax.scatter(meas_xy[:, 0], meas_xy[:, 1], s=3, c="tab:orange", label="DA4AD", zorder=4)
    ax.set_aspect("equal")
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_title(title or "trajectory")
    ax.legend(loc="best")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return save_png(fig, path)


def error_plot(path: Path | AtomicFile, t: np.ndarray, errors: np.ndarray, sigmas: np.ndarray,
               meas_t: np.ndarray | None = None, meas_errors: np.ndarray | None = None) -> Path:
    """Longitudinal, lateral (m) and yaw (deg) errors over time with the +-3 sigma bounds.
    errors, sigmas: (N, 3) with yaw in radians; meas_*: the visual measurements' errors."""
    fig, axes = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
    labels = ["longitudinal [m]", "lateral [m]", "yaw [deg]"]
    for k, ax in enumerate(axes):
        scale = np.degrees(1.0) if k == 2 else 1.0
        if meas_t is not None and meas_errors is not None and len(meas_t):
            ax.plot(meas_t, meas_errors[:, k] * scale, ".", ms=2, c="tab:orange", label="DA4AD")
        ax.plot(t, errors[:, k] * scale, "-", c="tab:blue", lw=0.8, label="fused")
        ax.fill_between(t, -3 * sigmas[:, k] * scale, 3 * sigmas[:, k] * scale, color="tab:blue",
                        alpha=0.15, label="±3σ")
        ax.set_ylabel(labels[k])
        ax.grid(alpha=0.3)
        lim = np.nanpercentile(np.abs(errors[:, k] * scale), 99.5) * 3 + 1e-6
        ax.set_ylim(-lim, lim)
    axes[0].legend(loc="upper right", ncol=3)
    axes[-1].set_xlabel("time [s]")
    fig.tight_layout()
    return save_png(fig, path)


def availability_plot(path: Path | AtomicFile, meas_t: np.ndarray, available: np.ndarray, accepted: np.ndarray,
                      status_t: np.ndarray, status: np.ndarray) -> Path:
    """DA4AD availability (available / N/A / rejected by the gate) and the filter status."""
    fig, (a0, a1) = plt.subplots(2, 1, figsize=(10, 3.5), sharex=True)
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
    return save_png(fig, path)


def cdf_plot(path: Path | AtomicFile, curves: dict[str, np.ndarray], xlabel: str = "horizontal error [m]") -> Path:
    """Empirical CDFs of error magnitudes, one curve per name."""
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, err in curves.items():
        e = np.sort(np.abs(err[np.isfinite(err)]))
        if len(e):
            ax.plot(e, np.arange(1, len(e) + 1) / len(e), label=name)
    for x in (0.1, 0.2, 0.3):
        ax.axvline(x, c="0.7", lw=0.8, ls="--")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("fraction of epochs")
    ax.set_xlim(left=0)
    ax.set_ylim(0, 1.01)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    fig.tight_layout()
    return save_png(fig, path)
