"""Accuracy metrics of the paper's Table 1 (pure math, no I/O).

Errors of an estimate (x, y, yaw) against ground truth are split into longitudinal and lateral
components in the ground truth's body frame (as Apollo MSF and the paper report them); yaw errors
are wrapped. Rows with available=False count towards N/A and are left out of the error figures.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from .so3 import wrap_angle


@dataclass(frozen=True)
class AccuracyRow:
    """One row of Table 1. Distances in metres, angles in degrees, shares in percent."""

    frames: int
    na_pct: float
    horizontal_rms: float
    horizontal_max: float
    under_0_1m_pct: float
    under_0_2m_pct: float
    under_0_3m_pct: float
    longitudinal_rms: float
    longitudinal_max: float
    lateral_rms: float
    lateral_max: float
    yaw_rms_deg: float
    yaw_max_deg: float
    under_0_1deg_pct: float
    under_0_3deg_pct: float
    under_0_6deg_pct: float

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


def body_frame_errors(est: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(N, 3) errors (longitudinal m, lateral m, yaw rad) of est (N, 3) = (x, y, yaw) against
    truth (N, 3), expressed in the truth's body frame."""
    est, truth = np.asarray(est, float), np.asarray(truth, float)
    d = est[:, :2] - truth[:, :2]
    c, s = np.cos(truth[:, 2]), np.sin(truth[:, 2])
    lon = c * d[:, 0] + s * d[:, 1]
    lat = -s * d[:, 0] + c * d[:, 1]
    return np.column_stack([lon, lat, wrap_angle(est[:, 2] - truth[:, 2])])


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x**2))) if len(x) else float("nan")


def _max(x: np.ndarray) -> float:
    return float(np.max(np.abs(x))) if len(x) else float("nan")


def _pct(mask: np.ndarray) -> float:
    return float(100.0 * np.mean(mask)) if len(mask) else float("nan")


def accuracy_row(est: np.ndarray, truth: np.ndarray, available: np.ndarray | None = None) -> AccuracyRow:
    """Table 1 figures for estimates est (N, 3) against truth (N, 3); available (N,) bool."""
    n = len(truth)
    available = np.ones(n, bool) if available is None else np.asarray(available, bool)
    e = body_frame_errors(est[available], truth[available]) if available.any() else np.zeros((0, 3))
    horiz = np.hypot(e[:, 0], e[:, 1])
    yaw_deg = np.degrees(np.abs(e[:, 2]))
    return AccuracyRow(
        frames=n, na_pct=_pct(~available),
        horizontal_rms=_rms(horiz), horizontal_max=_max(horiz),
        under_0_1m_pct=_pct(horiz < 0.1), under_0_2m_pct=_pct(horiz < 0.2), under_0_3m_pct=_pct(horiz < 0.3),
        longitudinal_rms=_rms(e[:, 0]), longitudinal_max=_max(e[:, 0]),
        lateral_rms=_rms(e[:, 1]), lateral_max=_max(e[:, 1]),
        yaw_rms_deg=_rms(yaw_deg), yaw_max_deg=_max(yaw_deg),
        under_0_1deg_pct=_pct(yaw_deg < 0.1), under_0_3deg_pct=_pct(yaw_deg < 0.3),
        under_0_6deg_pct=_pct(yaw_deg < 0.6),
    )


_COLUMNS = [("N/A %", "na_pct", ".1f"), ("horiz RMS", "horizontal_rms", ".3f"),
            ("horiz max", "horizontal_max", ".3f"), ("<0.1m %", "under_0_1m_pct", ".1f"),
            ("<0.2m %", "under_0_2m_pct", ".1f"), ("<0.3m %", "under_0_3m_pct", ".1f"),
            ("long RMS", "longitudinal_rms", ".3f"), ("long max", "longitudinal_max", ".3f"),
            ("lat RMS", "lateral_rms", ".3f"), ("lat max", "lateral_max", ".3f"),
            ("yaw RMS°", "yaw_rms_deg", ".3f"), ("yaw max°", "yaw_max_deg", ".3f"),
            ("<0.1° %", "under_0_1deg_pct", ".1f"), ("<0.3° %", "under_0_3deg_pct", ".1f"),
            ("<0.6° %", "under_0_6deg_pct", ".1f")]


def markdown_table(rows: dict[str, AccuracyRow]) -> str:
    """Rows (method/condition name -> AccuracyRow) as a markdown table with the Table 1 columns."""
    head = "| method | frames | " + " | ".join(c for c, _, _ in _COLUMNS) + " |"
    sep = "|---|---:|" + "---:|" * len(_COLUMNS)
    lines = [head, sep]
    for name, row in rows.items():
        cells = [format(getattr(row, key), fmt) for _, key, fmt in _COLUMNS]
        lines.append(f"| {name} | {row.frames} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
