"""A time-stamped graph of named frames that answers ``T_target_source`` at a stamp.

Like tf2: each frame has at most one parent and no frame is its own ancestor (an edge that would
close a cycle is refused); an edge is static (valid at every time) or a sorted series of stamped
samples, interpolated (lerp + slerp) between neighbours and never extrapolated.
Lookups at the image's stamp are the point: a pose from "the latest transform" is wrong by the
robot's motion during the transport delay.
"""

from __future__ import annotations

import bisect
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from engine.errors import ExtrapolationError, FramesNotConnectedError, InputError
from engine.stamps import to_seconds
from engine.transforms import F64, as_transform, compose, interpolate_transform, invert_transform


@dataclass
class _Edge:
    parent: str
    static: bool
    stamps: list[int] = field(default_factory=list)
    transforms: list[F64] = field(default_factory=list)

    def at(self, child: str, stamp_ns: int) -> F64:
        if self.static:
            return self.transforms[0]
        stamps = self.stamps
        i = bisect.bisect_left(stamps, stamp_ns)
        if i < len(stamps) and stamps[i] == stamp_ns:
            return self.transforms[i]
        if i == 0 or i == len(stamps):
            raise ExtrapolationError(
                f"transform {self.parent} -> {child} at t={to_seconds(stamp_ns):.9f} s is outside the "
                f"buffered window [{to_seconds(stamps[0]):.9f}, {to_seconds(stamps[-1]):.9f}] s "
                f"({len(stamps)} samples)"
            )
        t0, t1 = stamps[i - 1], stamps[i]
        return interpolate_transform(self.transforms[i - 1], self.transforms[i], (stamp_ns - t0) / (t1 - t0))


class TransformBuffer:
    """Stamped transforms between named frames, looked up by interpolation.

    ``cache_ns`` bounds memory: samples older than the newest sample of that edge minus
    ``cache_ns`` are dropped (default 10 s, like tf2).
    """

    def __init__(self, cache_ns: int = 10_000_000_000) -> None:
        if cache_ns <= 0:
            raise InputError(f"cache_ns must be positive, got {cache_ns}")
        self.cache_ns = cache_ns
        self._edges: dict[str, _Edge] = {}

    def _parent_of(self, frame: str, batch: Mapping[str, str]) -> str | None:
        if frame in batch:
            return batch[frame]
        edge = self._edges.get(frame)
        return edge.parent if edge is not None else None

    def _check(self, parent: str, child: str, static: bool, batch: Mapping[str, str]) -> None:
        """Raise InputError if the edge ``parent -> child`` cannot join the graph (with the edges of
        ``batch``, child -> parent, added before it): a second parent, a static/dynamic mix, or a cycle."""
        if not parent or not child or parent == child:
            raise InputError(f"edge needs two different non-empty frame names, got {parent!r} -> {child!r}")
        known = self._parent_of(child, batch)
        if known is not None and known != parent:
            raise InputError(f"frame {child!r} already has parent {known!r}; refusing second parent {parent!r}")
        edge = self._edges.get(child)
        if edge is not None and edge.static != static:
            kind = "static" if edge.static else "dynamic"
            raise InputError(
                f"edge {parent} -> {child} is {kind}; cannot add a {'static' if static else 'dynamic'} sample"
            )
        if known is not None:
            return  # a new sample of an edge the graph has: its shape does not change
        frame: str | None = parent
        seen = set()
        while frame is not None and frame not in seen:
            if frame == child:
                raise InputError(
                    f"edge {parent} -> {child} would close a cycle: {child!r} is already an ancestor of {parent!r}"
                )
            seen.add(frame)
            frame = self._parent_of(frame, batch)

    def add(self, parent: str, child: str, stamp_ns: int, T_parent_child: ArrayLike, static: bool = False) -> None:
        """Add the transform ``T_parent_child`` valid at ``stamp_ns`` (or always, if ``static``).

        An edge that gives ``child`` a second parent, mixes static and dynamic samples, or would make a
        frame its own ancestor raises InputError and leaves the buffer as it was."""
        self._check(parent, child, static, {})
        T = as_transform(T_parent_child, f"T_{parent}_{child}")
        self._insert(parent, child, stamp_ns, T, static)

    def add_all(self, edges: Iterable[tuple[str, str, int, ArrayLike]]) -> None:
        """Add dynamic edges ``(parent, child, stamp_ns, T_parent_child)`` all or none: if one cannot be
        added (as :meth:`add` would refuse it, given the edges before it too), InputError is raised and
        the buffer is left as it was."""
        batch: dict[str, str] = {}
        checked = []
        for parent, child, stamp_ns, T_parent_child in edges:
            self._check(parent, child, False, batch)
            checked.append((parent, child, stamp_ns, as_transform(T_parent_child, f"T_{parent}_{child}")))
            batch[child] = parent
        for parent, child, stamp_ns, T in checked:
            self._insert(parent, child, stamp_ns, T, False)

    def _insert(self, parent: str, child: str, stamp_ns: int, T: F64, static: bool) -> None:
        edge = self._edges.get(child)
        if edge is None:
            edge = self._edges[child] = _Edge(parent=parent, static=static)
        if static:
            edge.stamps = [stamp_ns]
            edge.transforms = [T]
            return
        i = bisect.bisect_left(edge.stamps, stamp_ns)
        if i < len(edge.stamps) and edge.stamps[i] == stamp_ns:
            edge.transforms[i] = T
        else:
            edge.stamps.insert(i, stamp_ns)
            edge.transforms.insert(i, T)
        horizon = edge.stamps[-1] - self.cache_ns
        drop = bisect.bisect_left(edge.stamps, horizon)
        if drop > 0:
            del edge.stamps[:drop]
            del edge.transforms[:drop]

    @property
    def frames(self) -> list[str]:
        """Every frame named by an edge, sorted."""
        names = set(self._edges)
        names.update(e.parent for e in self._edges.values())
        return sorted(names)

    def _chain(self, frame: str) -> list[str]:
        chain = [frame]
        while chain[-1] in self._edges:
            chain.append(self._edges[chain[-1]].parent)
            if len(chain) > 1000:
                raise InputError(f"transform graph has a cycle through {frame!r}")
        return chain

    def lookup(self, target: str, source: str, stamp_ns: int) -> F64:
        """``T_target_source`` at ``stamp_ns``, interpolated on every dynamic edge of the chain."""
        known = self.frames
        for name in (target, source):
            if name not in known:
                raise FramesNotConnectedError(f"frame {name!r} is unknown; known frames: {known}")
        if target == source:
            return np.eye(4)
        up_source = self._chain(source)
        up_target = self._chain(target)
        common = next((f for f in up_source if f in set(up_target)), None)
        if common is None:
            raise FramesNotConnectedError(
                f"frames {target!r} and {source!r} are not connected: {target!r} has root {up_target[-1]!r}, "
                f"{source!r} has root {up_source[-1]!r}; known frames: {known}"
            )
        T_common_source = self._to_ancestor(up_source, common, stamp_ns)
        T_common_target = self._to_ancestor(up_target, common, stamp_ns)
        return compose(invert_transform(T_common_target), T_common_source)

    def _to_ancestor(self, chain: list[str], ancestor: str, stamp_ns: int) -> F64:
        T = np.eye(4)
        for frame in chain:
            if frame == ancestor:
                return T
            T = compose(self._edges[frame].at(frame, stamp_ns), T)
        return T

    def can_transform(self, target: str, source: str, stamp_ns: int) -> bool:
        """Whether :meth:`lookup` would succeed."""
        try:
            self.lookup(target, source, stamp_ns)
        except (FramesNotConnectedError, ExtrapolationError):
            return False
        return True
