"""The project's own exception types. Every error a user can cause derives from Da4adError and
carries a one-line message naming the file, field or topic at fault and what was expected."""

from __future__ import annotations

from collections.abc import Iterable


class Da4adError(Exception):
    """Base class: the CLI prints ``str(err)`` on one line and exits non-zero."""


class ConfigError(Da4adError):
    """A config file is missing, unreadable, or fails validation (unknown key, wrong type...)."""


class LogError(Da4adError):
    """An MCAP log cannot be read or written: truncated, corrupt, empty, unknown schema."""


class SchemaError(LogError):
    """A topic we need carries a schema we cannot decode."""


class MapError(Da4adError):
    """A map database is missing, of another schema version, or inconsistent."""


class InputError(Da4adError):
    """A bad argument or record handed to a library call (wrong shape, NaN, wrong units)."""


class OutputError(Da4adError):
    """An output file or folder cannot be written (no space, no permission, a folder another run
    holds); no partial file is left under its final name."""


LISTED = 8  # items an error message names before it says how many more there are


def listing(items: Iterable[object], limit: int = LISTED, sep: str = ", ") -> str:
    """``items`` (any iterable; each shown by ``str``) joined by ``sep`` for a one-line message:
    the first ``limit`` of them, then ``... and N more`` when there are more, so an error naming a
    list stays readable whatever the list's length."""
    shown = [str(item) for item in items]
    if len(shown) <= limit:
        return sep.join(shown)
    return sep.join(shown[:limit]) + f"{sep}... and {len(shown) - limit} more"
