# Old town: narrow one-lane streets and sidewalks, short brick rows with shops and many signs, few
# trees, worn cobble-like paving and patched asphalt. Keys of TownConfig (sim/town/config.py);
# a town's own keys win over these.
lanes_per_direction: 1
lane_width_m: [2.9, 3.2]  # m
sidewalk_width_m: [2.0, 2.6]  # m
facade_weights: [0.45, 0.25, 0.15, 0.15, 0.0]  # brick a, brick b, plaster a, plaster b, office
facade_tint: [1.0, 0.93, 0.85]
brick_colors: [[0.5, 0.2, 0.13], [0.68, 0.52, 0.36]]
storeys: [1, 4]
building_width_m: [7.0, 14.0]  # m
building_depth_m: [9.0, 14.0]  # m
setback_m: [0.0, 0.5]  # m
gap_probability: 0.08
shop_probability: 0.7
tree_lined_probability: 0.3
tree_spacing_m: 14.0  # m
courtyard_plants: [1, 4]
parking_spacing_m: 6.0  # m
sign_probability: 0.45
blade_sign_probability: 0.6
furniture_per_100m: 5.0
asphalt_cracks: 12
asphalt_patches: 3
paving_slabs: 12
road_tint: [0.95, 0.93, 0.9]
sidewalk_tint: [0.95, 0.88, 0.8]
