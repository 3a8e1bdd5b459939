"""``POST /v1/next-move`` and the robot sessions behind it."""

from __future__ import annotations

import time

from fastapi import APIRouter, Depends, Request, Response, status
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool

from common.errors import Unprocessable
from service.active import Identity
from service.api.deps import CoreDep, MetricsDep
from service.api.errors import ERROR_RESPONSES
from service.api.frames import (
    MAX_ANGLE_DEG,
    bool_field,
    float_field,
    frame_openapi,
    int_field,
    read_frame,
    str_field,
)
from service.api.routes.recognize import recognized_public
from service.api.schemas import IdentityPublic, NextMoveResponse, SessionPublic, ViewFRCPublic
from service.api.security import Caller, require_role
from service.auth import Role
from service.next_move import NextMoveRequest, NextMoveResult, NextMoveService
from service.observability import Metrics
from service.recognition import Score
from service.sessions import owned

router = APIRouter(
    prefix="/v1", tags=["active"], responses=ERROR_RESPONSES, dependencies=[Depends(require_role(Role.robot))]
)

_FIELDS = {
    "session_id": {"type": "string", "description": "Omit on the first frame: a session is started."},
    "seq": {
        "type": "integer",
        "minimum": 1,
        "description": "The n-th frame of a session carries seq=n (first frame 1). A seq already applied "
        "is answered again from the session (header Idempotent-Replay: true) and applies nothing; "
        "one beyond the next answers 409 frame_out_of_order. Omitted: the frame is applied.",
    },
    "moved_deg": {"type": "number", "description": "Observed-yaw change actually made since the last frame."},
    "moved": {"type": "boolean", "description": "false when the robot could not make the asked move."},
    "theta_deg": {"type": "number", "description": "First frame only: step θ in degrees."},
    "max_steps": {"type": "integer", "description": "First frame only: at most this many moves."},
    "threshold_t": {"type": "number", "description": "First frame only: FRC that ends the session."},
    "policy": {"type": "string", "description": "First frame only: policy name (default from settings)."},
    "fusion": {"type": "string", "description": "First frame only: max | mean_distance | sum_similarity."},
    "side": {"type": "string", "description": "First frame only: synthesis | pose | combined."},
}


def _request(
    frame_fields: dict[str, object], data: bytes, media_type: str | None, *, owner: str
) -> NextMoveRequest:
    fields = dict(frame_fields)
    moved = bool_field(fields, "moved", default=True)
    moved_deg = float_field(fields, "moved_deg", ge=-MAX_ANGLE_DEG, le=MAX_ANGLE_DEG)
    if not moved and moved_deg not in (None, 0.0):
        raise Unprocessable(
            "moved=false means the robot stayed where it was; moved_deg must then be 0 or absent",
            detail={"moved": False, "moved_deg": moved_deg},
        )
    options = {
        "theta": float_field(fields, "theta_deg"),
        "max_steps": int_field(fields, "max_steps"),
        "threshold_t": float_field(fields, "threshold_t"),
        "fusion": str_field(fields, "fusion"),
        "side": str_field(fields, "side"),
    }
    return NextMoveRequest(
        data=data,
        media_type=media_type,
        session_id=str_field(fields, "session_id"),
        moved_deg=moved_deg,
        could_not_move=not moved,
        seq=int_field(fields, "seq", ge=1, le=2**31),
        owner=owner,
        policy=str_field(fields, "policy"),
        options={k: v for k, v in options.items() if v is not None},
    )


def _response(result: NextMoveResult, metrics: Metrics) -> NextMoveResponse:
    d = result.decision
    metrics.observe_stages(result.timings_ms)
    metrics.observe_decision(action=d.action, reason=d.reason.value)
    face = None
    if result.face is not None and result.face_score is not None:
        real = result.face_score
        known = real.identity is not None and real.frc > 0
        score = Score(
            identity=Identity(real.identity.person_id, real.identity.name)
            if known and real.identity
            else None,
            distance=real.distance,
            frc=real.frc,
        )
        face = recognized_public(result.face, score)
    return NextMoveResponse(
        session_id=result.session_id,
        seq=result.seq,
        action=d.action,
        yaw_change_deg=d.yaw_change_deg,
        done=d.done,
        identity=IdentityPublic(person_id=d.identity.person_id, name=d.identity.name)
        if d.identity and d.frc > 0
        else None,
        frc=d.frc,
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


@router.post(
    "/next-move",
    openapi_extra=frame_openapi(_FIELDS),
    response_model=NextMoveResponse,
    responses={200: {"headers": {"Idempotent-Replay": {"schema": {"type": "string", "enum": ["true"]}}}}},
)
async def next_move(request: Request, core: CoreDep, metrics: MetricsDep, principal: Caller) -> JSONResponse:
    frame = await read_frame(request, max_bytes=core.settings.max_upload_bytes)
    move = _request(frame.fields, frame.data, frame.media_type, owner=principal.key_id)
    service = NextMoveService(core=core, sessions=core.sessions)
    outcome = await run_in_threadpool(
        service.handle, move, render=lambda result: _response(result, metrics).model_dump(mode="json")
    )
    headers = {"Idempotent-Replay": "true"} if outcome.replayed else None
    return JSONResponse(outcome.reply, headers=headers)


@router.get("/sessions/{session_id}")
def get_session(session_id: str, core: CoreDep, principal: Caller) -> SessionPublic:
    record = owned(core.sessions.get(session_id=session_id), key_id=principal.key_id)
    state = record.state
    return SessionPublic(
        session_id=record.id,
        policy=record.policy,
        config=record.config,
        done=bool(state.get("done")),
        step=int(state.get("moves", 0)),
        frames=int(state.get("frames", 0)),
        version=record.version,
        seq=record.seq,
        expires_in_s=max(0.0, record.expires_at - time.time()),
        last_decision=record.last_decision,
    )


@router.delete("/sessions/{session_id}", status_code=status.HTTP_204_NO_CONTENT)
def delete_session(session_id: str, core: CoreDep, principal: Caller) -> Response:
    owned(core.sessions.get(session_id=session_id), key_id=principal.key_id)
    core.sessions.delete(session_id=session_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)
