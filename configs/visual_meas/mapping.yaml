# build-map: deviations from the defaults of MappingConfig (visual_meas/config.py, where every
# key is documented with its unit). None: the packaged map is built with those defaults.
