"""``POST /v1/next-move`` and the robot sessions behind it."""

from __future__ import annotations

import time

from fastapi import APIRouter, Depends, Request, Response, status
from starlette.concurrency import run_in_threadpool

from service.api.deps import CoreDep, MetricsDep
from service.api.errors import ERROR_RESPONSES
from service.api.frames import bool_field, float_field, frame_openapi, int_field, read_frame, str_field
from service.api.routes.recognize import (
    K_FIELD,
    candidates_field,
    candidates_public,
    identity_public,
    operating_point_public,
    recognized_public,
)
from service.api.schemas import NextMoveResponse, SessionPublic, ViewFRCPublic
from service.api.security import require_role
from service.auth import Role
from service.next_move import NextMoveRequest, NextMoveService

router = APIRouter(
    prefix="/v1", tags=["active"], responses=ERROR_RESPONSES, dependencies=[Depends(require_role(Role.robot))]
)

_FIELDS = {
    "session_id": {"type": "string", "description": "Omit on the first frame: a session is started."},
    "moved_deg": {"type": "number", "description": "Observed-yaw change actually made since the last frame."},
    "moved": {"type": "boolean", "description": "false when the robot could not make the asked move."},
    "theta_deg": {"type": "number", "description": "First frame only: step θ in degrees."},
    "max_steps": {"type": "integer", "description": "First frame only: at most this many moves."},
    "threshold_t": {"type": "number", "description": "First frame only: FRC that ends the session."},
    "policy": {"type": "string", "description": "First frame only: policy name (default from settings)."},
    "fusion": {"type": "string", "description": "First frame only: max | mean_distance | sum_similarity."},
    "side": {"type": "string", "description": "First frame only: synthesis | pose | combined."},
    "stop": {
        "type": "string",
        "description": "First frame only: settled (stop once named or confidently unknown) | paper.",
    },
    "unknown_below": {
        "type": "number",
        "description": "First frame only: stop as unknown once the best confidence is below this (0..1).",
    },
    **K_FIELD,
}


def _request(frame_fields: dict[str, object], data: bytes, media_type: str | None) -> NextMoveRequest:
    fields = dict(frame_fields)
    moved = bool_field(fields, "moved", default=True)
    options = {
        "theta": float_field(fields, "theta_deg"),
        "max_steps": int_field(fields, "max_steps"),
        "threshold_t": float_field(fields, "threshold_t"),
        "fusion": str_field(fields, "fusion"),
        "side": str_field(fields, "side"),
        "stop": str_field(fields, "stop"),
        "unknown_below": float_field(fields, "unknown_below"),
    }
    return NextMoveRequest(
        data=data,
        media_type=media_type,
        session_id=str_field(fields, "session_id"),
        moved_deg=float_field(fields, "moved_deg"),
        could_not_move=not moved,
        policy=str_field(fields, "policy"),
        options={k: v for k, v in options.items() if v is not None},
    )


@router.post("/next-move", openapi_extra=frame_openapi(_FIELDS))
async def next_move(request: Request, core: CoreDep, metrics: MetricsDep) -> NextMoveResponse:
    frame = await read_frame(request, max_bytes=core.settings.max_upload_bytes)
    move = _request(frame.fields, frame.data, frame.media_type)
    k = candidates_field(frame.fields)
    service = NextMoveService(core=core, sessions=core.sessions)
    result = await run_in_threadpool(service.handle, move)
    d = result.decision
    metrics.observe_stages(result.timings_ms)
    metrics.observe_decision(action=d.action, reason=d.reason.value)
    face = None
    recognizer = core.recognizer
    if result.face is not None and result.face_score is not None:
        real = result.face_score
        face = recognized_public(result.face, real, recognizer.named(real), k=k)
    return NextMoveResponse(
        session_id=result.session_id,
        action=d.action,
        yaw_change_deg=d.yaw_change_deg,
        done=d.done,
        identity=identity_public(d.identity if d.recognized else None),
        frc=d.frc,
        confidence=d.confidence,
        candidates=candidates_public(d.candidates, k),
        operating_point=operating_point_public(recognizer.operating_point),
        distance=d.distance,
        step=d.step,
        reason=d.reason.value,
        policy=result.policy,
        real_frc=d.real_frc,
        synth_frcs=[ViewFRCPublic(yaw_delta=delta, frc=frc) for delta, frc in d.synth_frc],
        synth_unavailable={f"{k:g}": v for k, v in result.synth_reasons.items()},
        face=face,
        faces_in_frame=result.faces_in_frame,
        total_yaw_change_deg=d.total_yaw_change_deg,
        timings_ms=result.timings_ms,
    )


@router.get("/sessions/{session_id}")
def get_session(session_id: str, core: CoreDep) -> SessionPublic:
    record = core.sessions.get(session_id=session_id)
    state = record.state
    return SessionPublic(
        session_id=record.id,
        policy=record.policy,
        config=record.config,
        done=bool(state.get("done")),
        step=int(state.get("moves", 0)),
        frames=int(state.get("frames", 0)),
        version=record.version,
        expires_in_s=max(0.0, record.expires_at - time.time()),
        last_decision=record.last_decision,
    )


@router.delete("/sessions/{session_id}", status_code=status.HTTP_204_NO_CONTENT)
def delete_session(session_id: str, core: CoreDep) -> Response:
    core.sessions.delete(session_id=session_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)
