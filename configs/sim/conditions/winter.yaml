# Winter without snow: bare trees, low cold sun, long shadows.
sun_azimuth_deg: 165.0            # deg
sun_elevation_deg: 14.0           # deg
sun_color_temperature_k: 5000.0   # K
sun_intensity: 2.2                # linear multiplier
ambient_intensity: 0.5            # sky-light multiplier
sky_zenith_color: [0.22, 0.36, 0.70]   # linear RGB
sky_horizon_color: [0.70, 0.74, 0.82]  # linear RGB
foliage_density: 0.0              # bare branches
pedestrian_density_per_km: 10.0   # pedestrians per km
