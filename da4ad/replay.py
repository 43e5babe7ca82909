"""Pipeline stage: replay an MCAP log against a map and write the fused trajectory.

``main(log, map_path, out_dir, config, ...) -> Path`` streams the log in time order: IMU to the
estimator, each camera epoch through DA4AD (prior = the estimator's prediction at the frame
time, the measurement applied at the frame time after its latency), GNSS when configured. Ground
truth is never an input: it is copied to the output and used to score. Outputs in OUT/:
fused.mcap (ROS 2), fused_foxglove.mcap + foxglove_layout.json, fused.tum, truth.tum (when the log
has ground truth), measurements.csv, metrics.json, report.md and plots. A log without ground truth
is replayed the same way; its report holds what needs no truth (NIS, innovations, covariance,
status, DA4AD / GNSS agreement) and says that it has none. Faults (missing or undecodable frames, IMU gaps, NaNs, a prior
off the map) are counted, never fatal; Ctrl-C closes every output validly and still writes the
metrics of what was processed.
"""

from __future__ import annotations

import logging
import time
from contextlib import ExitStack
from pathlib import Path

import numpy as np
from tqdm import tqdm

from da4ad.io.outputs import SIGINT_GUARD, OutputSet, interrupt_name, sigint_noted
from da4ad.io.profile import SensorProfile
from da4ad.io.records import PoseStamped

from .pipeline import Pipeline
from .replay_config import ReplayConfig
from .report import PLOT_FILES, interruption_reason, write_report
from .sinks import (BaselineSink, FoxgloveSink, McapSink, MeasurementsCsv, PoseMessages, Recorder, TruthTum,
                    TumSink)
from .source import LogSource

log = logging.getLogger(__name__)

# every file a replay writes into OUT: replaced as one set (da4ad.io.outputs.OutputSet)
REPLAY_OUTPUTS = (McapSink.FILE, FoxgloveSink.FILE, FoxgloveSink.LAYOUT, TumSink.FILE, TruthTum.FILE,
                  MeasurementsCsv.FILE, "metrics.json", "report.md", *PLOT_FILES)


def main(log_path: str | Path, map_path: str | Path | None, out_dir: str | Path,
         config: ReplayConfig, weights: str | Path | None = None,
         start_s: float | None = None, end_s: float | None = None, recover: bool = False,
         progress: bool = True, profile: SensorProfile | None = None) -> Path:
    """Replay ``log_path`` against ``map_path`` into ``out_dir``; returns the metrics.json path.
    start_s / end_s: seconds after the log's first message (a window of the log). ``map_path``
    None: GNSS + IMU only (no images read; the fusion preset gnss_imu unless the config names
    another). ``profile``: where the sensors are in the log (None: the simulator's profile, its
    topics renamed by ``config.topics``)."""
    out = Path(out_dir)
    source = LogSource.open(log_path, config, map_path, profile, recover, start_s, end_s)
    sensors = source.sensors
    pipe = Pipeline.from_config(config, map_path, weights, T_body_imu=sensors.imu_mount(),
                                gnss_lever_arm=sensors.gnss_lever_arm(), profile=source.profile)
    baseline = BaselineSink.load(map_path) if map_path is not None and config.outputs.baseline else None
    rec, csv_out, truth_tum = Recorder(), MeasurementsCsv(), TruthTum()
    stage: str | None = None  # where a Ctrl-C stopped the run
    t_wall0 = time.perf_counter()
    tf_ns = source.data_start_ns()  # /tf_static at the start of what is replayed
    with OutputSet(out, owned=REPLAY_OUTPUTS) as outputs, sigint_noted() as late:
        with ExitStack() as files:
            fused = files.enter_context(McapSink(outputs, source.reader.datum, sensors.static_transforms, tf_ns))
            tum = files.enter_context(TumSink(outputs))
            fox = files.enter_context(FoxgloveSink(outputs, config.outputs))
            poses = PoseMessages([fused, tum, fox], config.outputs.odometry_every, pipe.estimator.latest)
            for sink in (rec, poses, fox, csv_out, *([baseline] if baseline is not None else [])):
                pipe.subscribe(sink)
            bar = tqdm(total=source.imu_count(), desc="replay", unit="imu", leave=False, mininterval=0.5,
                       disable=not progress)
            pipe.on_imu(lambda _: bar.update(1))

            def on_truth(pose: PoseStamped) -> None:  # the ground truth: outputs and scoring only
                for sink in (rec, fused, fox, truth_tum):
                    sink.on_truth(pose)

            try:
                with SIGINT_GUARD.interruptible():  # the one stage Ctrl-C cuts short at once
                    source.feed(pipe, on_truth)
                    pipe.close()
            except KeyboardInterrupt:
                stage = "processing"
                log.warning("interrupted: writing the outputs of what was processed so far")
                if pipe.localizer is not None:
                    pipe.localizer.close()
            finally:
                bar.close()
            # From here on a Ctrl-C is noted (``late``), never cuts a file short: it skips the
            # plots not yet drawn; metrics.json and report.md are always written.
            fox.finish(outputs, config.cameras)
            done = {"epochs": str(poses.written), "imu_samples": str(rec.imu_samples),
                    "last_imu_ns": str(rec.last_imu_ns if rec.last_imu_ns is not None else "")}
            reason = "" if stage is None else (f"interrupted ({interrupt_name()}) during processing after "
                                               f"{rec.imu_samples} of {source.imu_count()} IMU samples")
            for w in (fused, fox):
                w.close(complete=stage is None, reason=reason, info=done)
        wall = time.perf_counter() - t_wall0
        csv_out.write(outputs)
        truth_tum.write(outputs)
        record = rec.record(pipe, config, wall_s=wall, log_path=str(log_path),
                            map_path="" if map_path is None else str(map_path), interrupted=stage is not None,
                            truth_source=str(source.truth_topic or "tf") if source.truth is not None
                            else source.no_truth_reason(),
                            baseline=baseline.measurements if baseline is not None else ())
        record.info["interrupted_stage"] = stage
        record.info["datum"] = source.datum.as_dict()
        # damaged log regions met (recover mode: skipped; io.salvage.Damage.as_dict())
        record.counters["log_damage"] = [d.as_dict() for d in source.reader.faults]
        try:
            write_report(outputs, record, plots_enabled=config.outputs.plots, map_xy=_map_positions(pipe))
        except KeyboardInterrupt:  # metrics.json and report.md are written: say where it came
            stage = record.info.get("interrupted_stage")  # "plots" if it cut them short, else
            # None (a Ctrl-C while the files were written: they are complete)
        outputs.commit(complete=stage is None,
                       reason=interruption_reason(stage, len(rec.t), record.log_span_s))
        interrupted = stage is not None or late.received  # a Ctrl-C in the commit included
    if interrupted:
        raise KeyboardInterrupt
    return out / "metrics.json"


def _map_positions(pipe: Pipeline) -> np.ndarray:
    if pipe.localizer is None:
        return np.zeros((0, 2))
    try:
        ids = pipe.localizer.map.frame_ids()
        return np.array([pipe.localizer.map.frame(i).T_world_body[:2, 3] for i in ids]) if ids else np.zeros((0, 2))
    except Exception:  # the map is only decoration on the plot
        return np.zeros((0, 2))
