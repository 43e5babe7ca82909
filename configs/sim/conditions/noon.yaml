# Noon, clear sky: the mapping run's light. Every key of sim.conditions.Condition is listed
# here with its unit; the other presets change only what differs (unlisted keys = defaults).
sun_azimuth_deg: 180.0            # deg, compass bearing of the sun (0 north, 90 east)
sun_elevation_deg: 58.0           # deg above the horizon
sun_color_temperature_k: 5700.0   # K, colour of direct sunlight
sun_intensity: 3.0                # linear irradiance multiplier of direct sun
ambient_intensity: 0.55           # sky-light multiplier
ambient_color: [0.75, 0.85, 1.0]  # linear RGB of the sky light
sky_zenith_color: [0.16, 0.34, 0.80]   # linear RGB radiance overhead
sky_horizon_color: [0.62, 0.74, 0.92]  # linear RGB radiance at the horizon
cloud_cover: 0.15                 # 0..1 fraction of sky covered by clouds
shadow_strength: 1.0              # 0..1, 1 = full cast shadows
fog_density: 0.0                  # 1/m extinction (visibility about 3 / density)
fog_color: [0.7, 0.72, 0.75]      # linear RGB radiance of fog
snow_coverage: 0.0                # 0..1 snow on upward surfaces
wet_road: 0.0                     # 0..1 wetness (dark, specular, puddles)
night: false                      # street lights, lit windows, headlights
street_light_intensity: 6.0       # linear radiance at 1 m from a lamp
street_light_color_temperature_k: 3000.0  # K
headlight_intensity: 40.0         # ego headlights, linear radiance at 1 m on axis
window_light_fraction: 0.35       # 0..1 share of windows lit at night
foliage_density: 1.0              # 0..1, 1 full crowns, 0 bare branches
foliage_colors:                   # linear RGB leaf colours, one drawn per tree
  - [0.16, 0.30, 0.08]
  - [0.20, 0.34, 0.09]
  - [0.12, 0.26, 0.07]
parked_car_density: 0.45          # 0..1 share of kerbside spots taken
traffic_density_per_km: 6.0       # moving cars per km of route per direction
pedestrian_density_per_km: 20.0   # pedestrians per km of route
exposure_ev: 0.0                  # stops added to the exposure
auto_exposure: true               # meter every frame to auto_exposure_target
auto_exposure_target: 0.40        # 0..1 mean display brightness
lens_fog: 0.0                     # 0..1 condensation on the lens (blur + veil)
vignetting: 0.25                  # 0..1 corner darkening (1 = cos^4 law)
sensor_noise_std: 0.006           # std of pixel noise on the 0..1 scale (at base gain)
