# Sensor profile of the simulator's own logs (da4ad simulate): where everything is in a log.
# Every command uses this one when given no --profile. `da4ad profile LOG.mcap --out FILE`
# writes one for any other log; the keys are those of da4ad.io.profile.SensorProfile.
body_frame: base_link  # the vehicle frame (x forward, y left, z up) poses and extrinsics refer to
time_source: header  # message time: header (the header stamp) or log (the MCAP log time)
tf_static_topic: /tf_static  # static transforms (tf2_msgs/msg/TFMessage); null: none in the log
tf_topic: /tf  # dynamic transforms; may be absent from the log (the simulator writes none)
imu:
  topic: /imu/data  # sensor_msgs/msg/Imu; null: no IMU
  required: true  # false: a log without the topic passes the profile's check
  frame_id: imu  # the IMU's tf frame (mounting: body_frame -> frame_id); null: the messages' frame_id
  extrinsics: null  # {xyz_m: [x, y, z] (m), rpy_deg: [roll, pitch, yaw] (deg)}: overrides tf
  noise: null  # {accelerometer_noise_density (m/s^2/sqrt(Hz)), gyroscope_noise_density
  # (rad/s/sqrt(Hz)), accelerometer_random_walk (m/s^3/sqrt(Hz)), gyroscope_random_walk
  # (rad/s^2/sqrt(Hz))}: override the fusion config's
gnss:
  topic: /gnss/fix  # sensor_msgs/msg/NavSatFix; null: no GNSS
  required: false  # the simulator's GNSS may be switched off (gnss.enabled)
  antenna_frame: null  # the antenna's tf frame (lever arm from tf); null: not from tf (the
  # simulator's antenna is at the body origin; lever_arm_m or the fusion config's lever arm)
  lever_arm_m: null  # [x, y, z] m, antenna in the body frame: overrides tf and the fusion config
  # m, 1-sigma [east, north, up] (one number: every axis) of fixes with covariance type 0
  # (unknown); null: the fusion config's gnss.unknown_covariance_sigma
  unknown_covariance_sigma_m: null
  noise: null  # {inflation (factor), variance_floor: [e, n, u] (m^2)}: override the fusion config's
  # the map frame's origin {latitude (deg), longitude (deg), altitude (m, WGS84 ellipsoid)};
  # null: the log's datum metadata (the simulator writes one), else the map's (build-map
  # stores or estimates it), else, without a map, the first fix as a local origin
  datum: null
lidar:
  topic: /lidar/points  # sensor_msgs/msg/PointCloud2; null: no LiDAR (a map needs one)
  required: false  # only the mapping trial records it; only build-map reads it
  frame_id: lidar  # null: the messages' frame_id
  extrinsics: null  # T_body_lidar override, as imu.extrinsics
cameras:  # null: no cameras; one entry per camera; name "{camera}" is a pattern: every camera whose topics match
  - name: "{camera}"
    image_topic: /camera/{camera}/image/compressed  # sensor_msgs/msg/CompressedImage or Image
    camera_info_topic: /camera/{camera}/camera_info  # sensor_msgs/msg/CameraInfo
    frame_id: camera_{camera}  # the optical frame (x right, y down, z forward); null: the messages'
    intrinsics: null  # {width, height (px), fx, fy, cx, cy (px), distortion_model, distortion}
    extrinsics: null  # T_body_camera override (of the optical frame), as imu.extrinsics
    latency_s: null  # s, exposure to header stamp, taken off the stamps; null: none (stamps = exposure)
mapping_pose:  # the poses a map is built from
  kind: odometry  # odometry | pose | pose_with_covariance | tf
  topic: /ground_truth/odometry
  parent_frame: map  # the world frame (ENU) of the poses
  child_frame: base_link  # the frame posed; null: body_frame
  required: false  # true: a log without the topic fails the check (online drives may lack it)
truth_pose:  # the poses results are scored against; null: the log has no truth
  kind: odometry
  topic: /ground_truth/odometry
  parent_frame: map
  child_frame: base_link
  required: false
