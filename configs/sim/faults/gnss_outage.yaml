# A long GNSS outage (tunnel, parking garage, dense canyon): no fix at all. Severity sets its
# length; the clip needs quiet_start_s + the outage + quiet_end_s of driving.
base: realistic
quiet_end_s: 30.0             # s, time left after the outage to recover
gnss:
  outages:
    count: 1                  # outages per trial
    duration_s: [60.0, 80.0]  # s
severities:
  low: {gnss: {outages: {duration_s: [30.0, 45.0]}}}     # s
  high: {gnss: {outages: {duration_s: [100.0, 120.0]}}}  # s
