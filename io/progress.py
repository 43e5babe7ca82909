"""Progress bars over a stretch of log time: a total known before the first message is read, and
an end at it.

A stage that walks a log (build-map, localize, evaluate) does not know how many frames it will
keep until it has read them, but it knows the stretch of log time it walks. :class:`SpanBar`
counts that stretch in seconds of log: each kept frame moves the bar to its stamp, and a walk that
ran to its end (the stretch is done, whatever frames it kept) ends at the total. A walk stopped by
an error or Ctrl-C leaves the bar where it got.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from types import TracebackType
from typing import Protocol, TypeVar

from tqdm import tqdm

class Stamped(Protocol):
    @property
    def stamp_ns(self) -> int: ...


S = TypeVar("S", bound=Stamped)

BAR_FORMAT = "{desc}: {percentage:3.0f}%|{bar}| {n:.1f}/{total:.1f} s of log [{elapsed}<{remaining}]"


class SpanBar:
    """A tqdm bar over log time ``[start_ns, end_ns]`` in seconds (``enabled`` False: silent).

    Use it as a context manager: leaving the block normally ends the bar at its total, leaving it
    by an exception closes it where it got."""

    def __init__(self, desc: str, start_ns: int, end_ns: int, enabled: bool = True) -> None:
        self.start_ns = int(start_ns)
        self.total_s = max((int(end_ns) - self.start_ns) / 1e9, 0.0)
        self.bar = tqdm(total=self.total_s, desc=desc, disable=not enabled, leave=False,
                        bar_format=BAR_FORMAT)

    def at(self, stamp_ns: int) -> None:
        """Move the bar to the log time ``stamp_ns`` (never back, never past the total)."""
        pos = min(max((int(stamp_ns) - self.start_ns) / 1e9, 0.0), self.total_s)
        if pos > self.bar.n:
            self.bar.update(pos - self.bar.n)

    def finish(self) -> None:
        """The stretch is done: the bar ends at its total."""
        if self.bar.n < self.total_s:
            self.bar.update(self.total_s - self.bar.n)
        self.bar.close()

    def close(self) -> None:
        """Close where the bar got (the walk stopped early); a second close does nothing."""
        self.bar.close()

    def __enter__(self) -> "SpanBar":
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if exc_type is None:
            self.finish()
        else:
            self.close()


def along_log(items: Iterable[S], desc: str, start_ns: int, end_ns: int, enabled: bool = True) -> Iterator[S]:
    """``items`` (each with a ``stamp_ns``) as they come, a :class:`SpanBar` over ``[start_ns,
    end_ns]`` moved to each one's stamp; it ends at its total once ``items`` is exhausted, and
    stays where it got when the walk stops early."""
    with SpanBar(desc, start_ns, end_ns, enabled) as bar:
        for item in items:
            bar.at(item.stamp_ns)
            yield item
