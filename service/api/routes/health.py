"""Liveness (cheap, no dependencies) and readiness (models loaded, gallery answering)."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse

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
    if core is None:
        loading = getattr(request.app.state, "loading", None)
        checks = {"models": "loading"}
        if loading is not None and loading.started:
            checks = {"models": "ok", "index": f"loading {loading.loaded} / {loading.total}"}
        body = HealthPublic(status="not_ready", checks=checks)
        return JSONResponse(body.model_dump(), status_code=503)
    checks = {"models": "ok", "index": f"ok ({core.gallery.indexed_faces} faces)"}
    for name, probe in (("gallery_store", core.gallery.count_faces), ("sessions", core.sessions.count)):
        try:
            probe()
            checks[name] = "ok"
        except Exception as exc:  # readiness reports a backend failure instead of raising
            checks[name] = f"unavailable: {type(exc).__name__}"
    degraded = any(v.startswith("unavailable") for v in checks.values())
    body = HealthPublic(status="degraded" if degraded else "ready", checks=checks)
    return JSONResponse(body.model_dump(), status_code=200)
