"""Liveness, readiness, where the 3D view runs, and the landmark classes with their display colours."""

from __future__ import annotations

import time
from typing import Any

from fastapi import APIRouter, Request, Response

from app.api.common import ApiError, Health, Ready, ViewerFocusIn, ViewerOut, api_key_of, error_responses
from app.api.deps import API, Reader, ServiceDep, SessionDep, find_landmark, find_map
from app.auth import Principal, hash_key
from app.db.core import check_ready
from engine.classes import CLASSES, class_color_hex

VERSION = "0.1.0"

router = APIRouter(prefix=API, tags=["health"])


@router.get("/health", response_model=Health, summary="Liveness")
def health(svc: ServiceDep) -> Health:
    return Health(status="ok", version=VERSION, uptime_s=round(time.time() - svc.started_at, 3))


@router.get("/ready", response_model=Ready, summary="Readiness", responses=error_responses(503))
def ready(request: Request, response: Response, svc: ServiceDep) -> Ready:
    """Ready or not for anyone (a load balancer's probe needs no key); the database, schema, detector and
    authentication mode only for a caller with a valid key (or in local development mode)."""
    ok, revision = check_ready(svc.engine, svc.schema)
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


@router.get("/viewer", response_model=ViewerOut, summary="Where the 3D view runs", responses=error_responses())
def viewer(request: Request, svc: ServiceDep, p: Reader) -> ViewerOut:
    """The 3D view's address on this origin, with a token for the caller's key (``app.api.viewer_proxy``)."""
    from app.api.viewer_proxy import issue_token

    v = svc.viewer
    if v is None:
        return ViewerOut(enabled=False, url=None, port=None)
    _may_open_viewer(p)
    key = api_key_of(request.headers, request.query_params)
    token = issue_token(request, None if svc.keys.dev_mode or not key else hash_key(key))
    return ViewerOut(enabled=True, url=f"/viewer/?token={token}", port=v.port, map_id=v.map_id, landmark_id=v.selected)


@router.put(
    "/viewer/focus", status_code=204, summary="Show a map and highlight a landmark in the 3D view",
    responses=error_responses(403, 404, 409),
)  # fmt: skip
def viewer_focus(body: ViewerFocusIn, svc: ServiceDep, db: SessionDep, p: Reader) -> Response:
    """What the dashboard sends when its operator selects a map or a landmark: the 3D view shows that map with
    the landmark outlined and its label placed first. The 3D view is one scene for everyone watching it, so
    the last choice holds (clicking a box there selects it too)."""
    v = svc.viewer
    if v is None:
        raise ApiError(409, "conflict", "the 3D view is off (start the service with SEMMAP_VIEWER=1)")
    _may_open_viewer(p)
    m = find_map(db, str(body.map))
    if body.landmark_id is not None:
        lm = find_landmark(db, body.landmark_id)
        if lm.map_id != m.id or lm.state != "confirmed":  # only confirmed landmarks are drawn
            raise ApiError(404, "not_found", f"map {m.name!r} has no confirmed landmark {body.landmark_id}")
    v.focus(m.id, body.landmark_id)
    return Response(status_code=204)


def _may_open_viewer(p: Principal) -> None:
    """A 403 for a key that may not open the 3D view (:func:`app.api.viewer_proxy.may_open`)."""
    from app.api.viewer_proxy import may_open

    if not may_open(p):
        raise ApiError(403, "forbidden", "the 3D view shows every map: a key limited to one map cannot open it")


@router.get("/classes", summary="The landmark classes and their display colours")
def classes() -> list[dict[str, Any]]:
    return [{"name": c, "color": class_color_hex(c)} for c in CLASSES]
