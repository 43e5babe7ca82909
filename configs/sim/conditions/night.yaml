# Night: no sun, a dark blue sky, sodium-warm street lights (the 8 nearest are lit), lit
# windows and shop signs, the ego car's headlights; high gain makes noise visible.
sun_azimuth_deg: 0.0              # deg
sun_elevation_deg: -20.0          # deg, below the horizon
sun_intensity: 0.0                # no sun
shadow_strength: 0.0              # no sun shadows
ambient_intensity: 0.025          # moon and sky glow
ambient_color: [0.5, 0.6, 1.0]    # linear RGB
sky_zenith_color: [0.004, 0.006, 0.018]  # linear RGB
sky_horizon_color: [0.02, 0.022, 0.035]  # linear RGB (city glow)
cloud_cover: 0.3                  # 0..1
night: true                       # lights on
street_light_intensity: 8.0       # linear radiance at 1 m
street_light_color_temperature_k: 2400.0  # K, sodium-like
headlight_intensity: 25.0         # linear radiance at 1 m on axis
fog_color: [0.02, 0.022, 0.03]    # linear RGB (haze colour)
traffic_density_per_km: 3.0       # cars per km per direction
pedestrian_density_per_km: 4.0    # pedestrians per km
auto_exposure_target: 0.28        # 0..1, night images stay dark
sensor_noise_std: 0.01            # at base gain; amplified by the night gain
