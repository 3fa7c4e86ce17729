"""The application factory.

``create_app(settings, logbook_path=..., data_dir=..., control_socket=..., work_dir=...)`` returns a FastAPI app whose
lifespan opens a :class:`~server.context.ServerContext` (a logbook writer for the few changes, pooled
read-only connections, the capture daemon's control client) and closes it on shutdown. Routes:

- ``/api/v1/...``: one router per resource (status, acquisitions, captures, images, track, rows, stocks,
  jobs, exports), each behind a bearer token with a role (``server.auth``); ``/api/v1/health`` is open.
- ``/metrics``: Prometheus text (token with read rights).
- ``/openapi.json``: the schema (any valid token). No Swagger page: it would load from a CDN.
- ``/driver``, ``/office``, ``/static/...``: the pages.

Every error answers with the shape of ``server.errors``; bodies over ``max_body_bytes`` get a 413.
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

from fastapi import FastAPI
from fastapi.responses import JSONResponse

from server import errors
from server.auth import CanSeeStatus
from server.context import ServerContext
from server.middleware import (
    BodyLimitMiddleware,
    MetricsMiddleware,
    RequestMetrics,
    RouteTemplates,
    SecurityHeadersMiddleware,
)
from server.routers import (
    acquisitions,
    captures,
    exports,
    health,
    images,
    jobs,
    metrics,
    pages,
    rows,
    status,
    stocks,
    track,
)
from server.settings import ServerSettings

API_PREFIX = "/api/v1"
API_ROUTERS = (status, acquisitions, captures, images, track, rows, stocks, jobs, exports)


def create_app(
    settings: ServerSettings,
    *,
    logbook_path: str | Path,
    data_dir: str | Path,
    control_socket: str | Path,
    work_dir: str | Path | None = None,
) -> FastAPI:
    """``work_dir``: the worker's outputs, for acquisition reports and stock crops (None: those answer 404)."""
    ctx = ServerContext(
        settings,
        Path(logbook_path),
        Path(data_dir),
        Path(control_socket),
        Path(work_dir) if work_dir else None,
    )

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        ctx.open()
        try:
            yield
        finally:
            ctx.close()

    app = FastAPI(
        title="vinemap",
        summary="Vine-by-vine mapping appliance: capture control, acquisitions, images, stocks.",
        description=(
            "Bearer tokens with roles: **driver** (status, start, stop), **office** (read everything), "
            '**admin** (everything). Errors share one shape: `{"error": {status, code, message, details}}`.'
        ),
        version=health._version(),
        lifespan=lifespan,
        docs_url=None,
        redoc_url=None,
        openapi_url=None,
    )
    app.state.ctx = ctx
    app.state.metrics = RequestMetrics()
    errors.install(app)

    app.include_router(health.router, prefix=API_PREFIX)
    for module in API_ROUTERS:
        app.include_router(module.router, prefix=API_PREFIX)
    app.include_router(metrics.router)
    app.include_router(pages.router)

    @app.get("/openapi.json", include_in_schema=False)
    def openapi(_: CanSeeStatus) -> JSONResponse:
        return JSONResponse(_schema(app))

    # outermost last: metrics see every answer, the body limit runs before any route
    app.add_middleware(BodyLimitMiddleware, max_bytes=settings.max_body_bytes)
    app.add_middleware(SecurityHeadersMiddleware)
    templates = RouteTemplates(
        lambda: app.openapi()["paths"], extra=("/", "/driver", "/office", "/static/{name}", "/openapi.json")
    )
    app.add_middleware(MetricsMiddleware, metrics=app.state.metrics, templates=templates)
    return app


def _schema(app: FastAPI) -> dict[str, Any]:
    schema = app.openapi()
    for ops in schema["paths"].values():
        for op in ops.values():
            for code, response in op["responses"].items():
                _errors_as_json(code, response)
    # Every route but health needs the bearer token; say so once, globally.
    schema.setdefault("security", [{"HTTPBearer": []}])
    health_op = schema["paths"].get(f"{API_PREFIX}/health", {}).get("get")
    if health_op is not None:
        health_op["security"] = []
    return schema


def _errors_as_json(status: str, response: dict[str, Any]) -> None:
    """Errors are JSON on every route; FastAPI files them under the route's own media type (text/csv...)."""
    if status.startswith("2"):
        return
    content = response.get("content", {})
    error = next(
        (
            body
            for body in content.values()
            if body.get("schema", {}).get("$ref", "").endswith("/ErrorResponse")
        ),
        None,
    )
    if error is not None:
        response["content"] = {"application/json": error}
