# An RTK receiver moving between fixed, float and single fixes, each with its own noise, an
# honest covariance and its NavSatStatus (fixed GBAS_FIX 2, float SBAS_FIX 1, single FIX 0).
# Severity sets how long each mode holds.
base: realistic
gnss:
  rtk:
    enabled: true
    start_mode: fixed
    fixed_hold_s: [30.0, 90.0]   # s
    float_hold_s: [5.0, 20.0]    # s
    single_hold_s: [5.0, 15.0]   # s
    fixed_std_m: [0.02, 0.03]    # m, (horizontal, vertical) noise std
    float_std_m: [0.3, 0.5]      # m
    single_std_m: [1.5, 3.0]     # m
severities:
  low: {gnss: {rtk: {fixed_hold_s: [60.0, 120.0], float_hold_s: [3.0, 10.0], single_hold_s: [2.0, 5.0]}}}
  high: {gnss: {rtk: {fixed_hold_s: [10.0, 30.0], float_hold_s: [10.0, 30.0], single_hold_s: [10.0, 30.0]}}}
