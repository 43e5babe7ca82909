# GNSS multipath: the fixes of an interval jump sideways by a constant offset while the receiver
# keeps reporting its normal covariance. Severity sets the jump and how long it lasts.
base: realistic
gnss:
  multipath:
    count: 2                  # jumps per trial
    offset_m: [8.0, 15.0]     # m, horizontal offset size (direction random)
    duration_s: [5.0, 10.0]   # s
severities:
  low: {gnss: {multipath: {offset_m: [3.0, 6.0], duration_s: [1.0, 5.0]}}}
  high: {gnss: {multipath: {offset_m: [20.0, 30.0], duration_s: [10.0, 20.0]}}}
