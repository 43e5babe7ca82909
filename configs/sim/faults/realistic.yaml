# A real car's MEMS IMU, on by default for every trial: scale-factor error, axis misalignment,
# bias instability beyond the random walk and a little header-stamp jitter. GNSS and camera are
# as the sim config's gnss / camera keys make them. Every per-fault preset builds on this one.
imu:
  scale_factor_ppm: [1000.0, 5000.0]  # ppm, per-axis scale-factor error size (sign random)
  misalignment_mrad: [0.5, 2.0]       # mrad, size of each off-diagonal misalignment term
  bias_instability:
    gyro_std_rad_s: 3.0e-5            # rad/s, Gauss-Markov bias std per axis
    accel_std_mps2: 1.0e-3            # m/s^2, Gauss-Markov bias std per axis
    time_s: 600.0                     # s, correlation time
  timestamp_jitter_s: 5.0e-5          # s, std of the header stamps around the sample times
