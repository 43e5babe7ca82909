# The strict N/A preset (`localizer: localizer_strict` in a replay config, or `localizer:
# {na_max_std: ...}` in an evaluate config): the coarse-only check of weights without chosen limits
# (config.DEFAULT_NA_MAX_STD) plus one on the middle cascade level. Every other key keeps the
# default of LocalizerConfig (visual_meas/config.py). Fewer frames available, far fewer gross
# errors (docs/na-check.md).
na_max_std:
  - {x_m: 0.8, y_m: 0.6, yaw_deg: 1.1}   # coarse (+-2 m grid), as DEFAULT_NA_MAX_STD
  - {x_m: 0.24, y_m: 0.24}   # middle (+-0.5 m grid): the loosest limit whose accepted frames met
                             # the one-camera accuracy target on the calibration town
