"""Reading TUM trajectory files (``t x y z qx qy qz qw`` per line) back into arrays."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from . import codec_base as B
from .errors import LogError


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Parse a TUM file: (stamps (N,) int64 ns, positions (N, 3) m, quaternions (N, 4) x y z w).

    Stamps are parsed from the decimal text exactly (no float rounding of the seconds)."""
    path = Path(path)
    stamps, rows = [], []
    try:
        text = path.read_text(encoding="ascii")
    except (OSError, UnicodeDecodeError) as err:
        raise LogError(f"{path}: cannot read TUM file ({err})") from None
    for lineno, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) != 8:
            raise LogError(f"{path}:{lineno}: expected 8 columns 't x y z qx qy qz qw', "
                           f"got {len(parts)}")
        try:
            sec, _, frac = parts[0].partition(".")
            frac = (frac + "000000000")[:9]
            stamps.append(int(sec) * B.NS + int(frac))
            rows.append([float(v) for v in parts[1:]])
        except ValueError:
            raise LogError(f"{path}:{lineno}: not a number in {line!r}") from None
    arr = np.array(rows, dtype=np.float64).reshape(-1, 7)
    return np.array(stamps, dtype=np.int64), arr[:, :3], arr[:, 3:]
