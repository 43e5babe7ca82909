# Fusion defaults: the ESKF with DA4AD (x, y, yaw), GNSS, road-plane and non-holonomic updates.
# Every key is validated (unknown keys, wrong types and negative sigmas are errors naming the key).
estimator: eskf                        # eskf | smoother (GTSAM IncrementalFixedLagSmoother)

imu:                                   # continuous-time noise model (Kalibr / OpenVINS units)
  accelerometer_noise_density: 2.0e-3  # m/s^2/sqrt(Hz)   white noise on the specific force
  gyroscope_noise_density: 1.7e-4      # rad/s/sqrt(Hz)   white noise on the body rate
  accelerometer_random_walk: 3.0e-4    # m/s^3/sqrt(Hz)   accelerometer bias random walk
  gyroscope_random_walk: 2.0e-5        # rad/s^2/sqrt(Hz) gyroscope bias random walk
  rotation_rpy_deg: [0.0, 0.0, 0.0]    # deg, the IMU's roll, pitch, yaw in the body frame (FLU)
  lever_arm: [0.0, 0.0, 0.0]           # m, the IMU's position in the body frame

imu_checks:                            # every IMU sample at the intake
  enabled: true                        # false: only NaN, duplicates, order and time jumps
  accelerometer_range: 160.0           # m/s^2 per axis; beyond it: dropped (impossible)
  gyroscope_range: 35.0                # rad/s per axis
  spike_accel: 20.0                    # m/s^2 jump from the previous sample, not confirmed by
                                       # the next: a spike (dropped)
  spike_gyro: 1.0                      # rad/s, the same for the gyro
  stuck_samples: 3                     # identical readings in a row: stuck (degraded)
  collinear_samples: 4                 # samples exactly on one line (accel or gyro, 3 axes):
                                       # a driver's interpolation of a drop-out (degraded)
  collinear_tolerance: 1.0e-9          # relative; rounding, far below any sensor's noise
  degraded_noise_scale: 300.0          # x the white-noise densities over degraded samples and
                                       # over gaps longer than time.max_imu_gap_s
  max_reorder_s: 0.05                  # s; an older sample within this of the newest is inserted
  clock_step_confirm: 3                # samples in a row that confirm a clock step
  clock_step_min_s: 0.1                # s; header minus receive (log) time changing by more,
                                       # confirmed: the driver's clock stepped (re-timed)

health:                                # the estimate's own consistency checks and recovery
  nis_window: 10                       # absolute measurements per NIS window (per sensor)
  nis_probability: 0.999               # window NIS sum above chi2.ppf(p, its dof): inconsistent
  gnss_checks_before_ok: 5             # while fixes arrive, OK / VALID wait for this many of them
                                       # checked against the estimate (after a start or recovery)
  reopen_biases: true                  # a NIS window (accepted results) far above its bound grows
                                       # the IMU biases' covariance by init.sigmas (a step)
  reopen_biases_probability: 0.9999    # far above: beyond chi2.ppf(this, the window's dof)
  suspect_after_rejections: 3          # rejections in a row that cap the status at NOT_STABLE
  recovery_fix_window_s: 10.0          # s of recent fixes that re-anchor position and velocity
  recovery_tilt_sigma: 0.05            # rad, roll / pitch std when the accelerometer cannot re-level
  recovery_velocity_sigma: 2.0         # m/s, velocity std when the fixes give no velocity
  max_recoveries: 2                    # recoveries without a good stretch before a new start
  visual_disagreement_window: 20       # DA4AD results compared with the GNSS-held estimate
  gnss_disagreement_s: 30.0            # s of fixes disagreeing with a DA4AD-held estimate (longer
                                       # than a multipath episode) that stand DA4AD down
  gnss_disagreement_share: 0.75        # share of them with a NIS above its 95 % point
  visual_resume_window: 100            # compared DA4AD results that must agree (80 % and their
                                       # NIS sum) before a stood-down DA4AD is fused again
  visual_standdown_s: 30.0             # s DA4AD is compared, not fused, once judged wrong
  not_started_warning_s: 10.0          # s of IMU data without a start before each warning

propagation:                           # nominal integration, gravity, batching
  integration: rk4                     # midpoint | rk4 (Simpson on the world acceleration)
  gravity: 9.80665                     # m/s^2, world gravity is (0, 0, -gravity) in ENU
  estimate_gravity: false              # true: 18-dim error state with dg
  gravity_sigma: 0.02                  # m/s^2, initial std per axis when estimated
  batch_size: 32                       # IMU samples buffered before a propagation batch

time:                                  # history, delays, gaps, jumps
  history_s: 2.0                       # s of states and samples kept for rewinds
  max_measurement_delay_s: 1.0         # s; older measurements are dropped (counted)
  max_imu_gap_s: 0.05                  # s; longer gaps between IMU samples are bridged, counted
  max_time_jump_s: 1.0                 # s; a larger jump (either way) resets the filter
  max_extrapolation_s: 0.2             # s past the newest sample that state_at may predict
  processing_delay_s: 0.0              # s of the newest IMU held back from batch processing, so
                                       # measurements up to this late need no rewind (outputs lag)

init:                                  # first state and alignment
  mode: auto                           # auto (from the first fixes) | given (call initialize())
  alignment: auto                      # auto | static | moving
  alignment_window_s: 0.5              # s of IMU averaged for gravity direction and gyro bias
  static_accel_std: 0.05               # m/s^2; below this accel std (and gyro below) = at rest
  static_gyro_max: 0.01                # rad/s
  static_max_speed: 0.5                # m/s; fitted speed above this + 3 sigma = moving; zero velocity
                                       # only when speed + 3 sigma stays under it (else the fit)
  max_fix_interval_s: 1.5              # s between consecutive fixes of the start (1 Hz GNSS)
  fixes: 3                             # consistent fixes before starting (an outlier among
                                       # them is caught by the smooth-motion test); >= 2 unless
                                       # alignment is static
  max_init_acceleration: 4.0           # m/s^2, slack of that test (and the acceleration
                                       # uncertainty of the velocity fit without a height map)
  acceleration_sigma: 0.3              # m/s^2, error of the IMU acceleration compensating the
                                       # velocity fit on a mapped road (slope, accel bias)
  acceleration_sigma_unmapped: 0.8     # m/s^2, the same without a height map (the road taken
                                       # as level: grade and tilt leak gravity into the fit)
  max_init_yaw_rate: 1.0               # rad/s, slack of that test
  min_speed_for_heading: 1.0           # m/s; a GNSS-only start needs the fitted speed above this
                                       # by 3 sigma (its heading variance comes from the fit)
  initial_height: 0.0                  # m, z when neither a height map nor GNSS gives one
  sigmas:                              # initial standard deviations
    position_xy: 0.5                   # m (when the fix has no covariance)
    position_z: 0.3                    # m
    velocity_static: 0.05              # m/s, a start the fixes prove at rest
    velocity_moving: 1.0               # m/s (vertical; given starts); horizontal: fitted
    roll_pitch_static: 0.005           # rad
    roll_pitch_moving: 0.03            # rad
    yaw: 0.05                          # rad, given starts without a covariance
    accel_bias: 0.05                   # m/s^2
    gyro_bias: 2.0e-3                  # rad/s
    gyro_bias_static: 5.0e-4           # rad/s after averaging the gyro at rest

visual:                                # DA4AD: absolute x, y, yaw = prior composed with offset
  enabled: true                        # fuse DA4AD results
  inflation: 2.94                      # multiplies DA4AD's covariance (unitless): with the error
                                       # states, `da4ad tune --keep-imu --error-state` on the second
                                       # town (README); 3 for the white model (error_state off);
                                       # synthetic white measurements: 1
  variance_floor: [1.0e-4, 1.0e-4, 1.0e-6]   # m^2, m^2, rad^2 (diagonal of R)
  gate:                                # chi-square gate of this measurement type
    enabled: true                      # apply the chi-square gate (false: accept every measurement)
    probability: 0.9999                # gate = chi2.ppf(probability, 3) = 21.11 (tuned with the above)
  error_state:                         # DA4AD's correlated error as a Gauss-Markov state (eskf only):
                                       # offset error = L (sqrt(f) b + sqrt(1 - f) n), L L^T the
                                       # inflated covariance, b (unitless, unit variance) estimated,
                                       # db/dt = -b / correlation_time + noise, n white
    enabled: true                      # 18 (21 with gravity) error states; false: the white model
    correlated_fraction: [0.3, 0.3, 0.3]   # f: share of DA4AD's variance per axis (longitudinal,
                                       # lateral, yaw) that persists from frame to frame, in [0, 1)
    correlation_time_s: 0.5            # s, e^-1 time of b's autocorrelation

gnss:                                  # GNSS position (ENU) with its covariance
  enabled: true                        # fuse GNSS results
  use_z: false                         # also fuse the height
  lever_arm: [0.0, 0.0, 0.0]           # m, antenna in the body frame (FLU)
  inflation: 1.0                       # multiplies the fix covariance (unitless)
  variance_floor: [1.0e-4, 1.0e-4, 1.0e-4]   # m^2
  unknown_covariance_sigma: [3.0, 3.0, 6.0]  # m, 1-sigma (east, north, up) of a fix without a
                                       # covariance (NavSatFix covariance_type 0, unknown)
  gate:                                # chi-square gate of this measurement type
    enabled: true                      # apply the chi-square gate (false: accept every measurement)
    probability: 0.999                 # gate = chi2.ppf(probability, dof)
  error_state:                         # the receiver's slowly wandering error (atmosphere, multipath)
                                       # as Gauss-Markov states, as for DA4AD above (eskf only)
    enabled: true                      # 2 more error states (3 with use_z); false: white fixes
    correlated_fraction: [0.5, 0.5, 0.5]   # share of the fix covariance per axis (x, y, z) that
                                       # persists, in [0, 1) (tuned with the DA4AD values)
    correlation_time_s: 60.0           # s, e^-1 time of its autocorrelation

height:                                # road-plane pseudo-measurements
  enabled: true                        # apply the height pseudo-measurement
  body_height: 0.0                     # m, body origin above the road surface
  sigma: 0.05                          # m
  level_enabled: true                  # body z axis along the road normal
  level_sigma: 0.02                    # rad
  plane_height: 0.0                    # m, road height when no height map is given
  interval_s: 0.2                      # s between pseudo-updates without absolute measurements
                                       # (they also come with every absolute measurement)
  gate:                                # chi-square gate of this measurement type
    enabled: true                      # apply the chi-square gate (false: accept every measurement)
    probability: 0.9999                # gate = chi2.ppf(probability, dof)

nonholonomic:                          # zero lateral / vertical velocity (rear axle point)
  enabled: true                        # apply the nonholonomic pseudo-measurement
  sigma_lateral: 0.05                  # m/s
  sigma_vertical: 0.05                 # m/s
  lever_arm: [0.0, 0.0, 0.0]           # m, the constrained point in the body frame
  min_speed: 0.0                       # m/s; below it the constraint is skipped
  interval_s: 0.2                      # s, as for height
  gate:                                # chi-square gate of this measurement type
    enabled: true                      # apply the chi-square gate (false: accept every measurement)
    probability: 0.9999                # gate = chi2.ppf(probability, dof)

status:                                # Apollo MSF-like status per epoch
  valid_position_std: 0.3              # m
  valid_yaw_std: 0.1                   # rad
  ok_position_std: 1.0                 # m
  ok_yaw_std: 0.2                      # rad
  stable_after_updates: 3              # accepted absolute updates before OK / VALID

reinit:                                # when to give up on the current estimate
  max_consecutive_rejections: 10       # absolute measurements rejected in a row -> reinit
  divergence_position_std: 50.0        # m, horizontal std beyond this -> NOT_INIT
  divergence_yaw_std: 1.0              # rad

smoother:                              # used when estimator: smoother
  lag_s: 2.0                           # s of keyframes in the window
  relinearize_threshold: 0.01          # ISAM2 relinearization threshold
  relinearize_skip: 1                  # relinearize every n-th update
  factorization: QR                    # QR | CHOLESKY (QR avoids IndeterminateSystem early on)
  integration_covariance: 1.0e-8       # m^2/s, gtsam adds it x dt to the position
  max_keyframe_interval_s: 0.5         # s; IMU-only keyframes when no measurement comes
