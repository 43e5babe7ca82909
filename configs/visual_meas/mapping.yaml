# build-map: the DA4AD map database from the mapping trial (visual_meas/mapping.py). Units in comments.
spacing_m: 3.0               # m of travel between map frames
cameras: [front]             # cameras stored per map frame (rig3: [front, front_left, front_right])
keypoints: wfps              # AKS method: wfps (paper, heatmap-weighted FPS) | fps | topk | random
keypoints_per_scale: 64      # M keypoints per camera and scale (s = 2, 4, 8)
num_candidates: 1024         # K random LiDAR candidates drawn before (W)FPS
keypoint_space: pixel        # (W)FPS distance: pixel (spreads keypoints over the image) | world
visibility:                  # z-buffer: which LiDAR points the camera sees
  min_depth_m: 1.0           # m, nearer points dropped
  max_depth_m: 80.0          # m, farther points dropped
  cell_px: 4                 # px, z-buffer cell edge (about the LiDAR's beam gap in the image)
  window_cells: 3            # cells, min-filter window: occluders need LiDAR points this close
  depth_tolerance_m: 0.3     # m, kept when depth <= nearest + max(tol_m, tol_rel * nearest)
  depth_tolerance_rel: 0.05  # fraction of the nearest depth
sift: true                   # also store the SIFT baseline's features (table sift_frames, same file)
sift_features: 400           # SIFT features kept per map image (the strongest with LiDAR depth)
seed: 0                      # keypoint selection seed
num_threads: 1               # torch CPU threads (2 OpenMP threads on a busy 2-core machine: 1.3 s per LFE pass instead of 35 ms, measured)
device: cpu                  # cpu | cuda | auto
max_frames: null             # stop after this many map frames (null: the whole log)
start_s: null                # s after the log start: map only [start_s, end_s) (null: all)
end_s: null
