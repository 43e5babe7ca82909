# The GTSAM fixed-lag smoother preset: the default noise models, estimator switched. Keys not
# given here take the defaults of fusion/default.yaml's schema (see that file for units).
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

smoother:
  lag_s: 2.0                           # s of keyframes in the window
  relinearize_threshold: 0.01          # ISAM2 relinearization threshold (tangent units)
  relinearize_skip: 1                  # relinearize every update
  factorization: QR                    # QR | CHOLESKY (QR avoids IndeterminateSystem early on)
  integration_covariance: 1.0e-8       # m^2/s, gtsam adds it x dt to the position
  max_keyframe_interval_s: 0.5         # s; IMU-only keyframes when no measurement comes
