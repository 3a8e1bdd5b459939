"""Application factory: ``create_app(settings)`` builds the FastAPI app; its lifespan owns all state."""

from __future__ import annotations

import logging
import time
import uuid
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request, Response
from fastapi.routing import APIRoute
from starlette.concurrency import run_in_threadpool

from service.api.errors import install_error_handlers
from service.api.openapi import build_openapi
from service.api.routes import (
    health,
    metrics,
    next_move,
    persons,
    recognize,
    session_list,
    synthesize,
    verify,
)
from service.api.security import Security
from service.api.web import install_web
from service.auth import KeyRing, RateLimiter
from service.config import Settings, get_settings
from service.core import Core, build_core
from service.observability import Metrics

__all__ = ["create_app"]

logger = logging.getLogger("service.access")
app_logger = logging.getLogger("service.app")


_DESCRIPTION = """\
A robot POSTs the frame its camera sees; the service detects and recognizes the face against the enrolled
gallery and answers **stay / left / right** (`/v1/next-move`) so its next real photo is more recognizable.

* **Keys**: send `Authorization: Bearer <key>` or `X-API-Key: <key>` (the *Authorize* button). Roles:
  `robot` (recognize, verify, synthesize, next-move, sessions) < `operator` (+ the gallery) < `admin`
  (+ `/metrics`). With no keys configured on a loopback bind every route is open.
* **Images**: multipart field `image`, or JSON `{"image_base64": …}` with the other fields beside it.
* **Errors**: one shape, `{"error": {"code", "message", "detail"}, "request_id"}`; each operation lists the
  codes it can answer.
* **Console**: the operator console is at [`/console/`](/console/).
"""

_TAGS = [
    {"name": "recognition", "description": "Who is in a frame (1:N), or is it this person (1:1)."},
    {"name": "active", "description": "Robot sessions: one frame in, where to move next out."},
    {"name": "synthesis", "description": "The face as the robot would see it after moving around the head."},
    {"name": "gallery", "description": "Enrolled persons and their face samples (operator role)."},
    {"name": "health", "description": "Liveness and readiness probes (no key)."},
    {"name": "observability", "description": "Prometheus metrics (admin role)."},
    {"name": "meta", "description": "Links to the console and these docs."},
]


def _operation_id(route: APIRoute) -> str:
    # Stable OpenAPI operation ids (SDK generators and schemathesis reports key on them).
    tag = route.tags[0] if route.tags else "default"
    return f"{tag}-{route.name}"


def create_app(settings: Settings | None = None, *, core: Core | None = None) -> FastAPI:
    """Build the app. ``core`` lets tests inject a prebuilt core (its lifecycle stays the caller's).

    With no ``settings``, they are read from the environment (``uvicorn 'service.app:create_app' --factory``).
    """
    settings = settings or get_settings()
    keyring = KeyRing.from_lines(settings.key_lines())

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        owned = core is None
        if not keyring.enabled:
            app_logger.warning("no API keys configured: the API is open to every client of %s", settings.host)
        app.state.core = core or await run_in_threadpool(build_core, settings)
        try:
            yield
        finally:
            if owned:
                app.state.core.close()
            app.state.core = None

    app = FastAPI(
        title="ActiveFace",
        version="0.1.0",
        summary="Active face recognition for robots: recognize, synthesize rotated views, decide where to move.",  # noqa: E501
        description=_DESCRIPTION,
        openapi_tags=_TAGS,
        lifespan=lifespan,
        generate_unique_id_function=_operation_id,
        # Served from the fastapi-offline package by service.api.web, not from a CDN.
        docs_url=None,
        redoc_url=None,
    )
    app.openapi = lambda: build_openapi(app)  # type: ignore[method-assign]
    app.state.core = None
    app.state.security = Security(
        keyring=keyring, limiter=RateLimiter(rate=settings.rate_limit_per_s, burst=settings.rate_limit_burst)
    )

    def _gallery_size() -> tuple[int, int]:
        current: Core | None = app.state.core
        return (current.gallery.count_persons(), current.gallery.count_faces()) if current else (0, 0)

    def _sessions() -> int:
        current: Core | None = app.state.core
        return current.sessions.count() if current else 0

    app.state.metrics = Metrics(gallery_size=_gallery_size, active_sessions=_sessions)
    install_error_handlers(app)

    @app.middleware("http")
    async def request_context(
        request: Request, call_next: Callable[[Request], Awaitable[Response]]
    ) -> Response:
        request.state.request_id = request.headers.get("x-request-id") or uuid.uuid4().hex
        request.state.key_id = None
        start = time.perf_counter()
        response = await call_next(request)
        elapsed = time.perf_counter() - start
        response.headers["X-Request-ID"] = request.state.request_id
        route = request.scope.get("route")
        # Route templates keep metric labels bounded (no ids from paths).
        template = route.path if route is not None else "unmatched"
        app.state.metrics.observe_request(
            route=template, method=request.method, status=response.status_code, seconds=elapsed
        )
        logger.info(
            "request",
            extra={
                "request_id": request.state.request_id,
                "method": request.method,
                "route": template,
                "status": response.status_code,
                "latency_ms": round(elapsed * 1e3, 2),
                "key_id": request.state.key_id,
            },
        )
        return response

    for module in (health, persons, recognize, verify, synthesize, next_move, session_list, metrics):
        app.include_router(module.router)
    install_web(app, eval_dir=settings.console_eval_dir)
    return app
