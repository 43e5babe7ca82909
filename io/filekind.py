"""What kind of file an input is, from its first bytes: the checks a command makes before it loads
anything heavy, so that a log that is no MCAP file or a map that is no SQLite database is named in
one line at once (the readers make the full checks when they open the file).

Standard library only (no numpy, no torch): the CLI runs these before importing a stage.
"""

from __future__ import annotations

from pathlib import Path

MCAP_MAGIC = b"\x89MCAP0\r\n"  # the first bytes of every MCAP file (MCAP spec: magic)
SQLITE_MAGIC = b"SQLite format 3\x00"  # the first bytes of every SQLite 3 database


def _head(path: Path, size: int) -> bytes | str:
    """The file's first ``size`` bytes, or the one-line reason they cannot be read."""
    try:
        with open(path, "rb") as f:
            return f.read(size)
    except OSError as err:
        return f"{path}: cannot open ({err.strerror or err})"


def mcap_problem(path: str | Path) -> str:
    """"" when ``path`` starts like an MCAP file, else why not (one line naming the file)."""
    path = Path(path)
    head = _head(path, len(MCAP_MAGIC))
    if isinstance(head, str):
        return head
    if not head:
        return f"{path}: empty file (0 bytes), not an MCAP log"
    if head != MCAP_MAGIC:
        return f"{path}: not an MCAP file (starts with {head[:8]!r}, expected the MCAP magic)"
    return ""


def map_problem(path: str | Path) -> str:
    """"" when ``path`` starts like an SQLite database (a DA4AD map is one), else why not."""
    path = Path(path)
    head = _head(path, len(SQLITE_MAGIC))
    if isinstance(head, str):
        return head
    if head != SQLITE_MAGIC:
        return f"{path}: not a DA4AD map database (not an SQLite file: starts with {head[:8]!r})"
    return ""
