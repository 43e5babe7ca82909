# da4ad train: deviations from the defaults of TrainConfig (visual_meas/train.py; its sections in
# visual_meas/dataset.py and visual_meas/calibrate.py), where every key is documented with its
# unit. None: the shipped weights were trained with those defaults (docs/weights.md).
