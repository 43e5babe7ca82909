# Online DA4AD localization: deviations from the defaults of LocalizerConfig
# (visual_meas/config.py, where every key is documented with its unit). None: the packaged
# localizer runs with those defaults. Give a key here (or in your own file) to change it.
