"""Typed configs of the fusion layer, one block per component (OpenVINS-style options structs).

Loaded from ``configs/fusion/*.yaml`` through :func:`da4ad.io.config.load_preset`, which names the
file and the dotted key in every error. Every model forbids unknown keys (``StrictModel``); noise
densities, sigmas and variances are validated as positive / non-negative so that a negative
variance is a ``ConfigError`` and not a NaN ten minutes into a replay.

Units are SI and are repeated in the YAML comments: densities per sqrt(Hz), sigmas in the unit of
the quantity, probabilities in (0, 1), times in seconds (converted to int ns by the filter).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, model_validator

from da4ad.io.config import StrictModel, load_preset

log = logging.getLogger(__name__)

PositiveFloat = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
NonNegativeFloat = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
Probability = Annotated[float, Field(gt=0.0, lt=1.0)]
Vector3 = tuple[float, float, float]
PositiveVector3 = tuple[PositiveFloat, PositiveFloat, PositiveFloat]
NonNegativeVector3 = tuple[NonNegativeFloat, NonNegativeFloat, NonNegativeFloat]

DEFAULT_CONFIG = "fusion/default.yaml"


class ImuNoiseConfig(StrictModel):
    """IMU noise model (Kalibr / OpenVINS convention: continuous-time densities)."""

    accelerometer_noise_density: PositiveFloat = 2.0e-3  # m/s^2/sqrt(Hz)
    gyroscope_noise_density: PositiveFloat = 1.7e-4  # rad/s/sqrt(Hz)
    accelerometer_random_walk: PositiveFloat = 3.0e-4  # m/s^3/sqrt(Hz)
    gyroscope_random_walk: PositiveFloat = 2.0e-5  # rad/s^2/sqrt(Hz)
    # the IMU's mounting: body FLU <- IMU frame (ZYX Euler angles, yaw about z first) and the
    # IMU's position in the body frame; readings are turned into the body frame before fusion
    rotation_rpy_deg: Vector3 = (0.0, 0.0, 0.0)  # deg, roll, pitch, yaw of the IMU in the body
    lever_arm: Vector3 = (0.0, 0.0, 0.0)  # m, IMU origin in the body frame (FLU)


class ImuChecksConfig(StrictModel):
    """Checks of every IMU sample at the intake: impossible values, spikes, stuck or
    interpolated data (a driver filling a drop-out), clock steps. Samples the checks call
    degraded are kept but propagated with white noise ``degraded_noise_scale`` times the
    densities, so that the covariance covers what the filter could not see."""

    enabled: bool = True
    accelerometer_range: PositiveFloat = 160.0  # m/s^2 per axis; beyond it a sample is rejected
    gyroscope_range: PositiveFloat = 35.0  # rad/s per axis
    spike_accel: PositiveFloat = 20.0  # m/s^2; a jump this large from the previous sample that
    # the next sample does not confirm is a spike (dropped)
    spike_gyro: PositiveFloat = 1.0  # rad/s, the same for the gyro
    stuck_samples: Annotated[int, Field(ge=2, le=1000)] = 3  # identical readings in a row = stuck
    collinear_samples: Annotated[int, Field(ge=3, le=1000)] = 4  # samples exactly on one line
    # (accelerometer or gyro, all three axes) = a driver's interpolation
    collinear_tolerance: PositiveFloat = 1.0e-9  # relative; float rounding, far below sensor noise
    degraded_noise_scale: Annotated[float, Field(ge=1.0, allow_inf_nan=False)] = 300.0  # x the
    # white-noise densities over degraded samples and over gaps longer than time.max_imu_gap_s
    max_reorder_s: PositiveFloat = 0.05  # s; an older sample within this of the newest is
    # inserted (out of order), an older one starts a clock-step check
    clock_step_confirm: Annotated[int, Field(ge=1, le=1000)] = 3  # samples in a row that
    # confirm a clock step
    clock_step_min_s: PositiveFloat = 0.1  # s; a change of header minus receive (log) time
    # beyond this, confirmed, is a clock step of the driver (re-timed)


class HealthConfig(StrictModel):
    """Consistency checks of the running estimate and what to do when they fail."""

    nis_window: Annotated[int, Field(ge=2, le=1000)] = 10  # absolute measurements per NIS window
    nis_probability: Probability = 0.999  # the window's mean NIS above chi2.ppf(p, n dof) / n
    # marks the estimate inconsistent (status capped at NOT_STABLE)
    gnss_checks_before_ok: Annotated[int, Field(ge=0, le=1000)] = 5  # while GNSS fixes arrive,
    # the status waits for this many of them checked against the estimate (since a start or a
    # recovery) before OK / VALID
    reopen_biases: bool = True  # a NIS window (its accepted results) far above its bound grows
    # the IMU biases' covariance by init.sigmas (accel_bias, gyro_bias): they may have stepped
    reopen_biases_probability: Probability = 0.9999  # "far above": the window's NIS sum
    # beyond chi2.ppf(this, its dof)
    suspect_after_rejections: Annotated[int, Field(ge=1)] = 3  # rejections in a row that cap
    # the status at NOT_STABLE
    recovery_fix_window_s: PositiveFloat = 10.0  # s of recent absolute fixes used to re-anchor
    # position and velocity in a recovery
    recovery_tilt_sigma: PositiveFloat = 0.05  # rad, roll / pitch std after a recovery that
    # could not re-level from the accelerometer
    recovery_velocity_sigma: PositiveFloat = 2.0  # m/s, velocity std when the fixes give none
    recovery_bias_scale: Annotated[float, Field(ge=1.0, le=100.0, allow_inf_nan=False)] = 5.0
    # x init.sigmas.accel_bias / gyro_bias: the IMU bias std at least this after a recovery
    # (a bias step is what a rejection streak of an IMU-held estimate most often means)
    max_recoveries: Annotated[int, Field(ge=0)] = 2  # recoveries without a good stretch between
    # them before a full re-initialization
    visual_disagreement_window: Annotated[int, Field(ge=2)] = 20  # DA4AD results compared with
    # the GNSS-held estimate when DA4AD keeps failing while GNSS passes
    gnss_disagreement_s: PositiveFloat = 30.0  # s of GNSS fixes that, disagreeing with a
    # DA4AD-held estimate for that long, stand DA4AD down (longer than a multipath episode)
    gnss_disagreement_share: Probability = 0.75  # share of those fixes with a NIS above its
    # 95 % point that counts as disagreement
    visual_resume_window: Annotated[int, Field(ge=2)] = 100  # compared DA4AD results that
    # must agree with the estimate (80 %, and their NIS sum) before a stood-down DA4AD is fused
    visual_standdown_s: PositiveFloat = 30.0  # s DA4AD stays out after it was judged wrong
    # (a wrong map); its results are still compared, not fused
    not_started_warning_s: PositiveFloat = 10.0  # s of IMU data without a start before a warning
    recovery_probation_s: PositiveFloat = 30.0  # s after a recovery, a restart after a failure
    # or the end of a reinit.max_consecutive_rejections streak during which the status stays
    # NOT_STABLE (the fixes re-anchored onto are unverified; longer than a multipath episode)
    probation_cross_checks: Annotated[int, Field(ge=1, le=1000)] = 5  # accepted results of
    # another absolute sensor (DA4AD after GNSS, GNSS after DA4AD) that end the probation early
    gnss_jump_factor: Annotated[float, Field(gt=1.0, allow_inf_nan=False)] = 5.0  # x the gate:
    # a GNSS rejection streak whose first NIS exceeds this begins with a jump (multipath)
    gnss_jump_tolerance: Probability = 0.3  # share of the jump's size (or 3 sigmas of the fix
    # and the prediction, m) the streak's residuals may move and still be one constant offset
    gnss_jump_hold_s: PositiveFloat = 25.0  # s a jump's rejection streak must last before a
    # recovery re-anchors onto it (longer than a multipath episode)


class PropagationConfig(StrictModel):
    """Nominal integration scheme, gravity, and batching of IMU samples."""

    integration: Literal["midpoint", "rk4"] = "rk4"
    gravity: PositiveFloat = 9.80665  # m/s^2, magnitude; world gravity is (0, 0, -gravity) in ENU
    estimate_gravity: bool = False  # True: 18-dim error state with dg
    gravity_sigma: PositiveFloat = 0.02  # m/s^2, initial std of each gravity component
    batch_size: Annotated[int, Field(ge=1, le=10000)] = 32  # IMU samples buffered per propagation


class TimeConfig(StrictModel):
    """History, delays, gaps and jumps (robot_localization's smooth_lagged_data, Apollo's max delay)."""

    history_s: PositiveFloat = 2.0  # s of states and IMU samples kept for rewinds
    max_measurement_delay_s: PositiveFloat = 1.0  # s; older measurements are dropped (counted)
    max_imu_gap_s: PositiveFloat = 0.05  # s; a longer IMU gap is bridged and counted
    max_time_jump_s: PositiveFloat = 1.0  # s; a larger forward/backward jump resets the filter
    max_extrapolation_s: NonNegativeFloat = 0.2  # s past the newest IMU sample state_at may predict
    processing_delay_s: NonNegativeFloat = 0.0  # s of newest IMU held back from batch processing

    @model_validator(mode="after")
    def _delay_within_history(self) -> "TimeConfig":
        if self.max_measurement_delay_s > self.history_s:
            raise ValueError("max_measurement_delay_s must not exceed history_s")
        if self.max_imu_gap_s >= self.max_time_jump_s:
            raise ValueError("max_imu_gap_s must be smaller than max_time_jump_s")
        if self.processing_delay_s >= self.history_s:
            raise ValueError("processing_delay_s must be smaller than history_s")
        return self


class InitialSigmas(StrictModel):
    """Initial standard deviations of the error state (used where the fix gives none)."""

    position_xy: PositiveFloat = 0.5  # m
    position_z: PositiveFloat = 0.3  # m
    velocity_static: PositiveFloat = 0.05  # m/s, at rest: the IMU looks static and the start fixes
    # bound the speed under static_max_speed (else the fitted velocity and its covariance)
    velocity_moving: PositiveFloat = 1.0  # m/s, velocity not fitted from fixes (vertical, given starts)
    roll_pitch_static: PositiveFloat = 0.005  # rad, gravity-aligned at rest
    roll_pitch_moving: PositiveFloat = 0.03  # rad, accelerations bias the gravity direction
    yaw: PositiveFloat = 0.05  # rad, given starts without a covariance
    accel_bias: PositiveFloat = 0.05  # m/s^2
    gyro_bias: PositiveFloat = 2.0e-3  # rad/s
    gyro_bias_static: PositiveFloat = 5.0e-4  # rad/s, after averaging the gyro at rest


class InitConfig(StrictModel):
    """Initialization: the first pose and the alignment of roll / pitch / velocity / gyro bias."""

    mode: Literal["auto", "given"] = "auto"  # given: wait for Eskf.initialize()
    alignment: Literal["auto", "static", "moving"] = "auto"
    alignment_window_s: PositiveFloat = 0.5  # s of IMU averaged for gravity / gyro bias
    static_accel_std: PositiveFloat = 0.05  # m/s^2; accel std below this (and gyro below) = at rest
    static_gyro_max: PositiveFloat = 0.01  # rad/s
    static_max_speed: PositiveFloat = 0.5  # m/s; fitted speed above this + 3 sigma = moving; zero
    # velocity only when speed + 3 sigma stays under it (fixes that cannot tell: the fit)
    max_fix_interval_s: PositiveFloat = 1.5  # s between consecutive fixes of the start (1 Hz GNSS)
    fixes: Annotated[int, Field(ge=1, le=10)] = 3  # consistent fixes needed (>= 2 unless static)
    max_init_acceleration: PositiveFloat = 4.0  # m/s^2, slack of the fix consistency test (and
    # the acceleration uncertainty of the velocity fit without a height map)
    acceleration_sigma: PositiveFloat = 0.3  # m/s^2, error of the IMU acceleration that
    # compensates the velocity fit on a mapped road (its slope, the accelerometer bias)
    acceleration_sigma_unmapped: PositiveFloat = 0.8  # m/s^2, the same without a height map
    # (the road taken as level: its grade and the body's tilt leak gravity into the horizontal)
    max_init_yaw_rate: PositiveFloat = 1.0  # rad/s, slack of the fix consistency test
    min_speed_for_heading: PositiveFloat = 1.0  # m/s; a GNSS-only heading needs the fitted
    # speed above this by 3 sigma (the heading's variance then comes from the fit)
    initial_height: float = 0.0  # m, z when neither a height map nor GNSS gives one
    sigmas: InitialSigmas = InitialSigmas()


class GateConfig(StrictModel):
    """Chi-square gating of one measurement type."""

    enabled: bool = True
    probability: Probability = 0.999  # the gate is chi2.ppf(probability, dof)


Fraction = Annotated[float, Field(ge=0.0, lt=1.0)]


class CorrelatedErrorConfig(StrictModel):
    """A measurement's correlated error as first-order Gauss-Markov states (ESKF only).

    DA4AD's errors persist over consecutive frames (the same map frame, the same scene), a GNSS
    receiver's over tens of seconds (atmosphere, multipath), and both scale with the sensor's
    own uncertainty. With C the measurement's covariance (DA4AD: its prior's body frame; GNSS:
    ENU; times the inflation), L its Cholesky factor and D = diag(correlated_fraction), the
    error is L (sqrt(D) b + sqrt(1 - D) n): b unitless, a unit-variance Gauss-Markov process
    estimated in the filter (db/dt = -b / correlation_time + noise), n white. The per-fix
    covariance stays C; only its persistence is modelled."""

    enabled: bool = True
    correlated_fraction: tuple[Fraction, Fraction, Fraction] = (0.3, 0.3, 0.3)  # share of
    # each axis' variance (DA4AD: longitudinal, lateral, yaw; GNSS: x, y, z) that persists
    correlation_time_s: PositiveFloat = 0.5  # s, e^-1 time of b's autocorrelation


class VisualConfig(StrictModel):
    """The DA4AD 3-DoF measurement: x, y, yaw = prior composed with the offset."""

    enabled: bool = True
    # multiplies the covariance rotated into the world (with the error states; the white model,
    # error_state off, needs about 3: it would otherwise average DA4AD's correlated errors away)
    inflation: PositiveFloat = 2.94
    variance_floor: NonNegativeVector3 = (1.0e-4, 1.0e-4, 1.0e-6)  # m^2, m^2, rad^2 (diagonal)
    gate: GateConfig = GateConfig(probability=0.9999)
    error_state: CorrelatedErrorConfig = CorrelatedErrorConfig()


class GnssConfig(StrictModel):
    """GNSS position with its covariance and the antenna lever arm."""

    enabled: bool = True
    use_z: bool = False  # also fuse the height
    lever_arm: Vector3 = (0.0, 0.0, 0.0)  # m, antenna position in the body frame (FLU)
    inflation: PositiveFloat = 1.0
    variance_floor: NonNegativeVector3 = (1.0e-4, 1.0e-4, 1.0e-4)  # m^2
    # m, 1-sigma per axis (east, north, up) of a fix whose receiver gives no covariance
    # (sensor_msgs/NavSatFix covariance_type 0, unknown)
    unknown_covariance_sigma: PositiveVector3 = (3.0, 3.0, 6.0)
    gate: GateConfig = GateConfig()
    error_state: CorrelatedErrorConfig = CorrelatedErrorConfig(
        correlated_fraction=(0.5, 0.5, 0.5), correlation_time_s=60.0)


class HeightConfig(StrictModel):
    """Road-plane pseudo-measurement: z = map height at (x, y) + body height; body z = road normal."""

    enabled: bool = True
    body_height: float = 0.0  # m, body origin above the road surface
    sigma: PositiveFloat = 0.05  # m, height of the body origin above the road
    level_enabled: bool = True
    level_sigma: PositiveFloat = 0.02  # rad, roll / pitch relative to the road plane
    plane_height: float = 0.0  # m, road height when no height function is given
    interval_s: PositiveFloat = 0.2  # s between pseudo-updates when no absolute measurement comes
    gate: GateConfig = GateConfig(probability=0.9999)

    @model_validator(mode="before")
    @classmethod
    def _drop_retired_keys(cls, data: Any) -> Any:
        # gradient_step (m) was never read (a FunctionHeightMap takes its own step); configs that
        # da4ad tune wrote before its removal still carry it: accepted, ignored, warned about.
        if isinstance(data, dict) and "gradient_step" in data:
            log.warning("height.gradient_step is no longer a config key (it had no effect): "
                        "ignored; remove it from the file")
            data = {k: v for k, v in data.items() if k != "gradient_step"}
        return data


class NonholonomicConfig(StrictModel):
    """Zero lateral and vertical velocity of a point on the rear axle (optional)."""

    enabled: bool = True
    sigma_lateral: PositiveFloat = 0.05  # m/s
    sigma_vertical: PositiveFloat = 0.05  # m/s
    lever_arm: Vector3 = (0.0, 0.0, 0.0)  # m, the constrained point in the body frame
    min_speed: NonNegativeFloat = 0.0  # m/s; below it the constraint is skipped
    interval_s: PositiveFloat = 0.2  # s between pseudo-updates when no absolute measurement comes
    gate: GateConfig = GateConfig(probability=0.9999)


class StatusConfig(StrictModel):
    """Apollo MSF-like status thresholds (std = sqrt of the worst horizontal eigenvalue)."""

    valid_position_std: PositiveFloat = 0.3  # m
    valid_yaw_std: PositiveFloat = 0.1  # rad
    ok_position_std: PositiveFloat = 1.0  # m
    ok_yaw_std: PositiveFloat = 0.2  # rad
    stable_after_updates: Annotated[int, Field(ge=0)] = 3  # accepted absolute updates before OK

    @model_validator(mode="after")
    def _valid_tighter_than_ok(self) -> "StatusConfig":
        if self.valid_position_std > self.ok_position_std or self.valid_yaw_std > self.ok_yaw_std:
            raise ValueError("valid_* thresholds must not exceed ok_* thresholds")
        return self


class ReinitConfig(StrictModel):
    """When to give up on the current estimate."""

    max_consecutive_rejections: Annotated[int, Field(ge=1)] = 10  # absolute measurements in a row
    divergence_position_std: PositiveFloat = 50.0  # m, a larger horizontal std resets the filter
    divergence_yaw_std: PositiveFloat = 1.0  # rad


class SmootherConfig(StrictModel):
    """GTSAM IncrementalFixedLagSmoother (estimator: smoother)."""

    lag_s: PositiveFloat = 2.0  # s of keyframes kept in the window
    relinearize_threshold: PositiveFloat = 0.01  # ISAM2 relinearization threshold (tangent units)
    relinearize_skip: Annotated[int, Field(ge=1)] = 1  # updates between relinearizations (1: every one)
    factorization: Literal["QR", "CHOLESKY"] = "QR"  # QR avoids IndeterminateSystem early on
    integration_covariance: PositiveFloat = 1.0e-8  # m^2/s, gtsam adds it x dt to the position
    max_keyframe_interval_s: PositiveFloat = 0.5  # s; an IMU-only keyframe after this long
    gnss_independent_interval_s: NonNegativeFloat = 0.0  # s; the white GNSS model counts fixes
    # this far apart as independent: a fix closer to the previous one gets its covariance times
    # this over the interval (a receiver's error persists; 0: every fix independent)


class FusionConfig(StrictModel):
    """Everything the estimators read."""

    estimator: Literal["eskf", "smoother"] = "eskf"
    imu: ImuNoiseConfig = ImuNoiseConfig()
    imu_checks: ImuChecksConfig = ImuChecksConfig()
    health: HealthConfig = HealthConfig()
    propagation: PropagationConfig = PropagationConfig()
    time: TimeConfig = TimeConfig()
    init: InitConfig = InitConfig()
    visual: VisualConfig = VisualConfig()
    gnss: GnssConfig = GnssConfig()
    height: HeightConfig = HeightConfig()
    nonholonomic: NonholonomicConfig = NonholonomicConfig()
    status: StatusConfig = StatusConfig()
    reinit: ReinitConfig = ReinitConfig()
    smoother: SmootherConfig = SmootherConfig()

    def correlated_errors(self) -> tuple[tuple[str, int, float], ...]:
        """(measurement kind, states, correlation time s) of each correlated-error block of the
        ESKF state, in layout order: DA4AD's (3), then GNSS's (2, or 3 with use_z)."""
        blocks = []
        if self.visual.error_state.enabled:
            blocks.append(("visual", 3, self.visual.error_state.correlation_time_s))
        if self.gnss.error_state.enabled:
            blocks.append(("gnss", 3 if self.gnss.use_z else 2,
                           self.gnss.error_state.correlation_time_s))
        return tuple(blocks)

    def correlated_error_count(self) -> int:
        """How many correlated-error states the ESKF carries (the sum over the blocks)."""
        return sum(n for _, n, _ in self.correlated_errors())


def load_fusion_config(path: str | Path | None = None,
                       overrides: dict[str, Any] | None = None) -> FusionConfig:
    """Load a fusion config; ``None`` loads the packaged ``configs/fusion/default.yaml``.

    Raises ConfigError naming the file and the dotted key (unknown key, wrong type, negative
    variance, inconsistent thresholds).
    """
    return load_preset(FusionConfig, path, DEFAULT_CONFIG, overrides)
