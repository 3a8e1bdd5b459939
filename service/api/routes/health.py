"""Liveness (cheap, no dependencies) and readiness (models loaded, gallery answering)."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse

from service.api.readiness import Readiness
from service.api.schemas import HealthPublic

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=HealthPublic, summary="Liveness")
def healthz() -> HealthPublic:
    """The process answers; reads nothing else (use `/readyz` for readiness)."""
    return HealthPublic(status="ok")


@router.get(
    "/readyz", response_model=HealthPublic, responses={503: {"model": HealthPublic}}, summary="Readiness"
)
def readyz(request: Request) -> JSONResponse:
    """Ready = models loaded and the gallery index in memory, so recognition can be answered.

    A storage backend that is down (PostgreSQL, SQLite file, Redis) makes the replica "degraded", not
    unready: recognition still works from the in-memory index, and taking every replica out of a load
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
    degraded = any(v.startswith("unavailable") for v in checks.values())
    body = HealthPublic(status="degraded" if degraded else "ready", checks=checks)
    return JSONResponse(body.model_dump(), status_code=200)
