# Exposure jumps: the image's brightness steps by a gain of 2^(+-stops) for an interval (an auto
# exposure that overshoots, a gain change). Severity sets the size and number.
base: realistic
camera:
  exposure_jumps:
    count: 2                  # jumps per trial
    duration_s: [1.0, 3.0]    # s
    stops: [0.5, 1.0]         # EV, step size (sign random)
severities:
  low: {camera: {exposure_jumps: {count: 1, stops: [0.3, 0.5]}}}
  high: {camera: {exposure_jumps: {count: 4, duration_s: [2.0, 5.0], stops: [1.5, 2.0]}}}
