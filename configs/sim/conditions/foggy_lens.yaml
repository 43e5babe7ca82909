# Foggy lens: condensation on the camera window (as in the paper's dataset): a clear noon day
# seen through a blurred, veiled lens; the world itself is unchanged.
sun_azimuth_deg: 170.0            # deg
sun_elevation_deg: 50.0           # deg
sun_intensity: 2.8                # linear multiplier
lens_fog: 0.8                     # 0..1 blur + veil strength
vignetting: 0.4                   # 0..1
