# An RTK receiver moving between fixed, float and single fixes, each with its own noise, an
# honest covariance and its NavSatStatus (fixed GBAS_FIX 2, float SBAS_FIX 1, single FIX 0).
# The medium level is sim.faults.RtkSpec's defaults (hold times and noise per mode, with units);
# severity sets how long each mode holds.
base: realistic
gnss:
  rtk:
    enabled: true
severities:
  low: {gnss: {rtk: {fixed_hold_s: [60.0, 120.0], float_hold_s: [3.0, 10.0], single_hold_s: [2.0, 5.0]}}}
  high: {gnss: {rtk: {fixed_hold_s: [10.0, 30.0], float_hold_s: [10.0, 30.0], single_hold_s: [10.0, 30.0]}}}
