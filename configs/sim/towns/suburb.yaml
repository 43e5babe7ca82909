# Suburb: wide one-lane streets, narrow sidewalks, low plastered houses set back behind gardens,
# tree-lined streets and leafy courtyards, few shops, signs and parked cars; smooth asphalt.
# Keys of TownConfig (sim/town/config.py); a town's own keys win over these.
lanes_per_direction: 1
lane_width_m: [3.5, 3.9]  # m
sidewalk_width_m: [1.6, 2.2]  # m
facade_weights: [0.1, 0.15, 0.4, 0.35, 0.0]  # brick a, brick b, plaster a, plaster b, office
facade_tint: [1.0, 1.0, 0.97]
storeys: [1, 2]
building_width_m: [10.0, 16.0]  # m
building_depth_m: [9.0, 13.0]  # m
setback_m: [3.0, 7.0]  # m
gap_probability: 0.55
gap_m: [6.0, 18.0]  # m
shop_probability: 0.1
tree_lined_probability: 0.95
tree_spacing_m: 8.0  # m
courtyard_plants: [5, 10]
parking_spacing_m: 6.8  # m
parked_car_share: 0.55
sign_probability: 0.2
blade_sign_probability: 0.1
furniture_per_100m: 2.0
asphalt_cracks: 3
asphalt_patches: 0
sidewalk_tint: [1.02, 1.02, 1.0]
