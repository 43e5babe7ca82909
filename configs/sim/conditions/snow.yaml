# Snow: a winter day after snowfall: upward surfaces white, the road partly covered with clear
# wheel tracks, bare trees, low sun, bright diffuse light.
sun_azimuth_deg: 190.0            # deg
sun_elevation_deg: 18.0           # deg, winter sun
sun_color_temperature_k: 5200.0   # K
sun_intensity: 1.6                # linear multiplier
ambient_intensity: 0.9            # sky-light multiplier (snow brightens everything)
ambient_color: [0.85, 0.9, 1.0]   # linear RGB
sky_zenith_color: [0.45, 0.52, 0.65]   # linear RGB
sky_horizon_color: [0.78, 0.8, 0.84]   # linear RGB
cloud_cover: 0.7                  # 0..1
shadow_strength: 0.7              # 0..1
snow_coverage: 0.85               # 0..1
foliage_density: 0.0              # bare trees
fog_density: 0.003                # 1/m, winter haze
fog_color: [0.8, 0.82, 0.86]      # linear RGB
parked_car_density: 0.5           # 0..1
pedestrian_density_per_km: 8.0    # fewer people out
auto_exposure_target: 0.45        # 0..1
