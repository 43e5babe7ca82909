# The GTSAM fixed-lag smoother preset: the default noise models, estimator switched. Keys not
# given here take the defaults of FusionConfig (fusion/config.py, with their units).
estimator: smoother

visual:                                # the smoother models measurement errors as white:
  inflation: 3.0                       # the white model's inflation of DA4AD's covariance
  gate:
    probability: 0.999
  error_state:
    enabled: false                     # no correlated-error states in the smoother (eskf only)

gnss:
  error_state:
    enabled: false

time:
  processing_delay_s: 0.1              # s; keyframes wait this long for late DA4AD results
                                       # (a later one is inserted into the window, at its
                                       # own stamp; older than the window: dropped, counted)
