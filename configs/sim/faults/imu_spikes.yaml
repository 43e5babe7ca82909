# Isolated one-sample spikes on one axis of the gyro or the accelerometer (physically possible
# values, inconsistent with the neighbours). Severity sets their number and size.
base: realistic
imu:
  spikes:
    count: 5                  # spikes per trial
    gyro_rad_s: [2.0, 5.0]    # rad/s, spike size on a gyro axis (accel_mps2: SpikeSpec's default)
severities:
  low: {imu: {spikes: {count: 2, gyro_rad_s: [0.5, 1.0], accel_mps2: [5.0, 10.0]}}}
  high: {imu: {spikes: {count: 20, gyro_rad_s: [5.0, 20.0], accel_mps2: [50.0, 150.0]}}}
