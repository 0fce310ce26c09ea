"""Landmarks: a map's landmarks (filtered, or as GeoJSON), one landmark with its history, and the operator's
corrections (add, relabel, verify, move or resize, notes, delete, merge, split).

A correction changes the map's registrar and the database together, under the map's lock: the registrar
applies it, the events are stored in one transaction, and only then are they published; a failed write
reloads the registrar from the database, so the two never disagree.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from typing import Annotated, Any

from fastapi import APIRouter, Query, Request, Response
from sqlalchemy.orm import Session

from app.api.common import (
    CLASS_LIST_PATTERN,
    STATE_PATTERN,
    ApiError,
    EvidenceOut,
    LandmarkCreate,
    LandmarkDetail,
    LandmarkOut,
    LandmarkPatch,
    MergeIn,
    error_responses,
)
from app.api.deps import (
    API,
    MAX_ID,
    Id,
    Operator,
    Reader,
    ServiceDep,
    SessionDep,
    check_map_access,
    find_landmark,
    find_map,
    may_see_map,
)
from app.api.forward import owned
from app.db import store
from app.db.models import EvidenceRow, LandmarkRow
from app.service import Service
from engine.classes import CLASSES
from engine.errors import SemmapError
from engine.footprint import Footprint
from engine.registration import LandmarkEvent, Registrar

router = APIRouter(prefix=API, tags=["landmarks"])

ClassFilter = Annotated[
    str | None, Query(alias="class", pattern=CLASS_LIST_PATTERN, description="class name(s), comma-separated")
]
StateFilter = Annotated[
    str | None, Query(pattern=STATE_PATTERN, description="confirmed (default), retired, deleted or all")
]
STATES = ("confirmed", "retired", "deleted", "all")
NoteQuery = Annotated[
    str | None, Query(max_length=500, description="why this correction is made (kept in the landmark's history)")
]


# ------------------------------------------------------------------ reading
def _parse_bbox(bbox: str | None) -> tuple[float, float, float, float] | None:
    if not bbox:
        return None
    try:
        x0, y0, x1, y1 = (float(v) for v in bbox.split(","))
    except ValueError as exc:
        raise ApiError(400, "invalid_input", f"bbox must be 'xmin,ymin,xmax,ymax' in metres, got {bbox!r}") from exc
    if not all(math.isfinite(v) for v in (x0, y0, x1, y1)) or x0 > x1 or y0 > y1:
        raise ApiError(400, "invalid_input", f"bbox needs finite xmin <= xmax and ymin <= ymax, got {bbox!r}")
    return x0, y0, x1, y1


def query_landmarks(
    db: Session,
    map_id: int,
    class_name: str | None,
    state: str | None,
    bbox: str | None,
    min_confidence: float | None,
    since_ns: int | None,
) -> list[LandmarkRow]:
    """The landmarks a listing's query parameters select (a 400 names what is wrong with them)."""
    names = [c.strip() for c in (class_name or "").split(",") if c.strip()]
    bad = [c for c in names if c not in CLASSES]
    if bad:
        raise ApiError(400, "invalid_input", f"unknown class {bad}; known classes: {', '.join(CLASSES)}")
    st = state or "confirmed"
    if st not in STATES:
        raise ApiError(400, "invalid_input", f"state must be one of {STATES}, got {st!r}")
    return store.find_landmarks(
        db,
        map_id,
        classes=names,
        state=None if st == "all" else st,
        bbox=_parse_bbox(bbox),
        min_confidence=min_confidence,
        since_ns=since_ns,
    )


@router.get(
    "/maps/{map_ref}/landmarks",
    response_model=list[LandmarkOut],
    responses=error_responses(400, 404),
)
def list_landmarks(
    map_ref: str,
    db: SessionDep,
    p: Reader,
    class_name: ClassFilter = None,
    state: StateFilter = None,
    bbox: Annotated[str | None, Query(description="xmin,ymin,xmax,ymax in metres (footprint centre inside)")] = None,
    min_confidence: Annotated[float | None, Query(ge=0, le=1)] = None,
    since_ns: Annotated[int | None, Query(ge=0, le=MAX_ID, description="last seen at or after this stamp (ns)")] = None,
) -> list[dict[str, Any]]:
    m = find_map(db, map_ref)
    check_map_access(p, m.id)
    rows = query_landmarks(db, m.id, class_name, state, bbox, min_confidence, since_ns)
    return [store.landmark_json(r) for r in rows]


def _geojson_feature(r: LandmarkRow) -> dict[str, Any]:
    """The footprint as a closed polygon ring (map-frame metres), the landmark's fields as properties."""
    c, s = math.cos(r.yaw), math.sin(r.yaw)
    hl, hw = r.length / 2, r.width / 2
    ring = [
        [round(r.cx + c * a - s * b, 4), round(r.cy + s * a + c * b, 4)]
        for a, b in ((-hl, -hw), (hl, -hw), (hl, hw), (-hl, hw), (-hl, -hw))
    ]
    props = {k: v for k, v in store.landmark_json(r).items() if k not in ("footprint", "created_at", "updated_at")}
    props["yaw"] = r.yaw
    return {"type": "Feature", "id": r.id, "geometry": {"type": "Polygon", "coordinates": [ring]}, "properties": props}


@router.get(
    "/maps/{map_ref}/landmarks.geojson",
    responses={200: {"content": {"application/geo+json": {}}}, **error_responses(400, 404)},
    response_class=Response,
    summary="Landmark footprints as a GeoJSON FeatureCollection (map-frame metres, not WGS84)",
)
def landmarks_geojson(
    map_ref: str,
    db: SessionDep,
    p: Reader,
    class_name: ClassFilter = None,
    state: StateFilter = None,
) -> Response:
    m = find_map(db, map_ref)
    check_map_access(p, m.id)
    body = {
        "type": "FeatureCollection",
        "name": m.name,
        "crs_note": f"coordinates are metres in the map frame {m.frame_id!r} of map {m.name!r}, not longitude/latitude",
        "features": [_geojson_feature(r) for r in query_landmarks(db, m.id, class_name, state, None, None, None)],
    }
    return Response(json.dumps(body), media_type="application/geo+json")


@router.get("/landmarks/{landmark_id}", response_model=LandmarkDetail, responses=error_responses(404))
def get_landmark(landmark_id: Id, db: SessionDep, p: Reader) -> dict[str, Any]:
    row = find_landmark(db, landmark_id)
    check_map_access(p, row.map_id)
    return store.landmark_detail_json(row)


@router.get(
    "/landmarks/{landmark_id}/evidence",
    response_model=list[EvidenceOut],
    responses=error_responses(404),
    summary="Camera crops of the landmark's best observations (best first), each with the URL of its JPEG",
)
def list_evidence(landmark_id: Id, db: SessionDep, p: Reader) -> list[dict[str, Any]]:
    row = find_landmark(db, landmark_id)
    check_map_access(p, row.map_id)
    return [store.evidence_json(e) for e in store.list_evidence(db, landmark_id)]


@router.get(
    "/landmarks/{landmark_id}/evidence/{n}.jpg",
    response_class=Response,
    responses={200: {"content": {"image/jpeg": {}}, "description": "the crop, JPEG"}, **error_responses(404)},
    summary="One camera crop of the landmark (JPEG; n from its evidence list)",
)
def get_evidence(landmark_id: Id, n: Id, db: SessionDep, p: Reader) -> Response:
    row = find_landmark(db, landmark_id)
    check_map_access(p, row.map_id)
    ev = db.get(EvidenceRow, n)
    if ev is None or ev.landmark_id != landmark_id:
        raise ApiError(404, "not_found", f"landmark {landmark_id} has no evidence {n}")
    # A crop never changes once stored (a better one gets a new id), so the browser may keep it.
    return Response(ev.jpeg, media_type="image/jpeg", headers={"Cache-Control": "private, max-age=3600"})


# ------------------------------------------------------------------ corrections
Edit = Callable[[Registrar, int], list[LandmarkEvent]]
"""A correction: ``edit(registrar, engine_id)`` applies it and returns its events."""


def _engine_id(svc: Service, map_id: int, landmark_id: int) -> int:
    try:
        return svc.map_worker(map_id).engine_id(landmark_id)
    except KeyError as exc:
        raise ApiError(404, "not_found", f"landmark {landmark_id} is not in map {map_id}'s engine") from exc


def _correct(
    svc: Service, map_id: int, landmark_id: int, actor: str, edit: Edit, note: str | None = None
) -> list[dict[str, Any]]:
    """Apply ``edit`` through the map's worker (one transaction, with the operator's ``note`` on why in the
    landmark's history); returns the events as JSON."""
    return _correct_with_notes(svc, map_id, landmark_id, actor, edit, None, note)


def _correct_with_notes(
    svc: Service,
    map_id: int,
    landmark_id: int,
    actor: str,
    edit: Edit,
    notes: str | None,
    note: str | None = None,
) -> list[dict[str, Any]]:
    """:func:`_correct` with the operator's notes (the landmark's) and ``note`` (why this correction) written
    in the same transaction as the edit's events: all are stored or none is."""
    eid = _engine_id(svc, map_id, landmark_id)

    def also(db: Session, events: list[dict[str, Any]]) -> None:
        # ``note`` also on any landmark the edit made (a split's parts), so their history says why.
        made = [e["id"] for e in events if e.get("kind") == "created" and e.get("id") not in (None, landmark_id)]
        _write_notes(db, actor, landmark_id, notes, note, made)

    # Relabel and verify find the landmark before they change it, so an edit that raises has changed nothing: the
    # second step cannot fail where the first found the landmark.
    return _apply(svc, map_id, actor, lambda reg: edit(reg, eid), also)


def _write_notes(
    db: Session, actor: str, landmark_id: int, notes: str | None, note: str | None, also_on: Sequence[int] = ()
) -> None:
    """The landmark's ``notes`` (where given) and the correction's ``note`` on it and on ``also_on``."""
    if notes is not None:
        store.set_landmark_notes(find_landmark(db, landmark_id), notes, actor)
    if note:
        for i in [landmark_id, *also_on]:
            store.add_correction_note(find_landmark(db, i), note, actor)


def _apply(
    svc: Service,
    map_id: int,
    actor: str,
    action: Callable[[Registrar], list[LandmarkEvent]],
    also: Callable[[Session, list[dict[str, Any]]], None],
) -> list[dict[str, Any]]:
    """Run a correction through the map's worker (events and ``also``'s writes in one transaction); the engine's
    refusal is a 400; the 3D view is told."""
    try:
        out = svc.map_worker(map_id).correct(action, actor, also)
    except SemmapError as exc:
        raise ApiError(400, "invalid_input", str(exc)) from exc
    if svc.viewer is not None:
        svc.viewer.notify()
    return out


def _detail(svc: Service, landmark_id: int) -> dict[str, Any]:
    with svc.sessions() as db:
        return store.landmark_detail_json(find_landmark(db, landmark_id))


def _map_and_state(svc: Service, landmark_id: int) -> tuple[int, str]:
    """The landmark's map and state (a 404 when there is no such landmark)."""
    with svc.sessions() as db:
        row = find_landmark(db, landmark_id)
        return row.map_id, row.state


def _new_box(reg: Registrar, eid: int, body: LandmarkPatch) -> tuple[Footprint, float, float]:
    """The box a patch draws: its footprint and heights, and for what it leaves out the landmark's own as the
    registrar has it now (read under the map's lock, so no frame moves it in between)."""
    current = next((lm for lm in reg.landmarks(include_retired=True) if lm.id == eid), None)
    if current is None:
        raise SemmapError(f"landmark {eid} is not on this map")
    fp = current.footprint if body.footprint is None else Footprint(**body.footprint.model_dump())
    z_min = current.z_min if body.z_min is None else body.z_min
    z_max = current.z_max if body.z_max is None else body.z_max
    return fp, z_min, z_max


@router.post(
    "/maps/{map_ref}/landmarks",
    status_code=201,
    response_model=LandmarkDetail,
    responses=error_responses(400, 404),
    summary="Add an object the detector missed, as a box: a verified landmark that later sightings join",
)
async def add_landmark(map_ref: str, body: LandmarkCreate, svc: ServiceDep, p: Operator, request: Request) -> Any:
    def work() -> dict[str, Any]:
        with svc.sessions() as db:
            m = find_map(db, map_ref)
            check_map_access(p, m.id)
            map_id = m.id
        actor = f"operator:{p.name}"
        fp = Footprint(**body.footprint.model_dump())

        def also(db: Session, events: list[dict[str, Any]]) -> None:
            _write_notes(db, actor, events[0]["id"], body.notes, body.note)

        # The engine refuses an unknown class or a bad box (a 400) before it changes anything.
        out = _apply(svc, map_id, actor, lambda reg: [reg.add(body.class_name, fp, body.z_min, body.z_max)], also)
        return _detail(svc, out[0]["id"])

    return await owned(request, work)


@router.patch(
    "/landmarks/{landmark_id}",
    response_model=LandmarkDetail,
    responses=error_responses(400, 404, 409),
    summary="Operator corrections: relabel, pin as verified, move or resize (footprint, heights), notes",
)
async def patch_landmark(
    landmark_id: Id, body: LandmarkPatch, svc: ServiceDep, p: Operator, request: Request
) -> dict[str, Any]:
    """The fields given are applied together, in one transaction: all of them or, on any failure, none."""

    def work() -> dict[str, Any]:
        map_id, state = _map_and_state(svc, landmark_id)
        check_map_access(p, map_id)
        if state == "deleted":
            raise ApiError(409, "conflict", f"landmark {landmark_id} was deleted")
        if body.class_name is not None and body.class_name not in CLASSES:
            raise ApiError(400, "invalid_input", f"unknown class {body.class_name!r}; known: {', '.join(CLASSES)}")
        actor = f"operator:{p.name}"
        class_name, verified = body.class_name, body.verified
        box = body.footprint is not None or body.z_min is not None or body.z_max is not None

        def edit(reg: Registrar, eid: int) -> list[LandmarkEvent]:
            events = []
            if box:  # first: it is the step that may refuse its input, before anything changed
                events.append(reg.reshape(eid, *_new_box(reg, eid, body)))
            if class_name is not None:
                events.append(reg.relabel(eid, class_name))
            if verified is not None:
                events.append(reg.verify(eid, verified))
            return events

        if class_name is not None or verified is not None or box:
            _correct_with_notes(svc, map_id, landmark_id, actor, edit, body.notes, body.note)
        elif body.notes is not None or body.note:  # notes alone do not touch the registrar
            with svc.sessions.begin() as db:
                row = find_landmark(db, landmark_id)
                if body.notes is not None:
                    store.set_landmark_notes(row, body.notes, actor)
                if body.note:
                    store.add_correction_note(row, body.note, actor)
        return _detail(svc, landmark_id)

    result: dict[str, Any] = await owned(request, work)
    return result


@router.delete(
    "/landmarks/{landmark_id}",
    status_code=204,
    responses=error_responses(404),
    summary="Delete a false positive (the same object is not registered again)",
)
async def delete_landmark(
    landmark_id: Id, svc: ServiceDep, p: Operator, request: Request, note: NoteQuery = None
) -> Response:
    def work() -> None:
        map_id, state = _map_and_state(svc, landmark_id)
        check_map_access(p, map_id)
        if state != "deleted":
            _correct(svc, map_id, landmark_id, f"operator:{p.name}", lambda reg, eid: [reg.delete(eid)], note)

    forwarded = await owned(request, work)
    return forwarded if isinstance(forwarded, Response) else Response(status_code=204)


@router.post(
    "/landmarks/{landmark_id}/merge",
    response_model=LandmarkDetail,
    responses=error_responses(400, 404),
    summary="Merge another landmark into this one (two registrations of one object)",
)
async def merge_landmarks(
    landmark_id: Id, body: MergeIn, svc: ServiceDep, p: Operator, request: Request
) -> dict[str, Any]:
    def work() -> dict[str, Any]:
        with svc.sessions() as db:
            a = find_landmark(db, landmark_id)
            check_map_access(p, a.map_id)
            b = find_landmark(db, body.other)
            if a.map_id != b.map_id:
                if not may_see_map(p, b.map_id):  # a map-scoped key learns nothing of other maps
                    raise ApiError(404, "not_found", f"no landmark {body.other}")
                raise ApiError(400, "invalid_input", f"landmarks {a.id} and {b.id} are on different maps")
            map_id = a.map_id
        other = _engine_id(svc, map_id, body.other)
        _correct(svc, map_id, landmark_id, f"operator:{p.name}", lambda reg, eid: reg.merge(eid, other), body.note)
        return _detail(svc, landmark_id)

    merged: dict[str, Any] = await owned(request, work)
    return merged


@router.post(
    "/landmarks/{landmark_id}/split",
    response_model=list[LandmarkOut],
    responses=error_responses(400, 404),
    summary="Split a landmark that is two objects side by side (along its long side); returns the two new ones",
)
async def split_landmark(
    landmark_id: Id, svc: ServiceDep, p: Operator, request: Request, note: NoteQuery = None
) -> list[dict[str, Any]]:
    def work() -> list[dict[str, Any]]:
        map_id, _state = _map_and_state(svc, landmark_id)
        check_map_access(p, map_id)
        events = _correct(svc, map_id, landmark_id, f"operator:{p.name}", lambda reg, eid: reg.split(eid), note)
        ids = [e["id"] for e in events if e["kind"] == "created"]
        with svc.sessions() as db:
            return [store.landmark_json(find_landmark(db, i)) for i in ids]

    parts: list[dict[str, Any]] = await owned(request, work)
    return parts
