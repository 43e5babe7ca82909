"""The ``da4ad replay`` / ``da4ad tune`` settings: the typed models (the defaults, with units),
loading a YAML of them, and the fixed DA4AD latency they resolve to.

Light on purpose: pydantic and da4ad.io only (no numpy, torch, scipy, gtsam, cv2 or
matplotlib at import), so that a config with a wrong key is refused with its one-line error
before any stage loads.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Literal

from pydantic import Field

from da4ad.io.config import StrictModel, load_preset, packaged_config
from da4ad.io.errors import InputError
from da4ad.io.topics import TopicConfig

DEFAULT_LATENCY_MS = 50.0  # ms, mode fixed when neither the config nor the weights give a figure
WEIGHTS_LATENCY_KEY = "latency"  # the weights' JSON: {"total_ms": {"<cameras>": ms per camera epoch}, ...}


class LatencyConfig(StrictModel):
    """How long a DA4AD result takes to arrive after its frame (docs/latency.md)."""

    # fixed: every result fixed_ms after its frame (the replay depends only on its inputs);
    # measured: after the time DA4AD took on this machine, times scale (depends on the machine's
    # speed at that moment); none: as soon as the frame is read
    mode: Literal["fixed", "measured", "none"] = "fixed"
    # ms, with mode fixed; None: the weights' measured figure for the replay's number of cameras
    # (their JSON's latency.total_ms, times scale), else DEFAULT_LATENCY_MS
    fixed_ms: float | None = Field(None, ge=0.0, allow_inf_nan=False)
    scale: float = Field(1.0, gt=0.0)  # a measured latency times this (e.g. a slower target CPU: > 1)


def weights_latency_ms(weights_info: Mapping[str, object], cameras: int, source: str = "weights"
                       ) -> float | None:
    """The per-frame DA4AD time (ms) the weights' JSON records for ``cameras`` cameras
    (``latency.total_ms["<cameras>"]``), None when it records none. InputError naming the file
    (``source``) and the key for a malformed entry."""
    entry = weights_info.get(WEIGHTS_LATENCY_KEY)
    if entry is None:
        return None
    key = f"{WEIGHTS_LATENCY_KEY}.total_ms"
    table = entry.get("total_ms") if isinstance(entry, dict) else None
    if not isinstance(table, dict):
        raise InputError(f"{source}: {key} must be a mapping of camera count -> ms, got {table!r}")
    value = table.get(str(cameras))
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
        raise InputError(f"{source}: {key}.{cameras} must be a finite number of ms >= 0, got {value!r}")
    return float(value)


def fixed_latency_ms(config: LatencyConfig, weights_info: Mapping[str, object], cameras: int,
                     source: str = "weights") -> tuple[float, str]:
    """(ms, where it came from: "config", "weights" or "default") of mode fixed."""
    if config.fixed_ms is not None:
        return float(config.fixed_ms), "config"
    measured = weights_latency_ms(weights_info, cameras, source)
    if measured is not None:
        return measured * config.scale, "weights"
    return DEFAULT_LATENCY_MS, "default"


class OutputConfig(StrictModel):
    baseline: bool = False  # also run the SIFT + PnP baseline on every camera epoch (same prior; scored, never fused)
    foxglove: bool = True  # write fused_foxglove.mcap + a layout JSON
    foxglove_images: bool = True  # camera images in the Foxglove file
    plots: bool = True  # PNG plots
    odometry_every: int = Field(1, ge=1)  # write every n-th fused epoch to fused.mcap / .tum


class ReplayConfig(StrictModel):
    """``da4ad replay`` settings: the defaults (configs/replay/default.yaml holds deviations)."""

    fusion: str = "default"  # a preset in configs/fusion/ or a YAML path
    localizer: str = "localizer"  # a preset in configs/visual_meas/ or a YAML path
    # eskf | smoother: overrides the fusion preset's choice; None keeps it (the smoother needs a
    # preset without visual.error_state: fusion default becomes smoother)
    estimator: Literal["eskf", "smoother"] | None = None
    cameras: list[str] = ["front"]  # camera names in the log (a rig: [front, front_left, front_right])
    gnss: bool = True  # feed GNSS fixes to the estimator (and the bootstrap prior)
    gnss_init_after_s: float = Field(5.0, ge=0.0)  # s: GNSS may start the filter only this long after
    # the first fix; before that DA4AD (bootstrapped from GNSS + map heading) starts it with a yaw
    # it measures, instead of a heading from noisy GNSS motion
    bootstrap_max_distance_m: float = Field(15.0, gt=0.0)  # m, map frame near the first GNSS fix
    latency: LatencyConfig = LatencyConfig()
    max_camera_gap_factor: float = Field(1.5, gt=1.0)  # a frame gap over this x period = missing frames
    topics: TopicConfig = TopicConfig()  # as `da4ad simulate` writes them (a sensor profile: any log's)
    outputs: OutputConfig = OutputConfig()


def preset_path(kind: str, name_or_path: str) -> Path:
    """A YAML path as given, or the packaged preset configs/<kind>/<name>.yaml."""
    path = Path(name_or_path)
    if path.suffix in (".yaml", ".yml"):
        return path
    return packaged_config(f"{kind}/{name_or_path}.yaml")


def load_replay_config(path: str | Path | None = None, overrides: dict | None = None) -> ReplayConfig:
    """The packaged configs/replay/default.yaml (the model's defaults and its deviations) or a user
    file, with ``overrides`` on top."""
    return load_preset(ReplayConfig, path, "replay/default.yaml", overrides)
