"""Operator corrections through any replica: a correction of a map whose engine another replica owns is
forwarded to that owner (same method, path, query, body and key), so it reaches the owner's engine before
its next frame and no observation can overwrite it. The owner's answer is returned as it came."""

from __future__ import annotations

import http.client
import logging
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Callable
from typing import Any

from fastapi import Request, Response
from fastapi.concurrency import run_in_threadpool

from app.api.common import ApiError
from app.leases import LeaseLost, NotOwner

log = logging.getLogger("semmap.forward")
FORWARDED = "X-Semmap-Forwarded"
"""Set on a forwarded request: its receiver never forwards it again (an owner that changed meanwhile is a 503)."""
_PASSED = ("authorization", "x-api-key", "content-type", "accept")


async def owned(request: Request, work: Callable[[], Any]) -> Any:
    """Run ``work`` (a correction, in the threadpool) here if this replica owns the map or takes its lease;
    else forward the request to the owner and return the owner's answer."""
    try:
        return await run_in_threadpool(work)
    except LeaseLost as lost:  # taken over meanwhile: nothing was written; the next try goes to the new owner
        request.app.state.service.lease_lost(lost.lease)
        raise ApiError(503, "map_moving", f"map {lost.map_id} moved to another replica: try again") from None
    except NotOwner as exc:
        if request.headers.get(FORWARDED):
            raise ApiError(
                503, "map_moving", f"map {exc.map_id} is changing hands between replicas: try again"
            ) from None
        body = await request.body()
        return await run_in_threadpool(_forward, request, body, exc)


def _forward(request: Request, body: bytes, exc: NotOwner) -> Response:
    svc = request.app.state.service
    path = request.scope.get("raw_path") or urllib.parse.quote(request.url.path).encode()  # as the caller spelt it
    url = exc.url.rstrip("/") + path.decode("latin-1") + (f"?{request.url.query}" if request.url.query else "")
    headers = {k: v for k, v in request.headers.items() if k.lower() in _PASSED}
    headers[FORWARDED] = svc.leases.replica_id
    req = urllib.request.Request(url, data=body or None, method=request.method, headers=headers)
    try:
        with urllib.request.urlopen(req, timeout=30) as r:
            status, data, ctype = r.status, r.read(), r.headers.get("content-type")
    except urllib.error.HTTPError as err:
        status, data, ctype = err.code, err.read(), err.headers.get("content-type")
    except (OSError, ValueError, http.client.HTTPException) as err:
        raise ApiError(
            503, "owner_unreachable", f"map {exc.map_id}'s owner at {exc.url} cannot be reached ({err}): try again"
        ) from None
    log.info(
        "%s %s forwarded to map %d's owner at %s: %d", request.method, request.url.path, exc.map_id, exc.url, status
    )
    return Response(data, status_code=status, media_type=ctype)
