"""Robots (each with its live counters while it streams) and their mapping sessions."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from app.api.common import ApiError, RobotOut, SessionOut, error_responses, one_robot
from app.api.deps import API, MAX_ID, Id, Reader, ServiceDep, SessionDep, may_see_map, scope_map_id
from app.db import store
from app.db.models import RobotRow, SessionRow
from app.service import Service

router = APIRouter(prefix=API, tags=["robots"])


def _robot_out(svc: Service, row: RobotRow) -> RobotOut:
    stats = svc.robot_stats(row.id) or {"connected": False}
    return RobotOut(id=row.id, name=row.name, last_seen_at=row.last_seen_at, **stats)


@router.get("/robots", response_model=list[RobotOut], responses=error_responses())
def list_robots(db: SessionDep, svc: ServiceDep, p: Reader) -> list[RobotOut]:
    out = [_robot_out(svc, r) for r in store.list_robots(db)]
    return [r for r in out if may_see_map(p, r.map_id)]


@router.get("/robots/{robot_id}", response_model=RobotOut, responses=error_responses(404))
def get_robot(robot_id: str, db: SessionDep, svc: ServiceDep, p: Reader) -> RobotOut:
    row = db.get(RobotRow, robot_id)
    out = _robot_out(svc, row) if row is not None else None
    if out is None or not may_see_map(p, out.map_id):  # a robot on another map is no robot to a map-scoped key
        raise ApiError(404, "not_found", f"no robot {robot_id!r} has connected yet")
    return out


def _session_out(s: SessionRow) -> SessionOut:
    return SessionOut(
        id=s.id,
        robot_id=s.robot_id,
        map_id=s.map_id,
        started_at=s.started_at,
        ended_at=s.ended_at,
        last_seq=s.last_seq,
        frames_received=s.frames_received,
        frames_processed=s.frames_processed,
        frames_dropped=s.frames_dropped,
        frames_rejected=s.frames_rejected,
        detections=s.detections,
        landmarks_created=s.landmarks_created,
        raw_detections_per_landmark=(s.detections / s.landmarks_created) if s.landmarks_created else None,
    )


@router.get("/sessions", response_model=list[SessionOut], responses=error_responses())
def list_sessions(
    db: SessionDep,
    _p: Reader,
    robot_id: Annotated[str | None, Query(max_length=64, description="only this robot's sessions")] = None,
    # The older spelling of robot_id, still accepted.
    robot: Annotated[str | None, Query(max_length=64, include_in_schema=False)] = None,
    map_id: Annotated[int | None, Query(ge=1, le=MAX_ID)] = None,
) -> list[SessionOut]:
    rows = store.list_sessions(db, robot_id=one_robot(robot_id, robot), map_id=map_id, scope_map_id=scope_map_id(_p))
    return [_session_out(s) for s in rows]


@router.get("/sessions/{session_id}", response_model=SessionOut, responses=error_responses(404))
def get_session(session_id: Id, db: SessionDep, p: Reader) -> SessionOut:
    s = db.get(SessionRow, session_id)
    if s is None or not may_see_map(p, s.map_id):
        raise ApiError(404, "not_found", f"no session {session_id}")
    return _session_out(s)
