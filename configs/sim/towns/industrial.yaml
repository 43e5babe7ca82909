# Industrial: wide two-lane roads, narrow sidewalks, big low sheds and offices with long gaps,
# grey walls, few trees, shops or signs; cracked and patched concrete-grey asphalt.
# Keys of TownConfig (sim/town/config.py); a town's own keys win over these.
lanes_per_direction: 2
lane_width_m: [3.6, 3.9]  # m
sidewalk_width_m: [1.5, 2.0]  # m
facade_weights: [0.0, 0.3, 0.05, 0.3, 0.35]  # brick a, brick b, plaster a, plaster b, office
facade_tint: [0.82, 0.83, 0.8]
brick_colors: [[0.42, 0.2, 0.15], [0.6, 0.56, 0.5]]
storeys: [1, 3]
ground_floor_m: 5.0  # m
storey_m: 4.0  # m
building_width_m: [20.0, 40.0]  # m
building_depth_m: [14.0, 24.0]  # m
setback_m: [1.0, 6.0]  # m
gap_probability: 0.4
gap_m: [8.0, 25.0]  # m
shop_probability: 0.05
tree_lined_probability: 0.2
tree_spacing_m: 16.0  # m
courtyard_plants: [0, 2]
parking_spacing_m: 7.0  # m
parked_car_share: 0.5
sign_probability: 0.35
blade_sign_probability: 0.05
furniture_per_100m: 1.5
traffic_light_probability: 0.3
asphalt_cracks: 20
asphalt_patches: 4
paving_slabs: 4
road_tint: [0.85, 0.86, 0.86]
sidewalk_tint: [0.9, 0.9, 0.9]
