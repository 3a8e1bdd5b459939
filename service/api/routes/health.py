"""Liveness (cheap, no dependencies) and readiness (models loaded, gallery answering)."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse

from service.api.readiness import STOPPED, Readiness, sync_check
from service.api.schemas import HealthPublic

router = APIRouter(tags=["health"])

# A follower that has not read the change feed for this long (at least) is reported as lagging.
_SYNC_STALE_MIN_S = 5.0


@router.get("/healthz", response_model=HealthPublic, summary="Liveness")
def healthz() -> HealthPublic:
    """The process answers; reads nothing else (use `/readyz` for readiness)."""
    return HealthPublic(status="ok")


@router.get(
    "/readyz", response_model=HealthPublic, responses={503: {"model": HealthPublic}}, summary="Readiness"
)
def readyz(request: Request) -> JSONResponse:
    """Ready = models loaded, the gallery index in memory and (fleet mode) following the shared gallery.

    `gallery_store` is "ok" only if a write could commit now. With a PostgreSQL gallery, `gallery_sync`
    shows the follower of its change sequence; a follower whose thread died makes the replica not ready
    (503), since its index no longer changes. A storage backend that is down or cannot write
    (PostgreSQL, SQLite file, Redis), or a disconnected or lagging follower, makes the replica "degraded",
    not unready: recognition still works from the in-memory index, and taking every replica out of a load
    balancer at once would turn a database outage into a full outage.
    """
    core = getattr(request.app.state, "core", None)
    readiness: Readiness | None = getattr(request.app.state, "readiness", None)
    if core is None or readiness is None:
        loading = getattr(request.app.state, "loading", None)
        checks = {"models": "loading"}
        if loading is not None and loading.started:
            checks = {"models": "ok", "index": f"loading {loading.loaded} / {loading.total}"}
        body = HealthPublic(status="not_ready", checks=checks)
        return JSONResponse(body.model_dump(), status_code=503)
    # Cached backend checks within a fixed budget (service.api.readiness): a stalled backend shows as
    # "unavailable" within the budget instead of holding the probe past its timeout.
    checks = {"models": "ok", "index": f"ok ({core.gallery.indexed_faces} faces)", **readiness.report()}
    if core.gallery_sync is not None:
        # The follower's state is in memory; a healthy one reads the feed at least every poll interval.
        stale_after = max(_SYNC_STALE_MIN_S, 10 * core.settings.gallery_sync_poll_s)
        checks["gallery_sync"] = sync_check(core.gallery_sync, stale_after_s=stale_after)
    if any(v.startswith(STOPPED) for v in checks.values()):
        # A dead follower: the index stays as it was while the store moves on; answers would be stale.
        body = HealthPublic(status="not_ready", checks=checks)
        return JSONResponse(body.model_dump(), status_code=503)
    degraded = any(v.startswith("unavailable") for v in checks.values())
    body = HealthPublic(status="degraded" if degraded else "ready", checks=checks)
    return JSONResponse(body.model_dump(), status_code=200)
