"""Application factory: ``create_app(settings)`` builds the FastAPI app; its lifespan owns all state."""

from __future__ import annotations

import asyncio
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import APIRouter, Depends, FastAPI
from fastapi.routing import APIRoute
from starlette.concurrency import run_in_threadpool

from service.api.errors import install_error_handlers
from service.api.middleware import BodyLimits, RequestGuard, RouteRule
from service.api.openapi import build_openapi
from service.api.readiness import Readiness
from service.api.routes import (
    corrections,
    gallery_transfer,
    health,
    metrics,
    next_move,
    persons,
    recognize,
    session_list,
    synthesize,
    verify,
)
from service.api.security import Security, require_key
from service.api.web import install_web
from service.auth import KeyRing, Limiter, RateLimiter
from service.config import Settings, get_settings
from service.core import Core, GalleryLoading, build_core
from service.observability import Metrics, configure_logging

__all__ = ["create_app", "protected_router"]

app_logger = logging.getLogger("service.app")


_DESCRIPTION = """\
A robot POSTs the frame its camera sees; the service detects and recognizes the face against the enrolled
gallery and answers **stay / left / right** (`/v1/next-move`) so its next real photo is more recognizable.

* **Keys**: send `Authorization: Bearer <key>` or `X-API-Key: <key>` (the *Authorize* button). Roles:
  `robot` (recognize, verify, synthesize, next-move, sessions, correcting its own sessions) < `operator`
  (+ the gallery, every correction) < `admin` (+ `/metrics`, whole-gallery export and import). With no
  keys configured on a loopback bind every route is open.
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
    {
        "name": "corrections",
        "description": "That's not X: mark an answer as wrong, list and undo corrections.",
    },
    {"name": "transfer", "description": "The whole gallery as an archive, out and in (admin role)."},
    {"name": "health", "description": "Liveness and readiness probes (no key)."},
    {"name": "observability", "description": "Prometheus metrics (admin role)."},
    {"name": "meta", "description": "Links to the console and these docs."},
]


def protected_router(*routers: APIRouter) -> APIRouter:
    """One parent that requires a key for every route below it, so a route added later is protected even
    if its router forgets to name a role (each router still names the role it needs)."""
    parent = APIRouter(dependencies=[Depends(require_key)])
    for router in routers:
        parent.include_router(router)
    return parent


def _operation_id(route: APIRoute) -> str:
    # Stable OpenAPI operation ids (SDK generators and schemathesis reports key on them).
    tag = route.tags[0] if route.tags else "default"
    return f"{tag}-{route.name}"


def _limiter(settings: Settings) -> Limiter:
    """One bucket per key in this process, or in Redis (shared by the fleet) when sessions live there."""
    url = settings.sessions_url or ""
    scheme = url.split(":", 1)[0].lower()
    if scheme in ("redis", "rediss") and settings.rate_limit_per_s > 0:
        from service.rate_limit_redis import RedisRateLimiter

        return RedisRateLimiter(
            url,
            rate=settings.rate_limit_per_s,
            burst=settings.rate_limit_burst,
            key_prefix=settings.rate_limit_key_prefix,
            socket_timeout=settings.rate_limit_redis_timeout_s,
            retry_after_failure_s=settings.rate_limit_redis_retry_s,
        )
    return RateLimiter(rate=settings.rate_limit_per_s, burst=settings.rate_limit_burst)


def create_app(settings: Settings | None = None, *, core: Core | None = None) -> FastAPI:
    """Build the app. ``core`` lets tests inject a prebuilt core (its lifecycle stays the caller's).

    With no ``settings``, they are read from the environment (``uvicorn 'service.app:create_app' --factory``)
    and, that being a server entry point, logging is configured as ``python -m service`` does. Whatever
    address the server binds, without API keys only connections accepted on a loopback address are
    served (service.api.middleware checks the socket, not ``Settings.host``).
    """
    if settings is None:
        settings = get_settings()
        configure_logging(level=settings.log_level, json_lines=settings.log_json)
    keyring = KeyRing.from_lines(settings.key_lines())

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        if not keyring.enabled:
            app_logger.warning("no API keys configured: the API is open to every client of %s", settings.host)
        owned = core is None
        loading = app.state.loading = GalleryLoading()

        def serve(built: Core) -> None:
            # Readiness checks cached backend answers within a fixed budget (service.api.readiness).
            sessions = built.sessions
            app.state.readiness = Readiness(
                {
                    # A write probe, not a count: a store that reads fine but cannot write (another
                    # replica frozen holding the changes lock, a read-only server) must not look ok.
                    "gallery_store": built.gallery.check_writable,
                    # A ping where the store has one: counting Redis sessions walks every key.
                    "sessions": getattr(sessions, "ping", None) or sessions.count,
                },
                budget_s=settings.readiness_budget_s,
            )
            app.state.core = built

        async def build() -> None:
            serve(await run_in_threadpool(build_core, settings, loading=loading))

        building = None
        if core is not None:
            serve(core)
        elif not settings.serve_while_loading:
            await build()
        else:
            # Listen at once; requests get 503 "still starting" and /readyz "loading n / N" meanwhile.
            building = asyncio.get_running_loop().create_task(build())
        try:
            yield
        finally:
            if building is not None:
                # The build thread cannot be interrupted; wait for it so its core is closed too.
                await asyncio.gather(building, return_exceptions=True)
            if app.state.readiness is not None:
                app.state.readiness.close()
                app.state.readiness = None
            if owned and app.state.core is not None:
                app.state.core.close()
            app.state.core = None
            app.state.security.limiter.close()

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
    app.state.loading = None
    app.state.readiness = None
    app.state.security = Security(keyring=keyring, limiter=_limiter(settings))

    def _gallery_size() -> tuple[int, int]:
        current: Core | None = app.state.core
        return (current.gallery.count_persons(), current.gallery.count_faces()) if current else (0, 0)

    def _sessions() -> int:
        current: Core | None = app.state.core
        return current.sessions.count() if current else 0

    def _indexed() -> int:
        current: Core | None = app.state.core
        return current.gallery.indexed_faces if current else 0

    app.state.metrics = Metrics(
        gallery_size=_gallery_size,
        active_sessions=_sessions,
        indexed_faces=_indexed,
        gallery_sync=lambda: app.state.core.gallery_sync if app.state.core is not None else None,
    )
    install_error_handlers(app)

    # Base64 inflates a frame by 4/3 and multipart adds headers: the frame routes' body limit allows both.
    limits = BodyLimits(
        json_bytes=settings.max_json_body_bytes,
        frame_bytes=settings.max_upload_bytes * 4 // 3 + 64 * 1024,
        archive_bytes=settings.max_import_bytes,
    )
    modules = (
        persons,
        gallery_transfer,
        recognize,
        verify,
        synthesize,
        next_move,
        session_list,
        corrections,
        metrics,
    )
    keyed = [m.router for m in modules]
    rules = [*RouteRule.of(health.router), *(rule for r in keyed for rule in RouteRule.of(r, keyed=True))]
    app.add_middleware(
        RequestGuard, rules=rules, security=app.state.security, metrics=app.state.metrics, limits=limits
    )
    app.include_router(health.router)
    app.include_router(protected_router(*keyed))
    install_web(app, eval_dir=settings.console_eval_dir)
    return app
