# Overcast: no direct sun, soft grey sky light, no shadows, flat contrast.
sun_azimuth_deg: 160.0            # deg (only sets where the sky is brightest)
sun_elevation_deg: 40.0           # deg
sun_intensity: 0.0                # no direct sunlight
shadow_strength: 0.0              # no cast shadows
ambient_intensity: 1.6            # bright diffuse sky
ambient_color: [0.9, 0.92, 0.95]  # linear RGB, neutral grey
sky_zenith_color: [0.62, 0.64, 0.68]   # linear RGB
sky_horizon_color: [0.75, 0.76, 0.78]  # linear RGB
cloud_cover: 1.0                  # 0..1
fog_density: 0.002                # 1/m, light haze
fog_color: [0.72, 0.73, 0.75]     # linear RGB
