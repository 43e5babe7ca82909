# A sudden IMU bias change (a temperature or shock event), kept to the end of the trial.
# Severity sets the step size.
base: realistic
imu:
  bias_steps:
    count: 1                      # steps per trial
    gyro_rad_s: [5.0e-4, 1.0e-3]  # rad/s, step size per axis (sign random)
    accel_mps2: [0.05, 0.1]       # m/s^2, step size per axis (sign random)
severities:
  low: {imu: {bias_steps: {gyro_rad_s: [1.0e-4, 2.0e-4], accel_mps2: [0.01, 0.02]}}}
  high: {imu: {bias_steps: {gyro_rad_s: [2.0e-3, 5.0e-3], accel_mps2: [0.2, 0.5]}}}
