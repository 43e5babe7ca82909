# A stuck IMU: the last good sample repeats (gyro and accelerometer) while the stamps advance.
# Severity sets how long it stays stuck.
base: realistic
imu:
  stuck:
    count: 2                  # stuck spells per trial
    duration_s: [0.2, 0.5]    # s
severities:
  low: {imu: {stuck: {duration_s: [0.05, 0.1]}}}       # s
  high: {imu: {stuck: {duration_s: [1.0, 2.0]}}}       # s
