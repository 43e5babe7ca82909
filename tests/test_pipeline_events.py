"""What a Pipeline emits to its subscribers (da4ad/pipeline.py): IMU samples and GNSS fixes after
the estimator took them, DA4AD's measurement and then the camera epoch (the frames as fed, the
rectified frames DA4AD localized and its prior), and the SIFT baseline as one such subscriber
(da4ad/sinks.py BaselineSink), never inside the pipeline."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from da4ad.io.records import CameraFrame, CameraInfo, GnssFix, ImuSample, VisualMeasurement
from da4ad.pipeline import CameraEpoch, Pipeline
from da4ad.replay_config import ReplayConfig
from da4ad.sinks import BaselineSink

K = np.array([[192.0, 0.0, 191.5], [0.0, 192.0, 95.5], [0.0, 0.0, 1.0]])  # the trained view's pinhole


def _frame(stamp: int, info: CameraInfo | None) -> CameraFrame:
    return CameraFrame(stamp, "front", np.full((192, 384, 3), 90, np.uint8), info, "jpeg")


def _pipeline() -> tuple[Pipeline, list, list]:
    """A pipeline around a stand-in estimator (never initialized: the prior comes from the GNSS
    fix and the map) and a stand-in localizer that records what it was given."""
    fed: list = []
    localized: list = []
    map_frame = SimpleNamespace(T_world_body=np.eye(4))

    def localize(frames, prior):
        localized.append((frames, prior))
        return VisualMeasurement(int(frames[0].stamp_ns), np.zeros(3), np.zeros(3), np.eye(3) * 0.01, True)

    localizer = SimpleNamespace(weights_info={}, localize=localize,
                                map=SimpleNamespace(nearest_frames=lambda x, y, k, max_distance_m: [map_frame]))
    estimator = SimpleNamespace(feed_visual=fed.append, feed_imu=fed.append, feed_gnss=fed.append,
                                latest=lambda: None, add_callback=lambda cb: None)
    return Pipeline(localizer, estimator, ReplayConfig()), fed, localized  # type: ignore[arg-type]


class Sink:
    """Takes every event but on_state (a sink defines only what it writes)."""

    def __init__(self) -> None:
        self.events: list[tuple[str, object]] = []

    def on_imu(self, s: ImuSample) -> None:
        self.events.append(("imu", s))

    def on_gnss(self, f: GnssFix) -> None:
        self.events.append(("gnss", f))

    def on_measurement(self, m: VisualMeasurement) -> None:
        self.events.append(("measurement", m))

    def on_epoch(self, e: CameraEpoch) -> None:
        self.events.append(("epoch", e))


def test_a_subscriber_gets_inputs_then_the_measurement_then_the_epoch():
    pipe, fed, localized = _pipeline()
    sink = Sink()
    pipe.subscribe(sink)
    imu = ImuSample(1_000_000_000, np.zeros(3), np.array([0.0, 0.0, 9.81]))
    fix = GnssFix(1_000_000_000, np.array([3.0, 4.0, 0.0]), np.eye(3))
    pipe.feed_imu(imu)
    pipe.feed_gnss(fix)
    assert sink.events == [("imu", imu), ("gnss", fix)] and fed == [imu]  # the fix waits gnss_init_after_s
    info = CameraInfo("front", 384, 192, K, np.eye(4))
    good = _frame(1_050_000_000, info)
    meas = pipe.feed_frames([good])
    kinds = [k for k, _ in sink.events]
    assert kinds == ["imu", "gnss", "measurement", "epoch"]
    epoch = sink.events[-1][1]
    assert isinstance(epoch, CameraEpoch) and epoch.measurement is meas and epoch.frames == [good]
    (frames, prior), = localized
    assert epoch.localized == frames and epoch.prior is prior
    assert np.allclose(prior[:2, 3], [3.0, 4.0])  # bootstrapped from the GNSS fix
    assert frames[0].info is not None and np.allclose(frames[0].info.K, K)


def test_an_epoch_with_no_usable_frame_localizes_nothing():
    pipe, _, localized = _pipeline()
    sink = Sink()
    pipe.subscribe(sink)
    pipe.feed_gnss(GnssFix(1_000_000_000, np.array([3.0, 4.0, 0.0]), np.eye(3)))
    bad = _frame(1_050_000_000, None)  # no camera_info
    meas = pipe.feed_frames([bad])
    epoch = sink.events[-1][1]
    assert not meas.available and "camera_info" in meas.reason
    assert isinstance(epoch, CameraEpoch) and epoch.frames == [bad] and epoch.localized == [] and not localized


def test_the_baseline_is_a_subscriber_on_the_epochs_da4ad_localized():
    pipe, _, localized = _pipeline()
    calls: list = []
    stand_in = SimpleNamespace(localize=lambda frames, prior: calls.append((frames, prior)) or
                               VisualMeasurement.unavailable(int(frames[0].stamp_ns), np.zeros(3), "no match"))
    baseline = BaselineSink(stand_in)  # type: ignore[arg-type]
    pipe.subscribe(baseline)
    info = CameraInfo("front", 384, 192, K, np.eye(4))
    pipe.feed_frames([_frame(1_000_000_000, info)])  # no prior yet: DA4AD did not run, nor the baseline
    pipe.feed_gnss(GnssFix(1_000_000_000, np.array([3.0, 4.0, 0.0]), np.eye(3)))
    pipe.feed_frames([_frame(1_100_000_000, info)])
    assert len(calls) == 1 and calls == localized
    assert [m.stamp_ns for m in baseline.measurements] == [1_100_000_000]
    assert not hasattr(pipe, "baseline")
