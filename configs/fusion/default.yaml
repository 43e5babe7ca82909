# Fusion defaults: the ESKF with DA4AD (x, y, yaw), GNSS, road-plane and non-holonomic updates.
# Deviations from the defaults of FusionConfig (fusion/config.py, where every key is documented
# with its unit, Kalibr / OpenVINS conventions for the IMU). None: the packaged estimator runs
# with those defaults. Every key of a fusion file is validated (unknown keys, wrong types and
# negative sigmas are errors naming the key).
