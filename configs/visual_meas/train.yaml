# da4ad train: deviations from the defaults of TrainConfig (visual_meas/config.py, with its
# sections), where every key is documented with its unit. None: the shipped weights were trained
# with those defaults (docs/weights.md).
