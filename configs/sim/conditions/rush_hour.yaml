# Rush hour: noon light with dense parking, traffic and pedestrians (heavy occlusion).
sun_elevation_deg: 45.0           # deg
parked_car_density: 0.9           # 0..1
traffic_density_per_km: 20.0      # cars per km per direction
pedestrian_density_per_km: 80.0   # pedestrians per km
