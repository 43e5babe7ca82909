"""da4ad.fusion: the estimator. An IMU error-state Kalman filter (Sola 2017) whose main
measurement is DA4AD (io.records.VisualMeasurement), with GNSS, road-plane and non-holonomic
updates, and a GTSAM fixed-lag smoother behind the same interface. No torch here.

Typical use (a host stack's loop)::

    from da4ad.fusion import Eskf, load_fusion_config
    f = Eskf(load_fusion_config(), height_map)     # or make_estimator(config, height_map)
    f.add_callback(publish)                        # one FusedState per IMU epoch
    f.feed_imu(sample); f.feed_visual(meas); f.feed_gnss(fix)
    prior = f.state_at(frame.stamp_ns)             # the DA4AD prior for a camera frame
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .config import FusionConfig, load_fusion_config
    from .dataset import Dataset, Truth, evaluate, run_dataset
    from .eskf import Eskf
    from .estimator import Diagnostics, Estimator, make_estimator
    from .updaters import Outcome, UpdateResult
    from .updaters.height import FunctionHeightMap, HeightMap, PlaneHeightMap

# name -> the submodule defining it, imported on first use (importing da4ad.fusion.config, a
# light module, then loads neither scipy nor the filter)
_LAZY = {"FusionConfig": "config", "load_fusion_config": "config", "Dataset": "dataset", "Truth": "dataset",
         "evaluate": "dataset", "run_dataset": "dataset", "Eskf": "eskf", "Diagnostics": "estimator",
         "Estimator": "estimator", "make_estimator": "estimator", "Outcome": "updaters",
         "UpdateResult": "updaters", "FunctionHeightMap": "updaters.height", "HeightMap": "updaters.height",
         "PlaneHeightMap": "updaters.height"}

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{module}"), name)
