"""The 3D view behind the app's own authentication.

viser serves its web client and its websocket on a port of its own, with no authentication, so it binds to
127.0.0.1 only and the app proxies it under ``/viewer/`` on the dashboard's origin. ``GET /api/v1/viewer``
(any key that may read every map) hands out a token; ``/viewer/?token=T`` checks it and keeps it in an
HttpOnly cookie scoped to ``/viewer``, which the browser then sends with the viser client's websocket
(``/viewer``). A token lives :data:`TOKEN_TTL_S` and dies with its key: a revoked key's token opens nothing.
In local development mode (no keys) no token is needed.
"""

from __future__ import annotations

import asyncio
import contextlib
import http.client
import secrets
import time
import urllib.error
import urllib.parse
import urllib.request
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from fastapi import APIRouter, Request, WebSocket
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import Response
from starlette.requests import HTTPConnection

from app.auth import Principal

if TYPE_CHECKING:
    from app.service import Service

router = APIRouter()

COOKIE = "semmap_viewer"
TOKEN_TTL_S = 12 * 3600.0
MAX_TOKENS = 4096
WATCH_S = 5.0
"""How often an open 3D-view websocket checks that its token (and key) is still good."""


@dataclass(frozen=True)
class _Token:
    key_hash: str | None
    expires: float


class ViewerTokens:
    """Short-lived tokens for the 3D view, each tied to the key that asked for it."""

    def __init__(self) -> None:
        self._tokens: dict[str, _Token] = {}
        self._by_key: dict[str | None, str] = {}
        """One live token per key: a key that asks again gets the same one, so no key can crowd others out."""

    def issue(self, key_hash: str | None) -> str:
        now = time.monotonic()
        mine = self._by_key.get(key_hash)
        if mine is not None and mine in self._tokens and self._tokens[mine].expires > now + TOKEN_TTL_S / 2:
            return mine
        if len(self._tokens) >= MAX_TOKENS:
            self._tokens = {t: v for t, v in self._tokens.items() if v.expires > now}
            self._by_key = {k: t for k, t in self._by_key.items() if t in self._tokens}
            while len(self._tokens) >= MAX_TOKENS:  # as many live keys as tokens: the oldest token goes
                gone = next(iter(self._tokens))
                self._by_key.pop(self._tokens.pop(gone).key_hash, None)
        token = secrets.token_urlsafe(24)
        self._tokens[token] = _Token(key_hash, now + TOKEN_TTL_S)
        self._by_key[key_hash] = token
        return token

    def check(self, svc: Service, token: str | None) -> bool:
        """The token is live and its key still may read every map (always true in development mode)."""
        if svc.keys.dev_mode:
            return True
        entry = self._tokens.get(token or "")
        if entry is None or entry.expires <= time.monotonic() or entry.key_hash is None:
            return False
        p = svc.keys.principal_for_hash(entry.key_hash)
        return p is not None and may_open(p)


def may_open(p: Principal) -> bool:
    """The 3D view shows every map: only a key that may read every map may open it."""
    return p.can("read") and (p.map_id is None or p.role == "admin")


def _tokens(conn: HTTPConnection) -> ViewerTokens:
    """The app's tokens (``create_app`` puts one :class:`ViewerTokens` in ``app.state``)."""
    tokens: ViewerTokens = conn.app.state.viewer_tokens
    return tokens


def issue_token(conn: HTTPConnection, key_hash: str | None) -> str:
    return _tokens(conn).issue(key_hash)


def _upstream(svc: Service) -> tuple[str, int] | None:
    v = getattr(svc, "viewer", None)
    return None if v is None else (v.host if v.host not in ("0.0.0.0", "::") else "127.0.0.1", v.port)


def _refused(status: int, message: str) -> Response:
    return Response(message + "\n", status_code=status, media_type="text/plain; charset=utf-8")


@router.get("/viewer", include_in_schema=False)
@router.get("/viewer/{path:path}", include_in_schema=False)
async def viewer_http(request: Request, path: str = "") -> Response:
    svc: Service = request.app.state.service
    up = _upstream(svc)
    if up is None:
        return _refused(404, "the 3D view is off on this service (SEMMAP_VIEWER=0)")
    token = request.query_params.get("token")
    tokens = _tokens(request)
    if not tokens.check(svc, token or request.cookies.get(COOKIE)):
        return _refused(401, "open the 3D view from the dashboard (its link carries a token for your key)")
    if request.url.path == "/viewer":  # the client's websocket URL is the page's without the slash
        return Response(status_code=307, headers={"Location": "/viewer/" + (f"?token={token}" if token else "")})
    host, port = up

    def fetch() -> tuple[int, bytes, str]:
        url = f"http://{host}:{port}/{urllib.parse.quote(path)}"
        try:
            with urllib.request.urlopen(url, timeout=30) as r:
                return r.status, r.read(), r.headers.get("Content-Type", "application/octet-stream")
        except urllib.error.HTTPError as exc:
            return exc.code, exc.read(), exc.headers.get("Content-Type", "text/plain")
        except (urllib.error.URLError, ValueError, http.client.HTTPException, OSError) as exc:
            return 502, f"the 3D view is not answering: {exc.__class__.__name__}\n".encode(), "text/plain"

    status, body, ctype = await run_in_threadpool(fetch)
    out = Response(body, status_code=status, media_type=ctype, headers={"Cache-Control": "no-store"})
    if token:
        out.set_cookie(COOKIE, token, max_age=int(TOKEN_TTL_S), path="/viewer", httponly=True, samesite="strict")
    return out


@router.websocket("/viewer")
async def viewer_ws(ws: WebSocket) -> None:
    import websockets

    svc: Service = ws.app.state.service
    up = _upstream(svc)
    if up is None or not _tokens(ws).check(svc, ws.query_params.get("token") or ws.cookies.get(COOKIE)):
        await ws.close(code=4401, reason="open the 3D view from the dashboard")
        return
    host, port = up
    protocols = list(ws.scope.get("subprotocols") or [])
    try:
        upstream = await websockets.connect(
            f"ws://{host}:{port}", subprotocols=protocols or None, max_size=None, open_timeout=10  # type: ignore[arg-type]
        )
    except (TimeoutError, OSError, websockets.WebSocketException):
        await ws.close(code=1011, reason="the 3D view is not answering")
        return
    await ws.accept(subprotocol=upstream.subprotocol)

    async def down() -> None:
        async for msg in upstream:
            if isinstance(msg, bytes):
                await ws.send_bytes(msg)
            else:
                await ws.send_text(msg)

    async def up_() -> None:
        while True:
            msg: dict[str, Any] = await ws.receive()
            if msg["type"] == "websocket.disconnect":
                return
            data = msg.get("bytes")
            await upstream.send(data if data is not None else msg.get("text") or "")

    tokens = _tokens(ws)
    token = ws.query_params.get("token") or ws.cookies.get(COOKIE)

    async def watch() -> None:  # a revoked key or an expired token ends an open view too
        while tokens.check(svc, token):
            await asyncio.sleep(WATCH_S)

    watcher = asyncio.create_task(watch())
    tasks = [asyncio.create_task(down()), asyncio.create_task(up_()), watcher]
    code = 1000
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        if watcher.done() and not watcher.cancelled() and watcher.exception() is None:
            code = 4401  # the token or its key is no longer good
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        await upstream.close()
        with contextlib.suppress(RuntimeError):  # already closed
            await ws.close(code=code, reason="the key behind this view was revoked" if code == 4401 else "")
