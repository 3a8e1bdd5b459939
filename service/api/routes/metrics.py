"""``GET /metrics``: Prometheus exposition (admin role when keys are configured)."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Request, Response

from service.api.security import require_role
from service.auth import Role

router = APIRouter(tags=["observability"], dependencies=[Depends(require_role(Role.admin))])


@router.get(
    "/metrics",
    response_class=Response,
    responses={200: {"content": {"text/plain": {}}}},
    summary="Prometheus metrics",
)
def metrics(request: Request) -> Response:
    """Request counts and latencies by route template, inference stage times, gallery size, sessions."""
    registry = request.app.state.metrics
    return Response(registry.render(), media_type=registry.content_type)
