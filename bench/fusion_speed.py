"""Speed of the fusion core (issue 4, section 4), as ratios measured in the same run.

1. IMU propagation, microseconds per sample averaged over a replay of a simulated drive (200 Hz
   IMU, 10 Hz DA4AD arriving 30 ms late): the time spent in Propagator.propagate (nominal state
   at every sample, covariance exact at each segment end) divided by the IMU samples of the
   replay. The time includes the re-propagation after a late measurement's rewind and the
   extra node at each measurement stamp; the samples before the filter is aligned are not
   propagated. The figure per propagated step is printed beside it.
   References on the same samples: gtsam's PreintegratedCombinedMeasurements.
   integrateMeasurement (C++ through its Python binding) and filterpy's EKF predict on a
   15-state with F given. Targets from the issue: <= 10 us, i.e. <= 6.25x gtsam (1.6 us) and
   <= 1.79x filterpy (5.6 us) on the issue's machine.
2. A fusion-only replay of precomputed measurements: real-time factor with and without
   per-epoch outputs (FusedState with covariance at every IMU epoch), with the IMU fed per
   sample and as array batches between DA4AD arrivals, the same with DA4AD's and GNSS's
   correlated-error states (20 error states, the default config's model), the smoother on a clip.

The propagation blocks of one replay are recorded and re-timed in isolation, interleaved with
the references; each figure is the best of --repeats rounds (the machine is shared; the best
round is the least disturbed; the replays take the best of --repeats // 3). CPU time is printed
beside wall time.

    .venv/bin/python bench/fusion_speed.py [--seconds 60] [--repeats 9]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import gtsam
import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "fusion"))

from da4ad.fusion.dataset import Dataset, feed_dataset, run_dataset  # noqa: E402
from da4ad.fusion.eskf import Eskf  # noqa: E402
from da4ad.fusion.propagator import Propagator  # noqa: E402
from da4ad.fusion.smoother import FixedLagSmoother  # noqa: E402
from fusion_testkit import drive_dataset, matched_config  # noqa: E402  (shared with the tests)


class Recorder:
    """Records the arguments of every Propagator.propagate call of a replay."""

    def __init__(self) -> None:
        self.calls: list[tuple] = []
        self._orig = Propagator.propagate

    def __enter__(self) -> "Recorder":
        orig, calls = self._orig, self.calls

        def propagate(prop, state, stamps, gyro, accel):
            calls.append((prop, state.copy(), np.array(stamps), gyro.copy(), accel.copy()))
            return orig(prop, state, stamps, gyro, accel)

        Propagator.propagate = propagate  # type: ignore[method-assign]
        return self

    def __exit__(self, *exc: object) -> None:
        Propagator.propagate = self._orig  # type: ignore[method-assign]


class StageTimer:
    """Wall time spent inside the propagation and the measurement updates of a replay (the
    rest: history, rewinds, the IMU buffer, feeding the inputs): where a replay's time goes."""

    STAGES = (("propagation", Propagator, "propagate"), ("updates", Eskf, "_update_at"))

    def __init__(self) -> None:
        self.seconds = {name: 0.0 for name, _, _ in self.STAGES}
        self._orig = [getattr(owner, attr) for _, owner, attr in self.STAGES]

    def __enter__(self) -> "StageTimer":
        for (name, owner, attr), orig in zip(self.STAGES, self._orig):
            setattr(owner, attr, self._timed(name, orig))
        return self

    def _timed(self, name: str, orig):
        seconds = self.seconds

        def timed(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return orig(*args, **kwargs)
            finally:
                seconds[name] += time.perf_counter() - t0
        return timed

    def __exit__(self, *exc: object) -> None:
        for (_, owner, attr), orig in zip(self.STAGES, self._orig):
            setattr(owner, attr, orig)


def feed(f: Eskf, ds: Dataset) -> None:
    """Arrival-order replay with feed_imu per sample, no outputs collected."""
    feed_dataset(f, ds, on_input=_ignore)


def feed_batched(f: Eskf, ds: Dataset) -> None:
    """The same replay with the IMU samples between two DA4AD arrivals as one array batch
    (feed_imu_batch: what a host with a buffered IMU driver does; the same outputs)."""
    feed_dataset(f, ds)


def _ignore(_: object) -> None:
    pass


def clock(fn) -> tuple[float, float]:
    w0, c0 = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - w0, time.process_time() - c0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--smoother-seconds", type=float, default=20.0)
    args = ap.parse_args()
    ds, _ = drive_dataset(60.0, seed=1, clip_s=args.seconds)
    span_s = (ds.imu[-1].stamp_ns - ds.imu[0].stamp_ns) * 1e-9  # what "real time" is
    cfg = matched_config()
    cfg20 = matched_config(visual={"error_state": {"enabled": True}},
                           gnss={"error_state": {"enabled": True}})
    n = len(ds.imu)
    acc = np.array([s.linear_acceleration for s in ds.imu])
    gyr = np.array([s.angular_velocity for s in ds.imu])
    dt = 1.0 / 200.0
    params = gtsam.PreintegrationCombinedParams.MakeSharedU(cfg.propagation.gravity)
    params.setAccelerometerCovariance(np.eye(3) * cfg.imu.accelerometer_noise_density ** 2)
    params.setGyroscopeCovariance(np.eye(3) * cfg.imu.gyroscope_noise_density ** 2)
    params.setIntegrationCovariance(np.eye(3) * 1e-8)
    F = Eskf(cfg).propagator.step_jacobians(  # a realistic F for filterpy
        Eskf(cfg).propagator.integrate(_state(cfg), np.full(1, dt), gyr[:2], acc[:2]))[0]

    best: dict[str, tuple[float, float]] = {}

    def keep(name: str, wall: float, cpu: float) -> None:
        if name not in best or wall < best[name][0]:
            best[name] = (wall, cpu)

    with Recorder() as rec:  # the propagation blocks of one replay, to re-time in isolation
        feed(Eskf(cfg, ds.height_map), ds)
    steps = sum(len(c[2]) for c in rec.calls)  # propagated steps: samples, nodes, re-runs
    pim = gtsam.PreintegratedCombinedMeasurements(params, gtsam.imuBias.ConstantBias())
    ekf = ExtendedKalmanFilter(dim_x=15, dim_z=3)
    ekf.F = F
    ekf.Q = np.eye(15) * 1e-9

    def run_ours() -> None:
        for prop, state, stamps, gyro, accel in rec.calls:
            Propagator.propagate(prop, state, stamps, gyro, accel)

    def run_gtsam() -> None:
        for k in range(n):
            if k % 20 == 0:
                pim.resetIntegration()
            pim.integrateMeasurement(acc[k], gyr[k], dt)

    def run_filterpy() -> None:
        for _ in range(n):
            ekf.predict()

    for _ in range(args.repeats):  # short interleaved rounds: the least disturbed one counts
        w, c = clock(run_ours)
        keep("propagate", w / n, c / n)
        w, c = clock(run_gtsam)
        keep("gtsam", w / n, c / n)
        w, c = clock(run_filterpy)
        keep("filterpy", w / n, c / n)
    for _ in range(max(1, args.repeats // 3)):
        f = Eskf(cfg, ds.height_map)
        w, c = clock(lambda: feed(f, ds))
        keep("replay", w, c)
        outputs: list = []
        f = Eskf(cfg, ds.height_map)
        f.add_callback(outputs.append)
        w, c = clock(lambda: feed(f, ds))
        keep("replay_outputs", w, c)
        f = Eskf(cfg, ds.height_map)
        w, c = clock(lambda: feed_batched(f, ds))
        keep("replay_batched", w, c)
        f = Eskf(cfg20, ds.height_map)
        w, c = clock(lambda: feed_batched(f, ds))
        keep("replay_batched_20", w, c)
    staged: list[tuple[float, dict[str, float]]] = []
    for _ in range(max(1, args.repeats // 3)):  # batched replays timed by stage: the fastest
        f = Eskf(cfg, ds.height_map)
        with StageTimer() as timer:
            w, _ = clock(lambda: feed_batched(f, ds))
        staged.append((w, timer.seconds))
    w_staged, stage_s = min(staged, key=lambda run: run[0])

    us = {k: (v[0] * 1e6, v[1] * 1e6) for k, v in best.items()}
    p, g, fp = us["propagate"], us["gtsam"], us["filterpy"]
    print(f"IMU propagation over a {span_s:.0f} s replay ({n} IMU samples; {steps} steps "
          f"propagated in {len(rec.calls)} batches: re-runs after rewinds and measurement nodes "
          f"in, the samples before alignment out; 200 Hz IMU, 10 Hz DA4AD; best of "
          f"{args.repeats} interleaved rounds):")
    print(f"  ours (rk4, covariance exact per segment) {p[0]:6.2f} us/sample wall "
          f"({p[1]:.2f} CPU; {p[0] * n / steps:.2f} per propagated step)")
    print(f"  gtsam integrateMeasurement               {g[0]:6.2f} us/sample wall "
          f"({g[1]:.2f} CPU)")
    print(f"  filterpy EKF predict (15-state, F given) {fp[0]:6.2f} us/sample wall "
          f"({fp[1]:.2f} CPU)")
    print(f"  ratio ours / gtsam    {p[0] / g[0]:.2f} (target <= {10 / 1.6:.2f})")
    print(f"  ratio ours / filterpy {p[0] / fp[0]:.2f} (target <= {10 / 5.6:.2f})")
    print(f"  -> on the issue's machine (gtsam 1.6 us): ours ~ {1.6 * p[0] / g[0]:.1f} us/sample; "
          f"(filterpy 5.6 us): ~ {5.6 * p[0] / fp[0]:.1f} us/sample (target 10)")
    for name, label in (("replay", "feed_imu per sample, no outputs collected"),
                        ("replay_outputs", "feed_imu per sample, a FusedState per IMU epoch"),
                        ("replay_batched", "feed_imu_batch between DA4AD arrivals, no outputs"),
                        ("replay_batched_20", "the same with the correlated-error states (20)")):
        w, c = best[name]
        print(f"fusion-only replay ({label}): {span_s / w:6.1f}x real time wall "
              f"({span_s / c:.1f}x CPU), {w / n * 1e6:.1f} us per IMU sample all-in "
              f"(target >= 500x)")
    shares = {k: v / w_staged for k, v in stage_s.items()}
    epochs = len(ds.visual)
    print(f"where a batched replay's time goes (fastest of {len(staged)}: {w_staged / epochs * 1e6:.0f} "
          f"us per 10 Hz epoch; 500x leaves {1e6 / (500 * epochs / span_s):.0f}): "
          + ", ".join(f"{k} {v:.0%} ({stage_s[k] / epochs * 1e6:.0f} us)" for k, v in shares.items())
          + f", the rest (history, rewinds, IMU buffer, feeding the inputs) "
          f"{1 - sum(shares.values()):.0%}; propagation as timed in the replay would alone cap it "
          f"at {span_s / stage_s['propagation']:.0f}x real time")
    clip, _ = drive_dataset(60.0, seed=1, clip_s=args.smoother_seconds)
    clip_s = (clip.imu[-1].stamp_ns - clip.imu[0].stamp_ns) * 1e-9
    sm = FixedLagSmoother(matched_config(estimator="smoother",
                                         time={"processing_delay_s": 0.1}), clip.height_map)
    w, c = clock(lambda: run_dataset(sm, clip))
    print(f"smoother replay ({clip_s:.0f} s clip, lag "
          f"{cfg.smoother.lag_s} s): {clip_s / w:.1f}x real time wall")


def _state(cfg):
    from da4ad.core.so3 import rotation_from_rpy
    from da4ad.fusion.state import State
    return State(0, np.zeros(3), np.array([10.0, 0.0, 0.0]), rotation_from_rpy(0.01, 0.02, 0.3),
                 np.zeros(3), np.zeros(3), np.array([0.0, 0.0, -cfg.propagation.gravity]),
                 np.eye(15) * 1e-4)


if __name__ == "__main__":
    main()
