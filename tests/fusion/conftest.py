"""fusion tests: make the shared helpers (fusion_testkit.py) importable."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
