"""The continuous-frame dynamic constraint: per-frame observations in, unique landmarks out.

Per frame:
1. associate the frame's observations one-to-one (Hungarian) with live tracks of their class,
   gated by distance to the track's footprint and by the fused footprint's plausible size;
2. matched tracks fuse the observation's points; a tentative track matched in N of the last M
   frames is confirmed (or joins the landmark it duplicates); unmatched observations start tracks;
3. tentative tracks unmatched for M frames expire (a one-frame false positive never reaches the map);
4. negative evidence: a confirmed landmark in view, unoccluded and in range, but not matched, loses
   confidence and is retired below a threshold.
Every change to a confirmed landmark is returned as a :class:`LandmarkEvent`.

Several robots may map one building at once (``step(source=...)``): the N of M frames and the M frames of
expiry are counted in the frames of the source (robot, camera) that saw the track, never in the map's frames
from every robot, and negative evidence comes only from a view that could contain the landmark. Association
is shared, so two robots seeing one object make one landmark.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from engine.camera import CameraIntrinsics
from engine.classes import CLASSES
from engine.errors import InputError
from engine.footprint import MIN_SIDE_FOR_OVERLAP_M, Footprint
from engine.observation import Observation, WeakDetection
from engine.registration.config import APART_FRAMES, ClassPolicy, RegistrarConfig
from engine.registration.corrections import Corrections
from engine.registration.doorways import Doorways
from engine.registration.landmark import EventKind, Landmark, LandmarkEvent, LandmarkState, Track
from engine.registration.persistence import STATE_VERSION, Persistence
from engine.transforms import F64, as_transform, invert_transform

_GATED = 1e6
HELD_WINDOWS = 4
"""A tentative track that met its confirmation rule but was held back by a 3D rule (``Registrar._plausible``)
expires only after this many of its class's windows without a sighting: a robot needs a few seconds to see an
object from a second standpoint, and a track that expired would start again from one."""
STALE_WINDOWS = 4
"""A tentative track not hit in ``STALE_WINDOWS * confirm_window`` frames per source streaming (all sources
counted) expires even if the source that saw it went silent."""


@dataclass(frozen=True, eq=False)
class View:
    """What the camera saw in this frame, for negative evidence: ``depth_m`` float32 (H, W)."""

    intrinsics: CameraIntrinsics
    T_map_camera: F64
    depth_m: NDArray[np.float32] | None = None


def _distance_to_rect(px: float, py: float, fp: Footprint) -> float:
    c, s = math.cos(fp.yaw), math.sin(fp.yaw)
    dx, dy = px - fp.cx, py - fp.cy
    along = abs(dx * c + dy * s) - max(fp.length, MIN_SIDE_FOR_OVERLAP_M) / 2
    across = abs(-dx * s + dy * c) - max(fp.width, MIN_SIDE_FOR_OVERLAP_M) / 2
    return math.hypot(max(along, 0.0), max(across, 0.0))


def _gate_distance(obs: Observation, track: Track) -> float:
    """How far an observation is from a track for association: its centroid from the track's gate footprint, or
    the track's centroid from its footprint, whichever is nearer."""
    return min(
        _distance_to_rect(float(obs.centroid[0]), float(obs.centroid[1]), track.gate_fp),
        _distance_to_rect(float(track.centroid[0]), float(track.centroid[1]), obs.footprint),
    )


def _may_reach(w: WeakDetection, track: Track, gate: float) -> bool:
    """Whether a weak detection's observation can lie within ``gate`` of ``track`` (:func:`_gate_distance`), from
    its bounding disc (centre c, radius r) alone. Its centroid lies in the disc, so it is no nearer the track's gate
    footprint than the disc's centre less r. Its footprint (the minimum-area rectangle of points in the disc,
    widened to ``MIN_SIDE_FOR_OVERLAP_M``) reaches at most the disc's diameter plus that side beyond the disc, so
    the track's centroid must be within ``gate + 3 r`` and that side of the centre. False means no match."""
    (cx, cy), r = w.centre_xy, w.radius_m
    slack = 1e-3
    if _distance_to_rect(cx, cy, track.gate_fp) <= gate + r + slack:
        return True
    tc = track.centroid
    return math.hypot(float(tc[0]) - cx, float(tc[1]) - cy) <= gate + 3 * r + MIN_SIDE_FOR_OVERLAP_M + slack


def _extracted(obs: Observation | WeakDetection) -> Observation:
    """The observation behind a weak sighting that matched a track (so its extraction succeeded)."""
    if isinstance(obs, WeakDetection):
        real = obs.observation()
        assert real is not None  # a WeakDetection matches no track unless it was extracted
        return real
    return obs


def _close(a: Footprint, b: Footprint, tol_m: float = 0.05) -> bool:
    """The same footprint for a doorway lookup: centre, length and width within ``tol_m``, yaw within 3 degrees."""
    dyaw = abs(a.yaw - b.yaw) % math.pi
    return (
        math.hypot(a.cx - b.cx, a.cy - b.cy) <= tol_m
        and abs(a.length - b.length) <= tol_m
        and abs(a.width - b.width) <= tol_m
        and min(dyaw, math.pi - dyaw) <= math.radians(3.0)
    )


def _rect_gap(a: Footprint, b: Footprint) -> float:
    """The shortest distance between two footprints (0 where they overlap): between convex polygons it is reached
    at a corner of one of them."""
    if a.io_min(b) > 0:
        return 0.0
    return min(
        min(_distance_to_rect(float(x), float(y), b) for x, y in a.corners()),
        min(_distance_to_rect(float(x), float(y), a) for x, y in b.corners()),
    )


def _union_length(a: Footprint, b: Footprint) -> float:
    pts = np.concatenate((a._corners, b._corners)).astype(np.float32)
    (_, _), (w, h), _ = cv2.minAreaRect(pts)
    return float(max(w, h))


class Registrar(Corrections, Persistence):
    """Turns a stream of per-frame observations into unique, persistent landmarks."""

    def __init__(self, config: RegistrarConfig | None = None, doorways: Doorways | None = None) -> None:
        self.config = config or RegistrarConfig()
        self.doorways = doorways
        """The building's doorways (from its occupancy map): door landmarks are placed at the doorway
        their points touch, and two door tracks at one doorway are one landmark. None: no map."""
        self._doorway_cache: dict[int, tuple[Doorways, Footprint, Footprint | None]] = {}
        self._tracks: list[Track] = []
        self._retired: list[Track] = []
        self._deleted: list[Track] = []
        self._apart: dict[tuple[int, int], int] = {}
        """(lower track id, higher): frames in which the two were matched to observations ``apart_m`` apart."""
        self._next_track_id = 1
        self._next_landmark_id = 1
        self.frame_index = 0
        """Frames stepped, from every source."""
        self._clocks: dict[str, int] = {}
        """Per source (robot, camera): its frames stepped."""
        self.sightings: dict[int, int] = {}
        """After :meth:`step`: confirmed landmark id -> index of the frame's observation that landmark was
        matched to (or confirmed by) in that frame; what a caller needs to find the pixels of a landmark."""
        self.stats = {
            "frames": 0,
            "observations": 0,
            "tracks_started": 0,
            "tracks_expired": 0,
            "class_conflicts": 0,
            "door_leaves": 0,
            "merged": 0,
            "suppressed": 0,
            "held_off_floor": 0,
            "held_too_low": 0,
            "held_one_standpoint": 0,
            "held_off_wall": 0,
        }

    # ---------------------------------------------------------------- queries
    def landmarks(self, include_retired: bool = False) -> list[Landmark]:
        """Snapshots of the confirmed (and optionally retired) landmarks, by id."""
        tracks = [t for t in self._tracks if t.state is LandmarkState.CONFIRMED]
        if include_retired:
            tracks += self._retired
        return sorted((self._snapshot(t) for t in tracks), key=lambda lm: lm.id)

    def tentative(self) -> list[Landmark]:
        """Snapshots of the tentative tracks (not on the map; for viewers)."""
        return [t.snapshot() for t in self._tracks if t.state is LandmarkState.TENTATIVE]

    def landmark_points(self, landmark_id: int) -> F64:
        """Fused points (K, 3), map frame, of one landmark."""
        for t in self._tracks + self._retired:
            if t.landmark_id == landmark_id and t.state is not LandmarkState.TENTATIVE:
                return t.points()
        raise KeyError(landmark_id)

    # ---------------------------------------------------------------- the frame step
    def step(
        self,
        stamp_ns: int,
        observations: Sequence[Observation],
        view: View | None = None,
        weak: Sequence[Observation | WeakDetection] = (),
        source: str = "",
    ) -> list[LandmarkEvent]:
        """Register one frame's observations; ``view`` enables negative evidence. Returns the events.

        ``weak``: the frame's detections below their class's threshold (but above a floor, see
        ``semmap eval --weak-conf``). They never start, confirm or move a landmark; a confirmed landmark that
        one of its own class lies on (within the class's gate) was seen, if faintly, so the frame is no miss. A
        :class:`WeakDetection` is extracted only where a track of its class is near enough to match it.
        ``source``: the robot (camera) that took the frame; confirmation and expiry count each source's own
        frames."""
        for obs in [*observations, *weak]:
            if obs.class_name not in CLASSES:
                raise InputError(f"observation class {obs.class_name!r} unknown; known: {', '.join(CLASSES)}")
        if not isinstance(source, str):
            raise InputError(f"frame source must be a string, got {type(source).__name__}")
        self.frame_index += 1
        frame = self.frame_index
        clocks = self._clocks
        clocks[source] = mine = clocks.get(source, 0) + 1
        self.stats["frames"] += 1
        self.stats["observations"] += len(observations)
        events: list[LandmarkEvent] = []
        cfg = self.config

        pairs = self._associate(observations)
        hits = [(self._tracks[j], i) for i, j in pairs]
        apart = any(cfg.policy(o.class_name).apart_m > 0 for o in observations)
        sightings = [(self._tracks[j], observations[i]) for i, j in pairs] if apart else []
        if apart:  # before any is confirmed: this frame's sightings count already
            self._note_apart(sightings)
        matched_tracks: set[int] = set()
        matched_obs: set[int] = set()
        seen: list[Track] = []  # the tracks an observation matched or started this frame
        for i, j in pairs:
            track, obs = self._tracks[j], observations[i]
            seen.append(track)
            matched_tracks.add(id(track))
            matched_obs.add(i)
            track.observe(obs, source, mine, frame, cfg.hit_logodds, cfg.max_logodds)
            track.add_observation(obs, cfg.voxel_m, cfg.max_points)
            if track.state is LandmarkState.TENTATIVE:
                track.note_viewpoint(obs)
            if track.state is LandmarkState.CONFIRMED:
                events.append(LandmarkEvent(EventKind.UPDATED, self._snapshot(track), stamp_ns, frame, "observed"))
            else:
                pol = cfg.policy(track.class_name)
                if (
                    (
                        track.hits_in_window(clocks, pol.confirm_window) >= pol.confirm_hits
                        or 0 < pol.confirm_total <= track.n_observations
                    )
                    and self._long_enough(track, pol.min_length_m)
                    and self._plausible(track, pol)
                ):
                    event = self._confirm(track, stamp_ns, frame)
                    if event is not None:
                        events.append(event)

        started: list[tuple[Track, Observation]] = []
        for i, obs in enumerate(observations):
            if i in matched_obs:
                continue
            track = Track(self._next_track_id, obs.class_name, frame, obs.stamp_ns)
            started.append((track, obs))
            track.min_width = cfg.policy(obs.class_name).depth_prior_m
            self._next_track_id += 1
            self.stats["tracks_started"] += 1
            track.observe(obs, source, mine, frame, cfg.hit_logodds, cfg.max_logodds)
            track.add_observation(obs, cfg.voxel_m, cfg.max_points)
            track.note_viewpoint(obs)
            matched_tracks.add(id(track))
            seen.append(track)
            self._tracks.append(track)
            pol = cfg.policy(track.class_name)
            if pol.confirm_hits <= 1 and self._long_enough(track, pol.min_length_m) and self._plausible(track, pol):
                event = self._confirm(track, stamp_ns, frame)
                if event is not None:
                    events.append(event)

        if apart and started:  # the new tracks' pairs (a new track confirmed at once was checked without them)
            self._note_apart(sightings + started, len(sightings))

        if cfg.merge_confirmed:
            events += self._merge_confirmed(seen, stamp_ns, frame)
        if cfg.class_conflict_overlap > 0:
            events += self._class_conflicts(seen, stamp_ns, frame)
        if cfg.door_leaf_gap_m > 0 and self.doorways is not None:
            events += self._door_leaves(seen, stamp_ns, frame)

        self._weak_sightings(weak, source, mine, frame)
        self._expire(clocks, frame)

        if view is not None:
            for obs in weak:
                matched_tracks.update(id(t) for t in self._weakly_seen(obs))
            events += self._negative_evidence(view, matched_tracks, stamp_ns, frame)
        index = {id(o): i for i, o in enumerate(observations)}
        self.sightings = {
            t.landmark_id: i
            for t, i in [*hits, *((t, index[id(o)]) for t, o in started)]
            if t.state is LandmarkState.CONFIRMED and t.landmark_id > 0
        }
        return events

    def _weak_sightings(self, weak: Sequence[Observation | WeakDetection], source: str, mine: int, frame: int) -> None:
        """Weak sightings of tentative tracks: under sparse confirmation a weakly seen track lives on, and a weak
        sighting is also a standpoint the object was seen from (``min_baseline_m``)."""
        cfg = self.config
        standpoints = cfg.min_baseline_m > 0
        for obs in weak:
            sparse = cfg.policy(obs.class_name).confirm_total > 0
            if sparse or standpoints:
                for t in self._weakly_seen(obs, LandmarkState.TENTATIVE):
                    if standpoints:
                        t.note_viewpoint(_extracted(obs))
                    if sparse:
                        t.last_weak[source] = mine
                        t.last_global = frame

    def _expire(self, clocks: dict[str, int], frame: int) -> None:
        """Drop tentative tracks unmatched for their window (counted in the frames of the robots that saw them, or
        ``STALE_WINDOWS`` windows per source over all frames) and retired ones from the live list."""
        cfg = self.config
        alive: list[Track] = []
        stale = STALE_WINDOWS * len(clocks)
        for track in self._tracks:
            if track.state is LandmarkState.TENTATIVE:
                window = cfg.policy(track.class_name).confirm_window
                if track.held:
                    window *= HELD_WINDOWS
                if track.idle(clocks) >= window or frame - track.last_global >= stale * window:
                    self.stats["tracks_expired"] += 1
                    continue
            elif track.state is LandmarkState.RETIRED:
                continue
            alive.append(track)
        self._tracks = alive

    def _note_apart(self, sightings: Sequence[tuple[Track, Observation]], first_new: int = 0) -> None:
        """Count the pairs of tracks matched in this frame to observations of their class at least the class's
        ``apart_m`` apart (``sightings[first_new:]``: only pairs with one of those; the others were counted)."""
        for b in range(max(first_new, 1), len(sightings)):
            tb, ob = sightings[b]
            far = self.config.policy(tb.class_name).apart_m
            if far <= 0:
                continue
            for a in range(b):
                ta, oa = sightings[a]
                if ta.class_name != tb.class_name or ta is tb:
                    continue
                if math.hypot(float(oa.centroid[0] - ob.centroid[0]), float(oa.centroid[1] - ob.centroid[1])) >= far:
                    key = (min(ta.track_id, tb.track_id), max(ta.track_id, tb.track_id))
                    self._apart[key] = self._apart.get(key, 0) + 1
        if len(self._apart) > 4096:  # forget pairs with a track that is gone
            live = {t.track_id for t in self._tracks}
            self._apart = {k: v for k, v in self._apart.items() if k[0] in live and k[1] in live}

    def _seen_apart(self, a: Track, b: Track) -> bool:
        key = (min(a.track_id, b.track_id), max(a.track_id, b.track_id))
        return self._apart.get(key, 0) >= APART_FRAMES

    def _long_enough(self, track: Track, min_length_m: float) -> bool:
        """``ClassPolicy.min_length_m``: the track's points span that far, or (a door) the doorway of the occupancy
        map it lies at does: a door seen as one jamb is as wide as its doorway, a door-like thing off any doorway
        (a bin taken for a door) is only as wide as its points."""
        if track.gate_fp.length >= min_length_m:
            return True
        place = self._doorway(track)
        return place is not None and place.length >= min_length_m

    def _merge_confirmed(self, seen: Sequence[Track], stamp_ns: int, frame: int) -> list[LandmarkEvent]:
        """Two landmarks of one class that a sighting shows to be one object (``RegistrarConfig.merge_confirmed``):
        the younger is fused into the older when their footprints overlap as a track joining a landmark must
        (``merge_overlap``), unless they were seen apart or an operator verified the younger. Two robots that start
        tracks on two sides of one object confirm two partial footprints; later sightings make them overlap."""
        events: list[LandmarkEvent] = []
        for track in seen:
            if track.state is not LandmarkState.CONFIRMED:
                continue
            mine = self._merge_fp(track)
            for other in list(self._tracks):
                if other is track or other.state is not LandmarkState.CONFIRMED or other.class_name != track.class_name:
                    continue
                ofp = self._merge_fp(other)
                if math.hypot(mine.cx - ofp.cx, mine.cy - ofp.cy) > (mine.length + ofp.length) / 2:
                    continue
                if self._seen_apart(track, other) or mine.io_min(ofp) < self.config.merge_overlap:
                    continue
                keep, gone = (track, other) if track.landmark_id < other.landmark_id else (other, track)
                if gone.pinned:
                    continue
                events += self.merge(keep.landmark_id, gone.landmark_id, stamp_ns)
                if gone is track:
                    break
        return events

    def _plausible(self, track: Track, pol: ClassPolicy) -> bool:
        """The 3D rules a detector's appearance cannot fake, checked before a track is confirmed (each failure counted
        in ``stats["held_<rule>"]``; the track stays tentative and is checked again when next seen): it stands where
        its class stands (``ClassPolicy.max_bottom_m``, ``min_top_m``; ``max_wall_m`` where the registrar has the
        building's map) and was seen from more than one standpoint (``RegistrarConfig.min_baseline_m``,
        ``min_bearing_deg``)."""
        cfg = self.config
        rule = ""
        if pol.max_bottom_m > 0 and track.z_min > pol.max_bottom_m:
            rule = "held_off_floor"
        elif pol.min_top_m > 0 and track.z_max < pol.min_top_m:
            rule = "held_too_low"
        elif (
            pol.max_wall_m > 0
            and self.doorways is not None
            and (
                (self.doorways.wall_distance(track.footprint) or 0.0) > pol.max_wall_m  # None: the map cannot tell
            )
        ):
            rule = "held_off_wall"
        elif cfg.min_baseline_m > 0:
            far, cos = track.spread
            if far < cfg.min_baseline_m and cos > math.cos(math.radians(cfg.min_bearing_deg)):
                rule = "held_one_standpoint"
        if rule:
            self.stats[rule] += 1
            track.held = True
            return False
        return True

    def _class_conflicts(self, seen: Sequence[Track], stamp_ns: int, frame: int) -> list[LandmarkEvent]:
        """Retire the landmarks of another class that the confirmed landmarks in ``seen`` show to be the same
        object under a name the detector gave it less often (``RegistrarConfig.class_conflict_overlap``)."""
        cfg = self.config
        events: list[LandmarkEvent] = []
        for track in seen:
            if track.state is not LandmarkState.CONFIRMED:
                continue
            fp = track.footprint
            for other in list(self._tracks):
                if (
                    other.state is not LandmarkState.CONFIRMED
                    or other.class_name == track.class_name
                    or other.pinned
                    or other.n_observations * cfg.class_conflict_ratio > track.n_observations
                ):
                    continue
                ofp = other.footprint
                if math.hypot(fp.cx - ofp.cx, fp.cy - ofp.cy) > (fp.length + ofp.length) / 2:
                    continue
                shorter = min(track.z_max - track.z_min, other.z_max - other.z_min)
                common = min(track.z_max, other.z_max) - max(track.z_min, other.z_min)
                if common < 0.5 * shorter or fp.io_min(ofp) < cfg.class_conflict_overlap:
                    continue
                other.state = LandmarkState.RETIRED
                self._tracks.remove(other)
                self._retired.append(other)
                self.stats["class_conflicts"] += 1
                snap = self._snapshot(other)
                events.append(LandmarkEvent(EventKind.RETIRED, snap, stamp_ns, frame, "class_conflict"))
        return events

    def _placed_doors(self) -> list[Footprint]:
        """The doorways that confirmed door landmarks are placed at."""
        if self.config.door_leaf_gap_m <= 0 or self.doorways is None:
            return []
        doors = (t for t in self._tracks if t.state is LandmarkState.CONFIRMED and t.class_name == "door")
        return [place for t in doors if (place := self._doorway(t)) is not None]

    def _leaf_of_placed_door(self, track: Track, placed: Sequence[Footprint]) -> bool:
        """``RegistrarConfig.door_leaf_gap_m``: ``track`` is a door at no doorway within that distance of a door
        placed at one (``placed``: their doorways)."""
        if not placed or track.class_name != "door" or track.pinned or self._doorway(track) is not None:
            return False
        return any(_rect_gap(track.footprint, place) <= self.config.door_leaf_gap_m for place in placed)

    def _door_leaves(self, seen: Sequence[Track], stamp_ns: int, frame: int) -> list[LandmarkEvent]:
        """Retire the door landmarks that turn out to be the leaf of a door placed at a doorway (mapped before that
        door was), when either is seen (``RegistrarConfig.door_leaf_gap_m``)."""
        if not any(t.class_name == "door" and t.state is LandmarkState.CONFIRMED for t in seen):
            return []
        placed = self._placed_doors()
        leaves = [
            t for t in self._tracks
            if t.state is LandmarkState.CONFIRMED and self._leaf_of_placed_door(t, placed)
        ]  # fmt: skip
        events: list[LandmarkEvent] = []
        for leaf in leaves:
            leaf.state = LandmarkState.RETIRED
            self._tracks.remove(leaf)
            self._retired.append(leaf)
            self.stats["door_leaves"] += 1
            events.append(LandmarkEvent(EventKind.RETIRED, self._snapshot(leaf), stamp_ns, frame, "door_leaf"))
        return events

    def _weakly_seen(
        self, obs: Observation | WeakDetection, state: LandmarkState = LandmarkState.CONFIRMED
    ) -> list[Track]:
        """Tracks in ``state`` (default: confirmed landmarks) of ``obs``'s class within the class's gate of it
        (either centroid in the other's footprint's gate, as in association). A weak detection is extracted only
        when its bounding disc comes near such a track (:func:`_may_reach`)."""
        gate = self.config.policy(obs.class_name).gate_m
        near = [t for t in self._tracks if t.state is state and t.class_name == obs.class_name]
        if isinstance(obs, WeakDetection):
            near = [t for t in near if _may_reach(obs, t, gate)]
            if not near:
                return []
            real = obs.observation()
            if real is None:
                return []
            return [t for t in near if _gate_distance(real, t) <= gate]
        return [t for t in near if _gate_distance(obs, t) <= gate]

    def _confirm(self, track: Track, stamp_ns: int, frame: int) -> LandmarkEvent | None:
        cfg = self.config
        if self._duplicate_of(track, self._deleted, placed=False) is not None:
            # An operator deleted this object: its re-detections never reach the map again.
            track.state = LandmarkState.RETIRED
            self.stats["suppressed"] += 1
            return None
        if track.class_name == "door" and self._leaf_of_placed_door(track, self._placed_doors()):
            # An open door's leaf beside a door already mapped at its doorway: never a landmark of its own.
            track.state = LandmarkState.RETIRED
            self.stats["door_leaves"] += 1
            return None
        host = self._duplicate_of(track, self._tracks)
        if host is not None:
            if self._apart:  # what was seen apart from the track was seen apart from the host it joins
                for (x, y), n in list(self._apart.items()):
                    if track.track_id in (x, y):
                        other = y if x == track.track_id else x
                        if other != host.track_id:
                            key = (min(other, host.track_id), max(other, host.track_id))
                            self._apart[key] = self._apart.get(key, 0) + n
            host.add_points(track.points(), float(track.counts.mean()), cfg.voxel_m, cfg.max_points)
            host.n_observations += track.n_observations
            host.score_sum += track.score_sum
            host.last_seen_ns = max(host.last_seen_ns, track.last_seen_ns)
            host.logodds = min(host.logodds + track.logodds, cfg.max_logodds)
            host.n_missed = 0
            host.hits.extend(track.hits)
            host.view_sum += track.view_sum
            track.state = LandmarkState.RETIRED  # dropped from the live list at the end of the step
            self.stats["merged"] += 1
            return LandmarkEvent(EventKind.UPDATED, self._snapshot(host), stamp_ns, frame, "merged_duplicate")
        track.state = LandmarkState.CONFIRMED
        track.landmark_id = self._next_landmark_id
        self._next_landmark_id += 1
        return LandmarkEvent(EventKind.CREATED, self._snapshot(track), stamp_ns, frame, "confirmed")

    def _snapshot(self, track: Track) -> Landmark:
        """The track's snapshot; a door's footprint is the doorway it touches, where the map has one."""
        lm = track.snapshot()
        place = self._doorway(track)
        if place is None:
            return lm
        return replace(lm, footprint=place, centroid=(place.cx, place.cy, lm.centroid[2]))

    def _doorway(self, track: Track) -> Footprint | None:
        if self.doorways is None or (track.label or track.class_name) != "door" or track.drawn is not None:
            return None  # an operator's box stands where it was drawn
        # Looked up again only once the door's footprint has moved (a lookup costs milliseconds, and a
        # confirmed door's footprint barely changes from frame to frame).
        fp = track.footprint
        hit = self._doorway_cache.get(track.track_id)
        if hit is not None and hit[0] is self.doorways and _close(hit[1], fp):
            return hit[2]
        place = self.doorways.doorway(fp)
        if len(self._doorway_cache) >= 1024:  # forget tracks that are gone
            live = {t.track_id for t in (*self._tracks, *self._retired, *self._deleted)}
            self._doorway_cache = {k: v for k, v in self._doorway_cache.items() if k in live}
        self._doorway_cache[track.track_id] = (self.doorways, fp, place)
        return place

    def _merge_fp(self, track: Track) -> Footprint:
        return self._doorway(track) or track.gate_fp

    def _duplicate_of(self, track: Track, among: Sequence[Track], placed: bool = True) -> Track | None:
        """The landmark among ``among`` that ``track`` duplicates; ``placed``: doors compared at their doorways
        (not for deleted landmarks: deleting a false door must not suppress a real one at that doorway)."""
        best, best_overlap = None, self.config.merge_overlap
        fp = self._merge_fp if placed else (lambda t: t.gate_fp)
        mine = fp(track)
        for other in among:
            if other.state not in (LandmarkState.CONFIRMED, LandmarkState.DELETED):
                continue
            if other.class_name != track.class_name or (placed and self._seen_apart(track, other)):
                continue
            overlap = mine.io_min(fp(other))
            if overlap >= best_overlap:
                best, best_overlap = other, overlap
        return best

    def _associate(self, observations: Sequence[Observation]) -> list[tuple[int, int]]:
        """One-to-one (observation index, track index) pairs that pass the gates."""
        if not observations or not self._tracks:
            return []
        cfg = self.config
        tracks = self._tracks
        t_xy = np.array([t.gate_fp.centre for t in tracks])
        t_reach = np.array([t.gate_fp.length / 2 for t in tracks])
        t_cls = np.array([t.class_name for t in tracks])
        cost = np.full((len(observations), len(tracks)), _GATED)
        pairs: list[tuple[int, int, float]] = []
        for i, obs in enumerate(observations):
            pol = cfg.policy(obs.class_name)
            ox, oy = float(obs.centroid[0]), float(obs.centroid[1])
            reach = t_reach + obs.footprint.length / 2 + pol.gate_m + 0.05
            near = np.hypot(t_xy[:, 0] - ox, t_xy[:, 1] - oy) <= reach
            for jj in np.flatnonzero(near & (t_cls == obs.class_name)):
                j = int(jj)
                track = tracks[j]
                fp = track.gate_fp
                d = _gate_distance(obs, track)
                if d > pol.gate_m:
                    continue
                # The union's long side is at most centre distance + both half-diagonals; only
                # when that bound exceeds the class limit is the exact union worth computing.
                ofp = obs.footprint
                bound = (
                    math.hypot(fp.cx - ofp.cx, fp.cy - ofp.cy)
                    + (math.hypot(fp.length, fp.width) + math.hypot(ofp.length, ofp.width)) / 2
                )
                if bound > pol.max_length_m and _union_length(fp, ofp) > pol.max_length_m:
                    continue
                tentative = 0.25 if track.state is LandmarkState.TENTATIVE else 0.0
                pairs.append((i, j, d / pol.gate_m + tentative))
        if not pairs:
            return []
        # Footprint overlap only matters where there is a choice to make: a row or column with two
        # or more candidates. Unambiguous pairs skip the polygon clipping.
        rows = np.bincount([p[0] for p in pairs], minlength=len(observations))
        cols = np.bincount([p[1] for p in pairs], minlength=len(tracks))
        for oi, tj, c in pairs:
            iou = 0.0
            if rows[oi] > 1 or cols[tj] > 1:
                iou = tracks[tj].gate_fp.iou(observations[oi].footprint)
            cost[oi, tj] = c + (1.0 - iou)
        from scipy.optimize import linear_sum_assignment  # here: importing scipy.optimize costs a second

        r_idx, c_idx = linear_sum_assignment(cost)
        return [(int(r), int(c)) for r, c in zip(r_idx, c_idx, strict=True) if cost[r, c] < _GATED]

    def _negative_evidence(self, view: View, matched: set[int], stamp_ns: int, frame: int) -> list[LandmarkEvent]:
        cfg = self.config
        candidates = [
            t for t in self._tracks if t.state is LandmarkState.CONFIRMED and id(t) not in matched and not t.pinned
        ]
        if not candidates:
            return []
        T_map_camera = as_transform(view.T_map_camera, "view.T_map_camera")
        cam = T_map_camera[:3, 3]
        centres = np.array([t.centroid for t in candidates])
        reach = cfg.visible_max_range_m + np.array([t.footprint.length for t in candidates])
        near = np.linalg.norm(centres - cam, axis=1) <= reach
        if not near.any():
            return []
        T_camera_map = invert_transform(T_map_camera)
        events: list[LandmarkEvent] = []
        for k in np.flatnonzero(near):
            track = candidates[k]
            samples = track.visibility_samples()
            pc = samples @ T_camera_map[:3, :3].T + T_camera_map[:3, 3]
            vis = view.intrinsics.visible(
                pc, view.depth_m, cfg.visible_min_range_m, cfg.visible_max_range_m, cfg.occlusion_tol_m
            )
            if vis.mean() < cfg.min_visible_fraction:
                continue
            if cfg.miss_view_cos > -1:
                ray = track.centroid[:2] - cam[:2]
                mean = track.view_sum
                norm = float(np.hypot(*ray) * np.hypot(*mean))
                if norm > 1e-9 and float(ray @ mean) / norm < cfg.miss_view_cos:
                    continue
            track.logodds -= cfg.miss_logodds
            track.n_missed += 1
            if track.logodds < cfg.retire_logodds:
                track.state = LandmarkState.RETIRED
                self._tracks.remove(track)
                self._retired.append(track)
                events.append(LandmarkEvent(EventKind.RETIRED, self._snapshot(track), stamp_ns, frame, "not_seen"))
            else:
                events.append(LandmarkEvent(EventKind.UPDATED, self._snapshot(track), stamp_ns, frame, "missed"))
        return events

    @classmethod
    def from_state(
        cls, state: dict[str, Any], config: RegistrarConfig | None = None, doorways: Doorways | None = None
    ) -> Registrar:
        """A registrar that continues from :meth:`export_state` (tentative tracks start afresh)."""
        if not isinstance(state, dict) or state.get("version") != STATE_VERSION:
            got = state.get("version") if isinstance(state, dict) else type(state).__name__
            raise InputError(f"registrar state version {got!r} unsupported; expected {STATE_VERSION}")
        reg = cls(config, doorways)
        try:
            for item in state["landmarks"]:
                reg._restore_track(item)
            reg._next_landmark_id = max(
                int(state["next_landmark_id"]),
                1 + max((t.landmark_id for t in reg._tracks + reg._retired + reg._deleted), default=0),
            )
            reg.frame_index = int(state.get("frame_index", 0))
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"registrar state is malformed: {exc!r}") from exc
        return reg
