# The ideal sensors: no fault at all (the simulator's logs as they were before fault presets).
# Every key of sim.faults.FaultsConfig keeps its default, which is "off".
{}
