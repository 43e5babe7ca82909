"""DA4AD visual localization (network, keypoints, matching, map, training, calibration, localizer).

Importing the package changes nothing in the process: thread counts and allocator settings are
the caller's (the CLI: da4ad.runtime.configure_process; a host stack: its own).
"""
