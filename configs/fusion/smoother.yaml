# The GTSAM fixed-lag smoother preset: the default noise models, estimator switched. Keys not
# given here take the defaults of fusion/default.yaml's schema (see that file for units).
estimator: smoother

smoother:
  lag_s: 2.0                           # s of keyframes in the window
  relinearize_threshold: 0.01          # ISAM2 relinearization threshold (tangent units)
  relinearize_skip: 1                  # relinearize every update
  factorization: QR                    # QR | CHOLESKY (QR avoids IndeterminateSystem early on)
  integration_covariance: 1.0e-8       # m^2/s^4 per Hz (preintegration's integration noise)
  bias_acc_omega_int: 1.0e-5           # preintegration's bias initial covariance
  max_keyframe_interval_s: 0.5         # s; IMU-only keyframes when no measurement comes
