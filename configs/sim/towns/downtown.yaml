# Downtown: two-lane avenues, wide sidewalks of large slabs, tall office and plaster blocks in
# closed rows, shops everywhere, busy signage and street furniture, few trees.
# Keys of TownConfig (sim/town/config.py); a town's own keys win over these.
lanes_per_direction: 2
lane_width_m: [3.2, 3.5]  # m
sidewalk_width_m: [3.5, 4.5]  # m
facade_weights: [0.05, 0.1, 0.15, 0.2, 0.5]  # brick a, brick b, plaster a, plaster b, office
facade_tint: [0.95, 0.97, 1.0]
storeys: [4, 9]
ground_floor_m: 4.5  # m
building_width_m: [15.0, 30.0]  # m
building_depth_m: [12.0, 20.0]  # m
setback_m: [0.0, 1.0]  # m
gap_probability: 0.1
shop_probability: 0.85
tree_lined_probability: 0.4
tree_spacing_m: 12.0  # m
courtyard_plants: [0, 2]
parked_car_share: 0.8
sign_probability: 0.5
blade_sign_probability: 0.5
furniture_per_100m: 7.0
traffic_light_probability: 0.8
asphalt_cracks: 4
paving_slabs: 6
road_tint: [0.9, 0.9, 0.92]
sidewalk_tint: [0.92, 0.92, 0.95]
