# Autumn: trees turn yellow, orange and red and lose part of their leaves; mild sun.
sun_elevation_deg: 32.0           # deg
sun_color_temperature_k: 5000.0   # K
sun_intensity: 2.4                # linear multiplier
cloud_cover: 0.45                 # 0..1
foliage_density: 0.55             # 0..1, crowns thinning
foliage_colors:                   # linear RGB leaf colours, one drawn per tree
  - [0.55, 0.28, 0.03]
  - [0.60, 0.12, 0.03]
  - [0.52, 0.42, 0.05]
  - [0.25, 0.28, 0.05]
