"""The shared core: pure math every layer uses (no I/O, no state).

- :mod:`da4ad.core.so3`: rotations (exp/log, quaternions, roll-pitch-yaw), angle wrapping, yaw of a
  rotation and its Jacobian.
- :mod:`da4ad.core.se2`: planar poses (x, y, yaw): from a 4x4 pose, composing a prior with a DA4AD
  offset, pose matrices from position + quaternion.
- :mod:`da4ad.core.metrics`: the paper's Table 1 errors (longitudinal, lateral, yaw in the truth's
  body frame) and their summary rows.
- :mod:`da4ad.core.consistency`: NEES / NIS, chi-square bounds, Monte-Carlo ANEES, whiteness.
"""
