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

from .config import FusionConfig, load_fusion_config
from .dataset import Dataset, Truth, evaluate, run_dataset
from .eskf import Eskf
from .estimator import Diagnostics, Estimator, make_estimator
from .updaters import Outcome, UpdateResult
from .updaters.height import FunctionHeightMap, HeightMap, PlaneHeightMap

__all__ = ["Dataset", "Diagnostics", "Eskf", "Estimator", "FunctionHeightMap", "FusionConfig",
           "HeightMap", "Outcome", "PlaneHeightMap", "Truth", "UpdateResult", "evaluate",
           "load_fusion_config", "make_estimator", "run_dataset"]
