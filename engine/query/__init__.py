"""Plain-words landmark queries answered with Nav2-ready goals (no web, database or viewer imports).

Flow: words -> :class:`ParsedQuery` (:class:`QueryParser`, vocabulary as data in :class:`Vocabulary`)
-> candidates ranked by travel distance on the occupancy grid (:class:`GridPlanner`: obstacles inflated
by the robot radius, unknown space not traversable by default, 8-connected Dijkstra fields) -> a goal pose
at a class-aware standoff (:func:`goal_candidates`) -> a JSON-able answer.

Entry points
------------
``answer(query, landmarks, grid, start_xy=None, robot_id=None, robots=None, count=None,
landmarks_version=None) -> dict`` (module-level, one shared :class:`QueryEngine`; a service keeps its own
engine, e.g. one per process, with its own :class:`PlannerConfig`).

- ``query``: the words, or a :class:`ParsedQuery` from :func:`parse_query`.
- ``landmarks``: any sequence of objects with ``id``, ``class_name`` and ``footprint``
  (:class:`engine.registration.Landmark`, ground-truth objects); ``state`` tentative/retired/deleted skipped.
- ``grid``: :class:`engine.occupancy.OccupancyMap`. Caches are keyed by content hashes of the grid and of
  the landmarks' ids/classes/footprints, so changing either invalidates them; ``landmarks_version`` (any
  string that changes whenever the landmarks do, e.g. a database revision) skips hashing the landmarks.
- start: the robot named in the words ("to robot 2") or ``robot_id``, looked up in ``robots`` (id ->
  ``(x, y[, yaw])`` or ``{"x", "y"}``), else ``start_xy`` (map metres). nearest needs a start; where, list,
  count, relative and by id work without one (then no route: ``reachable``/``travel_m`` are None).
- ``count``: overrides how many results the words asked for.

Errors (all :class:`engine.errors.InputError`): :class:`UnknownClassError` (lists known classes and
suggestions), :class:`StartError` (start outside the map, in an obstacle or unknown space, or nearer than
the robot radius to one with no free cell within ``start_snap_m``), :class:`UnknownRobotError`,
:class:`UnknownLandmarkError`.

Answer (all intents; metres, radians, map frame)::

    {"query": str, "parse": ParsedQuery.to_dict(), "intent": str,
     "start": {"x", "y", "robot_id", "cell_x", "cell_y", "snapped_m"} | None,
     "results": [{"landmark": {"id", "class", "footprint": {"cx", "cy", "length", "width", "yaw"}, "z_min", "z_max"},
                  "reachable": bool | None, "travel_m": float | None, "straight_line_m": float | None,
                  "goal": PoseStamped-shaped dict | None, "goal_side": str | None,
                  "path": {"frame_id", "points": [[x, y], ...], "length_m"} | None,
                  "reason": str (when not reachable), "reference_id", "gap_m" (relative)}, ...],
     "total": int (landmarks considered), "unreachable": [{"id", "class", "straight_line_m", "reason"}],
     "message": str, "count": int and "by_class": {class: n} (count intent),
     "landmark", "reachable", "travel_m", "straight_line_m", "goal", "path": copies of results[0]'s (None if none)}

``goal`` is ``{"header": {"frame_id": "map"}, "pose": {"position": {x, y, z}, "orientation": {x, y, z, w}}}``:
a free, traversable cell reachable from the start, facing the landmark's centre. ``travel_m`` is the
length of ``path`` (from the start point through cell centres to the goal); ``straight_line_m`` the
distance from the start to the landmark's centre. Unreachable landmarks of the asked class are listed in
``unreachable`` with a reason (nearest) or appear in ``results`` with ``reachable: false`` (listings).

Speed: the nearest query grows one multi-source field per class from that class's goal cells once,
then any start is a lookup plus a walk along predecessors; ``bench.bench_query`` measures it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from engine.occupancy.mapio import OccupancyMap
from engine.query._answer import (
    QueryEngine,
    footprint_gap_m,
    landmark_dict,
    landmarks_key,
    pose_stamped,
)
from engine.query._errors import QueryError, StartError, UnknownClassError, UnknownLandmarkError, UnknownRobotError
from engine.query._goals import DEFAULT_STANDOFFS, GoalCandidate, SideRule, Standoff, goal_candidates
from engine.query._parser import Intent, ParsedQuery, QueryParser, Reference, ReferenceKind
from engine.query._planner import DistanceField, GridPlanner, PlannerConfig, grid_key
from engine.query._vocabulary import DEFAULT_SYNONYMS, Vocabulary
from engine.registration.serialize import LandmarkLike

_DEFAULT = QueryEngine()


def parse_query(text: str) -> ParsedQuery:
    """The structured reading of ``text`` with the default vocabulary."""
    return _DEFAULT.parse(text)


def answer(
    query: str | ParsedQuery,
    landmarks: Sequence[LandmarkLike],
    grid: OccupancyMap,
    start_xy: tuple[float, float] | None = None,
    robot_id: str | None = None,
    robots: Mapping[str, Any] | None = None,
    count: int | None = None,
    landmarks_version: str | None = None,
) -> dict[str, Any]:
    """Answer ``query`` with the shared default engine (see the module docstring for the shape)."""
    return _DEFAULT.answer(query, landmarks, grid, start_xy, robot_id, robots, count, landmarks_version)


__all__ = [
    "DEFAULT_STANDOFFS",
    "DEFAULT_SYNONYMS",
    "DistanceField",
    "GoalCandidate",
    "GridPlanner",
    "Intent",
    "LandmarkLike",
    "ParsedQuery",
    "PlannerConfig",
    "QueryEngine",
    "QueryError",
    "QueryParser",
    "Reference",
    "ReferenceKind",
    "SideRule",
    "Standoff",
    "StartError",
    "UnknownClassError",
    "UnknownLandmarkError",
    "UnknownRobotError",
    "Vocabulary",
    "answer",
    "footprint_gap_m",
    "goal_candidates",
    "grid_key",
    "landmark_dict",
    "landmarks_key",
    "parse_query",
    "pose_stamped",
]
