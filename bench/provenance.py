"""Where a bench's figures came from: the commit, the files edited over it, the date, the machine
and the command. Every bench that writes JSON under docs/results/ stamps it with ``provenance()``
(the keys ``commit``, ``uncommitted``, ``date``, ``machine``, ``command``), and
``bench/render_results.py`` prints the stamp under each table.

The benches import it as ``from provenance import provenance`` (a script's own folder is on
``sys.path``; tests that import a bench put bench/ there first).
"""
from __future__ import annotations

import datetime as dt
import os
import platform
import subprocess
from pathlib import Path
from typing import Any, Sequence

ROOT = Path(__file__).resolve().parents[1]


def git(*args: str, cwd: Path = ROOT) -> str:
    """``git ARGS``'s stdout in ``cwd``; empty when git is missing, fails to start or hangs."""
    try:
        return subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, timeout=10).stdout
    except (OSError, subprocess.SubprocessError):
        return ""


def commit(cwd: Path = ROOT) -> str:
    """The checkout's HEAD commit (empty outside a git checkout)."""
    return git("rev-parse", "HEAD", cwd=cwd).strip()


def uncommitted(cwd: Path = ROOT, paths: Sequence[str] = (), untracked: bool = False) -> list[str]:
    """The tracked files edited over HEAD (and, with ``untracked``, new files too), optionally only
    those under ``paths`` (relative to the checkout)."""
    args = ["status", "--porcelain", f"--untracked-files={'normal' if untracked else 'no'}"]
    changed = git(*args, *(["--", *paths] if paths else []), cwd=cwd)  # "XY path" lines
    return [line[3:] for line in changed.splitlines() if len(line) > 3]


def now() -> dt.datetime:
    """The current time in UTC."""
    return dt.datetime.now(dt.timezone.utc)


def machine() -> dict[str, Any]:
    """The host: node name, processor, CPU count and Python version."""
    return {"node": platform.node(), "processor": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(), "python": platform.python_version()}


def command(script: str | Path, argv: Sequence[str]) -> str:
    """``python bench/NAME.py ARGV`` for the bench file ``script`` (its ``__file__``)."""
    path = Path(script).resolve()
    try:
        shown = str(path.relative_to(ROOT))
    except ValueError:
        shown = str(path)
    return " ".join(["python", shown, *argv])


def provenance(script: str | Path, argv: Sequence[str], *, cwd: Path = ROOT, paths: Sequence[str] = (),
               untracked: bool = False, date: dt.datetime | None = None,
               command_line: str | None = None) -> dict[str, Any]:
    """The stamp of a bench result: ``commit`` and ``uncommitted`` (of the checkout at ``cwd``,
    the edits limited to ``paths`` when given), ``date`` (ISO 8601 UTC, now unless given),
    ``machine`` and ``command`` (``python bench/NAME.py ARGV`` unless ``command_line`` is given)."""
    return {"commit": commit(cwd), "uncommitted": uncommitted(cwd, paths, untracked),
            "date": (date or now()).isoformat(timespec="seconds"), "machine": machine(),
            "command": command_line if command_line is not None else command(script, argv)}
