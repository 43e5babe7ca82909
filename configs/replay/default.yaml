# da4ad replay: deviations from the defaults of ReplayConfig (da4ad/pipeline.py, where every key
# is documented with its unit): one camera, the fusion preset `default`, DA4AD latency fixed.
# None: the packaged replay runs with those defaults. Give a key here (or in your own file) to
# change it, e.g. `latency: {mode: measured}` to pace DA4AD by its time on this machine.
