"""API keys: list, create (the key is shown once), revoke. Admin keys only."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Response

from app.api.common import ApiError, KeyCreate, KeyCreated, KeyOut, error_responses
from app.api.deps import API, Admin, Id, ServiceDep, SessionDep
from app.auth import create_key, revoke
from app.db import store
from app.db.models import ApiKeyRow, MapRow

router = APIRouter(prefix=f"{API}/keys", tags=["keys"])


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


@router.get("", response_model=list[KeyOut], responses=error_responses())
def list_keys(db: SessionDep, _p: Admin) -> list[dict[str, Any]]:
    return [_key_out(r) for r in store.list_keys(db)]


@router.post("", response_model=KeyCreated, status_code=201, responses=error_responses(400))
def add_key(body: KeyCreate, db: SessionDep, svc: ServiceDep, _p: Admin) -> dict[str, Any]:
    if body.map_id is not None and db.get(MapRow, body.map_id) is None:
        raise ApiError(400, "invalid_input", f"map_id {body.map_id}: no such map")
    try:
        row, key = create_key(db, body.name, body.role, body.robot_id, body.map_id, body.any_map)
    except ValueError as exc:
        raise ApiError(400, "invalid_input", str(exc)) from exc
    db.commit()
    svc.keys.invalidate()
    return {**_key_out(row), "key": key}


@router.delete("/{key_id}", status_code=204, responses=error_responses(404))
def delete_key(key_id: Id, db: SessionDep, svc: ServiceDep, _p: Admin) -> Response:
    if not revoke(db, key_id):
        raise ApiError(404, "not_found", f"no key {key_id}")
    db.commit()
    svc.keys.invalidate()
    return Response(status_code=204)
