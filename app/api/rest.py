"""REST under ``/api/v1``: maps, landmarks (with operator corrections), robots, sessions, keys, health."""

from __future__ import annotations

import json
import math
import tempfile
import time
from pathlib import Path
from typing import Annotated, Any

import cv2
from fastapi import APIRouter, Depends, File, Form, Query, Request, Response, UploadFile
from fastapi import Path as PathParam
from fastapi.concurrency import run_in_threadpool
from sqlalchemy import func, select, text
from sqlalchemy.orm import Session

from app.api.common import (
    ADMIN,
    CLASS_LIST_PATTERN,
    OPERATOR,
    READ,
    STATE_PATTERN,
    ApiError,
    Health,
    KeyCreate,
    KeyCreated,
    KeyOut,
    LandmarkDetail,
    LandmarkOut,
    LandmarkPatch,
    MapCreate,
    MapOut,
    MergeIn,
    Ready,
    RobotOut,
    SessionOut,
    ViewerOut,
    api_key_of,
    error_responses,
    get_service,
)
from app.auth import Principal, create_key, hash_key, revoke
from app.db.models import ApiKeyRow, LandmarkRow, MapRow, RobotRow, SessionRow
from app.db.store import landmark_json, map_from_row, set_map_grid
from app.service import Service
from engine.classes import CLASSES
from engine.errors import MapFormatError, SemmapError
from engine.occupancy.mapio import MapMode, OccupancyMap, cells_to_image

router = APIRouter(prefix="/api/v1")
MAX_ID = 2**63 - 1
Id = Annotated[int, PathParam(ge=1, le=MAX_ID)]
MAX_UPLOAD = 64 * 1024 * 1024
VERSION = "0.1.0"


# ------------------------------------------------------------------ helpers
def _db(svc: Service = Depends(get_service)) -> Any:
    with svc.sessions() as db:
        yield db


def find_map(db: Session, ref: str) -> MapRow:
    # A map id is ASCII digits only ('¹'.isdigit() is true, int('¹') raises).
    row = db.get(MapRow, int(ref)) if ref.isascii() and ref.isdigit() and len(ref) < 19 else None
    if row is None:
        row = db.scalars(select(MapRow).where(MapRow.name == ref)).first()
    if row is None:
        names = db.scalars(select(MapRow.name).order_by(MapRow.name).limit(20)).all()
        raise ApiError(404, "not_found", f"no map {ref!r}; maps: {', '.join(names) or '(none yet)'}")
    return row


def map_out(db: Session, row: MapRow) -> MapOut:
    n = db.scalar(
        select(func.count())
        .select_from(LandmarkRow)
        .where(LandmarkRow.map_id == row.id, LandmarkRow.state == "confirmed")
    )
    return MapOut(
        id=row.id,
        name=row.name,
        description=row.description,
        frame_id=row.frame_id,
        resolution=row.resolution,
        origin=[row.origin_x, row.origin_y, row.origin_yaw],
        width=row.width,
        height=row.height,
        has_grid=row.cells is not None,
        landmarks=int(n or 0),
        created_at=row.created_at,
        updated_at=row.updated_at,
    )


def _landmark(db: Session, landmark_id: int) -> LandmarkRow:
    row = db.get(LandmarkRow, landmark_id)
    if row is None:
        raise ApiError(404, "not_found", f"no landmark {landmark_id}")
    return row


def _one_robot(robot_id: str | None, robot: str | None) -> str | None:
    """``robot_id`` (the name every answer uses), or its older spelling ``robot``; both must agree."""
    if robot_id is not None and robot is not None and robot_id != robot:
        raise ApiError(400, "invalid_input", f"robot_id {robot_id!r} and robot {robot!r} disagree; give robot_id only")
    return robot_id if robot_id is not None else robot


def _may_see_map(p: Principal, map_id: int | None) -> bool:
    return p.map_id is None or p.role == "admin" or p.map_id == map_id


def _check_map_access(p: Principal, map_id: int) -> None:
    if not _may_see_map(p, map_id):
        raise ApiError(403, "forbidden", f"this key is limited to map {p.map_id}")


# ------------------------------------------------------------------ health
@router.get("/health", response_model=Health, tags=["health"], summary="Liveness")
def health(svc: Service = Depends(get_service)) -> Health:
    return Health(status="ok", version=VERSION, uptime_s=round(time.time() - svc.started_at, 3))


@router.get("/ready", response_model=Ready, tags=["health"], summary="Readiness", responses=error_responses(503))
def ready(request: Request, response: Response, svc: Service = Depends(get_service)) -> Ready:
    """Ready or not for anyone (a load balancer's probe needs no key); the database, schema, detector and
    authentication mode only for a caller with a valid key (or in local development mode)."""
    from app.db.core import current_revision

    ok, revision = True, ""
    try:
        with svc.engine.connect() as conn:
            conn.execute(text("SELECT 1"))
        revision = current_revision(svc.engine) or ""
        ok = revision == svc.schema
    except Exception:
        ok = False
    if not ok:
        response.status_code = 503
    if svc.keys.principal(api_key_of(request.headers, request.query_params)) is None:
        return Ready(ready=ok)
    return Ready(
        ready=ok,
        database=svc.engine.url.render_as_string(hide_password=True),
        schema_revision=revision,
        detector=svc.detector_name,
        robots_connected=len(svc.streams),
        dev_mode=svc.keys.dev_mode,
    )


@router.get(
    "/viewer", response_model=ViewerOut, tags=["health"], summary="Where the 3D view runs", responses=error_responses()
)
def viewer(request: Request, svc: Service = Depends(get_service), p: Principal = READ) -> ViewerOut:
    """The 3D view's address on this origin, with a token for the caller's key (``app.api.viewer_proxy``)."""
    from app.api.viewer_proxy import issue_token, may_open

    v = getattr(svc, "viewer", None)
    if v is None:
        return ViewerOut(enabled=False, url=None, port=None)
    if not may_open(p):
        raise ApiError(403, "forbidden", "the 3D view shows every map: a key limited to one map cannot open it")
    key = api_key_of(request.headers, request.query_params)
    token = issue_token(request, None if svc.keys.dev_mode or not key else hash_key(key))
    return ViewerOut(enabled=True, url=f"/viewer/?token={token}", port=v.port)


@router.get("/classes", tags=["health"], summary="The landmark classes and their display colours")
def classes() -> list[dict[str, Any]]:
    from app.viewer import CLASS_COLORS

    return [{"name": c, "color": "#{:02x}{:02x}{:02x}".format(*CLASS_COLORS[c])} for c in CLASSES]


# ------------------------------------------------------------------ maps
@router.get("/maps", response_model=list[MapOut], tags=["maps"], responses=error_responses())
def list_maps(db: Session = Depends(_db), p: Principal = READ) -> list[MapOut]:
    q = select(MapRow).order_by(MapRow.id)
    if p.map_id is not None and p.role != "admin":
        q = q.where(MapRow.id == p.map_id)
    return [map_out(db, r) for r in db.scalars(q)]


@router.post("/maps", response_model=MapOut, status_code=201, tags=["maps"], responses=error_responses(409))
def create_map(body: MapCreate, db: Session = Depends(_db), _p: Principal = ADMIN) -> MapOut:
    if db.scalars(select(MapRow).where(MapRow.name == body.name)).first() is not None:
        raise ApiError(409, "conflict", f"a map named {body.name!r} exists already")
    row = MapRow(name=body.name, description=body.description)
    db.add(row)
    db.commit()
    return map_out(db, row)


def _read_upload(upload: UploadFile, what: str) -> bytes:
    data = upload.file.read(MAX_UPLOAD + 1)
    if len(data) > MAX_UPLOAD:
        raise ApiError(413, "too_large", f"{what} is larger than {MAX_UPLOAD // (1024 * 1024)} MiB")
    if not data:
        raise ApiError(400, "invalid_input", f"{what} is empty")
    return data


def parse_map_upload(yaml_bytes: bytes, image_bytes: bytes, image_name: str) -> OccupancyMap:
    """A map_server YAML + image, read exactly as Nav2 would (through the engine's loader)."""
    import yaml

    try:
        meta = yaml.safe_load(yaml_bytes.decode("utf-8"))
    except (UnicodeDecodeError, yaml.YAMLError) as exc:
        raise ApiError(400, "invalid_input", f"map YAML cannot be parsed: {exc}") from exc
    if not isinstance(meta, dict):
        raise ApiError(400, "invalid_input", "map YAML must be a mapping (map_server format)")
    suffix = Path(image_name or str(meta.get("image", "map.pgm"))).suffix or ".pgm"
    with tempfile.TemporaryDirectory() as tmp:
        img = Path(tmp) / f"map{suffix}"
        img.write_bytes(image_bytes)
        meta["image"] = img.name
        y = Path(tmp) / "map.yaml"
        y.write_text(yaml.safe_dump(meta))
        try:
            return OccupancyMap.load(y)
        except MapFormatError as exc:
            raise ApiError(400, "invalid_map", str(exc).replace(str(Path(tmp)) + "/", "")) from exc


@router.post(
    "/maps/import",
    response_model=MapOut,
    status_code=201,
    tags=["maps"],
    summary="Import a map_server map (YAML + image); replaces the grid of an existing map of that name",
    responses=error_responses(400, 413),
)
def import_map(
    name: str = Form(..., min_length=1, max_length=120),
    yaml_file: UploadFile = File(..., alias="yaml", description="map_server YAML"),
    image: UploadFile = File(..., description="the PGM/PNG image the YAML names"),
    description: str = Form(""),
    db: Session = Depends(_db),
    _p: Principal = ADMIN,
    svc: Service = Depends(get_service),
) -> MapOut:
    grid = parse_map_upload(_read_upload(yaml_file, "yaml"), _read_upload(image, "image"), image.filename or "")
    row = db.scalars(select(MapRow).where(MapRow.name == name)).first()
    if row is None:
        row = MapRow(name=name, description=description)
        db.add(row)
    elif description:
        row.description = description
    set_map_grid(row, grid)
    db.commit()
    svc.map_grid_changed(row.id, grid)
    return map_out(db, row)


@router.get("/maps/{map_ref}", response_model=MapOut, tags=["maps"], responses=error_responses(404))
def get_map(map_ref: str, db: Session = Depends(_db), p: Principal = READ) -> MapOut:
    row = find_map(db, map_ref)
    _check_map_access(p, row.id)
    return map_out(db, row)


@router.delete("/maps/{map_ref}", status_code=204, tags=["maps"], responses=error_responses(404, 409))
def delete_map(
    map_ref: str, db: Session = Depends(_db), svc: Service = Depends(get_service), _p: Principal = ADMIN
) -> Response:
    row = find_map(db, map_ref)
    map_id, name = row.id, row.name
    db.rollback()  # the deletion is the service's, under the map's gate (exclusive of a robot's hello)
    busy = svc.delete_map(map_id)
    if busy:
        raise ApiError(409, "conflict", f"robots {busy} are streaming to map {name!r}; stop them first")
    svc.keys.invalidate()  # its map-scoped keys went with it
    return Response(status_code=204)


def _grid(row: MapRow) -> OccupancyMap:
    grid = map_from_row(row)
    if grid is None:
        raise ApiError(
            404, "no_grid", f"map {row.name!r} has no occupancy grid yet: import one (POST /api/v1/maps/import)"
        )
    return grid


@router.get(
    "/maps/{map_ref}/occupancy.png",
    tags=["maps"],
    responses={200: {"content": {"image/png": {}}}, **error_responses(404)},
    response_class=Response,
    summary="The occupancy grid as a PNG (north up: row 0 of the image is the top of the map)",
)
def occupancy_png(map_ref: str, db: Session = Depends(_db), p: Principal = READ) -> Response:
    row = find_map(db, map_ref)
    _check_map_access(p, row.id)
    grid = _grid(row)
    img = cells_to_image(grid.data, MapMode.TRINARY, grid.occupied_thresh, grid.free_thresh)
    _ok, buf = cv2.imencode(".png", img)
    return Response(buf.tobytes(), media_type="image/png")


@router.get(
    "/maps/{map_ref}/export/map.yaml",
    tags=["maps"],
    response_class=Response,
    responses={200: {"content": {"text/yaml": {}}}, **error_responses(404)},
    summary="map_server YAML (its image: export/map.pgm)",
)
def export_yaml(map_ref: str, db: Session = Depends(_db), p: Principal = READ) -> Response:
    row = find_map(db, map_ref)
    _check_map_access(p, row.id)
    grid = _grid(row)
    with tempfile.TemporaryDirectory() as tmp:
        y = grid.save(Path(tmp) / "map")
        return Response(y.read_text(), media_type="text/yaml")


@router.get(
    "/maps/{map_ref}/export/map.pgm",
    tags=["maps"],
    response_class=Response,
    responses={200: {"content": {"image/x-portable-graymap": {}}}, **error_responses(404)},
)
def export_pgm(map_ref: str, db: Session = Depends(_db), p: Principal = READ) -> Response:
    row = find_map(db, map_ref)
    _check_map_access(p, row.id)
    grid = _grid(row)
    with tempfile.TemporaryDirectory() as tmp:
        grid.save(Path(tmp) / "map")
        return Response((Path(tmp) / "map.pgm").read_bytes(), media_type="image/x-portable-graymap")


# ------------------------------------------------------------------ landmarks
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
    q = select(LandmarkRow).where(LandmarkRow.map_id == map_id)
    if class_name:
        names = [c.strip() for c in class_name.split(",") if c.strip()]
        bad = [c for c in names if c not in CLASSES]
        if bad:
            raise ApiError(400, "invalid_input", f"unknown class {bad}; known classes: {', '.join(CLASSES)}")
        q = q.where(LandmarkRow.class_name.in_(names))
    states = ("confirmed", "retired", "deleted", "all")
    st = state or "confirmed"
    if st not in states:
        raise ApiError(400, "invalid_input", f"state must be one of {states}, got {st!r}")
    if st != "all":
        q = q.where(LandmarkRow.state == st)
    box = _parse_bbox(bbox)
    if box is not None:
        q = q.where(LandmarkRow.cx.between(box[0], box[2]), LandmarkRow.cy.between(box[1], box[3]))
    if min_confidence is not None:
        q = q.where(LandmarkRow.confidence >= min_confidence)
    if since_ns is not None:
        q = q.where(LandmarkRow.last_seen_ns >= since_ns)
    return list(db.scalars(q.order_by(LandmarkRow.id)))


@router.get(
    "/maps/{map_ref}/landmarks",
    response_model=list[LandmarkOut],
    tags=["landmarks"],
    responses=error_responses(400, 404),
)
def list_landmarks(
    map_ref: str,
    class_name: str | None = Query(
        None, alias="class", pattern=CLASS_LIST_PATTERN, description="class name(s), comma-separated"
    ),
    state: str | None = Query(None, pattern=STATE_PATTERN, description="confirmed (default), retired, deleted or all"),
    bbox: str | None = Query(None, description="xmin,ymin,xmax,ymax in metres (footprint centre inside)"),
    min_confidence: float | None = Query(None, ge=0, le=1),
    since_ns: int | None = Query(None, ge=0, le=MAX_ID, description="last seen at or after this stamp (ns)"),
    db: Session = Depends(_db),
    p: Principal = READ,
) -> list[dict[str, Any]]:
    m = find_map(db, map_ref)
    _check_map_access(p, m.id)
    return [landmark_json(r) for r in query_landmarks(db, m.id, class_name, state, bbox, min_confidence, since_ns)]


@router.get(
    "/maps/{map_ref}/landmarks.geojson",
    tags=["landmarks"],
    responses={200: {"content": {"application/geo+json": {}}}, **error_responses(400, 404)},
    response_class=Response,
    summary="Landmark footprints as a GeoJSON FeatureCollection (map-frame metres, not WGS84)",
)
def landmarks_geojson(
    map_ref: str,
    class_name: str | None = Query(
        None, alias="class", pattern=CLASS_LIST_PATTERN, description="class name(s), comma-separated"
    ),
    state: str | None = Query(None, pattern=STATE_PATTERN, description="confirmed (default), retired, deleted or all"),
    db: Session = Depends(_db),
    p: Principal = READ,
) -> Response:
    m = find_map(db, map_ref)
    _check_map_access(p, m.id)
    features = []
    for r in query_landmarks(db, m.id, class_name, state, None, None, None):
        c, s = math.cos(r.yaw), math.sin(r.yaw)
        hl, hw = r.length / 2, r.width / 2
        ring = [
            [round(r.cx + c * a - s * b, 4), round(r.cy + s * a + c * b, 4)]
            for a, b in ((-hl, -hw), (hl, -hw), (hl, hw), (-hl, hw), (-hl, -hw))
        ]
        props = {k: v for k, v in landmark_json(r).items() if k not in ("footprint", "created_at", "updated_at")}
        props["yaw"] = r.yaw
        features.append(
            {"type": "Feature", "id": r.id, "geometry": {"type": "Polygon", "coordinates": [ring]}, "properties": props}
        )
    body = {
        "type": "FeatureCollection",
        "name": m.name,
        "crs_note": f"coordinates are metres in the map frame {m.frame_id!r} of map {m.name!r}, not longitude/latitude",
        "features": features,
    }
    return Response(json.dumps(body), media_type="application/geo+json")


@router.get(
    "/landmarks/{landmark_id}", response_model=LandmarkDetail, tags=["landmarks"], responses=error_responses(404)
)
def get_landmark(landmark_id: Id, db: Session = Depends(_db), p: Principal = READ) -> dict[str, Any]:
    row = _landmark(db, landmark_id)
    _check_map_access(p, row.map_id)
    out = landmark_json(row)
    out["history"] = [
        {
            "id": h.id,
            "at": h.at,
            "stamp_ns": h.stamp_ns,
            "kind": h.kind,
            "actor": h.actor,
            "session_id": h.session_id,
            "detail": h.detail if isinstance(h.detail, dict) else {"value": h.detail},
        }
        for h in row.history
    ]
    return out


def _engine_id(svc: Service, map_id: int, landmark_id: int) -> int:
    try:
        return svc.map_worker(map_id).engine_id(landmark_id)
    except KeyError as exc:
        raise ApiError(404, "not_found", f"landmark {landmark_id} is not in map {map_id}'s engine") from exc


def _correct(svc: Service, map_id: int, landmark_id: int, actor: str, fn: Any) -> list[dict[str, Any]]:
    """Apply ``fn(registrar, engine_id)`` as an operator correction; returns the events as JSON."""
    eid = _engine_id(svc, map_id, landmark_id)
    try:
        events: list[dict[str, Any]] = svc.map_worker(map_id).correct(lambda reg: fn(reg, eid), actor)
    except SemmapError as exc:
        raise ApiError(400, "invalid_input", str(exc)) from exc
    return events


@router.patch(
    "/landmarks/{landmark_id}",
    response_model=LandmarkDetail,
    tags=["landmarks"],
    responses=error_responses(400, 404, 409),
    summary="Operator corrections: relabel, pin as verified, notes",
)
async def patch_landmark(
    landmark_id: Id, body: LandmarkPatch, svc: Service = Depends(get_service), p: Principal = OPERATOR
) -> dict[str, Any]:
    def work() -> dict[str, Any]:
        with svc.sessions() as db:
            row = _landmark(db, landmark_id)
            map_id, state = row.map_id, row.state
        _check_map_access(p, map_id)
        if state == "deleted":
            raise ApiError(409, "conflict", f"landmark {landmark_id} was deleted")
        actor = f"operator:{p.name}"
        if body.class_name is not None:
            if body.class_name not in CLASSES:
                raise ApiError(400, "invalid_input", f"unknown class {body.class_name!r}; known: {', '.join(CLASSES)}")
            _correct(svc, map_id, landmark_id, actor, lambda reg, eid: [reg.relabel(eid, body.class_name)])
        if body.verified is not None:
            _correct(svc, map_id, landmark_id, actor, lambda reg, eid: [reg.verify(eid, body.verified)])
        if body.notes is not None:
            from app.db.models import HistoryRow

            with svc.sessions.begin() as db:
                row = _landmark(db, landmark_id)
                # ``before`` / ``after`` are maps in every history row (an engine row's hold the footprint).
                detail = {"before": {"notes": row.notes}, "after": {"notes": body.notes}}
                row.history.append(HistoryRow(kind="notes", actor=actor[:120], detail=detail))
                row.notes = body.notes
        with svc.sessions() as db:
            return get_landmark(landmark_id, db, p)

    return await run_in_threadpool(work)


@router.delete(
    "/landmarks/{landmark_id}",
    status_code=204,
    tags=["landmarks"],
    responses=error_responses(404),
    summary="Delete a false positive (the same object is not registered again)",
)
async def delete_landmark(landmark_id: Id, svc: Service = Depends(get_service), p: Principal = OPERATOR) -> Response:
    def work() -> None:
        with svc.sessions() as db:
            row = _landmark(db, landmark_id)
            map_id, state = row.map_id, row.state
        _check_map_access(p, map_id)
        if state != "deleted":
            _correct(svc, map_id, landmark_id, f"operator:{p.name}", lambda reg, eid: [reg.delete(eid)])

    await run_in_threadpool(work)
    return Response(status_code=204)


@router.post(
    "/landmarks/{landmark_id}/merge",
    response_model=LandmarkDetail,
    tags=["landmarks"],
    responses=error_responses(400, 404),
    summary="Merge another landmark into this one (two registrations of one object)",
)
async def merge_landmarks(
    landmark_id: Id, body: MergeIn, svc: Service = Depends(get_service), p: Principal = OPERATOR
) -> dict[str, Any]:
    def work() -> dict[str, Any]:
        with svc.sessions() as db:
            a = _landmark(db, landmark_id)
            _check_map_access(p, a.map_id)
            b = _landmark(db, body.other)
            if a.map_id != b.map_id:
                if not _may_see_map(p, b.map_id):  # a map-scoped key learns nothing of other maps
                    raise ApiError(404, "not_found", f"no landmark {body.other}")
                raise ApiError(400, "invalid_input", f"landmarks {a.id} and {b.id} are on different maps")
            map_id = a.map_id
        other = _engine_id(svc, map_id, body.other)
        _correct(svc, map_id, landmark_id, f"operator:{p.name}", lambda reg, eid: reg.merge(eid, other))
        with svc.sessions() as db:
            return get_landmark(landmark_id, db, p)

    return await run_in_threadpool(work)


@router.post(
    "/landmarks/{landmark_id}/split",
    response_model=list[LandmarkOut],
    tags=["landmarks"],
    responses=error_responses(400, 404),
    summary="Split a landmark that is two objects side by side (along its long side); returns the two new ones",
)
async def split_landmark(
    landmark_id: Id, svc: Service = Depends(get_service), p: Principal = OPERATOR
) -> list[dict[str, Any]]:
    def work() -> list[dict[str, Any]]:
        with svc.sessions() as db:
            map_id = _landmark(db, landmark_id).map_id
        _check_map_access(p, map_id)
        events = _correct(svc, map_id, landmark_id, f"operator:{p.name}", lambda reg, eid: reg.split(eid))
        ids = [e["id"] for e in events if e["kind"] == "created"]
        with svc.sessions() as db:
            return [landmark_json(_landmark(db, i)) for i in ids]

    return await run_in_threadpool(work)


# ------------------------------------------------------------------ queries
@router.get(
    "/maps/{map_ref}/query",
    tags=["query"],
    responses=error_responses(400, 404),
    summary="Plain-words query: which landmark, how far by route, and a Nav2 goal pose",
    description='`q` in plain words ("nearest fire extinguisher", "where is the evacuation box", "how many '
    'doors", "the bin next to the bench", "go to landmark 42"). The start is `robot` (a connected '
    "robot's live pose, or one named in the words) or `x`,`y` in map metres. The answer echoes the parse, "
    "ranks by travel distance on the occupancy grid and gives `goal` as a PoseStamped-shaped object.",
)
def query(
    map_ref: str,
    q: str = Query(..., min_length=1, max_length=300, description="the question, in plain words"),
    robot_id: str | None = Query(None, max_length=64, description="start at this robot's live pose"),
    robot: str | None = Query(None, max_length=64, include_in_schema=False),  # the older spelling of robot_id
    x: float | None = Query(None, description="start x, map metres"),
    y: float | None = Query(None, description="start y, map metres"),
    count: int | None = Query(None, ge=1, le=100),
    db: Session = Depends(_db),
    svc: Service = Depends(get_service),
    p: Principal = READ,
) -> dict[str, Any]:
    robot = _one_robot(robot_id, robot)
    m = find_map(db, map_ref)
    _check_map_access(p, m.id)
    if (x is None) != (y is None):
        raise ApiError(400, "invalid_input", "give both x and y (map metres), or neither")
    robots: dict[str, Any] = {}
    for rid in {*svc.streams, *svc.last_stats}:
        stats = svc.robot_stats(rid) or {}
        if stats.get("pose") and stats.get("map_id") == m.id:
            robots[rid] = tuple(stats["pose"])
    try:
        out = svc.queries.answer(db, m, q, (x, y) if x is not None and y is not None else None, robot, robots, count)
    except SemmapError as exc:
        raise ApiError(400, "invalid_query", str(exc)) from exc
    if out.get("goal"):
        path = (out.get("path") or {}).get("points")
        if svc.viewer is not None:
            svc.viewer.set_goal(m.id, out["goal"], path)
        svc.bus.publish({"type": "query", "map_id": m.id, "query": q, "goal": out["goal"], "path": path})
    return out


# ------------------------------------------------------------------ robots and sessions
def _robot_out(svc: Service, row: RobotRow) -> RobotOut:
    stats = svc.robot_stats(row.id) or {"connected": False}
    return RobotOut(id=row.id, name=row.name, last_seen_at=row.last_seen_at, **stats)


@router.get("/robots", response_model=list[RobotOut], tags=["robots"], responses=error_responses())
def list_robots(db: Session = Depends(_db), svc: Service = Depends(get_service), p: Principal = READ) -> list[RobotOut]:
    out = [_robot_out(svc, r) for r in db.scalars(select(RobotRow).order_by(RobotRow.id))]
    return [r for r in out if _may_see_map(p, r.map_id)]


@router.get("/robots/{robot_id}", response_model=RobotOut, tags=["robots"], responses=error_responses(404))
def get_robot(
    robot_id: str, db: Session = Depends(_db), svc: Service = Depends(get_service), p: Principal = READ
) -> RobotOut:
    row = db.get(RobotRow, robot_id)
    out = _robot_out(svc, row) if row is not None else None
    if out is None or not _may_see_map(p, out.map_id):  # a robot on another map is no robot to a map-scoped key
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


@router.get("/sessions", response_model=list[SessionOut], tags=["robots"], responses=error_responses())
def list_sessions(
    robot_id: str | None = Query(None, max_length=64, description="only this robot's sessions"),
    robot: str | None = Query(None, max_length=64, include_in_schema=False),  # the older spelling of robot_id
    map_id: int | None = Query(None, ge=1, le=MAX_ID),
    db: Session = Depends(_db),
    _p: Principal = READ,
) -> list[SessionOut]:
    robot = _one_robot(robot_id, robot)
    q = select(SessionRow).order_by(SessionRow.id)
    if _p.map_id is not None and _p.role != "admin":
        q = q.where(SessionRow.map_id == _p.map_id)
    if robot:
        q = q.where(SessionRow.robot_id == robot)
    if map_id is not None:
        q = q.where(SessionRow.map_id == map_id)
    return [_session_out(s) for s in db.scalars(q)]


@router.get("/sessions/{session_id}", response_model=SessionOut, tags=["robots"], responses=error_responses(404))
def get_session(session_id: Id, db: Session = Depends(_db), p: Principal = READ) -> SessionOut:
    s = db.get(SessionRow, session_id)
    if s is None or not _may_see_map(p, s.map_id):
        raise ApiError(404, "not_found", f"no session {session_id}")
    return _session_out(s)


# ------------------------------------------------------------------ keys
def _key_out(row: ApiKeyRow) -> dict[str, Any]:
    return {
        "id": row.id,
        "name": row.name,
        "role": row.role,
        "robot_id": row.robot_id,
        "map_id": row.map_id,
        "created_at": row.created_at,
        "revoked_at": row.revoked_at,
    }


@router.get("/keys", response_model=list[KeyOut], tags=["keys"], responses=error_responses())
def list_keys(db: Session = Depends(_db), _p: Principal = ADMIN) -> list[dict[str, Any]]:
    return [_key_out(r) for r in db.scalars(select(ApiKeyRow).order_by(ApiKeyRow.id))]


@router.post("/keys", response_model=KeyCreated, status_code=201, tags=["keys"], responses=error_responses(400))
def add_key(
    body: KeyCreate, db: Session = Depends(_db), svc: Service = Depends(get_service), _p: Principal = ADMIN
) -> dict[str, Any]:
    if body.map_id is not None and db.get(MapRow, body.map_id) is None:
        raise ApiError(400, "invalid_input", f"map_id {body.map_id}: no such map")
    try:
        row, key = create_key(db, body.name, body.role, body.robot_id, body.map_id, body.any_map)
    except ValueError as exc:
        raise ApiError(400, "invalid_input", str(exc)) from exc
    db.commit()
    svc.keys.invalidate()
    return {**_key_out(row), "key": key}


@router.delete("/keys/{key_id}", status_code=204, tags=["keys"], responses=error_responses(404))
def delete_key(
    key_id: Id, db: Session = Depends(_db), svc: Service = Depends(get_service), _p: Principal = ADMIN
) -> Response:
    if not revoke(db, key_id):
        raise ApiError(404, "not_found", f"no key {key_id}")
    db.commit()
    svc.keys.invalidate()
    return Response(status_code=204)
