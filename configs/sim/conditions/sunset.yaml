# Sunset: the sun a few degrees above the western horizon, orange light, very long shadows,
# a dim blue ambient; strong contrast and glare towards the sun.
sun_azimuth_deg: 275.0            # deg, compass bearing of the sun (west)
sun_elevation_deg: 6.0            # deg above the horizon
sun_color_temperature_k: 2600.0   # K, orange
sun_intensity: 2.4                # linear multiplier
ambient_intensity: 0.32           # sky-light multiplier
ambient_color: [0.55, 0.6, 0.9]   # linear RGB, bluish
sky_zenith_color: [0.10, 0.16, 0.42]   # linear RGB
sky_horizon_color: [0.95, 0.55, 0.30]  # linear RGB, orange glow
cloud_cover: 0.35                 # 0..1
fog_color: [0.8, 0.55, 0.4]       # linear RGB (haze takes the horizon colour)
