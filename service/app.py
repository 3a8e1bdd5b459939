"""Application factory: ``create_app(settings)`` builds the FastAPI app; its lifespan owns all state."""

from __future__ import annotations

import asyncio
import logging
import time
import uuid
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request, Response
from fastapi.routing import APIRoute
from starlette.concurrency import run_in_threadpool

from service.api.errors import install_error_handlers
from service.api.routes import health, metrics, next_move, persons, recognize, synthesize
from service.api.security import Security
from service.auth import KeyRing, Limiter, RateLimiter
from service.config import Settings, get_settings
from service.core import Core, GalleryLoading, build_core
from service.observability import Metrics

__all__ = ["create_app"]

logger = logging.getLogger("service.access")
app_logger = logging.getLogger("service.app")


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
        )
    return RateLimiter(rate=settings.rate_limit_per_s, burst=settings.rate_limit_burst)


def create_app(settings: Settings | None = None, *, core: Core | None = None) -> FastAPI:
    """Build the app. ``core`` lets tests inject a prebuilt core (its lifecycle stays the caller's).

    With no ``settings``, they are read from the environment (``uvicorn 'service.app:create_app' --factory``).
    """
    settings = settings or get_settings()
    keyring = KeyRing.from_lines(settings.key_lines())

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        if not keyring.enabled:
            app_logger.warning("no API keys configured: the API is open to every client of %s", settings.host)
        if core is not None:
            app.state.core = core
            try:
                yield
            finally:
                app.state.core = None
            return
        loading = app.state.loading = GalleryLoading()

        async def build() -> None:
            app.state.core = await run_in_threadpool(build_core, settings, loading=loading)

        if not settings.serve_while_loading:
            await build()
            building = None
        else:
            # Listen at once; requests get 503 "still starting" and /readyz "loading n / N" meanwhile.
            building = asyncio.get_running_loop().create_task(build())
        try:
            yield
        finally:
            if building is not None:
                # The build thread cannot be interrupted; wait for it so its core is closed too.
                await asyncio.gather(building, return_exceptions=True)
            if app.state.core is not None:
                app.state.core.close()
            app.state.core = None
            app.state.security.limiter.close()

    app = FastAPI(
        title="ActiveFace",
        version="0.1.0",
        description="Active face recognition for robots: recognize, synthesize rotated views, decide where to move.",  # noqa: E501
        lifespan=lifespan,
        generate_unique_id_function=_operation_id,
    )
    app.state.core = None
    app.state.loading = None
    app.state.security = Security(keyring=keyring, limiter=_limiter(settings))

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

    for module in (health, persons, recognize, synthesize, next_move, metrics):
        app.include_router(module.router)
    return app
