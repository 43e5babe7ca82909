# evaluate: the paper's Tables 1 and 2 on the held-out segment (visual_meas/evaluate.py). Units in comments.
trials: null                 # online trials to evaluate (null: every trial but 0, the mapping run)
frame_stride: 5              # every n-th camera frame of the held-out segment (10 Hz logs: 2 Hz)
max_frames_per_trial: null   # cap per trial (null: the whole held-out segment)
seed: 0                      # seed of the per-frame prior offsets and increment noise
prior:                       # the prior given to every method on every frame
  mode: uniform              # uniform: every frame ground truth composed with a uniform offset, the same
                             # for every method | chained: the paper's protocol (each method's previous
                             # estimate, or its prior where N/A, moved by the ground-truth increment plus
                             # white noise; the first frame of a trial as uniform)
  range_m: 1.0               # m, uniform dx and dy in +-this (the coarse grid spans +-2 m)
  range_deg: 1.0             # deg, uniform dyaw in +-this (the coarse grid spans +-2 deg)
  sigma_m: 0.05              # m/sqrt(s), increment noise density of dx, dy (chained; 3.5 cm per 0.5 s frame)
  sigma_deg: 0.05            # deg/sqrt(s), increment noise density of dyaw (chained)
split: null                  # held-out segment; null: the one recorded in the weights' JSON
one_camera: front            # camera of the one-camera rows
rig: [front, front_left, front_right]   # cameras of the three-camera rows (skipped if the data lacks them)
methods: [da4ad_1cam, da4ad_3cam, sift_1cam, sift_3cam]
table2: true                 # Table 2: WFPS / FPS map x weighted / reduce marginalization (one camera)
localizer: {}                # overrides of configs/visual_meas/localizer.yaml
baseline: {}                 # overrides of the SIFT baseline's options (visual_meas/baseline.py)
