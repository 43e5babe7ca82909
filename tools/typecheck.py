"""Type-check the installed package layout with mypy; part of ``make test``.

The source tree maps folders onto subpackages (``io/`` is ``da4ad.io``, ``sim/`` is ``da4ad.sim``
...) through setuptools' ``package-dir``, which mypy cannot follow. This script lays a tree of
symlinks in the package's real shape (``build/typecheck/da4ad/`` with links to ``da4ad/*.py`` and
to each mapped folder), runs ``mypy -p da4ad`` on it with the ``[tool.mypy]`` settings of
pyproject.toml, and prints each error under its path in the source tree.

Exit status: 0 when mypy reports nothing beyond the accepted baseline (``tools/typecheck_baseline.txt``,
one ``path: [code] message`` per line, line numbers left out so that edits elsewhere do not
move it; absent or empty means no error is accepted), 1 on any other error, 2 when the layout
cannot be built.

    python tools/typecheck.py              # check
    python tools/typecheck.py --all        # check, printing the accepted errors too
    python tools/typecheck.py --baseline   # rewrite the baseline from the current errors
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import tomllib
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
FARM = ROOT / "build" / "typecheck"
BASELINE = ROOT / "tools" / "typecheck_baseline.txt"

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


def error_key(line: str) -> str | None:
    m = _ERROR.match(line)
    if m is None:
        return None
    return f"{m['path']}: [{m['code'] or 'misc'}] {m['msg']}"


def read_baseline() -> Counter[str]:
    if not BASELINE.exists():
        return Counter()
    return Counter(l for l in BASELINE.read_text().splitlines() if l.strip() and not l.startswith("#"))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--baseline", action="store_true", help="rewrite the accepted baseline from the current errors")
    ap.add_argument("--all", action="store_true", help="print every error, the accepted ones too")
    args = ap.parse_args(argv)
    lines, _ = run_mypy()
    if args.all:
        print("\n".join(lines))
    errors = [(line, key) for line in lines if (key := error_key(line)) is not None]
    found = Counter(key for _, key in errors)
    if args.baseline:
        body = "".join(f"{k}\n" for k in sorted(found.elements()))
        BASELINE.write_text("# mypy errors accepted for now (tools/typecheck.py --baseline); fix, then remove\n" + body)
        print(f"typecheck: baseline written, {sum(found.values())} errors")
        return 0
    accepted = read_baseline()
    budget = Counter(accepted)
    new: list[str] = []
    for line, key in errors:
        if budget[key] > 0:
            budget[key] -= 1
        else:
            new.append(line)
    notes = {i for i, line in enumerate(lines) if ": note: " in line}
    if new:
        new_set = set(new)
        for i, line in enumerate(lines):  # each new error with the notes that follow it
            if line in new_set or (i in notes and i > 0 and lines[i - 1] in new_set):
                print(line)
        print(f"typecheck: {len(new)} new mypy error(s) ({len(errors)} in all, {sum(accepted.values())} accepted)")
        return 1
    fixed = sum(budget.values())
    tail = f", {fixed} accepted error(s) now fixed: run tools/typecheck.py --baseline" if fixed else ""
    print(f"typecheck: clean ({len(errors)} accepted in {BASELINE.name}{tail})" if accepted else "typecheck: clean")
    return 0


if __name__ == "__main__":
    sys.exit(main())
