# Wet road after rain: dark asphalt with specular sheen and puddles mirroring the grey sky,
# overcast light, no shadows.
sun_elevation_deg: 35.0           # deg
sun_intensity: 0.4                # weak sun through thin clouds
shadow_strength: 0.25             # 0..1
ambient_intensity: 1.2            # sky-light multiplier
ambient_color: [0.85, 0.88, 0.95] # linear RGB
sky_zenith_color: [0.5, 0.53, 0.6]     # linear RGB
sky_horizon_color: [0.72, 0.74, 0.78]  # linear RGB
cloud_cover: 0.9                  # 0..1
wet_road: 1.0                     # 0..1
fog_density: 0.004                # 1/m, spray and mist
fog_color: [0.65, 0.67, 0.7]      # linear RGB
pedestrian_density_per_km: 10.0   # pedestrians per km
