# A constant, unlogged latency between exposure and header stamp: the image shows the scene at t
# and is stamped t + latency. Severity sets the latency.
base: realistic
camera:
  latency_s: [0.025, 0.035]   # s, drawn once per trial
severities:
  low: {camera: {latency_s: [0.010, 0.015]}}    # s
  high: {camera: {latency_s: [0.045, 0.050]}}   # s
