"""A transform tree from a log's ``/tf_static`` and ``/tf``: chains between any two frames.

Frames are nodes, transforms edges ``parent -> child`` holding ``T_parent_child``; every frame
has at most one parent (as in tf2), so the tree is a forest and the chain between two frames is
unique. :meth:`TfTree.lookup` walks it in either direction (breadth-first over the undirected
graph) and composes ``T_target_source``, inverting the edges walked from child to parent.

Static edges hold one transform. Dynamic edges (``/tf``) hold a time series: between two samples
the translation is interpolated linearly and the rotation by slerp (:class:`~da4ad.io.poses.PoseTrack`);
before the first or after the last sample the end sample is held, but only up to ``hold_ns``
beyond it; further out a lookup is a :class:`TfError` naming the frames, the stamp and the span
the samples cover. Frame names are compared with a leading ``/`` removed, as tf2 does.

What the tree refuses (a :class:`TfError`, one line): a frame given two parents (naming both),
an edge that is both static and dynamic, an edge that would close a loop, a transform that is not
rigid or not finite, a chain between frames it does not know or that are not connected (naming
the frames it knows), and a chain through a dynamic edge looked up without a stamp. A static edge
given again replaces the earlier one (a re-latched ``/tf_static``, as tf2 treats it).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from .errors import InputError
from .poses import PoseTrack
from .records import NS_PER_S, StaticTransform

DEFAULT_HOLD_NS = 100_000_000  # ns: how far beyond its first / last sample a /tf edge is held
TF_STATIC_TOPIC = "/tf_static"
TF_TOPIC = "/tf"


class TfError(InputError):
    """A transform lookup or a transform given to the tree that cannot be honoured."""


def _name(frame: str) -> str:
    return frame[1:] if frame.startswith("/") else frame


def _s(stamp_ns: int) -> str:
    return f"{stamp_ns / NS_PER_S:.6f} s"


def _rigid(tf: StaticTransform, source: str) -> np.ndarray:
    """tf.T_parent_child as a float (4, 4) rigid transform, else a TfError naming the edge."""
    T = np.asarray(tf.T_parent_child, dtype=np.float64)
    what = f"tf: transform {tf.parent!r} -> {tf.child!r} ({source})"
    if T.shape != (4, 4):
        raise TfError(f"{what}: expected a (4, 4) matrix, got shape {T.shape}")
    R = T[:3, :3]
    if not np.all(np.isfinite(T)):
        raise TfError(f"{what}: not finite")
    if (not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9)
            or not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0):
        raise TfError(f"{what}: not a rigid transform (rotation orthonormal with det +1, last "
                      "row 0 0 0 1)")
    return T


@dataclass
class _Dynamic:
    """The samples of one /tf edge (stamp ns -> T), the interpolating track built on demand."""

    samples: dict[int, np.ndarray] = field(default_factory=dict)
    _track: PoseTrack | None = None

    def add(self, stamp_ns: int, T: np.ndarray) -> None:
        self.samples[stamp_ns] = T  # the same stamp again: the later message wins
        self._track = None

    @property
    def span(self) -> tuple[int, int]:
        return min(self.samples), max(self.samples)

    def at(self, stamps: np.ndarray) -> np.ndarray:
        """(N, 4, 4) at int64 stamps already inside [first - hold, last + hold]."""
        first, last = self.span
        t = np.clip(stamps, first, last)
        if first == last:
            return np.broadcast_to(self.samples[first], (len(t), 4, 4)).copy()
        if self._track is None:
            keys = sorted(self.samples)
            mats = np.stack([self.samples[k] for k in keys])
            self._track = PoseTrack(np.array(keys, np.int64), mats[:, :3, 3],
                                    Rotation.from_matrix(mats[:, :3, :3]).as_quat())
        pos, rot = self._track.interpolate(t)
        out = np.tile(np.eye(4), (len(t), 1, 1))
        out[:, :3, :3] = rot.as_matrix()
        out[:, :3, 3] = pos
        return out


class TfTree:
    """Static and time-varying transforms between named frames; see the module docstring.

    ``hold_ns``: how far (ns) beyond the first or last sample of a ``/tf`` edge a lookup still
    gets that end sample.
    """

    def __init__(self, hold_ns: int = DEFAULT_HOLD_NS) -> None:
        if hold_ns < 0:
            raise TfError(f"tf: hold_ns must be >= 0, got {hold_ns}")
        self.hold_ns = int(hold_ns)
        self._parent: dict[str, tuple[str, str]] = {}  # child -> (parent, "static" | "dynamic")
        self._static: dict[tuple[str, str], np.ndarray] = {}
        self._dynamic: dict[tuple[str, str], _Dynamic] = {}

    # building --------------------------------------------------------------------------------
    def add_static(self, transforms: Iterable[StaticTransform]) -> None:
        """Fixed edges (``/tf_static``); the same edge again replaces the earlier transform."""
        for tf in transforms:
            T = _rigid(tf, "static")  # checked before the edge joins the tree
            self._static[self._edge(tf, "static")] = T

    def add_dynamic(self, transforms: Iterable[StaticTransform]) -> None:
        """Time-varying edges (``/tf``): each transform is one sample at its ``stamp_ns``."""
        for tf in transforms:
            T = _rigid(tf, "/tf")
            self._dynamic.setdefault(self._edge(tf, "dynamic"), _Dynamic()).add(int(tf.stamp_ns), T)

    def _edge(self, tf: StaticTransform, kind: str) -> tuple[str, str]:
        """Checks the edge against the tree (one parent per frame, no loop, static xor dynamic)."""
        parent, child = _name(tf.parent), _name(tf.child)
        if not parent or not child:
            raise TfError(f"tf: transform {tf.parent!r} -> {tf.child!r} has an empty frame name")
        if parent == child:
            raise TfError(f"tf: transform from frame {parent!r} to itself")
        known = self._parent.get(child)
        if known is not None:
            old_parent, old_kind = known
            if old_parent != parent:
                raise TfError(f"tf: frame {child!r} has two parents: {old_parent!r} ({old_kind}) "
                              f"and {parent!r} ({kind})")
            if old_kind != kind:
                raise TfError(f"tf: edge {parent!r} -> {child!r} is both static and dynamic "
                              "(on /tf_static and /tf)")
            return parent, child
        up: str | None = parent
        while up is not None:
            if up == child:
                raise TfError(f"tf: transform {parent!r} -> {child!r} closes a loop "
                              f"({child!r} is already above {parent!r})")
            up = self._parent.get(up, (None, ""))[0]
        self._parent[child] = (parent, kind)
        return parent, child

    @classmethod
    def from_messages(cls, messages: Iterable[tuple[str, Any]],
                      tf_static_topic: str = TF_STATIC_TOPIC, tf_topic: str | None = TF_TOPIC,
                      hold_ns: int = DEFAULT_HOLD_NS) -> "TfTree":
        """A tree from ``(topic, record)`` pairs as :meth:`LogReader.messages` yields them:
        StaticTransform records on ``tf_static_topic`` are static edges, those on ``tf_topic``
        (None: no dynamic edges) samples of dynamic ones; anything else is passed over (other
        topics, a message the reader reported as undecodable)."""
        tree = cls(hold_ns)
        static: list[StaticTransform] = []
        dynamic: list[StaticTransform] = []
        for topic, rec in messages:
            if not isinstance(rec, StaticTransform):
                continue
            if topic == tf_static_topic:
                static.append(rec)
            elif tf_topic is not None and topic == tf_topic:
                dynamic.append(rec)
        tree.add_static(static)  # static first: a clash names the static edge as the first
        tree.add_dynamic(dynamic)
        return tree

    @classmethod
    def from_log(cls, reader: Any, tf_static_topic: str = TF_STATIC_TOPIC,
                 tf_topic: str | None = TF_TOPIC, hold_ns: int = DEFAULT_HOLD_NS) -> "TfTree":
        """A tree from a :class:`~da4ad.io.reader.LogReader` (or an iterable of ``(topic,
        record)`` pairs, as :meth:`from_messages`). Either topic may be absent from the log
        (then it adds nothing)."""
        if not hasattr(reader, "messages") or not hasattr(reader, "channels"):
            return cls.from_messages(reader, tf_static_topic, tf_topic, hold_ns)
        channels = reader.channels()
        topics = [t for t in (tf_static_topic, tf_topic) if t is not None and t in channels]
        messages = reader.messages(topics) if topics else iter(())
        return cls.from_messages(messages, tf_static_topic, tf_topic, hold_ns)

    # querying --------------------------------------------------------------------------------
    def frames(self) -> list[str]:
        """Every frame named by an edge, sorted."""
        return sorted(set(self._parent) | {p for p, _ in self._parent.values()})

    def parent(self, frame: str) -> str | None:
        """The frame's parent, None for a root or an unknown frame."""
        found = self._parent.get(_name(frame))
        return None if found is None else found[0]

    def is_static(self, target: str, source: str) -> bool:
        """True when the chain between the two frames has only static edges."""
        return not any(kind == "dynamic" for _, _, kind, _ in self._chain(target, source))

    def span(self, target: str, source: str) -> tuple[int, int] | None:
        """The stamps (ns) the chain's dynamic edges all cover (without the hold), None when the
        chain is static; (first, last) with first > last when they do not overlap."""
        spans = [self._dynamic[(p, c)].span for p, c, kind, _ in self._chain(target, source)
                 if kind == "dynamic"]
        if not spans:
            return None
        return max(s[0] for s in spans), min(s[1] for s in spans)

    def lookup(self, target: str, source: str, stamp_ns: int | None = None) -> np.ndarray:
        """T_target_source (4, 4): maps source coordinates into target, at ``stamp_ns`` (ns; only
        needed when the chain has a dynamic edge)."""
        stamps = None if stamp_ns is None else np.array([stamp_ns], np.int64)
        return self._compose(target, source, stamps)[0]

    def lookup_many(self, target: str, source: str, stamps_ns: np.ndarray) -> np.ndarray:
        """T_target_source (N, 4, 4) at each of ``stamps_ns`` (int ns), in one pass per edge."""
        stamps = np.atleast_1d(np.asarray(stamps_ns))
        if stamps.ndim != 1 or not np.issubdtype(stamps.dtype, np.integer):
            raise TfError(f"tf: lookup {target!r} <- {source!r}: stamps_ns must be a 1-D array "
                          f"of int ns, got {stamps.dtype} shape {stamps.shape}")
        return self._compose(target, source, stamps.astype(np.int64))

    def _compose(self, target: str, source: str, stamps: np.ndarray | None) -> np.ndarray:
        n = 1 if stamps is None else len(stamps)
        out = np.tile(np.eye(4), (n, 1, 1))
        for parent, child, kind, down in self._chain(target, source):
            if kind == "static":
                T = self._static[(parent, child)][None]
            else:
                if stamps is None:
                    raise TfError(f"tf: lookup {_name(target)!r} <- {_name(source)!r} needs a "
                                  f"stamp: {parent!r} -> {child!r} is a /tf (time-varying) edge")
                T = self._dynamic_at(parent, child, stamps)
            out = out @ (T if down else np.linalg.inv(T))
        return out

    def _dynamic_at(self, parent: str, child: str, stamps: np.ndarray) -> np.ndarray:
        edge = self._dynamic[(parent, child)]
        first, last = edge.span
        bad = (stamps < first - self.hold_ns) | (stamps > last + self.hold_ns)
        if bad.any():
            t = int(stamps[np.argmax(bad)])
            raise TfError(f"tf: no /tf transform {parent!r} -> {child!r} at {_s(t)}: its samples "
                          f"cover {_s(first)} .. {_s(last)} (held up to "
                          f"{self.hold_ns / NS_PER_S:g} s beyond)")
        return edge.at(stamps)

    def _chain(self, target: str, source: str) -> Iterator[tuple[str, str, str, bool]]:
        """The edges from target to source: (parent, child, kind, down), ``down`` when walked
        from parent to child (the edge's own direction, T_parent_child), else inverted."""
        target, source = _name(target), _name(source)
        known = set(self.frames())
        for frame in (target, source):
            if frame not in known:
                raise TfError(f"tf: no transform {target!r} <- {source!r}: frame {frame!r} is "
                              f"unknown (frames: {', '.join(sorted(known)) or 'none'})")
        neighbours: dict[str, list[tuple[str, bool]]] = {f: [] for f in known}
        for child, (parent, _kind) in self._parent.items():
            neighbours[parent].append((child, True))
            neighbours[child].append((parent, False))
        came: dict[str, tuple[str, bool] | None] = {target: None}
        queue = deque([target])
        while queue and source not in came:
            frame = queue.popleft()
            for nxt, down in neighbours[frame]:
                if nxt not in came:
                    came[nxt] = (frame, down)
                    queue.append(nxt)
        if source not in came:
            raise TfError(f"tf: no transform {target!r} <- {source!r}: the frames are not "
                          f"connected (frames: {', '.join(sorted(known))})")
        steps: list[tuple[str, str, str, bool]] = []
        frame = source
        while (prev := came[frame]) is not None:
            before, down = prev
            parent, child = (before, frame) if down else (frame, before)
            steps.append((parent, child, self._parent[child][1], down))
            frame = before
        return reversed(steps)
