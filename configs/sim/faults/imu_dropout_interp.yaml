# IMU drop-outs the driver fills with straight lines between the samples around them (gyro and
# accelerometer), on top of the realistic IMU. Severity sets the drop-out length.
base: realistic
imu:
  dropouts:
    count: 2                  # drop-outs per trial
    duration_s: [0.5, 1.0]    # s (fill: interpolate, the default)
severities:
  low: {imu: {dropouts: {duration_s: [0.1, 0.3]}}}     # s
  high: {imu: {dropouts: {duration_s: [1.5, 3.0]}}}    # s
