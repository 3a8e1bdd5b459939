"""Application factory: ``create_app(settings)`` builds the FastAPI app; its lifespan owns all state."""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI
from fastapi.routing import APIRoute
from starlette.concurrency import run_in_threadpool

from service.api.errors import install_error_handlers
from service.api.middleware import BodyLimits, RequestGuard, RouteRule
from service.api.readiness import Readiness
from service.api.routes import health, metrics, next_move, persons, recognize, synthesize
from service.api.security import Security
from service.auth import KeyRing, RateLimiter
from service.config import Settings, get_settings
from service.core import Core, build_core
from service.observability import Metrics, configure_logging

__all__ = ["create_app"]

app_logger = logging.getLogger("service.app")


def _operation_id(route: APIRoute) -> str:
    # Stable OpenAPI operation ids (SDK generators and schemathesis reports key on them).
    tag = route.tags[0] if route.tags else "default"
    return f"{tag}-{route.name}"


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
        owned = core is None
        if not keyring.enabled:
            app_logger.warning("no API keys configured: the API is open to every client of %s", settings.host)
        built = core if core is not None else await run_in_threadpool(build_core, settings)
        sessions = built.sessions
        readiness = app.state.readiness = Readiness(
            {
                "gallery_store": built.gallery.count_faces,
                # A ping where the store has one: counting Redis sessions walks every key.
                "sessions": getattr(sessions, "ping", None) or sessions.count,
            },
            budget_s=settings.readiness_budget_s,
        )
        app.state.core = built
        try:
            yield
        finally:
            readiness.close()
            app.state.readiness = None
            if owned:
                built.close()
            app.state.core = None

    app = FastAPI(
        title="ActiveFace",
        version="0.1.0",
        description="Active face recognition for robots: recognize, synthesize rotated views, decide where to move.",  # noqa: E501
        lifespan=lifespan,
        generate_unique_id_function=_operation_id,
    )
    app.state.core = None
    app.state.readiness = None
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

    # Base64 inflates a frame by 4/3 and multipart adds headers: the frame routes' body limit allows both.
    limits = BodyLimits(
        json_bytes=settings.max_json_body_bytes,
        frame_bytes=settings.max_upload_bytes * 4 // 3 + 64 * 1024,
    )
    modules = (health, persons, recognize, synthesize, next_move, metrics)
    rules = [rule for module in modules for rule in RouteRule.of(module.router)]
    app.add_middleware(
        RequestGuard, rules=rules, security=app.state.security, metrics=app.state.metrics, limits=limits
    )
    for module in modules:
        app.include_router(module.router)
    return app
