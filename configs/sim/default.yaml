# The default synthetic world: a ~2.2 km town route driven 10 times (trial 0 maps it),
# one front camera (384 x 192, 10 Hz), a 32-beam LiDAR, a 200 Hz IMU. Units in comments.
seed: 7                      # everything derives from it: same seed, same logs

route:
  length_m: 2200.0           # m, driven route length (slightly shortened by corner fillets)
  block_min_m: 70.0          # m, street-grid block edge range
  block_max_m: 130.0         # m
  corner_radius_m: 18.0      # m, turn fillet radius of the road centreline
  lanes_per_direction: 2
  lane_width_m: 3.5          # m
  sidewalk_width_m: 3.0      # m
  hill_amplitude_m: 1.5      # m, terrain relief (grades and cross-slopes)

drive:
  cruise_speed_mps: [8.0, 12.0]   # m/s, per-trial cruise speed range
  lateral_accel_mps2: 2.0         # m/s^2, curve speed limit
  stop_probability: 0.35          # chance of stopping at an intersection
  lane_change_probability: 0.3    # per trial
  wander_m: 0.25                  # m, std of the lateral wander in the lane
  start_still_s: 2.0              # s standing still at the start (static IMU alignment)

imu:
  rate_hz: 200.0                  # Hz
  noise:
    accelerometer_noise_density: 2.0e-3   # m/s^2/sqrt(Hz)
    gyroscope_noise_density: 1.7e-4       # rad/s/sqrt(Hz)
    accelerometer_random_walk: 3.0e-5     # m/s^3/sqrt(Hz)
    gyroscope_random_walk: 2.0e-6         # rad/s^2/sqrt(Hz)
    accelerometer_bias_std: 0.02          # m/s^2, initial bias draw
    gyroscope_bias_std: 5.0e-4            # rad/s, initial bias draw
    scale_error_std: 0.0                  # unitless
    misalignment_std: 0.0                 # rad

gnss:
  enabled: true
  rate_hz: 5.0                # Hz
  horizontal_std_m: 0.5       # m, white noise per axis
  vertical_std_m: 1.0         # m
  bias_std_m: 0.3             # m, Gauss-Markov bias
  bias_time_s: 60.0           # s
  outage_rate_per_min: 0.5    # outages per minute
  outage_duration_s: [2.0, 10.0]  # s

faults: realistic             # sensor faults of every trial: a preset of configs/sim/faults/
                              # (ideal: none; realistic: a real car's IMU errors; imu_*, gnss_*,
                              # camera_*: one fault class each), or {preset: NAME, severity:
                              # low|medium|high, ...overrides}; a trial may set its own faults:

camera_rate_hz: 10.0          # Hz
lidar_rate_hz: 2.0            # Hz, scans logged per second (a 10 Hz sensor decimated: logs stay ~1 MB/s)
lidar:
  beams: 32                   # lasers
  azimuth_steps: 1024         # firings per revolution
  vertical_fov_deg: [-25.0, 15.0]  # deg, lowest / highest beam
  range_noise_std_m: 0.02     # m
  dropout_probability: 0.05
  position_m: [0.0, 0.0, 1.9] # m, in the body frame (FLU)
ground_truth_rate_hz: 100.0   # Hz
jpeg_quality: 90

cameras:
  - {name: front, width: 384, height: 192, fx: 192.0, fy: 192.0, position_m: [1.5, 0.0, 1.6], yaw_deg: 0.0, pitch_deg: 5.0}
  - {name: front_left, width: 384, height: 192, fx: 192.0, fy: 192.0, position_m: [1.4, 0.3, 1.6], yaw_deg: 60.0, pitch_deg: 5.0}
  - {name: front_right, width: 384, height: 192, fx: 192.0, fy: 192.0, position_m: [1.4, -0.3, 1.6], yaw_deg: -60.0, pitch_deg: 5.0}
camera_sets:
  rig3: [front, front_left, front_right]
default_cameras: [front]

trials:                       # trial 0 is the mapping run; the rest are driven weeks later
  - {name: map_noon, condition: noon, days_after_first: 0}
  - {name: afternoon, condition: afternoon, days_after_first: 9, lidar: false}
  - {name: sunset, condition: sunset, days_after_first: 19, lidar: false}
  - {name: overcast, condition: overcast, days_after_first: 30, lidar: false}
  - {name: autumn, condition: autumn, days_after_first: 41, lidar: false}
  - {name: wet, condition: wet, days_after_first: 52, lidar: false}
  - {name: fog, condition: fog, days_after_first: 63, lidar: false}
  - {name: foggy_lens, condition: foggy_lens, days_after_first: 74, lidar: false}
  - {name: snow, condition: snow, days_after_first: 86, lidar: false}
  - {name: night, condition: night, days_after_first: 98, lidar: false}
