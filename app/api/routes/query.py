"""Plain-words queries on a map: which landmark, how far by route, and a Nav2 goal pose."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Query

from app.api.common import ApiError, error_responses, one_robot
from app.api.deps import API, Reader, ServiceDep, SessionDep, check_map_access, find_map
from app.service import Service
from engine.errors import SemmapError

router = APIRouter(prefix=f"{API}/maps", tags=["query"])


def _robot_poses(svc: Service, map_id: int) -> dict[str, Any]:
    """The live pose of every robot (connected, or seen this run) whose latest pose is on ``map_id``."""
    robots: dict[str, Any] = {}
    for rid in {*svc.streams, *svc.last_stats}:
        stats = svc.robot_stats(rid) or {}
        if stats.get("pose") and stats.get("map_id") == map_id:
            robots[rid] = tuple(stats["pose"])
    return robots


@router.get(
    "/{map_ref}/query",
    responses=error_responses(400, 404),
    summary="Plain-words query: which landmark, how far by route, and a Nav2 goal pose",
    description='`q` in plain words ("nearest fire extinguisher", "where is the evacuation box", "how many '
    'doors", "the bin next to the bench", "go to landmark 42"). The start is `robot` (a connected '
    "robot's live pose, or one named in the words) or `x`,`y` in map metres. The answer echoes the parse, "
    "ranks by travel distance on the occupancy grid and gives `goal` as a PoseStamped-shaped object.",
)
def query(
    map_ref: str,
    q: Annotated[str, Query(min_length=1, max_length=300, description="the question, in plain words")],
    db: SessionDep,
    svc: ServiceDep,
    p: Reader,
    robot_id: Annotated[str | None, Query(max_length=64, description="start at this robot's live pose")] = None,
    # The older spelling of robot_id, still accepted.
    robot: Annotated[str | None, Query(max_length=64, include_in_schema=False)] = None,
    x: Annotated[float | None, Query(description="start x, map metres")] = None,
    y: Annotated[float | None, Query(description="start y, map metres")] = None,
    count: Annotated[int | None, Query(ge=1, le=100)] = None,
) -> dict[str, Any]:
    robot = one_robot(robot_id, robot)
    m = find_map(db, map_ref)
    check_map_access(p, m.id)
    if (x is None) != (y is None):
        raise ApiError(400, "invalid_input", "give both x and y (map metres), or neither")
    start = (x, y) if x is not None and y is not None else None
    try:
        out = svc.queries.answer(db, m, q, start, robot, _robot_poses(svc, m.id), count)
    except SemmapError as exc:
        raise ApiError(400, "invalid_query", str(exc)) from exc
    if out.get("goal"):
        path = (out.get("path") or {}).get("points")
        if svc.viewer is not None:
            svc.viewer.set_goal(m.id, out["goal"], path)
        svc.bus.publish({"type": "query", "map_id": m.id, "query": q, "goal": out["goal"], "path": path})
    return out
