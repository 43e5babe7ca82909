# The strict N/A preset (`localizer: localizer_strict` in a replay config, or `localizer:
# {na_max_std: ...}` in an evaluate config): the coarse-only check of weights without chosen limits
# (localizer.DEFAULT_NA_MAX_STD) plus one on the middle cascade level. Keys not given take the
# schema defaults of visual_meas/localizer.py, which equal localizer.yaml's except num_threads
# (repeated below; tests/visual_meas/test_localizer.py checks). Fewer frames available, far fewer
# gross errors (README, "The N/A check").
na_max_std:
  - {x_m: 0.8, y_m: 0.6, yaw_deg: 1.1}   # coarse (+-2 m grid), as DEFAULT_NA_MAX_STD
  - {x_m: 0.24, y_m: 0.24}   # middle (+-0.5 m grid; flat, it has a std of 0.29 m): the loosest limit
                             # whose accepted frames had RMS <= 0.10 m on the calibration town
num_threads: 1               # as localizer.yaml
