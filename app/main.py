"""The FastAPI application: ``create_app(settings)``; ``semmap serve`` runs it under uvicorn."""

from __future__ import annotations

import asyncio
import functools
import logging
import re
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from fastapi_offline import FastAPIOffline
from starlette.exceptions import HTTPException as StarletteHTTPException

from app.api.common import ApiError
from app.api.deps import API
from app.api.routes import health, keys, landmarks, maps, query, robots
from app.api.routes.health import VERSION
from app.api.stream import router as stream_router
from app.api.viewer_proxy import ViewerTokens
from app.api.viewer_proxy import router as viewer_router
from app.auth import is_loopback
from app.service import Service
from app.settings import Settings
from engine.errors import SemmapError

log = logging.getLogger("semmap")
FRONTEND = Path(__file__).resolve().parent.parent / "frontend"


class StartupError(RuntimeError):
    """The service refuses to start (the message says why and what to do)."""


def refuse_unprotected(service: Service, settings: Settings) -> None:
    """Raise StartupError (closing ``service``) when it would serve beyond loopback without any API key; reading
    the keys logs the authentication mode. The app's lifespan checks this, and ``semmap serve`` before starting."""
    if service.keys.count() == 0 and not is_loopback(settings.host):
        service.close()
        raise StartupError(
            f"refusing to serve on {settings.host} without API keys: create one with "
            "`semmap keys create --role admin --name NAME` (same SEMMAP_DATABASE_URL), or bind to 127.0.0.1"
        )


def _error(status: int, code: str, message: str, detail: Any = None) -> JSONResponse:
    return JSONResponse({"error": {"code": code, "message": message, "detail": detail}}, status_code=status)


def allowed_methods(app: Any, scope: Any) -> set[str]:
    """The methods the API documents at ``scope``'s path (its OpenAPI document): those of the most literal path
    template that matches (``/maps/import`` rather than ``/maps/{map_ref}``); empty off the API."""
    path = scope.get("path", "")
    best: tuple[int, set[str]] | None = None
    for template, ops in app.openapi()["paths"].items():
        if not _template_regex(template).fullmatch(path):
            continue
        params = template.count("{")
        methods = {m.upper() for m in ops if m in ("get", "post", "put", "patch", "delete")}
        if best is None or params < best[0]:
            best = (params, methods)
        elif params == best[0]:
            best[1].update(methods)
    return best[1] if best else set()


@functools.lru_cache(maxsize=256)
def _template_regex(template: str) -> re.Pattern[str]:
    return re.compile(re.sub(r"\\\{[^}]+\\\}", "[^/]+", re.escape(template)))


def create_app(settings: Settings | None = None, service: Service | None = None) -> FastAPI:
    settings = settings or Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        svc = service or await asyncio.to_thread(Service, settings)
        refuse_unprotected(svc, settings)
        svc.bus.bind(asyncio.get_running_loop())
        await asyncio.to_thread(svc.start_viewer)
        app.state.service = svc
        log.info(
            "semmap %s: database %s (schema %s), detector %s",
            VERSION,
            svc.engine.url.render_as_string(),
            svc.schema,
            svc.detector_name,
        )
        try:
            yield
        finally:
            await asyncio.to_thread(svc.close)

    # Swagger UI and ReDoc served from the package (fastapi-offline): /docs works without internet.
    app = FastAPIOffline(
        title="semmap",
        version=VERSION,
        summary="Semantic landmark maps for indoor service robots",
        description="REST under /api/v1; robots stream over the websocket /api/v1/robots/{robot_id}/stream "
        "(msgpack, see app/protocol.py); dashboards listen on /api/v1/events.",
        lifespan=lifespan,
    )

    @app.exception_handler(ApiError)
    async def _api_error(request: Request, exc: ApiError) -> JSONResponse:
        request.app.state.service.metrics.http_errors.labels(str(exc.status)).inc()
        return _error(exc.status, exc.code, exc.message, exc.detail)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = [{"loc": list(e.get("loc", ())), "msg": e.get("msg", "")} for e in exc.errors()]
        where = "; ".join(f"{'.'.join(str(x) for x in e['loc'])}: {e['msg']}" for e in errors[:5])
        return _error(422, "invalid_input", f"request does not validate: {where}", errors)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        if exc.status_code == 400 and request.method in ("POST", "PUT", "PATCH"):
            # A body that is no JSON at all fails validation like one of the wrong shape (documented 422).
            return _error(422, "invalid_input", f"request does not validate: body: {exc.detail}")
        code = {404: "not_found", 405: "method_not_allowed"}.get(exc.status_code, "http_error")
        out = _error(exc.status_code, code, str(exc.detail))
        for name, value in (exc.headers or {}).items():
            out.headers[name] = value
        if exc.status_code == 405:  # every method of every route at this path, not only the one matched
            methods = allowed_methods(request.app, request.scope) or {"GET", "HEAD"}  # else the dashboard's files
            out.headers["Allow"] = ", ".join(sorted(methods))
        return out

    @app.exception_handler(SemmapError)
    async def _semmap(request: Request, exc: SemmapError) -> JSONResponse:
        return _error(400, "invalid_input", str(exc))

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return _error(500, "internal_error", f"the server failed: {exc!r} (this is a bug; the log has the details)")

    for resource in (health, maps, landmarks, query, robots, keys):
        app.include_router(resource.router)
    app.include_router(stream_router)
    app.include_router(viewer_router)
    app.state.viewer_tokens = ViewerTokens()

    @app.get("/metrics", include_in_schema=False)
    def metrics(request: Request) -> Response:
        return Response(request.app.state.service.metrics.render(), media_type="text/plain; version=0.0.4")

    if (FRONTEND / "index.html").exists():
        from fastapi.staticfiles import StaticFiles

        class Dashboard(StaticFiles):
            """The dashboard's files at ``/``; a path under the API is never one of them: a method the API does
            not have there is a 405 naming those it has (the mount would have answered 404), else a 404."""

            async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
                path = scope.get("path", "")
                if scope["type"] == "http" and path.startswith(API + "/"):
                    if allowed_methods(app, scope):  # the handler above names them in Allow
                        raise StarletteHTTPException(405)
                    raise StarletteHTTPException(404, f"no such API path: {path}")
                await super().__call__(scope, receive, send)

        app.mount("/", Dashboard(directory=FRONTEND, html=True), name="dashboard")
    return app
