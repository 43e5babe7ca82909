# Online DA4AD localization (visual_meas/localizer.py). Units in comments.
cameras: null                # use only these cameras of the frames given (null: every frame given)
max_map_distance_m: 10.0     # m, N/A when no map frame is this close to the prior
max_map_yaw_diff_deg: 45.0   # deg, a map frame must face within this of the prior's heading
min_keypoints: 12            # N/A when fewer map keypoints of a scale land in the image at the prior
min_image_std: 3.0           # grey levels (0-255): a camera image flatter than this is unusable
max_saturated_fraction: 0.95 # share of pixels at black (<= 2) or white (>= 253) that makes it unusable
marginalization: reduce      # online: reduce (plain average, the paper) | weighted (attention)
own_camera_only: true        # match each map keypoint only in the camera that mapped it (faster rigs)
na_max_std: null             # the paper's N/A check: raw marginal std limits per cascade level, coarse
                             # to fine, e.g. [{x_m: 0.8, y_m: 0.6, yaw_deg: 1.1}] (fewer entries: later
                             # levels unchecked); null: the limits the weights' JSON names
                             # (calibration.na_max_std: `da4ad calibrate` with na_search.apply), else
                             # that coarse-only check (localizer.DEFAULT_NA_MAX_STD; the shipped weights)
extra_floor: {x_m: null, y_m: null, yaw_deg: null}  # extra std floor per axis (m, m, deg), before calibration
calibration_factor: null     # covariance factor; null: the one fitted in training (weights JSON)
num_threads: 1               # torch CPU threads (2 OpenMP threads on a busy 2-core machine: 1.3 s per LFE pass instead of 35 ms, measured)
device: cpu                  # cpu | cuda | auto
lfe_precision: auto          # auto | float32 | bfloat16: bfloat16 runs the LFE under torch.autocast (CPUs with
                             # AMX / AVX512-BF16: 1.35-2x faster, same accuracy; matching stays float32);
                             # auto: bfloat16 where the CPU has it natively, else float32 (README, "The LFE in bfloat16")
map_cache_frames: 4          # decoded map frames kept in memory
