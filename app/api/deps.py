"""What a route declares it needs, as ``Annotated`` aliases: the service, a database session, and the caller's
key with the role the route requires (``Reader``, ``Operator``, ``Admin``); plus the scope checks and look-ups
that every resource shares (a key limited to one map sees nothing of the others).

Roles nest: ``admin`` may do what ``operator`` may, ``operator`` what ``read`` may (:meth:`Principal.can`).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator
from typing import Annotated, Any

from fastapi import Depends, Request, Security
from fastapi import Path as PathParam
from fastapi.security import APIKeyHeader, HTTPBearer
from sqlalchemy.exc import DBAPIError
from sqlalchemy.orm import Session

from app.api.common import ApiError, api_key_of
from app.auth import LOCKED, Principal
from app.db.models import LandmarkRow, MapRow
from app.db.store import map_by_ref, map_names
from app.service import Service

log = logging.getLogger("semmap.api")

API = "/api/v1"
"""Where the REST API lives; every router's prefix starts with it."""

MAX_ID = 2**63 - 1
Id = Annotated[int, PathParam(ge=1, le=MAX_ID)]
"""A database id in a path: 1 to 2^63 - 1 (anything else is a 422, never a database error)."""


# ------------------------------------------------------------------ service and database
def get_service(request: Request) -> Service:
    svc: Service = request.app.state.service
    return svc


ServiceDep = Annotated[Service, Depends(get_service)]


def get_db(svc: ServiceDep) -> Iterator[Session]:
    """A session for the request, closed after the response (a route that writes commits itself). A connection
    the database ended meanwhile (idle_in_transaction_session_timeout while this replica was paused) has nothing
    left to roll back: that is logged, not raised."""
    db = svc.sessions()
    try:
        yield db
    finally:
        try:
            db.close()
        except DBAPIError as exc:
            log.warning("a request's database session could not be closed cleanly: %s", exc.orig)


SessionDep = Annotated[Session, Depends(get_db)]


# ------------------------------------------------------------------ the caller's key
# Declared for the OpenAPI document (and /docs' Authorize button); the key is read by api_key_of.
_BEARER = HTTPBearer(auto_error=False, description="Authorization: Bearer KEY")
_HEADER = APIKeyHeader(name="X-API-Key", auto_error=False, description="the key in an X-API-Key header")


def principal(
    request: Request,
    _bearer: Any = Security(_BEARER),
    _header: Any = Security(_HEADER),
) -> Principal:
    """Who is calling: the key's principal (everyone is admin in local development mode), or a 401."""
    keys = request.app.state.service.keys
    key = api_key_of(request.headers, request.query_params)
    p: Principal | None = keys.principal(key)
    if p is None:
        if keys.mode == LOCKED:
            raise ApiError(
                401,
                "unauthorized",
                "no API key is active on this service (every key was revoked): create one with "
                "`semmap keys create --role admin --name NAME` on its database",
            )
        if key:
            raise ApiError(401, "unauthorized", "this API key is unknown or revoked")
        raise ApiError(401, "unauthorized", "send an API key: 'Authorization: Bearer KEY' or 'X-API-Key: KEY'")
    return p


def require(role: str) -> Callable[[Principal], Principal]:
    """A dependency that passes a principal allowed ``role`` and refuses any other with a 403."""

    def check(p: Principal = Depends(principal)) -> Principal:
        if not p.can(role):
            raise ApiError(403, "forbidden", f"a {p.role!r} key may not do this (needs {role!r})")
        return p

    return check


Reader = Annotated[Principal, Depends(require("read"))]
"""Any key that may read (operator and admin keys; not a robot's)."""
Operator = Annotated[Principal, Depends(require("operator"))]
"""A key that may correct landmarks."""
Admin = Annotated[Principal, Depends(require("admin"))]
"""A key that may manage maps and keys."""


# ------------------------------------------------------------------ scope
def scope_map_id(p: Principal) -> int | None:
    """The one map a key is limited to, or None when it may see every map (admin keys always may)."""
    return None if p.role == "admin" else p.map_id


def may_see_map(p: Principal, map_id: int | None) -> bool:
    scope = scope_map_id(p)
    return scope is None or scope == map_id


def check_map_access(p: Principal, map_id: int) -> None:
    """A 403 for a key limited to another map."""
    if not may_see_map(p, map_id):
        raise ApiError(403, "forbidden", f"this key is limited to map {p.map_id}")


# ------------------------------------------------------------------ look-ups
def find_map(db: Session, ref: str) -> MapRow:
    """The map with id or name ``ref``, or a 404 that names the maps there are."""
    row = map_by_ref(db, ref)
    if row is None:
        names = map_names(db)
        raise ApiError(404, "not_found", f"no map {ref!r}; maps: {', '.join(names) or '(none yet)'}")
    return row


def find_landmark(db: Session, landmark_id: int) -> LandmarkRow:
    row = db.get(LandmarkRow, landmark_id)
    if row is None:
        raise ApiError(404, "not_found", f"no landmark {landmark_id}")
    return row
