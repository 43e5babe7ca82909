# Fog: visibility about 60 m; everything beyond fades into grey, no shadows.
sun_azimuth_deg: 150.0            # deg
sun_elevation_deg: 25.0           # deg
sun_intensity: 0.3                # linear multiplier (diffused by fog)
shadow_strength: 0.2              # 0..1
ambient_intensity: 1.3            # sky-light multiplier
ambient_color: [0.88, 0.9, 0.92]  # linear RGB
sky_zenith_color: [0.75, 0.77, 0.8]    # linear RGB
sky_horizon_color: [0.78, 0.79, 0.81]  # linear RGB
cloud_cover: 1.0                  # 0..1
fog_density: 0.05                 # 1/m (visibility ~ 3 / 0.05 = 60 m)
fog_color: [0.72, 0.74, 0.76]     # linear RGB radiance of the fog
