# GNSS + IMU without a map on the GTSAM fixed-lag smoother: the gnss_imu deviations, the
# smoother's white measurement model. Keys not given here take the
# defaults of FusionConfig (fusion/config.py).
estimator: smoother

visual:
  enabled: false                       # no map: no DA4AD
  error_state:
    enabled: false

gnss:
  use_z: true                          # z from the fixes (no height map gives it)
  inflation: 3.0                       # the white model's inflation of the fix covariance (the
                                       # receiver's error wanders; the smoother has no error state)
  error_state:
    enabled: false                     # no correlated-error states in the smoother (eskf only)

height:
  enabled: false                       # no road surface to constrain z or roll / pitch

smoother:
  gnss_independent_interval_s: 0.5     # s; closer fixes share the receiver's persistent error:
                                       # their covariance grows by 0.5 s over the interval
