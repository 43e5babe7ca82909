"""Sensor faults of real drivers and receivers, written into the simulator's logs.

A trial's :class:`FaultsConfig` (a preset from ``configs/sim/faults/<name>.yaml`` or an inline
mapping, see :func:`resolve_fault_refs`) is drawn into a :class:`FaultSchedule` by
:func:`draw_schedule`: concrete event intervals, the trial's scale-factor / misalignment matrices
and its camera latency, all deterministic from the trial seed. The schedule is then applied to
the ideal streams by pure functions on arrays (:func:`apply_imu_faults`, :func:`apply_gnss_faults`,
:func:`camera_plan`), so the log holds what a real driver would deliver and nothing that tells the
estimator where the faults are. The truth of the faults (:meth:`FaultSchedule.truth`) goes to the
``da4ad.faults`` metadata record of the log and to the trial's entry in ``manifest.json``.

What each fault does to the log (times below are true times, the ground truth's clock):

- IMU scale factor and misalignment: the sensor output is ``M @ output`` with ``M = I + diag(s) +
  off-diagonal m`` drawn once per trial (gyro and accelerometer apart); bias instability: a
  first-order Gauss-Markov bias added on top of the random walk; bias steps: a constant bias
  change from one sample on; timestamp jitter: header stamps off the sample times by a clipped
  normal (never reordering samples).
- IMU drop-outs: the samples in the interval are absent (``missing``) or replaced by a straight
  line, in both gyro and accelerometer, between the good samples on either side, stamped on the
  nominal sample grid (``interpolate``, as drivers fill gaps); stuck: the last good sample repeats
  with advancing stamps; spikes: one sample's axis offset by a large value; garbage: one sample's
  axis set to a huge finite value; clock steps: from one sample on every header stamp is offset
  (cumulative over steps), while the log time (arrival) keeps the true clock.
- GNSS multipath: a constant horizontal offset added to the fixes of an interval, covariance left
  as the receiver's normal one; RTK: a mode timeline (fixed / float / single) with that mode's
  noise, honest covariance and ``NavSatStatus`` (fixed GBAS_FIX 2, float SBAS_FIX 1, single FIX 0);
  outages: no fix at all; over-optimistic: the reported covariance divided by factor^2.
- Camera: every image stamped ``latency`` after its exposure; dropped frames (single ones with a
  probability, and bursts); exposure jumps: the rendered image's brightness times a gain over an
  interval.

Every fault kind draws from its own random stream, so switching one on leaves the others (and the
ideal sensors) unchanged.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal

import numpy as np
from pydantic import AfterValidator, Field

from da4ad.io.config import StrictModel, deep_merge, read_yaml, validate
from da4ad.io.errors import ConfigError, LogError

from .conditions import preset_names, preset_path

if TYPE_CHECKING:  # for the annotations; the schedules and their configs load without the simulator
    from .gnss import GnssTrack

log = logging.getLogger(__name__)

SEVERITIES = ("low", "medium", "high")
FAULTS_METADATA = "da4ad.faults"  # MCAP metadata record holding FaultSchedule.truth()
TRUTH_VERSION = 1
_PRESET_DIR = "sim/faults"
_FAULT_STREAM = 17  # SeedSequence key of the fault streams: apart from every other draw of a trial

# NavSatStatus values written for each RTK mode (sensor_msgs/NavSatStatus).
RTK_STATUS = {"fixed": 2, "float": 1, "single": 0}
RTK_MODES = tuple(RTK_STATUS)


def _ordered(value: tuple[float, float]) -> tuple[float, float]:
    if value[0] > value[1]:
        raise ValueError(f"expected [low, high] with low <= high, got {list(value)}")
    return value


Range = Annotated[tuple[Annotated[float, Field(ge=0.0)], Annotated[float, Field(ge=0.0)]],
                  AfterValidator(_ordered)]
Std = tuple[Annotated[float, Field(gt=0.0)], Annotated[float, Field(gt=0.0)]]  # m, (horizontal, vertical)


# --------------------------------------------------------------------------- config

class EventSpec(StrictModel):
    """Events of one kind in a clip: ``count`` per trial plus ``per_minute`` per minute of clip,
    spread one per equal slot of the clip (between the quiet margins)."""

    count: int = Field(0, ge=0)  # events per trial
    per_minute: float = Field(0.0, ge=0.0)  # further events per minute of clip (rounded at random)
    duration_s: Range = (1.0, 1.0)  # s, each event's length, drawn uniformly


class DropoutSpec(EventSpec):
    fill: Literal["interpolate", "missing", "mixed"] = "interpolate"  # mixed: either, per event


class SpikeSpec(StrictModel):
    count: int = Field(0, ge=0)  # one-sample spikes per trial
    per_minute: float = Field(0.0, ge=0.0)  # further spikes per minute of clip
    gyro_rad_s: Range = (1.0, 5.0)  # rad/s, spike size on a gyro axis (sign random)
    accel_mps2: Range = (20.0, 50.0)  # m/s^2, spike size on an accelerometer axis (sign random)


class GarbageSpec(StrictModel):
    count: int = Field(0, ge=0)  # one-sample garbage values per trial
    per_minute: float = Field(0.0, ge=0.0)  # further ones per minute of clip
    values: list[float] = Field(default_factory=lambda: [1.0e30, -1.0e30], min_length=1)  # finite values written, one drawn per event


class ClockStepSpec(StrictModel):
    offsets_s: list[float] = []  # s, header-stamp steps in order (+ forward, - back), cumulative


class BiasInstability(StrictModel):
    gyro_std_rad_s: float = Field(0.0, ge=0.0)  # rad/s, Gauss-Markov bias std per axis
    accel_std_mps2: float = Field(0.0, ge=0.0)  # m/s^2, Gauss-Markov bias std per axis
    time_s: float = Field(300.0, gt=0.0)  # s, correlation time


class BiasStepSpec(StrictModel):
    count: int = Field(0, ge=0)  # bias steps per trial
    per_minute: float = Field(0.0, ge=0.0)  # further steps per minute of clip
    gyro_rad_s: Range = (0.0, 0.0)  # rad/s, step size per axis (sign random)
    accel_mps2: Range = (0.0, 0.0)  # m/s^2, step size per axis (sign random)


class ImuFaults(StrictModel):
    scale_factor_ppm: Range = (0.0, 0.0)  # ppm, per-axis scale error size (sign random), drawn per trial
    misalignment_mrad: Range = (0.0, 0.0)  # mrad, size of each off-diagonal term (sign random)
    bias_instability: BiasInstability = BiasInstability()
    timestamp_jitter_s: float = Field(0.0, ge=0.0, le=1.0e-2)  # s, std of header-stamp jitter
    dropouts: DropoutSpec = DropoutSpec()
    stuck: EventSpec = EventSpec()
    spikes: SpikeSpec = SpikeSpec()
    garbage: GarbageSpec = GarbageSpec()
    clock_steps: ClockStepSpec = ClockStepSpec()
    bias_steps: BiasStepSpec = BiasStepSpec()


class MultipathSpec(EventSpec):
    offset_m: Range = (3.0, 30.0)  # m, horizontal jump size (direction random)


class OptimisticSpec(EventSpec):
    factor: Range = (3.0, 10.0)  # reported std = true std / factor (>= 1)


class RtkSpec(StrictModel):
    enabled: bool = False  # replace the receiver's noise with an RTK mode timeline
    start_mode: Literal["fixed", "float", "single"] = "fixed"
    fixed_hold_s: Range = (30.0, 90.0)  # s, how long a fixed spell lasts
    float_hold_s: Range = (5.0, 20.0)  # s
    single_hold_s: Range = (5.0, 15.0)  # s
    fixed_std_m: Std = (0.02, 0.03)  # m, (horizontal, vertical) noise std, also the reported one
    float_std_m: Std = (0.3, 0.5)  # m
    single_std_m: Std = (1.5, 3.0)  # m


class GnssFaults(StrictModel):
    multipath: MultipathSpec = MultipathSpec()
    rtk: RtkSpec = RtkSpec()
    outages: EventSpec = EventSpec(duration_s=(30.0, 120.0))
    overoptimistic: OptimisticSpec = OptimisticSpec(duration_s=(10.0, 30.0))


class ExposureSpec(EventSpec):
    stops: Range = (1.0, 1.0)  # EV, size of the brightness step (gain 2^+-stops, sign random)


class CameraFaults(StrictModel):
    latency_s: Range = (0.0, 0.0)  # s, exposure-to-stamp latency, drawn once per trial
    drop_probability: float = Field(0.0, ge=0.0, lt=1.0)  # chance of losing any one frame
    drop_bursts: EventSpec = EventSpec()  # intervals with no frames at all
    exposure_jumps: ExposureSpec = ExposureSpec()


class FaultsConfig(StrictModel):
    """A trial's sensor faults. All defaults: the ideal sensors (no fault at all)."""

    preset: str = "inline"  # the preset it came from (set by resolve_fault_refs)
    severity: Literal["low", "medium", "high"] = "medium"  # the preset's level it came from
    quiet_start_s: float = Field(10.0, ge=0.0)  # s, no event starts this early in the clip
    quiet_end_s: float = Field(10.0, ge=0.0)  # s, every event ends this long before the clip ends
    imu: ImuFaults = ImuFaults()
    gnss: GnssFaults = GnssFaults()
    camera: CameraFaults = CameraFaults()

    @property
    def active(self) -> bool:
        """False for the ideal sensors (the logs are then exactly those of a fault-free world)."""
        keys = {"imu", "gnss", "camera"}
        return self.model_dump(include=keys) != FaultsConfig().model_dump(include=keys)


# --------------------------------------------------------------------------- presets

def fault_preset_names() -> list[str]:
    """Names of the packaged presets (``configs/sim/faults/*.yaml``), sorted."""
    return preset_names(_PRESET_DIR)


def _preset_data(name: str, severity: str, where: str, chain: tuple[str, ...] = ()) -> dict[str, Any]:
    """The raw mapping of preset ``name`` at ``severity``: its ``base`` preset, then its own
    keys, then its ``severities[severity]`` overrides."""
    path = preset_path(_PRESET_DIR, name, f"{where}: fault preset {name!r}")
    if str(path) in chain:
        raise ConfigError(f"{path}: base: preset chain loops ({' -> '.join(chain + (str(path),))})")
    data = read_yaml(path)
    base = data.pop("base", None)
    levels = data.pop("severities", {})
    for key, value in (("base", base), ("severities", levels)):
        if value is not None and not isinstance(value, str if key == "base" else dict):
            raise ConfigError(f"{path}: {key}: expected {'a preset name' if key == 'base' else 'a mapping'}")
    unknown = sorted(set(levels) - set(SEVERITIES))
    if unknown:
        raise ConfigError(f"{path}: severities.{unknown[0]}: unknown level; valid: {', '.join(SEVERITIES)}")
    if severity != "medium" and severity not in levels:
        have = ", ".join(["medium"] + [lv for lv in SEVERITIES if lv in levels and lv != "medium"])
        raise ConfigError(f"{where}.severity: preset {name!r} has no level {severity!r} (it has: {have})")
    out = _preset_data(base, "medium", f"{path}: base", chain + (str(path),)) if base else {}
    out = deep_merge(out, data)
    if severity in levels:
        if not isinstance(levels[severity], dict):
            raise ConfigError(f"{path}: severities.{severity}: expected a mapping")
        out = deep_merge(out, levels[severity])
    return out


def _resolve_one(value: Any, where: str) -> dict[str, Any]:
    """A ``faults:`` value (preset name, or mapping with an optional ``preset`` and
    ``severity`` plus overrides) as the FaultsConfig mapping it stands for."""
    if isinstance(value, str):
        value = {"preset": value}
    if not isinstance(value, dict):
        raise ConfigError(f"{where}: expected a preset name or a mapping, got {type(value).__name__}")
    value = dict(value)
    preset = value.pop("preset", "inline")
    severity = value.pop("severity", "medium")
    if not isinstance(preset, str):
        raise ConfigError(f"{where}.preset: expected a preset name, got {preset!r}")
    if severity not in SEVERITIES:
        raise ConfigError(f"{where}.severity: expected one of {', '.join(SEVERITIES)}, got {severity!r}")
    if preset == "inline":
        if severity != "medium":
            raise ConfigError(f"{where}.severity: needs a preset (an inline schedule has no levels)")
        base: dict[str, Any] = {}
    else:
        base = _preset_data(preset, severity, where)
    out = deep_merge(base, value)
    out["preset"], out["severity"] = preset, severity
    return out


def resolve_fault_refs(data: dict[str, Any], source: str) -> dict[str, Any]:
    """The sim config mapping ``data`` with its ``faults`` (and every ``trials[i].faults``)
    resolved from preset references into full mappings, ready for validation. A missing
    top-level ``faults`` stays missing (the model's default, ``realistic``, applies)."""
    out = dict(data)
    if "faults" in out:
        out["faults"] = _resolve_one(out["faults"], f"{source}: faults")
    trials = out.get("trials")
    if isinstance(trials, list):
        resolved = []
        for i, trial in enumerate(trials):
            if isinstance(trial, dict) and trial.get("faults") is not None:
                trial = dict(trial, faults=_resolve_one(trial["faults"], f"{source}: trials.{i}.faults"))
            resolved.append(trial)
        out["trials"] = resolved
    return out


def load_fault_preset(name: str, severity: str = "medium") -> FaultsConfig:
    """A packaged preset (or a YAML file by path) at one severity, validated."""
    return validate(FaultsConfig, _resolve_one({"preset": name, "severity": severity}, "faults"),
                    f"faults preset {name}")


# --------------------------------------------------------------------------- schedule

@dataclass(frozen=True)
class FaultEvent:
    """One fault: ``sensor`` (imu, gnss, camera), ``kind``, true-time interval [start_ns, end_ns)
    (start_ns == end_ns for a one-sample or instantaneous event) and its parameters."""

    sensor: str
    kind: str
    start_ns: int
    end_ns: int
    params: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {"sensor": self.sensor, "kind": self.kind, "start_ns": int(self.start_ns),
                "end_ns": int(self.end_ns), "params": self.params}


@dataclass(frozen=True)
class FaultSchedule:
    """A trial's faults made concrete. ``gyro_matrix`` / ``accel_matrix``: (3, 3) M with
    output = M @ sensor output; ``camera_latency_ns``: stamp minus exposure time."""

    config: FaultsConfig
    seed: int
    window_ns: tuple[int, int]
    imu_period_ns: int
    events: tuple[FaultEvent, ...]
    gyro_matrix: np.ndarray
    accel_matrix: np.ndarray
    camera_latency_ns: int
    dropped_frames: np.ndarray  # (F,) bool over the camera's exposure times

    def of(self, sensor: str, *kinds: str) -> list[FaultEvent]:
        return [e for e in self.events if e.sensor == sensor and (not kinds or e.kind in kinds)]

    def truth(self) -> dict[str, Any]:
        """The record the bench reads (``da4ad.faults`` metadata ``schedule`` / manifest
        ``faults``); see docs in the module and the report for its schema."""
        imu = self.config.imu
        return {
            "version": TRUTH_VERSION,
            "preset": self.config.preset,
            "severity": self.config.severity,
            "seed": int(self.seed),
            "window_ns": [int(self.window_ns[0]), int(self.window_ns[1])],
            "constants": {
                "imu_gyro_matrix": self.gyro_matrix.tolist(),
                "imu_accel_matrix": self.accel_matrix.tolist(),
                "imu_bias_instability": imu.bias_instability.model_dump(),
                "imu_timestamp_jitter_s": imu.timestamp_jitter_s,
                "camera_latency_ns": int(self.camera_latency_ns),
            },
            "events": [e.to_json() for e in self.events],
        }

    def metadata(self) -> dict[str, str]:
        """The ``da4ad.faults`` MCAP metadata record (str -> str)."""
        return {"preset": self.config.preset, "severity": self.config.severity,
                "schedule": json.dumps(self.truth(), separators=(",", ":"))}


def read_fault_truth(log_path: str | Path) -> dict[str, Any] | None:
    """The fault truth (:meth:`FaultSchedule.truth`) a simulated log carries in its
    ``da4ad.faults`` metadata; None for a log without faults (the ideal preset)."""
    from da4ad.io.reader import LogReader

    record = LogReader(log_path).metadata().get(FAULTS_METADATA)
    if record is None:
        return None
    try:
        return json.loads(record["schedule"])
    except (KeyError, json.JSONDecodeError) as err:
        raise LogError(f"{log_path}: metadata {FAULTS_METADATA}: no readable schedule ({err})") from None


def _rng(seed: int, stream: str) -> np.random.Generator:
    key = [ord(c) for c in stream]
    return np.random.default_rng(np.random.SeedSequence([seed, _FAULT_STREAM, *key]))


def _event_count(count: int, per_minute: float, span_s: float, rng: np.random.Generator) -> int:
    extra = 0 if per_minute <= 0 else int(np.floor(per_minute * span_s / 60.0 + rng.uniform()))
    return count + extra


def place_events(n: int, duration_s: tuple[float, float], lo_ns: int, hi_ns: int,
                 rng: np.random.Generator, what: str) -> list[tuple[int, int]]:
    """``n`` intervals (start, end) ns in [lo_ns, hi_ns], one per equal slot, each at a uniform
    place in its slot; a duration longer than its slot is shortened to the slot (with a
    warning)."""
    if n == 0:
        return []
    if hi_ns <= lo_ns:
        raise ConfigError(f"{what}: {n} event(s) need a clip longer than the quiet margins "
                          f"(faults.quiet_start_s + quiet_end_s); this clip leaves none")
    slot = (hi_ns - lo_ns) / n
    out = []
    for k in range(n):
        d = rng.uniform(*duration_s) * 1e9
        if d > slot:
            log.warning("%s: a %.1f s event shortened to %.1f s to fit its share of the clip",
                        what, d / 1e9, slot / 1e9)
            d = slot
        start = int(round(k * slot + rng.uniform(0.0, slot - d)))  # ns after lo_ns (exact ints)
        out.append((lo_ns + start, lo_ns + start + int(round(d))))
    return out


def _snap_up(t_ns: int, origin_ns: int, period_ns: int) -> int:
    """The first sample time of the grid origin + k * period at or after t_ns."""
    return origin_ns + -(-(t_ns - origin_ns) // period_ns) * period_ns


def _signed(rng: np.random.Generator, size_range: tuple[float, float], n: int | tuple[int, ...]) -> np.ndarray:
    return rng.uniform(*size_range, n) * rng.choice([-1.0, 1.0], n)


def _sensor_matrix(rng: np.random.Generator, scale_ppm: tuple[float, float],
                   misalign_mrad: tuple[float, float]) -> np.ndarray:
    """I + diag(scale errors) + off-diagonal misalignment (sizes drawn, signs random)."""
    M = np.eye(3) + np.diag(_signed(rng, scale_ppm, 3) * 1e-6)
    off = ~np.eye(3, dtype=bool)
    M[off] += _signed(rng, misalign_mrad, 6) * 1e-3
    return M


def draw_schedule(cfg: FaultsConfig, seed: int, window_ns: tuple[int, int], imu_origin_ns: int,
                  imu_period_ns: int, camera_t_ns: np.ndarray) -> FaultSchedule:
    """The concrete faults of a clip [window_ns] of a trial (deterministic from ``seed``).
    IMU events are snapped onto the IMU's sample grid (origin + k * period)."""
    t0, t1 = int(window_ns[0]), int(window_ns[1])
    lo, hi = t0 + int(cfg.quiet_start_s * 1e9), t1 - int(cfg.quiet_end_s * 1e9)
    span_s = max(hi - lo, 0) / 1e9
    imu, gnss, cam = cfg.imu, cfg.gnss, cfg.camera
    events: list[FaultEvent] = []

    def snap(t: int) -> int:
        return _snap_up(t, imu_origin_ns, imu_period_ns)

    def intervals(spec: EventSpec | SpikeSpec | GarbageSpec | BiasStepSpec, stream: str,
                  durations: tuple[float, float] | None = None) -> tuple[list[tuple[int, int]], np.random.Generator]:
        rng = _rng(seed, stream)
        n = _event_count(spec.count, spec.per_minute, span_s, rng)
        span = durations if durations is not None else getattr(spec, "duration_s", (0.0, 0.0))
        return place_events(n, span, lo, hi, rng,
                            f"faults.{stream}"), rng

    # IMU
    rng = _rng(seed, "imu.matrix")
    gyro_M = _sensor_matrix(rng, imu.scale_factor_ppm, imu.misalignment_mrad)
    accel_M = _sensor_matrix(rng, imu.scale_factor_ppm, imu.misalignment_mrad)
    spans, rng = intervals(imu.dropouts, "imu.dropouts")
    for a, b in spans:
        fill = imu.dropouts.fill if imu.dropouts.fill != "mixed" else str(rng.choice(["interpolate", "missing"]))
        s, e = snap(a), max(snap(b), snap(a) + imu_period_ns)
        events.append(FaultEvent("imu", "dropout_interpolated" if fill == "interpolate" else "dropout_missing",
                                 s, e, {"samples": (e - s) // imu_period_ns}))
    spans, _ = intervals(imu.stuck, "imu.stuck")
    for a, b in spans:
        s, e = snap(a), max(snap(b), snap(a) + imu_period_ns)
        events.append(FaultEvent("imu", "stuck", s, e, {"samples": (e - s) // imu_period_ns}))
    spans, rng = intervals(imu.spikes, "imu.spikes")
    for a, _b in spans:
        signal = str(rng.choice(["gyro", "accel"]))
        size = imu.spikes.gyro_rad_s if signal == "gyro" else imu.spikes.accel_mps2
        events.append(FaultEvent("imu", "spike", snap(a), snap(a),
                                 {"signal": signal, "axis": int(rng.integers(3)),
                                  "delta": float(_signed(rng, size, 1)[0])}))
    spans, rng = intervals(imu.garbage, "imu.garbage")
    for a, _b in spans:
        events.append(FaultEvent("imu", "garbage", snap(a), snap(a),
                                 {"signal": str(rng.choice(["gyro", "accel"])), "axis": int(rng.integers(3)),
                                  "value": float(rng.choice(imu.garbage.values))}))
    steps = imu.clock_steps.offsets_s
    spans = place_events(len(steps), (0.0, 0.0), lo, hi, _rng(seed, "imu.clock_steps"), "faults.imu.clock_steps")
    total = 0
    for (a, _b), offset in zip(spans, steps):
        total += int(round(offset * 1e9))
        events.append(FaultEvent("imu", "clock_step", snap(a), snap(a),
                                 {"offset_ns": int(round(offset * 1e9)), "total_offset_ns": total}))
    spans, rng = intervals(imu.bias_steps, "imu.bias_steps")
    for a, _b in spans:
        events.append(FaultEvent("imu", "bias_step", snap(a), snap(a),
                                 {"gyro_rad_s": _signed(rng, imu.bias_steps.gyro_rad_s, 3).tolist(),
                                  "accel_mps2": _signed(rng, imu.bias_steps.accel_mps2, 3).tolist()}))

    # GNSS
    spans, rng = intervals(gnss.multipath, "gnss.multipath")
    for a, b in spans:
        jump, heading = rng.uniform(*gnss.multipath.offset_m), rng.uniform(0.0, 2 * np.pi)
        events.append(FaultEvent("gnss", "multipath", a, b,
                                 {"offset_m": [jump * np.cos(heading), jump * np.sin(heading), 0.0]}))
    spans, _ = intervals(gnss.outages, "gnss.outages")
    events += [FaultEvent("gnss", "outage", a, b) for a, b in spans]
    spans, rng = intervals(gnss.overoptimistic, "gnss.overoptimistic")
    for a, b in spans:
        factor = max(1.0, float(rng.uniform(*gnss.overoptimistic.factor)))
        events.append(FaultEvent("gnss", "overoptimistic", a, b, {"factor": factor}))
    if gnss.rtk.enabled:
        events += _rtk_timeline(gnss.rtk, t0, t1, lo, _rng(seed, "gnss.rtk"))

    # Camera
    rng = _rng(seed, "camera.latency")
    latency_ns = int(round(rng.uniform(*cam.latency_s) * 1e9)) if cam.latency_s[1] > 0 else 0
    cam_t = np.asarray(camera_t_ns, dtype=np.int64)
    dropped = np.zeros(len(cam_t), bool)
    if cam.drop_probability > 0:
        dropped |= _rng(seed, "camera.drops").random(len(cam_t)) < cam.drop_probability
        inside = (cam_t >= t0) & (cam_t <= t1)
        events += [FaultEvent("camera", "frame_drop", int(t), int(t)) for t in cam_t[dropped & inside]]
    spans, _ = intervals(cam.drop_bursts, "camera.drop_bursts")
    for a, b in spans:
        dropped |= (cam_t >= a) & (cam_t < b)
        events.append(FaultEvent("camera", "drop_burst", a, b))
    spans, rng = intervals(cam.exposure_jumps, "camera.exposure_jumps")
    for a, b in spans:
        stops = float(_signed(rng, cam.exposure_jumps.stops, 1)[0])
        events.append(FaultEvent("camera", "exposure_jump", a, b, {"stops": stops, "gain": 2.0**stops}))

    events.sort(key=lambda e: (e.start_ns, e.sensor, e.kind))
    return FaultSchedule(cfg, int(seed), (t0, t1), int(imu_period_ns), tuple(events), gyro_M, accel_M,
                         latency_ns, dropped)


def _rtk_timeline(spec: RtkSpec, t0: int, t1: int, quiet_until: int, rng: np.random.Generator) -> list[FaultEvent]:
    """Consecutive RTK mode spells covering [t0, t1]; the first lasts at least to ``quiet_until``;
    each next mode is one of the other two, at random."""
    holds = {"fixed": spec.fixed_hold_s, "float": spec.float_hold_s, "single": spec.single_hold_s}
    stds = {"fixed": spec.fixed_std_m, "float": spec.float_std_m, "single": spec.single_std_m}
    out: list[FaultEvent] = []
    t, mode = t0, str(spec.start_mode)
    while t <= t1:
        end = t + max(int(rng.uniform(*holds[mode]) * 1e9), 1)
        if not out:
            end = max(end, quiet_until)
        end = min(end, t1 + 1)
        out.append(FaultEvent("gnss", "rtk_mode", t, end,
                              {"mode": mode, "status": RTK_STATUS[mode], "std_m": list(stds[mode])}))
        t = end
        mode = str(rng.choice([m for m in RTK_MODES if m != mode]))
    return out


# --------------------------------------------------------------------------- IMU

@dataclass(frozen=True)
class ImuStream:
    """What the IMU driver delivers: header stamps, arrival (log) times, gyro (N, 3) rad/s and
    accelerometer (N, 3) m/s^2. Arrival times keep the true clock; stamps carry its faults.
    ``true_ns``: when each written sample was really taken (filler: the nominal grid time)."""

    true_ns: np.ndarray
    stamp_ns: np.ndarray
    log_ns: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray


def gauss_markov(rng: np.random.Generator, n: int, dt_s: float, std: float, time_s: float) -> np.ndarray:
    """(n, 3) stationary first-order Gauss-Markov process: std per axis, correlation time."""
    phi = np.exp(-dt_s / time_s)
    b0 = rng.normal(0.0, std, 3)
    w = rng.normal(0.0, std * np.sqrt(1.0 - phi**2), (n, 3))
    from scipy.signal import lfilter  # here, not at import: scipy.signal takes seconds to load

    out, _ = lfilter([1.0], [1.0, -phi], w, axis=0, zi=(phi * b0)[None, :])
    return out


def jitter_stamps(t_ns: np.ndarray, std_s: float, period_ns: int, rng: np.random.Generator) -> np.ndarray:
    """Stamps with normal jitter, clipped to 0.4 periods so samples never swap."""
    j = np.clip(rng.normal(0.0, std_s * 1e9, len(t_ns)), -0.4 * period_ns, 0.4 * period_ns)
    return t_ns + np.round(j).astype(np.int64)


def interpolate_gap(t_ns: np.ndarray, x: np.ndarray, i0: int, i1: int) -> np.ndarray:
    """x with rows i0..i1-1 replaced by the straight line (in t) between rows i0-1 and i1."""
    out = x.copy()
    w = ((t_ns[i0:i1] - t_ns[i0 - 1]) / (t_ns[i1] - t_ns[i0 - 1]))[:, None]
    out[i0:i1] = x[i0 - 1] + w * (x[i1] - x[i0 - 1])
    return out


def hold_gap(x: np.ndarray, i0: int, i1: int) -> np.ndarray:
    """x with rows i0..i1-1 all equal to row i0-1 (a stuck sensor)."""
    out = x.copy()
    out[i0:i1] = x[i0 - 1]
    return out


def apply_imu_faults(t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray,
                     schedule: FaultSchedule) -> ImuStream:
    """The driver's stream from the sensor's samples at true times ``t_ns`` (the IMU grid).
    Continuous errors apply to every sample; events to their intervals. A config with no
    fault returns the inputs unchanged."""
    cfg = schedule.config.imu
    period = schedule.imu_period_ns
    t_true = np.asarray(t_ns, dtype=np.int64)
    stamp, gyro, accel = t_true.copy(), np.array(gyro, dtype=np.float64), np.array(accel, dtype=np.float64)
    n = len(t_true)
    if not np.array_equal(schedule.gyro_matrix, np.eye(3)):
        gyro = gyro @ schedule.gyro_matrix.T
    if not np.array_equal(schedule.accel_matrix, np.eye(3)):
        accel = accel @ schedule.accel_matrix.T
    bi = cfg.bias_instability
    if bi.gyro_std_rad_s > 0 or bi.accel_std_mps2 > 0:
        rng = _rng(schedule.seed, "imu.bias_instability")
        dt = period / 1e9
        gyro = gyro + gauss_markov(rng, n, dt, bi.gyro_std_rad_s, bi.time_s)
        accel = accel + gauss_markov(rng, n, dt, bi.accel_std_mps2, bi.time_s)
    if cfg.timestamp_jitter_s > 0:
        stamp = jitter_stamps(stamp, cfg.timestamp_jitter_s, period, _rng(schedule.seed, "imu.jitter"))

    def rows(e: FaultEvent) -> tuple[int, int]:
        i0 = int(np.searchsorted(t_true, e.start_ns))
        return i0, max(int(np.searchsorted(t_true, e.end_ns)), i0 + 1)

    for e in schedule.of("imu", "bias_step"):
        i0, _ = rows(e)
        gyro[i0:] += np.asarray(e.params["gyro_rad_s"])
        accel[i0:] += np.asarray(e.params["accel_mps2"])
    for e in schedule.of("imu", "spike", "garbage"):
        i0, _ = rows(e)
        target = gyro if e.params["signal"] == "gyro" else accel
        if e.kind == "spike":
            target[i0, e.params["axis"]] += e.params["delta"]
        else:
            target[i0, e.params["axis"]] = e.params["value"]
    for e in schedule.of("imu", "stuck"):
        i0, i1 = rows(e)
        gyro, accel = hold_gap(gyro, i0, i1), hold_gap(accel, i0, i1)
    keep = np.ones(n, bool)
    for e in schedule.of("imu", "dropout_interpolated", "dropout_missing"):
        i0, i1 = rows(e)
        if i0 < 1 or i1 >= n:
            continue  # no good sample on one side: the event lies outside this stream
        if e.kind == "dropout_missing":
            keep[i0:i1] = False
        else:
            stamp[i0:i1] = t_true[i0:i1]  # the driver stamps its filler on the nominal grid
            gyro, accel = interpolate_gap(stamp, gyro, i0, i1), interpolate_gap(stamp, accel, i0, i1)
    log_ns = stamp.copy()  # arrival: the driver's clock before any step
    for e in schedule.of("imu", "clock_step"):
        i0, _ = rows(e)
        stamp[i0:] += e.params["offset_ns"]
    return ImuStream(t_true[keep], stamp[keep], log_ns[keep], gyro[keep], accel[keep])


# --------------------------------------------------------------------------- GNSS

def _inside(t_ns: np.ndarray, e: FaultEvent) -> np.ndarray:
    return (t_ns >= e.start_ns) & (t_ns < e.end_ns)


def apply_gnss_faults(track: GnssTrack, schedule: FaultSchedule) -> GnssTrack:
    """The receiver's output under the schedule: RTK modes (noise, honest covariance, status),
    multipath offsets (covariance unchanged), over-optimistic covariances, outages."""
    pos, cov = track.position.copy(), track.covariance.copy()
    status, keep = track.status.copy(), track.keep.copy()
    modes = schedule.of("gnss", "rtk_mode")
    if modes:
        rng = _rng(schedule.seed, "gnss.rtk.noise")
        noise = rng.normal(0.0, 1.0, pos.shape)  # one draw per fix, whatever the timeline
        for e in modes:
            m = _inside(track.t_ns, e)
            h, v = e.params["std_m"]
            std = np.array([h, h, v])
            pos[m] = track.truth[m] + noise[m] * std
            cov[m] = np.diag(std**2)
            status[m] = e.params["status"]
    for e in schedule.of("gnss", "multipath"):
        pos[_inside(track.t_ns, e)] += np.asarray(e.params["offset_m"])
    for e in schedule.of("gnss", "overoptimistic"):
        cov[_inside(track.t_ns, e)] /= e.params["factor"] ** 2
    for e in schedule.of("gnss", "outage"):
        keep &= ~_inside(track.t_ns, e)
    return replace(track, position=pos, covariance=cov, status=status, keep=keep)


# --------------------------------------------------------------------------- camera

@dataclass(frozen=True)
class CameraPlan:
    """Per frame (exposure times F): header stamp ns, whether it is written, brightness gain."""

    stamp_ns: np.ndarray
    keep: np.ndarray
    gain: np.ndarray


def camera_plan(exposure_ns: np.ndarray, schedule: FaultSchedule) -> CameraPlan:
    """Stamps (exposure + latency), kept frames and gains for frames exposed at ``exposure_ns``
    (the times ``draw_schedule`` was given)."""
    t = np.asarray(exposure_ns, dtype=np.int64)
    gain = np.ones(len(t))
    for e in schedule.of("camera", "exposure_jump"):
        gain[_inside(t, e)] *= e.params["gain"]
    return CameraPlan(t + schedule.camera_latency_ns, ~schedule.dropped_frames, gain)


def apply_exposure(rgb: np.ndarray, gain: float) -> np.ndarray:
    """An RGB uint8 image with its brightness times ``gain`` (clipped to 0..255)."""
    if gain == 1.0:
        return rgb
    return np.clip(np.rint(rgb.astype(np.float32) * np.float32(gain)), 0, 255).astype(np.uint8)
