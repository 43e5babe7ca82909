# GNSS + IMU without a map: no DA4AD, no road height map, the height from GNSS. Only the
# deviations from the defaults of FusionConfig (fusion/config.py).
visual:
  enabled: false                       # no map: no DA4AD
  error_state:
    enabled: false                     # no DA4AD error states either
gnss:
  use_z: true                          # z from the fixes (no height map gives it)
height:
  enabled: false                       # no road surface to constrain z or roll / pitch
