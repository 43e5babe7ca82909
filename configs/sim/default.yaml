# da4ad simulate: deviations from the defaults of SimConfig (sim/config.py and the models it
# holds: route, town, drive, imu, gnss, lidar, cameras, trials, each key documented with its unit).
# None: the packaged world is those defaults (docs/world.md describes it). Give a key here, in your
# own file (--config) or on the command line to change it, e.g. `seed: 11` for another town,
# `faults: ideal` for fault-free sensors, `trials: [{name: map, condition: noon}, ...]` for other drives.
