"""Type-check the installed package layout with mypy; part of ``make test``.

The source tree maps folders onto subpackages (``io/`` is ``da4ad.io``, ``sim/`` is ``da4ad.sim``
...) through setuptools' ``package-dir``, which mypy cannot follow. This script lays a tree of
symlinks in the package's real shape (``build/typecheck/da4ad/`` with links to ``da4ad/*.py`` and
to each mapped folder), runs ``mypy -p da4ad`` on it with the ``[tool.mypy]`` settings of
pyproject.toml, and prints each error under its path in the source tree.

Exit status: 0 when mypy reports no error, 1 on any error (each printed with its notes), 2 when
the layout cannot be built or mypy itself fails.

    python tools/typecheck.py
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
FARM = ROOT / "build" / "typecheck"

# mypy's one-line error form: path:line: error: message  [code]
_ERROR = re.compile(r"^(?P<path>[^:]+):(?P<line>\d+)(?::\d+)?: error: (?P<msg>.*?)(?:  \[(?P<code>[a-z0-9-]+)\])?$")


def package_dirs() -> dict[str, str]:
    """The ``package-dir`` table of pyproject.toml: dotted package -> folder in the tree."""
    with open(ROOT / "pyproject.toml", "rb") as fh:
        data = tomllib.load(fh)
    table = data.get("tool", {}).get("setuptools", {}).get("package-dir")
    if not isinstance(table, dict) or "da4ad" not in table:
        raise SystemExit("typecheck: pyproject.toml [tool.setuptools] package-dir has no 'da4ad' entry")
    return {str(k): str(v) for k, v in table.items()}


def _link(target: Path, link: Path) -> None:
    """Make ``link`` a symlink to ``target``, replacing a stale one (idempotent)."""
    if link.is_symlink():
        if Path(os.readlink(link)) == target:
            return
        link.unlink()
    elif link.exists():
        raise SystemExit(f"typecheck: {link} exists and is not a symlink; remove {FARM}")
    link.symlink_to(target)


def build_farm() -> dict[str, str]:
    """Lay ``FARM/da4ad`` in the installed shape; returns farm-relative prefix -> source prefix."""
    dirs = package_dirs()
    top = FARM / "da4ad"
    top.mkdir(parents=True, exist_ok=True)
    src_top = ROOT / dirs["da4ad"]
    wanted: set[str] = set()
    for py in sorted(src_top.glob("*.py")):
        _link(py, top / py.name)
        wanted.add(py.name)
    prefixes = {"da4ad/": f"{dirs['da4ad']}/"}
    for dotted, folder in dirs.items():
        parts = dotted.split(".")
        if dotted == "da4ad" or len(parts) != 2:
            continue  # nested packages (da4ad.sim.town) come along inside their parent's link
        name = parts[1]
        _link(ROOT / folder, top / name)
        wanted.add(name)
        prefixes[f"da4ad/{name}/"] = f"{folder}/"
    for entry in top.iterdir():  # a module removed from da4ad/ must not linger
        if entry.name not in wanted and entry.is_symlink():
            entry.unlink()
    for dotted, folder in dirs.items():  # a nested mapping must agree with the folder tree
        parts = dotted.split(".")
        if len(parts) > 2:
            parent = dirs.get(".".join(parts[:-1]))
            if parent is None or Path(folder) != Path(parent) / parts[-1]:
                raise SystemExit(f"typecheck: package-dir {dotted!r} = {folder!r} is not its parent's subfolder")
    # Longest prefix first so da4ad/io/ wins over da4ad/.
    return dict(sorted(prefixes.items(), key=lambda kv: -len(kv[0])))


def to_source(path: str, prefixes: dict[str, str]) -> str:
    for farm, src in prefixes.items():
        if path.startswith(farm):
            return src + path[len(farm):]
    return path


def run_mypy() -> tuple[list[str], int]:
    from mypy import api

    prefixes = build_farm()
    cwd = os.getcwd()
    os.chdir(FARM)
    try:
        stdout, stderr, status = api.run([
            "--config-file", str(ROOT / "pyproject.toml"),
            "--cache-dir", str(FARM / ".mypy_cache"),
            "--no-error-summary", "--show-error-codes", "--no-color-output", "--no-pretty",
            "-p", "da4ad",
        ])
    finally:
        os.chdir(cwd)
    if status == 2 or stderr.strip():
        sys.stderr.write(stderr)
        sys.stderr.write(stdout)
        raise SystemExit(2)
    lines: list[str] = []
    seen: set[str] = set()
    for line in stdout.splitlines():
        head, sep, rest = line.partition(":")
        line = to_source(head, prefixes) + sep + rest if sep else line
        if line in seen:  # mypy can print a module's errors twice (once per pass over its cycle)
            continue
        seen.add(line)
        lines.append(line)
    return lines, status


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.parse_args(argv)
    lines, status = run_mypy()
    errors = [line for line in lines if _ERROR.match(line)]
    if errors or status != 0:
        print("\n".join(lines))  # each error with the notes that follow it
        print(f"typecheck: {len(errors)} mypy error(s)")
        return 1
    print("typecheck: clean")
    return 0


if __name__ == "__main__":
    sys.exit(main())
