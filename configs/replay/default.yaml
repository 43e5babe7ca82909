# da4ad replay: one camera, the ESKF, DA4AD latency as measured. Every key is validated.
fusion: default            # preset in configs/fusion/ (default | smoother ...) or a YAML path
localizer: localizer       # preset in configs/visual_meas/ or a YAML path
estimator: null            # eskf | smoother: overrides the fusion preset's choice; null keeps it
                           # (the smoother needs a preset without visual.error_state: fusion: smoother)
cameras: [front]           # camera names in the log (rig: [front, front_left, front_right])
gnss: true                 # fuse GNSS fixes (also used for the bootstrap prior before init)
gnss_init_after_s: 5.0     # s after the first fix before GNSS alone may start the filter (DA4AD first)
bootstrap_max_distance_m: 15.0   # m, nearest map frame to the first GNSS fix
latency:
  mode: measured           # measured (DA4AD's own time) | fixed | none
  fixed_ms: 50.0           # ms, with mode: fixed
  scale: 1.0               # measured latency times this (a slower target computer: > 1)
max_camera_gap_factor: 1.5 # a gap over 1.5 camera periods counts the frames in it as missing
topics:                    # as written by `da4ad simulate`
  imu: /imu/data
  image: /camera/{camera}/image/compressed
  camera_info: /camera/{camera}/camera_info
  lidar: /lidar/points
  gnss: /gnss/fix
  ground_truth: /ground_truth/odometry
  tf_static: /tf_static
outputs:
  baseline: false          # also score the SIFT + PnP baseline on the same priors (never fused)
  foxglove: true           # fused_foxglove.mcap + foxglove_layout.json
  foxglove_images: true    # camera images in the Foxglove file
  plots: true              # trajectory.png, errors.png, availability.png, error_cdf.png
  odometry_every: 1        # write every n-th fused IMU epoch (1: all) to fused.mcap and fused.tum
