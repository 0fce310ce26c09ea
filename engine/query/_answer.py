"""Answers: a parsed query + landmarks + an occupancy grid + a start -> a JSON-able dict."""

from __future__ import annotations

import hashlib
import itertools
import math
import threading
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from engine.footprint import Footprint
from engine.occupancy.mapio import OccupancyMap
from engine.query._errors import StartError, UnknownLandmarkError, UnknownRobotError
from engine.query._goals import DEFAULT_STANDOFFS, GoalCandidate, Standoff, goal_candidates, standoff_for
from engine.query._parser import Intent, ParsedQuery, QueryParser, ReferenceKind
from engine.query._planner import DistanceField, GridPlanner, PlannerConfig, grid_key
from engine.query._vocabulary import Vocabulary, plural
from engine.registration.serialize import LandmarkLike, landmark_core

_SKIPPED_STATES = frozenset({"tentative", "retired", "deleted"})


RobotPoses = Mapping[str, Any]
"""Robot id -> pose: ``(x, y)``, ``(x, y, yaw)``, or a mapping with ``x`` and ``y`` (metres, map frame)."""


@dataclass
class _LandmarkSet:
    landmarks: tuple[LandmarkLike, ...]
    candidates: list[list[GoalCandidate]]
    by_class: dict[str, list[int]]
    by_id: dict[int, int]
    fields: dict[str | None, tuple[DistanceField, dict[int, tuple[int, int]]]] = field(default_factory=dict)


@dataclass
class _MapState:
    planner: GridPlanner
    landmark_sets: OrderedDict[str, _LandmarkSet] = field(default_factory=OrderedDict)
    start_fields: OrderedDict[int, DistanceField] = field(default_factory=OrderedDict)
    goals: dict[tuple[str, float, float, float, float, float], list[GoalCandidate]] = field(default_factory=dict)
    """Goal candidates by (class, footprint): a changed landmark set recomputes only what changed."""
    class_fields: OrderedDict[bytes, DistanceField] = field(default_factory=OrderedDict)
    """Multi-source fields by their source nodes: only classes whose goals changed are regrown."""


def landmarks_key(landmarks: Sequence[LandmarkLike]) -> str:
    """A content hash of ids, classes and footprints: changes when the landmarks change."""
    h = hashlib.blake2b(digest_size=16)
    h.update(
        np.array(
            [(lm.id, lm.footprint.cx, lm.footprint.cy, lm.footprint.length, lm.footprint.width, lm.footprint.yaw)
             for lm in landmarks],
            dtype=np.float64,
        ).tobytes()
    )  # fmt: skip
    h.update("\0".join(lm.class_name for lm in landmarks).encode())
    return h.hexdigest()


class QueryEngine:
    """Parses and answers queries, caching per map (content hash) and per landmark set.

    Caches: up to ``max_maps`` grids (traversability, graph), per grid up to ``max_landmark_sets``
    landmark sets (goal candidates, one multi-source distance field per class, built on first use) and
    ``max_start_fields`` single-source fields (for k-nearest, where/list with a start, relative, by id).
    A changed grid or landmark list has a new hash, so stale fields are never used. Thread-safe (one lock).
    """

    def __init__(
        self,
        config: PlannerConfig | None = None,
        vocabulary: Vocabulary | None = None,
        standoffs: Mapping[str, Standoff] | None = None,
        near_m: float = 2.5,
        max_maps: int = 4,
        max_landmark_sets: int = 4,
        max_start_fields: int = 16,
    ) -> None:
        self.config = config or PlannerConfig()
        self.parser = QueryParser(vocabulary)
        self.standoffs = dict(DEFAULT_STANDOFFS if standoffs is None else standoffs)
        self.near_m = near_m
        self._max = (max_maps, max_landmark_sets, max_start_fields)
        self._maps: OrderedDict[str, _MapState] = OrderedDict()
        self._parses: OrderedDict[str, ParsedQuery] = OrderedDict()
        self._lock = threading.RLock()

    # ------------------------------------------------------------------ public
    def parse(self, text: str) -> ParsedQuery:
        """:meth:`QueryParser.parse`, memoised."""
        with self._lock:
            hit = self._parses.get(text)
            if hit is not None:
                self._parses.move_to_end(text)
                return hit
        parsed = self.parser.parse(text)
        with self._lock:
            self._parses[text] = parsed
            while len(self._parses) > 1024:
                self._parses.popitem(last=False)
        return parsed

    def planner(self, grid: OccupancyMap) -> GridPlanner:
        """The (cached) planner of ``grid``."""
        with self._lock:
            return self._map(grid).planner

    def answer(
        self,
        query: str | ParsedQuery,
        landmarks: Sequence[LandmarkLike],
        grid: OccupancyMap,
        start_xy: tuple[float, float] | None = None,
        robot_id: str | None = None,
        robots: RobotPoses | None = None,
        count: int | None = None,
        landmarks_version: str | None = None,
    ) -> dict[str, Any]:
        """See :mod:`engine.query` for the shape of the answer."""
        parsed = self.parse(query) if isinstance(query, str) else query
        with self._lock:
            state = self._map(grid)
            lset = self._landmark_set(state, landmarks, landmarks_version)
            start = self._start(parsed, state.planner, start_xy, robot_id, robots)
            return _Answerer(self, state, lset, parsed, start, count).run()

    # ------------------------------------------------------------------ caches
    def _map(self, grid: OccupancyMap) -> _MapState:
        key = grid_key(grid)
        state = self._maps.get(key)
        if state is None or state.planner.config != self.config:
            state = _MapState(GridPlanner(grid, self.config))
            self._maps[key] = state
            while len(self._maps) > self._max[0]:
                self._maps.popitem(last=False)
        self._maps.move_to_end(key)
        return state

    def _landmark_set(self, state: _MapState, landmarks: Sequence[LandmarkLike], version: str | None) -> _LandmarkSet:
        kept = tuple(lm for lm in landmarks if str(getattr(lm, "state", "confirmed")) not in _SKIPPED_STATES)
        key = landmarks_key(kept) if version is None else f"v:{version}"
        lset = state.landmark_sets.get(key)
        if lset is None:
            by_class: dict[str, list[int]] = {}
            by_id: dict[int, int] = {}
            candidates = []
            if len(state.goals) > 50_000:
                state.goals.clear()
            for i, lm in enumerate(kept):
                by_class.setdefault(lm.class_name, []).append(i)
                by_id[int(lm.id)] = i
                fp = lm.footprint
                gkey = (lm.class_name, fp.cx, fp.cy, fp.length, fp.width, fp.yaw)
                cands = state.goals.get(gkey)
                if cands is None:
                    cands = goal_candidates(fp, standoff_for(lm.class_name, self.standoffs), state.planner)
                    state.goals[gkey] = cands
                candidates.append(cands)
            lset = _LandmarkSet(kept, candidates, by_class, by_id)
            state.landmark_sets[key] = lset
            while len(state.landmark_sets) > self._max[1]:
                state.landmark_sets.popitem(last=False)
        state.landmark_sets.move_to_end(key)
        return lset

    def class_field(
        self, state: _MapState, lset: _LandmarkSet, class_name: str | None
    ) -> tuple[DistanceField, dict[int, tuple[int, int]]]:
        """The multi-source field grown from every goal candidate of the class (None: of every class)."""
        hit = lset.fields.get(class_name)
        if hit is None:
            owner: dict[int, tuple[int, int]] = {}
            members = range(len(lset.landmarks)) if class_name is None else lset.by_class.get(class_name, [])
            for i in members:
                for j, cand in enumerate(lset.candidates[i]):
                    owner.setdefault(cand.node, (i, j))
            sources = np.unique(np.fromiter(owner, dtype=np.int64, count=len(owner)))
            fkey = sources.tobytes()
            f = state.class_fields.get(fkey)
            if f is None:
                f = state.planner.field(sources)
                state.class_fields[fkey] = f
                while len(state.class_fields) > 4 * (len(self.parser.vocabulary.classes) + 1):
                    state.class_fields.popitem(last=False)
            state.class_fields.move_to_end(fkey)
            hit = (f, owner)
            lset.fields[class_name] = hit
        return hit

    def start_field(self, state: _MapState, node: int) -> DistanceField:
        """The single-source field from ``node`` (travel distance to every cell)."""
        f = state.start_fields.get(node)
        if f is None:
            f = state.planner.field(np.array([node], dtype=np.int64))
            state.start_fields[node] = f
            while len(state.start_fields) > self._max[2]:
                state.start_fields.popitem(last=False)
        state.start_fields.move_to_end(node)
        return f

    def _start(
        self,
        parsed: ParsedQuery,
        planner: GridPlanner,
        start_xy: tuple[float, float] | None,
        robot_id: str | None,
        robots: RobotPoses | None,
    ) -> _Start | None:
        rid = parsed.robot_id or robot_id
        if rid is not None:
            poses = robots or {}
            folded = {str(k).lower(): v for k, v in poses.items()}
            pose = poses.get(rid)
            if pose is None:
                pose = next(
                    (folded[k] for k in (rid.lower(), f"robot{rid}".lower(), f"r{rid}".lower()) if k in folded), None
                )
            if pose is None:
                known = ", ".join(sorted(map(str, poses))) or "none"
                raise UnknownRobotError(f"robot {rid!r} has no known pose; robots with a pose: {known}")
            xy = _pose_xy(pose, rid)
        elif start_xy is not None:
            xy = (float(start_xy[0]), float(start_xy[1]))
        else:
            return None
        node, snapped = planner.start_node(xy)
        return _Start(xy, node, snapped, rid)


@dataclass(frozen=True)
class _Start:
    xy: tuple[float, float]
    node: int
    snapped_m: float
    robot_id: str | None


def _pose_xy(pose: Any, rid: str) -> tuple[float, float]:
    try:
        if isinstance(pose, Mapping):
            p = pose.get("position", pose)
            return float(p["x"]), float(p["y"])
        return float(pose[0]), float(pose[1])
    except (KeyError, IndexError, TypeError, ValueError) as exc:
        raise StartError(f"robot {rid!r} pose must be (x, y[, yaw]) or {{'x': .., 'y': ..}}, got {pose!r}") from exc


def footprint_gap_m(a: Footprint, b: Footprint) -> float:
    """Edge-to-edge distance between two footprints (0 when they overlap)."""
    if a.intersection_area(b, min_side=1e-6) > 0:
        return 0.0
    return min(_corners_to_rect(a.corners(), b), _corners_to_rect(b.corners(), a))


def _corners_to_rect(pts: np.ndarray[Any, np.dtype[np.float64]], fp: Footprint) -> float:
    c, s = math.cos(fp.yaw), math.sin(fp.yaw)
    d = pts - (fp.cx, fp.cy)
    along, across = d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c
    gap = np.hypot(np.maximum(np.abs(along) - fp.length / 2, 0), np.maximum(np.abs(across) - fp.width / 2, 0))
    return float(gap.min())


def pose_stamped(x: float, y: float, yaw: float, frame_id: str = "map") -> dict[str, Any]:
    """A ``geometry_msgs/PoseStamped``-shaped dict (ROS field names; quaternion x, y, z, w)."""
    return {
        "header": {"frame_id": frame_id},
        "pose": {
            "position": {"x": x, "y": y, "z": 0.0},
            "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)},
        },
    }


def landmark_dict(lm: LandmarkLike) -> dict[str, Any]:
    """A landmark in an answer: the shared landmark JSON (:func:`engine.registration.serialize.landmark_core`)."""
    return landmark_core(lm)


class _Answerer:
    """One answer: the intent's logic over cached fields."""

    def __init__(
        self,
        engine: QueryEngine,
        state: _MapState,
        lset: _LandmarkSet,
        parsed: ParsedQuery,
        start: _Start | None,
        count: int | None,
    ) -> None:
        self.engine, self.state, self.lset, self.parsed, self.start = engine, state, lset, parsed, start
        self.planner = state.planner
        self.count = count if count is not None else parsed.count
        self.frame_id = self.planner.grid.frame_id

    def run(self) -> dict[str, Any]:
        p = self.parsed
        handler = {
            Intent.NEAREST: self._nearest,
            Intent.WHERE: self._where,
            Intent.LIST: self._list,
            Intent.COUNT: self._count,
            Intent.RELATIVE: self._relative,
            Intent.BY_ID: self._by_id,
        }[p.intent]
        out: dict[str, Any] = {"query": p.text, "parse": p.to_dict(), "intent": p.intent.value, "start": None}
        if self.start is not None:
            s = self.start
            sx, sy = self.planner.node_xy([s.node])[0]
            out["start"] = {
                "x": s.xy[0], "y": s.xy[1], "robot_id": s.robot_id, "cell_x": float(sx), "cell_y": float(sy),
                "snapped_m": s.snapped_m,
            }  # fmt: skip
        out.update(handler())
        first = out["results"][0] if out.get("results") else None
        for k in ("landmark", "reachable", "travel_m", "straight_line_m", "goal", "path"):
            out[k] = None if first is None else first.get(k)
        return out

    # ------------------------------------------------------------------ helpers
    def _members(self, class_name: str | None) -> list[int]:
        if class_name is None:
            return list(range(len(self.lset.landmarks)))
        return list(self.lset.by_class.get(class_name, []))

    def _need_start(self) -> _Start:
        if self.start is None:
            raise StartError(
                f"{self.parsed.intent.value!r} needs a start: a robot id with a known pose, or map coordinates (x, y)"
            )
        return self.start

    def _straight(self, i: int) -> float | None:
        if self.start is None:
            return None
        fp = self.lset.landmarks[i].footprint
        return math.hypot(fp.cx - self.start.xy[0], fp.cy - self.start.xy[1])

    def _reachable(self, i: int) -> tuple[bool | None, str]:
        cands = self.lset.candidates[i]
        if not cands:
            return False, "no traversable cell within reach of its footprint (robot radius, obstacles, unknown space)"
        if self.start is None:
            return None, ""
        comp = self.planner.component
        if any(comp[c.node] == comp[self.start.node] for c in cands):
            return True, ""
        return False, "no route from the start: its goal cells are not connected to the start's free space"

    def _entry(
        self, i: int, cand: GoalCandidate | None, nodes: list[int] | None, travel: float | None
    ) -> dict[str, Any]:
        reachable, reason = self._reachable(i)
        if cand is None and self.lset.candidates[i]:
            cand = self.lset.candidates[i][0]
        e: dict[str, Any] = {
            "landmark": landmark_dict(self.lset.landmarks[i]),
            "reachable": reachable,
            "travel_m": travel,
            "straight_line_m": self._straight(i),
            "goal": None if cand is None else pose_stamped(cand.x, cand.y, cand.yaw, self.frame_id),
            "goal_side": None if cand is None else cand.side,
            "path": None if nodes is None else self._path(nodes),
        }
        if reason:
            e["reason"] = reason
        return e

    def _path(self, nodes: list[int]) -> dict[str, Any]:
        """Polyline from the start point through cell centres to the goal (collinear points dropped)."""
        assert self.start is not None
        xy = self.planner.node_xy(nodes)
        pts = [self.start.xy] + [(float(x), float(y)) for x, y in xy]
        keep = [pts[0]]
        for k in range(1, len(pts) - 1):
            ax, ay = keep[-1]
            bx, by = pts[k]
            cx, cy = pts[k + 1]
            if abs((bx - ax) * (cy - by) - (by - ay) * (cx - bx)) > 1e-9:
                keep.append(pts[k])
        if len(pts) > 1:
            keep.append(pts[-1])
        length = sum(math.hypot(b[0] - a[0], b[1] - a[1]) for a, b in itertools.pairwise(keep))
        return {"frame_id": self.frame_id, "points": [[x, y] for x, y in keep], "length_m": length}

    def _ranked_from_start(self, members: list[int]) -> list[tuple[float, int, int]]:
        """(travel m, landmark index, candidate index) for reachable members, nearest first."""
        start = self._need_start()
        f = self.engine.start_field(self.state, start.node)
        ranked = []
        for i in members:
            cands = self.lset.candidates[i]
            if not cands:
                continue
            d = [float(f.distance[c.node]) for c in cands]
            j = int(np.argmin(d))
            if math.isfinite(d[j]):
                ranked.append((d[j], i, j))
        ranked.sort()
        return ranked

    def _routed_entry(self, i: int, j: int) -> dict[str, Any]:
        """An entry with the route from the start to candidate ``j`` of landmark ``i``."""
        start = self._need_start()
        f = self.engine.start_field(self.state, start.node)
        cand = self.lset.candidates[i][j]
        nodes = f.walk(cand.node)[::-1]
        entry = self._entry(i, cand, nodes, None)
        entry["travel_m"] = entry["path"]["length_m"]
        return entry

    def _unreachable(self, members: list[int], listed: set[int]) -> list[dict[str, Any]]:
        out = []
        for i in members:
            if i in listed:
                continue
            ok, reason = self._reachable(i)
            if ok is False:
                lm = self.lset.landmarks[i]
                out.append(
                    {"id": int(lm.id), "class": lm.class_name, "straight_line_m": self._straight(i), "reason": reason}
                )
        return out

    def _summary(self, members: list[int], results: list[dict[str, Any]], what: str) -> dict[str, Any]:
        listed = {self.lset.by_id[r["landmark"]["id"]] for r in results}
        unreachable = self._unreachable(members, listed) if self.start is not None else []
        return {
            "results": results,
            "total": len(members),
            "unreachable": unreachable,
            "message": what,
        }

    def _class_words(self, n: int = 1) -> str:
        words = (self.parsed.class_name or "landmark").replace("_", " ").split(" ")
        if n != 1:
            words[-1] = plural(words[-1])
        return " ".join(words)

    # ------------------------------------------------------------------ intents
    def _nearest(self) -> dict[str, Any]:
        start = self._need_start()
        members = self._members(self.parsed.class_name)
        k = self.count or 1
        results: list[dict[str, Any]] = []
        if k == 1:
            f, owner = self.engine.class_field(self.state, self.lset, self.parsed.class_name)
            if math.isfinite(f.distance[start.node]):
                nodes = f.walk(start.node)
                i, j = owner[nodes[-1]]
                e = self._entry(i, self.lset.candidates[i][j], nodes, None)
                e["travel_m"] = e["path"]["length_m"]
                results.append(e)
        else:
            results = [self._routed_entry(i, j) for _, i, j in self._ranked_from_start(members)[:k]]
        what = self._class_words()
        if results:
            r = results[0]
            msg = (
                f"nearest {what}: landmark {r['landmark']['id']}, {r['travel_m']:.1f} m by route "
                f"({r['straight_line_m']:.1f} m straight line)"
            )
        elif members:
            msg = f"no {what} is reachable from the start ({len(members)} known)"
        else:
            msg = f"no {what} on this map"
        return self._summary(members, results, msg)

    def _near_reference(self, members: list[int]) -> tuple[list[int], dict[int, tuple[float, int]]]:
        """Members within ``near_m`` of the parse's reference (all members when it has none), with the gaps."""
        ref = self.parsed.reference
        if ref is None or ref.kind is ReferenceKind.ROBOT:
            return members, {}
        refs = self._reference_members()
        gaps: dict[int, tuple[float, int]] = {}
        for i in members:
            best = min(
                ((footprint_gap_m(self.lset.landmarks[i].footprint, self.lset.landmarks[r].footprint), r)
                 for r in refs if r != i),
                default=None,
            )  # fmt: skip
            if best is not None:
                gaps[i] = best
        return [i for i in members if i in gaps and gaps[i][0] <= self.engine.near_m], gaps

    def _reference_members(self) -> list[int]:
        ref = self.parsed.reference
        assert ref is not None
        if ref.kind is ReferenceKind.LANDMARK:
            return [self._landmark_index(ref.landmark_id, ref.class_name)]
        return self._members(ref.class_name)

    def _landmark_index(self, landmark_id: int | None, class_name: str | None) -> int:
        i = self.lset.by_id.get(int(landmark_id if landmark_id is not None else -1))
        if i is None:
            ids = sorted(self.lset.by_id)
            shown = ", ".join(map(str, ids[:20])) + (" ..." if len(ids) > 20 else "")
            raise UnknownLandmarkError(f"no landmark with id {landmark_id}; ids on this map: {shown or 'none'}")
        lm = self.lset.landmarks[i]
        if class_name is not None and lm.class_name != class_name:
            raise UnknownLandmarkError(f"landmark {landmark_id} is a {lm.class_name}, not a {class_name}")
        return i

    def _listing(self, routed: bool) -> tuple[list[int], list[dict[str, Any]]]:
        members, gaps = self._near_reference(self._members(self.parsed.class_name))
        if self.start is None:
            by_id = sorted(members, key=lambda i: self.lset.landmarks[i].id)
            results = [self._entry(i, None, None, None) for i in by_id]
        else:
            ranked = self._ranked_from_start(members)
            results = []
            for n, (_, i, j) in enumerate(ranked):
                if routed or n == 0:
                    results.append(self._routed_entry(i, j))
                else:
                    e = self._entry(i, self.lset.candidates[i][j], None, None)
                    e["travel_m"] = ranked[n][0]
                    results.append(e)
            reached = {i for _, i, _ in ranked}
            results += [self._entry(i, None, None, None) for i in members if i not in reached]
        for e in results:
            i = self.lset.by_id[e["landmark"]["id"]]
            if i in gaps:
                e["reference_id"] = int(self.lset.landmarks[gaps[i][1]].id)
                e["gap_m"] = gaps[i][0]
        if self.count is not None:
            results = results[: self.count]
        return members, results

    def _where(self) -> dict[str, Any]:
        members, results = self._listing(routed=False)
        msg = f"{len(members)} {self._class_words(len(members))}" + (
            f"; nearest by route: landmark {results[0]['landmark']['id']}"
            if self.start is not None and results and results[0]["travel_m"] is not None
            else ""
        )
        return self._summary(members, results, msg)

    def _list(self) -> dict[str, Any]:
        members, results = self._listing(routed=False)
        return self._summary(members, results, f"{len(members)} {self._class_words(len(members))}")

    def _count(self) -> dict[str, Any]:
        members, _ = self._near_reference(self._members(self.parsed.class_name))
        by_class: dict[str, int] = {}
        for i in members:
            c = self.lset.landmarks[i].class_name
            by_class[c] = by_class.get(c, 0) + 1
        results = [self._entry(i, None, None, None) for i in sorted(members, key=lambda i: self.lset.landmarks[i].id)]
        out = self._summary(members, results, f"{len(members)} {self._class_words(len(members))}")
        out["count"] = len(members)
        out["by_class"] = by_class
        return out

    def _relative(self) -> dict[str, Any]:
        refs = set(self._reference_members())
        members = [i for i in self._members(self.parsed.class_name) if i not in refs]
        _, gaps = self._near_reference(members)
        order = sorted(gaps, key=lambda i: gaps[i][0])
        if self.parsed.plural:
            chosen = [i for i in order if gaps[i][0] <= self.engine.near_m] or order[:1]
        else:
            chosen = order[: self.count or 1]
        if self.count is not None:
            chosen = chosen[: self.count]
        results = []
        for i in chosen:
            results.append(self._route_to(i))
            results[-1]["reference_id"] = int(self.lset.landmarks[gaps[i][1]].id)
            results[-1]["gap_m"] = gaps[i][0]
        what = self._class_words()
        ref = self.parsed.reference
        ref_words = (
            f"landmark {ref.landmark_id}" if ref and ref.landmark_id is not None
            else (ref.class_name or "landmark").replace("_", " ") if ref else "?"
        )  # fmt: skip
        msg = (
            f"{what} nearest to {ref_words}: landmark {results[0]['landmark']['id']}, {results[0]['gap_m']:.1f} m apart"
            if results
            else f"no {what} near {ref_words}"
        )
        return self._summary(members, results, msg)

    def _by_id(self) -> dict[str, Any]:
        ref = self.parsed.reference
        assert ref is not None
        i = self._landmark_index(ref.landmark_id, ref.class_name)
        e = self._route_to(i)
        state = "reachable" if e["reachable"] else "not reachable" if e["reachable"] is False else "found"
        return self._summary([i], [e], f"landmark {ref.landmark_id} ({self.lset.landmarks[i].class_name}): {state}")

    def _route_to(self, i: int) -> dict[str, Any]:
        if self.start is None:
            return self._entry(i, None, None, None)
        ranked = self._ranked_from_start([i])
        if not ranked:
            return self._entry(i, None, None, None)
        _, _, j = ranked[0]
        return self._routed_entry(i, j)
