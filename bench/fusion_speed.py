"""Speed and memory of the fusion core (issue 22), as ratios against references timed in the same run.

1. IMU propagation, microseconds per IMU sample: the Propagator.propagate calls of one replay of
   a simulated drive (200 Hz IMU, 10 Hz DA4AD arriving 30 ms late; re-runs after rewinds and the
   extra node at each measurement stamp included, the samples before alignment not propagated)
   recorded, then re-timed in isolation with each backend (the compiled loop when numba is
   installed, the numpy block path), divided by the IMU samples of the replay. References on the
   same samples, interleaved: gtsam's PreintegratedCombinedMeasurements and
   PreintegratedImuMeasurements integrateMeasurement (C++ through the binding, per sample) and
   filterpy's EKF predict on a 15-state with F given. Target: <= 1.5x gtsam's (combined).
2. Fusion-only replays of precomputed measurements, real-time factor: the IMU per sample or as
   array batches between DA4AD arrivals (feed_dataset's default), without outputs and with a
   FusedState per IMU epoch, the 20-state model (DA4AD's and GNSS's correlated errors), each
   backend side by side. Targets: >= 500x, >= 300x with a FusedState per epoch.
3. Where a batched replay's time goes: propagation, updates, the rest.
4. The fixed-lag smoother on a clip. Target: >= 20x.
5. Memory: a replay of --memory-seconds of log (one hour by default) streamed from arrays,
   the resident set sampled every ten minutes of log: its peak and its growth after the first
   sample (flat: no growth with log length).

Each timing is the best of its rounds (the machine is shared; the best is the least disturbed
one); CPU time is printed beside wall time. The figures go to --out (JSON) with the commit,
date, machine and command.

    .venv/bin/python bench/fusion_speed.py [--seconds 60] [--repeats 6] [--memory-seconds 3600]
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any, Callable, Sequence

import gtsam
import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "fusion"))
sys.path.insert(0, str(ROOT / "bench"))

from da4ad.fusion.dataset import Dataset, feed_dataset, run_dataset  # noqa: E402
from da4ad.fusion.eskf import Eskf  # noqa: E402
from da4ad.fusion.propagator import Propagator, PropagatorOptions  # noqa: E402
from da4ad.fusion.smoother import FixedLagSmoother  # noqa: E402
from da4ad.fusion.synthetic import SyntheticVisualOptions, synthetic_visual  # noqa: E402
from da4ad.sim.imu import ImuNoise, simulate_imu_arrays  # noqa: E402
from da4ad.sim.trajectory import demo_trajectory  # noqa: E402
from provenance import provenance  # noqa: E402  (bench/provenance.py)
from fusion_testkit import drive_dataset, height_map, matched_config  # noqa: E402

DEFAULT_OUT = ROOT / "docs" / "results" / "fusion_speed.json"
TARGETS = {"propagation_over_gtsam": 1.5, "replay_x": 500.0, "replay_outputs_x": 300.0,
           "smoother_x": 20.0}
MARK_S = 600.0  # log seconds between two resident-set samples of the long replay


def backends() -> list[str]:
    """The propagator backends this machine has: the compiled loop (numba) when installed;
    ["numpy"] for a version without backends (the same bench times earlier code too)."""
    if "backend" not in PropagatorOptions.__dataclass_fields__:
        return ["numpy"]
    from da4ad.fusion.propagator import _kernel
    return (["numba"] if _kernel("auto") is not None else []) + ["numpy"]


def with_backend(options: PropagatorOptions, backend: str) -> Propagator:
    """A Propagator of ``options`` running ``backend`` (a version without backends: as is)."""
    if "backend" not in PropagatorOptions.__dataclass_fields__:
        return Propagator(options)
    return Propagator(replace(options, backend=backend))


class Recorder:
    """Records the arguments of every Propagator.propagate call of a replay."""

    def __init__(self) -> None:
        self.calls: list[tuple] = []
        self._orig = Propagator.propagate

    def __enter__(self) -> "Recorder":
        orig, calls = self._orig, self.calls

        def propagate(prop, state, stamps, gyro, accel, scales=None):
            calls.append((prop.options, state.copy(), np.array(stamps), np.array(gyro),
                          np.array(accel), None if scales is None else np.array(scales)))
            return orig(prop, state, stamps, gyro, accel, scales)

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

    def _timed(self, name: str, orig: Callable) -> Callable:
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


def eskf(cfg, ds_height, backend: str) -> Eskf:
    """An Eskf whose propagator runs ``backend``."""
    f = Eskf(cfg, ds_height)
    f.propagator = with_backend(f.propagator.options, backend)
    return f


def feed(f: Eskf, ds: Dataset, per_sample: bool) -> None:
    """Arrival-order replay: feed_imu per sample, or the IMU samples between two DA4AD arrivals
    as one array batch (feed_imu_batch: what a host with a buffered IMU driver does)."""
    feed_dataset(f, ds, on_input=_ignore if per_sample else None)


def _ignore(_: object) -> None:
    pass


def clock(fn: Callable[[], object]) -> tuple[float, float]:
    w0, c0 = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - w0, time.process_time() - c0


def rss_mb() -> float:
    """The resident set now (MB; Linux /proc, else the peak so far)."""
    try:
        pages = int(Path("/proc/self/statm").read_text().split()[1])
        return pages * resource.getpagesize() / 2 ** 20
    except (OSError, ValueError, IndexError):
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def long_replay(seconds: float, cfg, backend: str) -> dict[str, Any]:
    """A streamed fusion-only replay of ``seconds`` of a simulated drive (IMU arrays in batches
    between DA4AD arrivals, outputs counted, not kept): the resident set every MARK_S of log."""
    traj = demo_trajectory(seconds, seed=2)
    t, gyro, accel, _ = simulate_imu_arrays(traj, 200.0, ImuNoise(), seed=2)
    end = min(traj.end_ns, traj.start_ns + int(round(seconds * 1e9)))
    keep = t <= end
    t, gyro, accel = t[keep], np.ascontiguousarray(gyro[keep]), np.ascontiguousarray(accel[keep])
    cam_t = np.arange(traj.start_ns + int(0.05e9), end, int(1e8))
    s = traj.sample(cam_t)
    visual = synthetic_visual(cam_t, s.position, s.rotation.as_matrix(), SyntheticVisualOptions(),
                              seed=1002).measurements
    del s
    f = eskf(cfg, height_map(traj), backend)
    epochs = [0]
    f.add_callback(lambda _: epochs.__setitem__(0, epochs[0] + 1))
    delay = int(0.03e9)
    arrivals = np.array([m.stamp_ns + delay for m in visual], dtype=np.int64)
    cut = np.searchsorted(t, arrivals, side="right")  # ties: the IMU first
    marks: list[tuple[float, float]] = []
    next_mark = float(t[0]) + MARK_S * 1e9
    first = 0
    w0 = time.perf_counter()
    for m, c in zip(visual, cut.tolist()):
        if c > first:
            f.feed_imu_batch(t[first:c], gyro[first:c], accel[first:c])
            first = c
            if t[c - 1] >= next_mark:
                marks.append(((t[c - 1] - t[0]) * 1e-9, rss_mb()))
                next_mark += MARK_S * 1e9
        f.feed_visual(m)
    if first < t.shape[0]:
        f.feed_imu_batch(t[first:], gyro[first:], accel[first:])
    f.flush()
    wall = time.perf_counter() - w0
    marks.append(((t[-1] - t[0]) * 1e-9, rss_mb()))
    span = (t[-1] - t[0]) * 1e-9
    rss = [r for _, r in marks]
    return {"log_s": span, "wall_s": wall, "real_time_x": span / wall, "epochs": epochs[0],
            "rss_mb_marks": [[round(a, 1), round(r, 1)] for a, r in marks],
            "rss_peak_mb": max(rss), "rss_growth_mb": rss[-1] - rss[0],
            "process_peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def main(argv: Sequence[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="replay clip (s of log)")
    ap.add_argument("--repeats", type=int, default=6, help="rounds of the propagation timing")
    ap.add_argument("--smoother-seconds", type=float, default=20.0)
    ap.add_argument("--memory-seconds", type=float, default=3600.0,
                    help="log length of the streamed memory replay (0: skip)")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="JSON to write")
    args = ap.parse_args(argv)
    prov = provenance(__file__, argv)
    names = backends()
    default = names[0]
    ds, _ = drive_dataset(60.0, seed=1, clip_s=args.seconds)
    span_s = (ds.imu[-1].stamp_ns - ds.imu[0].stamp_ns) * 1e-9  # what "real time" is
    cfg = matched_config()
    cfg20 = matched_config(visual={"error_state": {"enabled": True}},
                           gnss={"error_state": {"enabled": True}})
    n = len(ds.imu)
    acc = np.array([s.linear_acceleration for s in ds.imu])
    gyr = np.array([s.angular_velocity for s in ds.imu])
    dt = 1.0 / 200.0
    for b in names:  # compile (or load the compiled loop) before anything is timed
        eskf(cfg, ds.height_map, b)

    # 1. propagation
    with Recorder() as rec:
        feed(eskf(cfg, ds.height_map, default), ds, per_sample=True)
    steps = sum(len(c[2]) for c in rec.calls)  # propagated steps: samples, nodes, re-runs
    props = {b: {} for b in names}

    def run_ours(b: str) -> None:
        cache = props[b]
        for opts, state, stamps, g_, a_, scales in rec.calls:
            prop = cache.get(opts)
            if prop is None:
                prop = cache[opts] = with_backend(opts, b)
            prop.propagate(state, stamps, g_, a_, scales)

    g = cfg.propagation.gravity
    combined = gtsam.PreintegrationCombinedParams.MakeSharedU(g)
    plain = gtsam.PreintegrationParams.MakeSharedU(g)
    for p in (combined, plain):
        p.setAccelerometerCovariance(np.eye(3) * cfg.imu.accelerometer_noise_density ** 2)
        p.setGyroscopeCovariance(np.eye(3) * cfg.imu.gyroscope_noise_density ** 2)
        p.setIntegrationCovariance(np.eye(3) * 1e-8)
    pims = {"gtsam_combined": gtsam.PreintegratedCombinedMeasurements(combined,
                                                                      gtsam.imuBias.ConstantBias()),
            "gtsam_imu": gtsam.PreintegratedImuMeasurements(plain, gtsam.imuBias.ConstantBias())}
    probe = Propagator(PropagatorOptions.from_config(cfg, correlated_errors=False))
    F = probe.step_jacobians(probe.integrate(_state(cfg), np.full(1, dt), gyr[:2], acc[:2]))[0]
    ekf = ExtendedKalmanFilter(dim_x=15, dim_z=3)
    ekf.F = F
    ekf.Q = np.eye(15) * 1e-9

    def run_gtsam(pim) -> None:
        for k in range(n):
            if k % 20 == 0:
                pim.resetIntegration()
            pim.integrateMeasurement(acc[k], gyr[k], dt)

    def run_filterpy() -> None:
        for _ in range(n):
            ekf.predict()

    best: dict[str, tuple[float, float]] = {}

    def keep(name: str, wall: float, cpu: float) -> None:
        if name not in best or wall < best[name][0]:
            best[name] = (wall, cpu)

    for _ in range(args.repeats):  # short interleaved rounds: the least disturbed one counts
        for b in names:
            keep(f"propagate_{b}", *clock(lambda: run_ours(b)))
        for name, pim in pims.items():
            keep(name, *clock(lambda: run_gtsam(pim)))
        keep("filterpy", *clock(run_filterpy))
    us = {k: v[0] / n * 1e6 for k, v in best.items()}
    cpu_us = {k: v[1] / n * 1e6 for k, v in best.items()}
    ref = us["gtsam_combined"]
    print(f"IMU propagation over a {span_s:.0f} s replay ({n} IMU samples; {steps} steps "
          f"propagated in {len(rec.calls)} calls; best of {args.repeats} interleaved rounds):")
    for k in [f"propagate_{b}" for b in names] + list(pims) + ["filterpy"]:
        print(f"  {k:24s} {us[k]:7.2f} us/sample wall ({cpu_us[k]:.2f} CPU)  "
              f"{us[k] / ref:5.2f}x gtsam combined, {us[k] / us['filterpy']:5.2f}x filterpy")
    print(f"  target: propagation <= {TARGETS['propagation_over_gtsam']}x gtsam's preintegration")

    # 2. replays
    modes = [("per_sample", cfg, True, False), ("per_sample_outputs", cfg, True, True),
             ("batched", cfg, False, False), ("batched_outputs", cfg, False, True),
             ("batched_20", cfg20, False, False)]
    replay: dict[str, dict[str, float]] = {}
    for _ in range(max(2, args.repeats // 3)):
        for b in names:
            for name, c, per_sample, outputs in modes:
                if b != default and name == "batched_20":
                    continue
                f = eskf(c, ds.height_map, b)
                if outputs:
                    f.add_callback(_ignore)
                w, cpu = clock(lambda: feed(f, ds, per_sample))
                r = replay.setdefault(f"{name}_{b}", {"wall_s": w, "cpu_s": cpu})
                if w < r["wall_s"]:
                    r.update(wall_s=w, cpu_s=cpu)
    for k, r in replay.items():
        r["real_time_x"] = span_s / r["wall_s"]
        r["us_per_imu_sample"] = r["wall_s"] / n * 1e6
        target = TARGETS["replay_outputs_x" if "outputs" in k else "replay_x"]
        print(f"fusion-only replay {k:28s} {r['real_time_x']:7.1f}x real time wall "
              f"({span_s / r['cpu_s']:.1f}x CPU), {r['us_per_imu_sample']:.1f} us per IMU "
              f"sample all-in (target >= {target:.0f}x)")

    # 3. stages
    staged: list[tuple[float, dict[str, float]]] = []
    for _ in range(2):
        f = eskf(cfg, ds.height_map, default)
        with StageTimer() as timer:
            w, _ = clock(lambda: feed(f, ds, per_sample=False))
        staged.append((w, dict(timer.seconds)))
    w_staged, stage_s = min(staged, key=lambda run: run[0])
    epochs = len(ds.visual)
    stage_s["rest"] = w_staged - sum(stage_s.values())
    print(f"where a batched replay's time goes ({default}; {w_staged / epochs * 1e6:.0f} us per "
          f"10 Hz epoch; 500x leaves {1e6 / (500 * epochs / span_s):.0f}): "
          + ", ".join(f"{k} {v / w_staged:.0%} ({v / epochs * 1e6:.0f} us)"
                      for k, v in stage_s.items()))

    # 4. smoother
    clip, _ = drive_dataset(60.0, seed=1, clip_s=args.smoother_seconds)
    clip_s = (clip.imu[-1].stamp_ns - clip.imu[0].stamp_ns) * 1e-9
    sm = FixedLagSmoother(matched_config(estimator="smoother",
                                         time={"processing_delay_s": 0.1}), clip.height_map)
    sm.propagator = with_backend(sm.propagator.options, default)
    w, cpu = clock(lambda: run_dataset(sm, clip))
    smoother = {"log_s": clip_s, "wall_s": w, "cpu_s": cpu, "real_time_x": clip_s / w}
    print(f"smoother replay ({clip_s:.0f} s clip, lag {cfg.smoother.lag_s} s): "
          f"{clip_s / w:.1f}x real time wall ({clip_s / cpu:.1f}x CPU; target >= "
          f"{TARGETS['smoother_x']:.0f}x)")

    # 5. memory
    memory = None
    if args.memory_seconds > 0:
        memory = long_replay(args.memory_seconds, cfg, default)
        print(f"memory: a streamed {memory['log_s']:.0f} s replay ({memory['real_time_x']:.0f}x "
              f"real time, {memory['epochs']} epochs out): resident set peak "
              f"{memory['rss_peak_mb']:.0f} MB, growth {memory['rss_growth_mb']:+.1f} MB from the "
              f"first {MARK_S:.0f} s to the end; every {MARK_S:.0f} s (log s, MB): "
              + " ".join(f"{a:.0f}:{r:.0f}" for a, r in memory["rss_mb_marks"])
              + f"; process peak (input generation included) {memory['process_peak_mb']:.0f} MB")

    ratio = us[f"propagate_{default}"] / ref
    met = {"propagation_over_gtsam": ratio <= TARGETS["propagation_over_gtsam"],
           "replay_x": replay[f"batched_{default}"]["real_time_x"] >= TARGETS["replay_x"],
           "replay_outputs_x": replay[f"batched_outputs_{default}"]["real_time_x"]
           >= TARGETS["replay_outputs_x"],
           "smoother_x": smoother["real_time_x"] >= TARGETS["smoother_x"]}
    print("targets met: " + ", ".join(f"{k} {'yes' if v else 'NO'}" for k, v in met.items()))
    result = {**prov, "backend": default, "backends": names, "replay_log_s": span_s,
              "imu_samples": n, "propagated_steps": steps, "propagate_calls": len(rec.calls),
              "propagation_us_per_sample": us, "propagation_cpu_us_per_sample": cpu_us,
              "propagation_over_gtsam": ratio, "replays": replay,
              "stages_us_per_epoch": {k: v / epochs * 1e6 for k, v in stage_s.items()},
              "smoother": smoother, "memory": memory, "targets": TARGETS, "targets_met": met}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out}")


def _state(cfg):
    from da4ad.core.so3 import rotation_from_rpy
    from da4ad.fusion.state import State
    return State(0, np.zeros(3), np.array([10.0, 0.0, 0.0]), rotation_from_rpy(0.01, 0.02, 0.3),
                 np.zeros(3), np.zeros(3), np.array([0.0, 0.0, -cfg.propagation.gravity]),
                 np.eye(15) * 1e-4)


if __name__ == "__main__":
    main()
