"""visual_meas tests: make the shared synthetic-scene helpers (vm_synthetic.py) importable and
keep torch to the 2 cores the project targets."""

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
torch.set_num_threads(2)
