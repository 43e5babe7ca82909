# Late afternoon: lower, warmer sun from the south-west; longer shadows; more traffic.
sun_azimuth_deg: 235.0            # deg, compass bearing of the sun
sun_elevation_deg: 28.0           # deg above the horizon
sun_color_temperature_k: 4600.0   # K
sun_intensity: 2.6                # linear multiplier
ambient_intensity: 0.5            # sky-light multiplier
ambient_color: [0.78, 0.84, 1.0]  # linear RGB
sky_zenith_color: [0.18, 0.33, 0.72]   # linear RGB
sky_horizon_color: [0.70, 0.72, 0.78]  # linear RGB
cloud_cover: 0.3                  # 0..1
parked_car_density: 0.6           # 0..1
traffic_density_per_km: 9.0       # cars per km per direction
pedestrian_density_per_km: 35.0   # pedestrians per km
