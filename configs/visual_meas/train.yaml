# da4ad train: the default model (visual_meas/train.py). Units in comments. Budget: <= 60 min on 2 CPU cores.
seed: 0                      # pairs, keypoints and augmentation derive from it (same seed: same weights)
iterations: 18000            # optimizer steps (0.14 s each on 2 free cores, measured: about 43 min)
batch_size: 1                # pairs per step (one camera per step)
data:                        # the training cache (read once from the logs)
  cameras: [front]           # cameras whose images become pairs (map camera = online camera)
  map_spacing_m: 3.0         # m between map frames (as build-map)
  online_spacing_m: 2.0      # m between cached online frames per trial
  trials: null               # online trials (null: every trial but 0)
  split:                     # held out for evaluation, never trained on
    held_out_fraction: 0.3   # the last 30 % of the route by arc length, in every trial
    held_out_margin_m: 60.0  # m, training frames end this far before the held-out segment
  visibility:                # LiDAR z-buffer (as build-map)
    min_depth_m: 1.0
    max_depth_m: 80.0
    cell_px: 4
    window_cells: 3
    depth_tolerance_m: 0.3
    depth_tolerance_rel: 0.05
sampler:                     # how a pair is drawn
  prior_range_m: 1.6         # m, truth offsets uniform in +-this (inside the +-2 m coarse grid)
  prior_range_deg: 1.6       # deg, truth yaw offsets uniform in +-this (coarse grid +-2 deg)
  keypoints_per_scale: 64    # M keypoints (FPS) per scale, as online
  num_candidates: 1024       # K random LiDAR candidates before FPS
  max_map_distance_m: 10.0   # m, pairs need a map frame this near the prior
  min_candidates: 64         # map frames with fewer visible LiDAR pixels are skipped
  brightness: 0.15           # online image gain jitter +- (photometric augmentation)
  contrast: 0.15             # online image contrast jitter +-
optim:
  lr: 1.0e-3                 # Adam learning rate after warm-up
  min_lr: 2.0e-5             # cosine decay floor
  warmup: 100                # iterations of linear warm-up
  weight_decay: 0.0
  grad_clip: 10.0            # max global gradient norm
loss:                        # the paper's eqs. 3-5 at every cascade level
  alpha: 1.0                 # absolute loss weight
  beta: 1.0                  # concentration loss weight
  C: 1.0                     # similarity hinge constant
  similarity_weight: 1.0     # scales the similarity loss (paper: 1)
  yaw_in_degrees: true       # yaw terms in degrees (balances them with the metre terms)
lfe: {}                      # overrides of visual_meas/model.py default_conf
wfm: {}                      # overrides of visual_meas/matching.py default_conf (levels, cost_gain, ...)
marginalization: weighted    # training: attention-weighted average (the paper; reduce online)
init_weights: null           # fine-tune from these weights instead of training from scratch
checkpoint_every: 250        # iterations between checkpoints
log_every: 10                # iterations per CSV row (averaged)
num_threads: 2               # torch CPU threads
device: cpu                  # cpu | cuda | auto (GPU when present)
precision: float32           # float32 | bfloat16: the LFE under torch.autocast (weights and Adam float32); on
                             # CPUs with AMX / AVX512-BF16 a step is 1.1-1.7x faster (README, "The shipped DA4AD weights")
calibration:                 # covariance factor fitted after training (alone: da4ad calibrate)
  frames: 600                # pairs localized for the fit (0: skip)
  method: spread             # spread (per-frame factor from the volume's spread, likelihood fit) |
                             # mean | median | quantile (95 % of the fitting NEES under chi2_95(3))
  segment: training          # training: fresh pairs of the training segment (frames seen in training:
                             # optimistic) | validation: the held_out_margin_m strip before the held-out
                             # segment (never trained on, never evaluated; 60 m, not representative here:
                             # held-out NEES 0.92 with it vs 4.38, README)
  spacing_m: 1.0             # m between the validation strip's cached online frames
  seed_offset: 1000003       # calibration pairs come from seed + this
  na_search:                 # N/A limits chosen on calibration frames never trained on (calibration data
                             # or the validation strip; not on training frames): of this grid, the most
                             # accurate rule that keeps as many frames as localizer.yaml's check
    enabled: true            # search and record it (weights JSON: calibration.na_search)
    apply: false             # true: the localizer takes the chosen limits (calibration.na_max_std) and the
                             # factor is fitted under them; off by default: in closed loop the chosen rule
                             # let the wet road diverge (README, "The N/A check")
    coarse_scales: [1.0, 1.2, 1.5, null]   # x the coarse limits 0.8 m, 0.6 m, 1.1 deg (null: unchecked)
    middle_m: [0.20, 0.22, 0.24, 0.26, 0.28, 0.30, null]   # m, x and y of the middle level(s)
    middle_yaw_deg: [0.4, 0.5, 0.6, null]  # deg, middle level(s)
    fine_m: [0.08, 0.09, 0.10, null]       # m, x and y of the final level
    availability_slack_pct: 0.0  # points of availability a rule may give up against the configured check
    rms_scale_m: 0.10        # accuracy = horizontal RMS / this + lateral RMS / lateral_scale_m + yaw RMS /
    lateral_scale_m: 0.05    # yaw_scale_deg over the kept frames (the issue's one-camera targets)
    yaw_scale_deg: 0.10
mapping:                     # the calibration map (as build-map; cameras follow data.cameras)
  spacing_m: 3.0
  keypoints: wfps
  keypoints_per_scale: 64
  num_candidates: 1024
  sift: false
