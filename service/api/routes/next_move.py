"""``POST /v1/next-move`` and the robot sessions behind it."""

from __future__ import annotations

import time

from fastapi import APIRouter, Depends, Request, Response, status
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool

from common.errors import Unprocessable
from service.api.deps import CoreDep, MetricsDep
from service.api.frames import (
    MAX_ANGLE_DEG,
    bool_field,
    float_field,
    frame_openapi,
    int_field,
    read_frame,
    str_field,
)
from service.api.routes.recognize import (
    K_FIELD,
    candidates_field,
    candidates_public,
    identity_public,
    operating_point_public,
    recognized_public,
)
from service.api.schemas import NextMoveResponse, SessionPublic, ViewFRCPublic
from service.api.security import Caller, require_role
from service.auth import Role
from service.core import Core
from service.next_move import NextMoveRequest, NextMoveResult, NextMoveService
from service.observability import Metrics
from service.sessions import SessionRecord, owned

router = APIRouter(prefix="/v1", tags=["active"], dependencies=[Depends(require_role(Role.robot))])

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
    "moved": {
        "type": "boolean",
        "description": "false when the robot could not make the asked move (one axis per answer: "
        "the yaw or the pitch move asked).",
    },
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

# Issue 15's pitch axis, kept together so a typed request model can take them over in one piece.
_PITCH_FIELDS = {
    "axes": {
        "type": "string",
        "description": "First frame only: the axes the robot can move: yaw (default: it circles the "
        "person) | yaw,pitch (its camera can also go up/down).",
    },
    "pitch_theta_deg": {
        "type": "number",
        "description": "First frame only: pitch step θp in degrees (axes=yaw,pitch).",
    },
    "moved_pitch_deg": {
        "type": "number",
        "description": "Observed-pitch change actually made since the last frame (pose.pitch sign).",
    },
}


def _pitch_request(fields: dict[str, object], *, moved: bool) -> tuple[float | None, dict[str, object]]:
    """``moved_pitch_deg`` and the first-frame pitch options (``axes`` in canonical order)."""
    moved_pitch_deg = float_field(fields, "moved_pitch_deg", ge=-MAX_ANGLE_DEG, le=MAX_ANGLE_DEG)
    if not moved and moved_pitch_deg not in (None, 0.0):
        raise Unprocessable(
            "moved=false means the robot stayed where it was; moved_pitch_deg must then be 0 or absent",
            detail={"moved": False, "moved_pitch_deg": moved_pitch_deg},
        )
    axes = str_field(fields, "axes")
    if axes is not None:
        names = {a.strip() for a in axes.split(",") if a.strip()}
        # "pitch,yaw" and "yaw, pitch" mean the same; anything else is left for the policy config to refuse.
        axes = "yaw,pitch" if names == {"yaw", "pitch"} else ",".join(sorted(names)) or axes
    return moved_pitch_deg, {"axes": axes, "pitch_theta": float_field(fields, "pitch_theta_deg")}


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
    moved_pitch_deg, pitch_options = _pitch_request(fields, moved=moved)
    options = {
        **pitch_options,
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
        moved_deg=moved_deg,
        moved_pitch_deg=moved_pitch_deg,
        could_not_move=not moved,
        seq=int_field(fields, "seq", ge=1, le=2**31),
        owner=owner,
        policy=str_field(fields, "policy"),
        options={k: v for k, v in options.items() if v is not None},
    )


def _response(result: NextMoveResult, core: Core, metrics: Metrics, *, k: int) -> NextMoveResponse:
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
        seq=result.seq,
        action=d.action,
        yaw_change_deg=d.yaw_change_deg,
        pitch_change_deg=d.pitch_change_deg,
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
        total_pitch_change_deg=d.total_pitch_change_deg,
        timings_ms=result.timings_ms,
    )


@router.post(
    "/next-move",
    openapi_extra=frame_openapi({**_FIELDS, **_PITCH_FIELDS}),
    response_model=NextMoveResponse,
    responses={200: {"headers": {"Idempotent-Replay": {"schema": {"type": "string", "enum": ["true"]}}}}},
    summary="One robot frame in, the next move out",
)
async def next_move(request: Request, core: CoreDep, metrics: MetricsDep, principal: Caller) -> JSONResponse:
    """The first frame (no `session_id`) starts a session; send each next frame with that `session_id`,
    its `seq` and `moved_deg` (the observed-yaw change actually made) or `moved=false` if the robot could
    not move. Turn `yaw_change_deg` into a move on a circle around the person (README, robot
    integration). A robot whose camera can also go up/down declares `axes=yaw,pitch` on the first frame;
    an answer then moves one axis: `pitch_change_deg` (action `up` / `down`, reported back as
    `moved_pitch_deg`) or `yaw_change_deg`. Stop when `done` is true: `identity` is then the session's
    answer from the evidence of all its real frames (`null` = unknown at the operating point), with its
    `confidence` and `candidates`."""
    frame = await read_frame(request, max_bytes=core.settings.max_upload_bytes)
    move = _request(frame.fields, frame.data, frame.media_type, owner=principal.key_id)
    k = candidates_field(frame.fields)
    service = NextMoveService(core=core, sessions=core.sessions)
    outcome = await run_in_threadpool(
        service.handle,
        move,
        render=lambda result: _response(result, core, metrics, k=k).model_dump(mode="json"),
    )
    headers = {"Idempotent-Replay": "true"} if outcome.replayed else None
    return JSONResponse(outcome.reply, headers=headers)


@router.get("/sessions/{session_id}", summary="A session's state")
def get_session(session_id: str, core: CoreDep, principal: Caller) -> SessionPublic:
    """Frames and moves so far, the last decision, and how long until it expires (404 `session_expired`;
    also 404 for a session another key started)."""
    return session_public(owned(core.sessions.get(session_id=session_id), key_id=principal.key_id))


def session_public(record: SessionRecord) -> SessionPublic:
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


@router.delete("/sessions/{session_id}", status_code=status.HTTP_204_NO_CONTENT, summary="End a session")
def delete_session(session_id: str, core: CoreDep, principal: Caller) -> Response:
    """Forget the session now instead of at its TTL (404 for a session another key started)."""
    owned(core.sessions.get(session_id=session_id), key_id=principal.key_id)
    core.sessions.delete(session_id=session_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)
