# Finite garbage: one axis of one sample set to a huge finite value (a driver's decoding error).
# Severity sets how many.
base: realistic
imu:
  garbage:
    count: 3                      # garbage samples per trial (values: GarbageSpec's default)
severities:
  low: {imu: {garbage: {count: 1}}}
  high: {imu: {garbage: {count: 10, values: [1.0e30, -1.0e30, 3.4e38, 1.0e10]}}}
