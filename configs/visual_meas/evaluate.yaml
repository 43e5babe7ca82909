# da4ad evaluate: deviations from the defaults of EvaluateConfig (visual_meas/config.py, where
# every key is documented with its unit). None: the packaged evaluation uses those defaults.
