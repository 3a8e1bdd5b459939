"""``GET /v1/sessions``: the live robot sessions, for an integrator watching a fleet (operator role).

Operator, not robot: one robot's key must not reveal the other robots' session ids (with an id, a robot
key could read or end another robot's session).
"""

from __future__ import annotations

from fastapi import APIRouter, Depends, Query

from common.errors import SessionNotFound
from service.api.deps import CoreDep
from service.api.presenters import session_public
from service.api.schemas import SessionsPublic
from service.api.security import require_role
from service.auth import Role

router = APIRouter(prefix="/v1", tags=["active"], dependencies=[Depends(require_role(Role.operator))])


@router.get("/sessions", summary="List live sessions")
def list_sessions(core: CoreDep, limit: int = Query(50, ge=1, le=200)) -> SessionsPublic:
    """Up to `limit` live sessions with their state and last decision, and how many are live in all."""
    items = []
    for session_id in core.sessions.ids(limit=limit):
        try:
            items.append(session_public(core.sessions.get(session_id=session_id)))
        except SessionNotFound:
            continue  # expired or ended between listing and reading
    return SessionsPublic(items=items, total=core.sessions.count())
