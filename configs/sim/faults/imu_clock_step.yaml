# The IMU driver's clock steps: from one sample on every header stamp is offset (cumulative over
# the steps, in this order), while the log time keeps the true clock. Severity sets the steps.
base: realistic
imu:
  clock_steps:
    offsets_s: [-0.5, 2.0]    # s, one step back, later one forward
severities:
  low: {imu: {clock_steps: {offsets_s: [-0.05, 0.2]}}}   # s
  high: {imu: {clock_steps: {offsets_s: [-2.0, 3.0]}}}   # s
