# Noon, clear sky: the mapping run's light. Like every condition preset it holds only what
# differs from sim.conditions.Condition's defaults (every key documented there with its unit).
sun_azimuth_deg: 180.0            # deg, compass bearing of the sun (0 north, 90 east)
sun_elevation_deg: 58.0           # deg above the horizon
sun_color_temperature_k: 5700.0   # K, colour of direct sunlight
sky_zenith_color: [0.16, 0.34, 0.80]   # linear RGB radiance overhead
cloud_cover: 0.15                 # 0..1 fraction of sky covered by clouds
