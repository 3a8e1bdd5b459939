"""``POST /v1/next-move`` and the robot sessions behind it."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Depends, Response, status
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool

from service.api.deps import CoreDep, MetricsDep
from service.api.frames import Frame, FrameBody
from service.api.presenters import next_move_public, session_public
from service.api.schemas import NextMoveFields, NextMoveResponse, SessionPublic
from service.api.security import Caller, require_role
from service.auth import Role
from service.next_move import NextMoveRequest, NextMoveResult, NextMoveService
from service.sessions import owned

router = APIRouter(prefix="/v1", tags=["active"], dependencies=[Depends(require_role(Role.robot))])

_BODY = FrameBody(NextMoveFields)


def _request(frame: Frame[NextMoveFields], *, owner: str) -> NextMoveRequest:
    fields = frame.fields
    # First-frame policy options, by the names PolicyConfig knows them (it validates their values).
    options = {
        "theta": fields.theta_deg,
        "max_steps": fields.max_steps,
        "threshold_t": fields.threshold_t,
        "fusion": fields.fusion,
        "side": fields.side,
        "stop": fields.stop,
        "unknown_below": fields.unknown_below,
        "axes": fields.axes,
        "pitch_theta": fields.pitch_theta_deg,
        "liveness": fields.liveness,
    }
    return NextMoveRequest(
        data=frame.data,
        media_type=frame.media_type,
        session_id=fields.session_id,
        moved_deg=fields.moved_deg,
        moved_pitch_deg=fields.moved_pitch_deg,
        could_not_move=not fields.moved,
        seq=fields.seq,
        owner=owner,
        policy=fields.policy,
        options={k: v for k, v in options.items() if v is not None},
    )


@router.post(
    "/next-move",
    openapi_extra=_BODY.openapi,
    response_model=NextMoveResponse,
    responses={200: {"headers": {"Idempotent-Replay": {"schema": {"type": "string", "enum": ["true"]}}}}},
    summary="One robot frame in, the next move out",
)
async def next_move(
    frame: Annotated[Frame[NextMoveFields], Depends(_BODY)],
    core: CoreDep,
    metrics: MetricsDep,
    principal: Caller,
) -> JSONResponse:
    """The first frame (no `session_id`) starts a session; send each next frame with that `session_id`,
    its `seq` and `moved_deg` (the observed-yaw change actually made) or `moved=false` if the robot could
    not move. Turn `yaw_change_deg` into a move on a circle around the person (README, robot
    integration). A robot whose camera can also go up/down declares `axes=yaw,pitch` on the first frame;
    an answer then moves one axis: `pitch_change_deg` (action `up` / `down`, reported back as
    `moved_pitch_deg`) or `yaw_change_deg`. Stop when `done` is true: `identity` is then the session's
    answer from the evidence of all its real frames (`null` = unknown at the operating point), with its
    `confidence` and `candidates`. Every answer carries `liveness` (a 3D head or a flat picture, judged
    from the geometry of the robot's own moves; `undecided` until it moved 25° in yaw near frontal);
    `liveness=required` on the first frame (or ACTIVEFACE_LIVENESS=required) names someone only with a
    `live` decision, asking one move of ACTIVEFACE_LIVENESS_MOVE_DEG (`liveness_move`) when the session
    would otherwise name someone while undecided."""
    service = NextMoveService(core=core, sessions=core.sessions)

    def render(result: NextMoveResult) -> dict[str, Any]:
        metrics.observe_stages(result.timings_ms)
        metrics.observe_decision(action=result.decision.action, reason=result.decision.reason.value)
        return next_move_public(result, core.recognizer, k=frame.fields.k).model_dump(mode="json")

    outcome = await run_in_threadpool(service.handle, _request(frame, owner=principal.key_id), render=render)
    headers = {"Idempotent-Replay": "true"} if outcome.replayed else None
    return JSONResponse(outcome.reply, headers=headers)


@router.get("/sessions/{session_id}", summary="A session's state")
def get_session(session_id: str, core: CoreDep, principal: Caller) -> SessionPublic:
    """Frames and moves so far, the last decision, and how long until it expires (404 `session_expired`;
    also 404 to a robot key for a session another key started). Operator and admin keys read any live
    session (the console's Watch, for an id from `GET /v1/sessions`), but only its owner drives or ends it."""
    record = core.sessions.get(session_id=session_id)
    # Reading is what GET /v1/sessions already shows an operator; driving stays with the owner.
    return session_public(
        record if principal.role >= Role.operator else owned(record, key_id=principal.key_id)
    )


@router.delete("/sessions/{session_id}", status_code=status.HTTP_204_NO_CONTENT, summary="End a session")
def delete_session(session_id: str, core: CoreDep, principal: Caller) -> Response:
    """Forget the session now instead of at its TTL (404 for a session another key started)."""
    owned(core.sessions.get(session_id=session_id), key_id=principal.key_id)
    core.sessions.delete(session_id=session_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)
