"""The registrar's state: export to JSON, restore, and seeding with landmarks known only by their box."""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

import numpy as np

from engine.classes import CLASSES
from engine.errors import InputError
from engine.footprint import Footprint
from engine.observation import voxel_keys
from engine.registration.base import TrackLists
from engine.registration.landmark import Landmark, LandmarkState, Track, drawn_state

STATE_VERSION = 1


MIN_SIDE_M = 0.02
"""The thinnest side (and height) an operator's box may have."""


def drawn_box(footprint: Footprint, z_min: float, z_max: float) -> tuple[Footprint, float, float]:
    """An operator's box, checked (finite, its centre within 10 km of the origin, sides of 0.02 to 20 m, a height of
    at least 0.02 m with ``z_min < z_max`` within -5..10 m) and with ``length >= width`` (a box drawn the other way
    round is turned, not refused)."""
    fp = footprint
    values = (fp.cx, fp.cy, fp.length, fp.width, fp.yaw, z_min, z_max)
    if not all(math.isfinite(v) for v in values):
        raise InputError(f"a box needs finite numbers, got {values}")
    if abs(fp.cx) > 10_000 or abs(fp.cy) > 10_000:
        raise InputError(f"a box's centre must lie within 10 km of the map's origin, got ({fp.cx}, {fp.cy})")
    if not (MIN_SIDE_M <= fp.length <= 20.0 and MIN_SIDE_M <= fp.width <= 20.0):
        raise InputError(f"a box's sides must be {MIN_SIDE_M} to 20 m, got {fp.length} x {fp.width}")
    if not (z_min >= -5.0 and z_min + MIN_SIDE_M <= z_max <= 10.0):
        raise InputError(f"a box needs -5 <= z_min < z_max <= 10 m, {MIN_SIDE_M} m apart, got {z_min} .. {z_max}")
    turned = Footprint.from_cv(fp.cx, fp.cy, fp.length, fp.width, math.degrees(fp.yaw))
    return turned, float(z_min), float(z_max)


def _drawn(raw: Any, landmark_id: Any) -> tuple[Footprint, float, float] | None:
    if raw is None:
        return None
    try:
        cx, cy, length, width, yaw, z0, z1 = (float(v) for v in raw)
    except (TypeError, ValueError) as exc:
        raise InputError(f"landmark {landmark_id}: drawn box must be 7 numbers, got {raw!r}") from exc
    return drawn_box(Footprint(cx, cy, length, width, yaw), z0, z1)


class Persistence(TrackLists):
    """:meth:`export_state` / ``Registrar.from_state``, one landmark's record, and :meth:`seed`."""

    def landmark_record(self, landmark_id: int) -> dict[str, Any]:
        """One landmark's full state as :meth:`from_state` reads it, with numpy arrays (for a database)."""
        t = self._find(landmark_id, deleted=True)
        return {
            "id": t.landmark_id,
            "class_name": t.class_name,
            "state": t.state.value,
            "logodds": t.logodds,
            "n_observations": t.n_observations,
            "n_missed": t.n_missed,
            "first_seen_ns": t.first_seen_ns,
            "last_seen_ns": t.last_seen_ns,
            "score_sum": t.score_sum,
            "view_sum": t.view_sum.copy(),
            "points": t.points(),
            "weights": t.counts.copy(),
            "label": t.label,
            "pinned": t.pinned,
            "drawn": drawn_state(t.drawn),
        }

    def export_state(self) -> dict[str, Any]:
        """JSON-serialisable state: confirmed and retired landmarks with their fused points, id counter."""
        return {
            "version": STATE_VERSION,
            "next_landmark_id": self._next_landmark_id,
            "frame_index": self.frame_index,
            "landmarks": [t.to_state() for t in self._tracks if t.state is LandmarkState.CONFIRMED]
            + [t.to_state() for t in self._retired]
            + [t.to_state() for t in self._deleted],
        }

    def _restore_track(self, item: dict[str, Any]) -> None:
        pts = np.asarray(item["points"], dtype=np.float64).reshape(-1, 3)
        raw_weights = item.get("weights")
        weights = np.asarray(np.ones(len(pts)) if raw_weights is None else raw_weights, dtype=np.float64).reshape(-1)
        if len(pts) == 0 or len(weights) != len(pts) or not np.all(np.isfinite(pts)):
            raise InputError(f"landmark {item.get('id')}: needs finite points with one weight each")
        name = str(item["class_name"])
        if name not in CLASSES:
            raise InputError(f"landmark {item.get('id')}: unknown class {name!r}")
        track = Track(self._next_track_id, name, self.frame_index, int(item["first_seen_ns"]))
        self._next_track_id += 1
        track.landmark_id = int(item["id"])
        track.state = LandmarkState(item.get("state", "confirmed"))
        track.logodds = float(item.get("logodds", self.config.max_logodds))
        track.n_observations = int(item.get("n_observations", 1))
        track.n_missed = int(item.get("n_missed", 0))
        track.last_seen_ns = int(item.get("last_seen_ns", track.first_seen_ns))
        track.score_sum = float(item.get("score_sum", track.n_observations))
        track.view_sum = np.asarray(item.get("view_sum", (0.0, 0.0)), dtype=np.float64).reshape(2)
        track.min_width = self.config.policy(name).depth_prior_m
        label = item.get("label")
        if label is not None and label not in CLASSES:
            raise InputError(f"landmark {item.get('id')}: unknown label {label!r}")
        track.label = label
        track.pinned = bool(item.get("pinned", False))
        track.drawn = _drawn(item.get("drawn"), item.get("id"))
        keys = voxel_keys(pts, self.config.voxel_m)
        uniq, inverse = np.unique(keys, return_inverse=True)
        track.keys = uniq.astype(np.int64)
        track.counts = np.bincount(inverse, weights=weights, minlength=len(uniq)).astype(np.float64)
        track.sums = np.stack(
            [np.bincount(inverse, weights=pts[:, a] * weights, minlength=len(uniq)) for a in range(3)], axis=1
        )
        track.refit(full=True)
        self._list_for(track.state).append(track)

    def seed(self, landmarks: Iterable[Landmark]) -> None:
        """Add confirmed landmarks known only by their box (e.g. imported): their ids are kept."""
        for lm in landmarks:
            if any(t.landmark_id == lm.id for t in self._tracks + self._retired + self._deleted):
                raise InputError(f"landmark id {lm.id} already present")
            corners = lm.footprint.corners()
            pts = np.concatenate(
                [np.column_stack([corners, np.full(4, lm.z_min)]), np.column_stack([corners, np.full(4, lm.z_max)])]
            )
            self._restore_track(
                {
                    "id": lm.id,
                    "class_name": lm.class_name,
                    "state": "confirmed",
                    "logodds": self.config.max_logodds,
                    "n_observations": lm.n_observations,
                    "first_seen_ns": lm.first_seen_ns,
                    "last_seen_ns": lm.last_seen_ns,
                    "points": pts.tolist(),
                }
            )
            self._next_landmark_id = max(self._next_landmark_id, lm.id + 1)
