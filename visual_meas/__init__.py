"""DA4AD visual localization (network, keypoints, matching, map, training, localizer).

Imported before torch (as the CLI does), this sets OpenMP's wait policy to PASSIVE unless the
environment says otherwise: torch's worker threads then sleep at barriers instead of spinning. On a
shared machine, with another process holding a core, spinning threads fight over it: a training
step measured 6.0 s with the default (active) policy and 0.44 s with PASSIVE, 2 threads each.
"""

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
