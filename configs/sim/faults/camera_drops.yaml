# Dropped camera frames: single frames lost at random and bursts with no frame at all.
# Severity sets the drop rate and the bursts.
base: realistic
camera:
  drop_probability: 0.1       # chance of losing any one frame
  drop_bursts:
    count: 1                  # bursts per trial
    duration_s: [1.0, 2.0]    # s
severities:
  low: {camera: {drop_probability: 0.03, drop_bursts: {count: 0}}}
  high: {camera: {drop_probability: 0.3, drop_bursts: {count: 2, duration_s: [2.0, 5.0]}}}
