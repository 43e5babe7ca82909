# A real car's camera for logs written by other tools: 1280 x 720 through a barrel-distorted
# plumb_bob lens, wide enough that the network's 2:1, 90 deg view (io/rectify.py TRAINED_VIEW)
# lies inside its image after rectification, corners included (at 16:9 this barrel distortion
# pulls the middle of the top and bottom edges in, so the lens spans more than the view).
# Keys as in a `cameras:` entry; use it as {name: front, preset: plumb_bob_720p, encoding: bgr8,
# ...overrides}.
width: 1280                   # pixels
height: 720                   # pixels
hfov_deg: 110.0               # deg, edge to edge of the middle row, through the lens
distortion: [-0.3, 0.05, 0.0, 0.0, 0.0]  # plumb_bob k1 k2 p1 p2 k3, unitless
