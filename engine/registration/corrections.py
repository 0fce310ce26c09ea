"""Operator corrections: relabel, verify, delete, merge, split, add and reshape; the registrar respects them
afterwards."""

from __future__ import annotations

import math

import numpy as np

from engine.classes import CLASSES
from engine.errors import InputError
from engine.footprint import Footprint
from engine.registration.base import TrackLists
from engine.registration.landmark import EventKind, LandmarkEvent, LandmarkState, Track, box_points
from engine.registration.persistence import MIN_SIDE_M, drawn_box


class Corrections(TrackLists):
    """What an operator may tell the registrar about its landmarks."""

    def relabel(self, landmark_id: int, class_name: str, stamp_ns: int = 0) -> LandmarkEvent:
        """The operator says what it is. Association keeps using the detector's class (the detector
        will go on calling it that), the map shows the label."""
        if class_name not in CLASSES:
            raise InputError(f"unknown class {class_name!r}; known classes: {', '.join(CLASSES)}")
        track = self._find(landmark_id)
        track.label = None if class_name == track.class_name else class_name
        return LandmarkEvent(EventKind.UPDATED, self._snapshot(track), stamp_ns, self.frame_index, "relabelled")

    def verify(self, landmark_id: int, verified: bool = True, stamp_ns: int = 0) -> LandmarkEvent:
        """Pin (or unpin) a landmark: pinned ones are never retired by negative evidence. Verifying
        a retired landmark puts it back on the map."""
        track = self._find(landmark_id)
        track.pinned = verified
        if verified and track.state is LandmarkState.RETIRED:
            self._retired.remove(track)
            track.state = LandmarkState.CONFIRMED
            track.logodds = self.config.max_logodds
            track.n_missed = 0
            self._tracks.append(track)
        return LandmarkEvent(EventKind.UPDATED, self._snapshot(track), stamp_ns, self.frame_index, "verified")

    def delete(self, landmark_id: int, stamp_ns: int = 0) -> LandmarkEvent:
        """Remove a landmark (a false positive). Its points stay, so re-detections of the same object
        are absorbed instead of registered again."""
        track = self._find(landmark_id)
        self._list_for(track.state).remove(track)
        track.state = LandmarkState.DELETED
        self._deleted.append(track)
        return LandmarkEvent(EventKind.RETIRED, self._snapshot(track), stamp_ns, self.frame_index, "deleted")

    def merge(self, keep_id: int, other_id: int, stamp_ns: int = 0) -> list[LandmarkEvent]:
        """Two landmarks are one object: ``other`` is fused into ``keep`` and leaves the map."""
        if keep_id == other_id:
            raise InputError(f"cannot merge landmark {keep_id} with itself")
        keep, other = self._find(keep_id), self._find(other_id)
        cfg = self.config
        keep.add_points(other.points(), float(other.counts.mean()), cfg.voxel_m, cfg.max_points)
        keep.n_observations += other.n_observations
        keep.score_sum += other.score_sum
        keep.first_seen_ns = min(keep.first_seen_ns, other.first_seen_ns)
        keep.last_seen_ns = max(keep.last_seen_ns, other.last_seen_ns)
        keep.view_sum += other.view_sum
        if keep.drawn is None and other.drawn is not None:  # the operator's box stands for the object
            keep.drawn = other.drawn
        keep.refit(full=True)
        self._list_for(other.state).remove(other)
        other.state = LandmarkState.RETIRED
        self._retired.append(other)
        self.stats["merged"] += 1
        return [
            LandmarkEvent(EventKind.UPDATED, self._snapshot(keep), stamp_ns, self.frame_index, f"merged:{other_id}"),
            LandmarkEvent(
                EventKind.RETIRED, self._snapshot(other), stamp_ns, self.frame_index, f"merged_into:{keep_id}"
            ),
        ]

    def split(self, landmark_id: int, stamp_ns: int = 0) -> list[LandmarkEvent]:
        """One landmark is two objects side by side: its points are split in two along the footprint's
        long axis (two-means on the projection); both halves become landmarks with new ids."""
        track = self._find(landmark_id)
        pts, w = track.points(), track.counts
        fp = track.footprint
        axis = np.array([math.cos(fp.yaw), math.sin(fp.yaw)])
        proj = pts[:, :2] @ axis
        lo, hi = float(np.quantile(proj, 0.25)), float(np.quantile(proj, 0.75))
        for _ in range(20):
            side = np.abs(proj - lo) > np.abs(proj - hi)
            if side.all() or not side.any():
                break
            lo, hi = float(proj[~side].mean()), float(proj[side].mean())
        if int(side.sum()) < 4 or int((~side).sum()) < 4:
            raise InputError(f"landmark {landmark_id} has too few points ({len(pts)}) to split")
        events: list[LandmarkEvent] = []
        halves = (
            _split_box(track.drawn, (lo + hi) / 2 - float(np.array([fp.cx, fp.cy]) @ axis)) if track.drawn else None
        )
        for k, part in enumerate((~side, side)):
            new = Track(self._next_track_id, track.class_name, self.frame_index, track.first_seen_ns)
            self._next_track_id += 1
            new.label, new.pinned = track.label, track.pinned
            new.min_width = track.min_width
            new.state = LandmarkState.CONFIRMED
            new.landmark_id = self._next_landmark_id
            self._next_landmark_id += 1
            new.logodds = track.logodds
            new.n_observations = track.n_observations
            new.score_sum = track.score_sum
            new.last_seen_ns = track.last_seen_ns
            new.view_sum = track.view_sum.copy()
            # The voxel store is sorted by key, so any subset of it still is.
            new.keys, new.sums, new.counts = track.keys[part].copy(), track.sums[part].copy(), w[part].copy()
            new.drawn = halves[k] if halves is not None else None
            new.refit(full=True)
            self._tracks.append(new)
            events.append(LandmarkEvent(EventKind.CREATED, self._snapshot(new), stamp_ns, self.frame_index, "split"))
        self._list_for(track.state).remove(track)
        track.state = LandmarkState.RETIRED
        self._retired.append(track)
        events.append(LandmarkEvent(EventKind.RETIRED, self._snapshot(track), stamp_ns, self.frame_index, "split"))
        return events

    def add(
        self, class_name: str, footprint: Footprint, z_min: float, z_max: float, stamp_ns: int = 0
    ) -> LandmarkEvent:
        """The operator adds an object the detector missed, as a box: a verified landmark (new id) whose geometry
        is the box as drawn. Sightings of the object later join it (association sees the box), none retires it."""
        if class_name not in CLASSES:
            raise InputError(f"unknown class {class_name!r}; known classes: {', '.join(CLASSES)}")
        box = drawn_box(footprint, z_min, z_max)
        cfg = self.config
        track = Track(self._next_track_id, class_name, self.frame_index, stamp_ns)
        self._next_track_id += 1
        track.state = LandmarkState.CONFIRMED
        track.landmark_id = self._next_landmark_id
        self._next_landmark_id += 1
        track.logodds = cfg.max_logodds
        track.pinned = True
        track.min_width = cfg.policy(class_name).depth_prior_m
        track.drawn = box
        track.add_points(box_points(*box), 1.0, cfg.voxel_m, cfg.max_points)
        self._tracks.append(track)
        return LandmarkEvent(EventKind.CREATED, self._snapshot(track), stamp_ns, self.frame_index, "added")

    def reshape(
        self, landmark_id: int, footprint: Footprint, z_min: float, z_max: float, stamp_ns: int = 0
    ) -> LandmarkEvent:
        """The operator moves or resizes a landmark's box: the box stands as drawn from now on, and the landmark is
        verified (the operator has looked at it; no automatic rule retires or merges it away). Its fused points
        outside the new box (with a margin of two voxels) are dropped, so association follows the object to where
        the operator says it is."""
        track = self._find(landmark_id)
        box = drawn_box(footprint, z_min, z_max)
        cfg = self.config
        fp, z0, z1 = box
        margin = 2 * cfg.voxel_m
        grown = Footprint(fp.cx, fp.cy, fp.length + 2 * margin, fp.width + 2 * margin, fp.yaw)
        pts = track.points()
        keep = grown.contains(pts[:, :2]) & (pts[:, 2] >= z0 - margin) & (pts[:, 2] <= z1 + margin)
        track.keys, track.sums, track.counts = track.keys[keep], track.sums[keep], track.counts[keep]
        track.drawn = box
        track.add_points(box_points(*box), 1.0, cfg.voxel_m, cfg.max_points)
        self.verify(landmark_id)  # pinned, and back on the map if it had been retired
        return LandmarkEvent(EventKind.UPDATED, self._snapshot(track), stamp_ns, self.frame_index, "reshaped")


def _split_box(
    drawn: tuple[Footprint, float, float], at: float
) -> tuple[tuple[Footprint, float, float], tuple[Footprint, float, float]]:
    """An operator's box cut across its long axis ``at`` metres from its centre (each half keeps at least the
    thinnest side a box may have): the near half first (the side ``split`` lists first: its points project below
    the cut). Both halves are checked as drawn boxes, so a box too short to cut raises before anything changes."""
    fp, z0, z1 = drawn
    half = fp.length / 2
    if fp.length < 2 * MIN_SIDE_M + 2e-6:
        raise InputError(f"a box {fp.length:.3f} m long is too short to split")
    margin = MIN_SIDE_M + 1e-6
    cut = min(max(at, -half + margin), half - margin)
    c, s = math.cos(fp.yaw), math.sin(fp.yaw)
    parts = []
    for a, b in ((-half, cut), (cut, half)):
        mid = (a + b) / 2
        box = Footprint(fp.cx + c * mid, fp.cy + s * mid, b - a, fp.width, fp.yaw)
        parts.append(drawn_box(box, z0, z1))
    return parts[0], parts[1]
