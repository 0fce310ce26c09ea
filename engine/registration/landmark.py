"""Landmarks (the product), their events, and the mutable track behind each one."""

from __future__ import annotations

import enum
import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from engine.footprint import Footprint
from engine.observation import Observation, group_by_key, voxel_keys

F64 = NDArray[np.float64]


class LandmarkState(enum.StrEnum):
    TENTATIVE = "tentative"
    """Seen, not yet consistently enough to be on the map (never persisted)."""
    CONFIRMED = "confirmed"
    RETIRED = "retired"
    """Was on the map; repeatedly not seen where it should have been."""
    DELETED = "deleted"
    """Removed by an operator: kept (with its points) so the same object is not registered again."""


class EventKind(enum.StrEnum):
    CREATED = "created"
    UPDATED = "updated"
    RETIRED = "retired"


@dataclass(frozen=True)
class Landmark:
    """An immutable snapshot of one registered object.

    ``id`` is stable and persistent for confirmed landmarks (1, 2, ...); a tentative track's
    snapshot carries ``id = -track_id``. ``footprint`` is the minimum-area rectangle of the fused
    points' x-y; ``z_min``/``z_max`` their height range (metres, map frame); ``centroid`` their mean.
    """

    id: int
    class_name: str
    state: LandmarkState
    footprint: Footprint
    z_min: float
    z_max: float
    centroid: tuple[float, float, float]
    confidence: float
    n_observations: int
    n_missed: int
    first_seen_ns: int
    last_seen_ns: int
    mean_score: float
    detected_class: str = ""
    """The class the detector sees it as (``class_name`` is the operator's label where one was given)."""
    verified: bool = False
    """Pinned by an operator: never retired by negative evidence."""
    drawn: bool = False
    """Its box is the one an operator drew (added or reshaped), not the fit to its points."""

    @property
    def height(self) -> float:
        return self.z_max - self.z_min

    @property
    def position(self) -> tuple[float, float, float]:
        """Footprint centre at mid-height: the object's centre, not its seen surface's mean."""
        return (self.footprint.cx, self.footprint.cy, (self.z_min + self.z_max) / 2)


@dataclass(frozen=True)
class LandmarkEvent:
    """A change to the map: ``kind`` of ``landmark`` (snapshot after the change) at ``stamp_ns``."""

    kind: EventKind
    landmark: Landmark
    stamp_ns: int
    frame_index: int
    reason: str = ""


CORE_FRACTION = 0.25
EXTENT_QUANTILE = 0.02


def _trimmed_range(values: NDArray[np.float64]) -> tuple[float, float]:
    """The ``EXTENT_QUANTILE`` and ``1 - EXTENT_QUANTILE`` order statistics (one partition)."""
    n = len(values)
    k = int(EXTENT_QUANTILE * (n - 1))
    part = np.partition(values, (k, n - 1 - k))
    return float(part[k]), float(part[n - 1 - k])


HULL_SAMPLE = 256


def _outline_sample(xy: NDArray[np.float64]) -> NDArray[np.float64]:
    """At most about ``HULL_SAMPLE`` of the stored points for rectangle fits.

    Voxel keys sort by (x, y, z), so a regular stride drops voxels stacked above one another first:
    the x-y outline, which is all a footprint fit sees, is almost untouched, at a fraction of the cost.
    """
    step = -(-len(xy) // HULL_SAMPLE)
    return xy[::step] if step > 1 else xy


def _robust_rect(xy: NDArray[np.float64]) -> Footprint:
    """Orientation of the minimum-area rectangle, extents from the 2 % / 98 % quantiles along it."""
    fp = Footprint.from_points_xy(_outline_sample(xy))
    c, s = math.cos(fp.yaw), math.sin(fp.yaw)
    d = xy - (fp.cx, fp.cy)
    along = d[:, 0] * c + d[:, 1] * s
    across = -d[:, 0] * s + d[:, 1] * c
    a0, a1 = _trimmed_range(along)
    b0, b1 = _trimmed_range(across)
    ma, mb = (a0 + a1) / 2, (b0 + b1) / 2
    cx, cy = fp.cx + ma * c - mb * s, fp.cy + ma * s + mb * c
    length, width = float(a1 - a0), float(b1 - b0)
    if width > length:
        return Footprint(float(cx), float(cy), width, length, fp.yaw + (math.pi / 2 if fp.yaw <= 0 else -math.pi / 2))
    return Footprint(float(cx), float(cy), length, width, fp.yaw)


def box_points(fp: Footprint, z_min: float, z_max: float) -> F64:
    """The 8 corners (8, 3) of a footprint's box from ``z_min`` to ``z_max``."""
    c = fp.corners()
    return np.concatenate([np.column_stack([c, np.full(4, z_min)]), np.column_stack([c, np.full(4, z_max)])])


def drawn_state(drawn: tuple[Footprint, float, float] | None) -> list[float] | None:
    """An operator's box as stored: [cx, cy, length, width, yaw, z_min, z_max] (None: not drawn)."""
    if drawn is None:
        return None
    fp, z0, z1 = drawn
    return [float(v) for v in (fp.cx, fp.cy, fp.length, fp.width, fp.yaw, z0, z1)]


class Track:
    """Mutable registration state of one tentative or confirmed object (internal to the registrar)."""

    __slots__ = (
        "centroid",
        "class_name",
        "counts",
        "drawn",
        "first_seen_ns",
        "footprint",
        "gate_fp",
        "held",
        "hits",
        "keys",
        "label",
        "landmark_id",
        "last_global",
        "last_hit",
        "last_seen_ns",
        "last_weak",
        "logodds",
        "min_width",
        "n_missed",
        "n_observations",
        "pinned",
        "score_sum",
        "spread",
        "state",
        "sums",
        "track_id",
        "view_first",
        "view_sum",
        "z_max",
        "z_min",
    )  # fmt: skip

    def __init__(self, track_id: int, class_name: str, frame_index: int, stamp_ns: int) -> None:
        self.track_id = track_id
        self.landmark_id = 0
        self.class_name = class_name
        self.state = LandmarkState.TENTATIVE
        self.hits: deque[tuple[str, int]] = deque(maxlen=64)
        """(source, that source's frame number) of the frames an observation matched this track in."""
        self.last_hit: dict[str, int] = {}
        """Per source (robot, camera): the last of its frames an observation matched this track in."""
        self.last_weak: dict[str, int] = {}
        """Per source: the last of its frames a weak detection lay on this tentative track
        (``ClassPolicy.confirm_total``)."""
        self.last_global = frame_index
        """The registrar's frame count (all sources) when this track was last hit or weakly seen."""
        self.keys: NDArray[np.int64] = np.zeros(0, np.int64)
        self.sums: NDArray[np.float64] = np.zeros((0, 3))
        self.counts: NDArray[np.float64] = np.zeros(0)
        self.footprint = Footprint(0.0, 0.0, 0.0, 0.0, 0.0)
        self.centroid = np.zeros(3)
        self.z_min = self.z_max = 0.0
        self.logodds = 0.0
        self.n_observations = 0
        self.n_missed = 0
        self.first_seen_ns = stamp_ns
        self.last_seen_ns = stamp_ns
        self.score_sum = 0.0
        self.view_sum = np.zeros(2)
        self.min_width = 0.0
        self.gate_fp = self.footprint
        self.label: str | None = None
        self.pinned = False
        self.held = False
        """The confirmation rule (N of M) was met, but a 3D rule held the track back: it lives longer, to be seen
        from another standpoint or in full (``Registrar`` keeps it ``HELD_WINDOWS`` windows)."""
        self.drawn: tuple[Footprint, float, float] | None = None
        """The box an operator drew (footprint, z_min, z_max): it is the landmark's geometry until redrawn, whatever
        the fused points say; the points still grow with new sightings, for association."""
        self.view_first: tuple[float, float, float, float] | None = None
        """The first observation's camera x, y and unit direction to the object (for ``spread``)."""
        self.spread = (0.0, 1.0)
        """(Farthest camera distance from the first one, metres; least cosine between a direction and the first)."""

    def note_viewpoint(self, obs: Observation) -> None:
        """Widen ``spread`` with this observation's standpoint; one without a camera counts as any standpoint."""
        if obs.camera_xy is None:
            self.spread = (math.inf, -1.0)
            return
        (x, y), (dx, dy) = obs.camera_xy, obs.view_dir_xy
        if self.view_first is None:
            self.view_first = (x, y, dx, dy)
            return
        x0, y0, dx0, dy0 = self.view_first
        far, cos = self.spread
        self.spread = (max(far, math.hypot(x - x0, y - y0)), min(cos, dx * dx0 + dy * dy0))

    def hits_in_window(self, clocks: Mapping[str, int], window: int) -> int:
        """Hits within the last ``window`` frames of the source that made each (``clocks``: each source's frame
        count): a robot's frames never count against a track that only another robot saw."""
        return sum(1 for s, f in self.hits if f > clocks.get(s, 0) - window)

    def idle(self, clocks: Mapping[str, int]) -> int:
        """Frames since this track was last hit or weakly seen, in the frames of the source that saw it most
        recently in its own count (the fewest over the sources that saw it)."""
        seen = self.last_hit.keys() | self.last_weak.keys()
        if not seen:
            return 0
        return min(clocks.get(s, 0) - max(self.last_hit.get(s, -1), self.last_weak.get(s, -1)) for s in seen)

    def add_observation(self, obs: Observation, voxel_m: float, max_points: int) -> None:
        """Fuse an observation's voxels, each with the observation's weight."""
        if obs.voxel_keys is not None and obs.voxel_m == voxel_m:
            w = obs.weight
            self._merge(
                obs.voxel_keys, obs.points_map.astype(np.float64) * w, np.full(len(obs.voxel_keys), w), max_points
            )
        else:
            self.add_points(obs.points_map, obs.weight, voxel_m, max_points)

    def add_points(self, points: NDArray[Any], weight: float, voxel_m: float, max_points: int) -> None:
        """Accumulate points (N, 3) into the voxel store with ``weight`` each, then refit geometry.

        ``keys`` stays sorted and unique: new voxels are merged in after one searchsorted, so the
        cost is the new points' sort plus a linear merge, not a re-sort of everything stored.
        """
        P = np.asarray(points, dtype=np.float64)
        new_keys, new_sums, new_counts = group_by_key(voxel_keys(P, voxel_m), P)
        self._merge(new_keys, new_sums * weight, new_counts * weight, max_points)

    def _merge(
        self,
        new_keys: NDArray[np.int64],
        new_sums: NDArray[np.float64],
        new_counts: NDArray[np.float64],
        max_points: int,
    ) -> None:
        """Merge sorted unique voxels (keys, weighted sums (n, 3), weights) into the store, refit."""
        K = len(self.keys)
        if K:
            pos = np.searchsorted(self.keys, new_keys)
            hit = pos < K
            hit[hit] = self.keys[pos[hit]] == new_keys[hit]
            self.counts[pos[hit]] += new_counts[hit]
            self.sums[pos[hit]] += new_sums[hit]
            miss = ~hit
            m = int(np.count_nonzero(miss))
            if m:
                # Merge the sorted misses into the sorted store in one pass.
                dest = pos[miss] + np.arange(m)
                old = np.ones(K + m, bool)
                old[dest] = False
                keys = np.empty(K + m, np.int64)
                counts = np.empty(K + m)
                sums = np.empty((K + m, 3))
                keys[old], keys[dest] = self.keys, new_keys[miss]
                counts[old], counts[dest] = self.counts, new_counts[miss]
                sums[old], sums[dest] = self.sums, new_sums[miss]
                self.keys, self.counts, self.sums = keys, counts, sums
        else:
            self.keys, self.counts, self.sums = new_keys, new_counts, new_sums
        if len(self.keys) > max_points:
            keep = np.sort(np.argpartition(-self.counts, max_points)[:max_points])
            self.keys, self.sums, self.counts = self.keys[keep], self.sums[keep], self.counts[keep]
        self.refit()

    def points(self) -> F64:
        """The fused points (K, 3): one weighted mean per voxel."""
        out: F64 = self.sums / self.counts[:, None]
        return out

    def refit(self, full: bool = False) -> None:
        """Footprint, centroid and height range from the fused voxels, robust to their fringe.

        Many views with pose and depth noise smear an object's surface; the extremes of all points
        grow with the number of views. So the rectangle is fitted to the well-supported voxels
        (weight >= ``CORE_FRACTION`` of the 90th percentile) and its extents are the
        ``EXTENT_QUANTILE`` quantiles of their projections, not the extremes.
        """
        pts = self.points()
        w = self.counts
        self.centroid = (self.sums.sum(axis=0) / w.sum()).astype(np.float64)
        # Association keeps the full extent: a door seen piecewise must still meet its pieces.
        self.gate_fp = self.completed(Footprint.from_points_xy(_outline_sample(pts[:, :2])))
        if self.drawn is not None:
            self.footprint, self.z_min, self.z_max = self.drawn
            self.centroid = np.array([self.footprint.cx, self.footprint.cy, (self.z_min + self.z_max) / 2])
            return
        # The robust fit settles after a few views; refreshing it on every 4th one keeps the
        # per-frame cost flat (``full`` forces it: restore, merge).
        if not (full or self.n_observations <= 8 or self.n_observations % 4 == 0):
            return
        if len(pts) >= 16:
            k = int(0.9 * (len(w) - 1))
            core = w >= CORE_FRACTION * float(np.partition(w, k)[k])
            if int(np.count_nonzero(core)) >= 8:
                pts = pts[core]
        if len(pts) >= 16:
            fp = _robust_rect(pts[:, :2])
            self.z_min, self.z_max = _trimmed_range(pts[:, 2])
        else:
            fp = Footprint.from_points_xy(pts[:, :2])
            self.z_min, self.z_max = float(pts[:, 2].min()), float(pts[:, 2].max())
        # Mask erosion pulls points in from the silhouette, pose and depth noise push them out; on
        # simulated patrols the two roughly cancel for small objects (an explicit erosion correction
        # measured worse: median IoU 0.557 against 0.593), so the fit is left as it is.
        self.footprint = self.completed(fp)

    def completed(self, fp: Footprint) -> Footprint:
        """``fp`` widened to ``min_width`` on the far side from the mean viewing direction."""
        if fp.width >= self.min_width:
            return fp
        ax, ay = -math.sin(fp.yaw), math.cos(fp.yaw)  # the short axis
        along = float(self.view_sum[0] * ax + self.view_sum[1] * ay)
        n = float(np.hypot(*self.view_sum))
        shift = (self.min_width - fp.width) / 2 * (along / n if n > 1e-9 else 0.0)
        return Footprint(fp.cx + ax * shift, fp.cy + ay * shift, max(fp.length, self.min_width), self.min_width, fp.yaw)

    def observe(
        self, obs: Observation, source: str, frame_index: int, global_frame: int, cfg_hit: float, cfg_max: float
    ) -> None:
        """``frame_index``: ``source``'s own frame count; ``global_frame``: the registrar's (all sources)."""
        self.hits.append((source, frame_index))
        self.last_hit[source] = frame_index
        self.last_global = global_frame
        self.n_observations += 1
        self.n_missed = 0
        self.score_sum += obs.score
        self.last_seen_ns = max(self.last_seen_ns, obs.stamp_ns)
        self.first_seen_ns = min(self.first_seen_ns, obs.stamp_ns)
        self.logodds = min(self.logodds + cfg_hit * obs.weight, cfg_max)
        self.view_sum += obs.view_dir_xy

    @property
    def confidence(self) -> float:
        return 1.0 / (1.0 + math.exp(-self.logodds))

    def snapshot(self) -> Landmark:
        c = self.centroid
        return Landmark(
            id=self.landmark_id if self.state is not LandmarkState.TENTATIVE else -self.track_id,
            class_name=self.label or self.class_name,
            state=self.state,
            footprint=self.footprint,
            z_min=self.z_min,
            z_max=self.z_max,
            centroid=(float(c[0]), float(c[1]), float(c[2])),
            confidence=self.confidence,
            n_observations=self.n_observations,
            n_missed=self.n_missed,
            first_seen_ns=self.first_seen_ns,
            last_seen_ns=self.last_seen_ns,
            mean_score=self.score_sum / max(self.n_observations, 1),
            detected_class=self.class_name,
            verified=self.pinned,
            drawn=self.drawn is not None,
        )

    def visibility_samples(self) -> F64:
        """Points (7, 3) the camera should see if the object is there: centre and inner corners."""
        fp = self.footprint
        inner = (fp.corners() - fp.centre) * 0.6 + fp.centre
        zm = (self.z_min + self.z_max) / 2
        h = self.z_max - self.z_min
        pts = [[fp.cx, fp.cy, zm], [fp.cx, fp.cy, self.z_min + 0.25 * h], [fp.cx, fp.cy, self.z_max - 0.25 * h]]
        pts += [[x, y, zm] for x, y in inner]
        return np.asarray(pts)

    def to_state(self) -> dict[str, Any]:
        return {
            "id": self.landmark_id,
            "class_name": self.class_name,
            "state": self.state.value,
            "logodds": self.logodds,
            "n_observations": self.n_observations,
            "n_missed": self.n_missed,
            "first_seen_ns": self.first_seen_ns,
            "last_seen_ns": self.last_seen_ns,
            "score_sum": self.score_sum,
            "view_sum": self.view_sum.round(4).tolist(),
            "points": self.points().round(4).tolist(),
            "weights": self.counts.round(4).tolist(),
            "label": self.label,
            "pinned": self.pinned,
            "drawn": drawn_state(self.drawn),
        }
