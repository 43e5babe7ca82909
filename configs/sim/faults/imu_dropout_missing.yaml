# IMU drop-outs with no samples at all (a gap in the stream), on top of the realistic IMU.
# Severity sets the drop-out length.
base: realistic
imu:
  dropouts:
    count: 2                  # drop-outs per trial
    duration_s: [0.5, 1.0]    # s
    fill: missing             # interpolate | missing | mixed
severities:
  low: {imu: {dropouts: {duration_s: [0.1, 0.3]}}}     # s
  high: {imu: {dropouts: {duration_s: [1.5, 3.0]}}}    # s
