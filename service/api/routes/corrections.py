"""Corrections ("that's not X"): mark a session's or an image's answer as wrong; list and undo them."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Query, Response, status
from starlette.concurrency import run_in_threadpool

from service.api.deps import CoreDep, GalleryDep
from service.api.frames import Frame, FrameBody
from service.api.presenters import correction_public
from service.api.schemas import CorrectionFields, CorrectionPublic, CorrectionsPublic
from service.api.security import Caller, require_role
from service.auth import Role
from service.corrections import correct_image, correct_session

router = APIRouter(prefix="/v1", tags=["corrections"])

_BODY = FrameBody(CorrectionFields)
_ROBOT = [Depends(require_role(Role.robot))]
_OPERATOR = [Depends(require_role(Role.operator))]


@router.post(
    "/sessions/{session_id}/correction",
    status_code=status.HTTP_201_CREATED,
    dependencies=_ROBOT,
    summary="That's not X: mark a session's answer as wrong",
)
def correct_session_answer(session_id: str, core: CoreDep, principal: Caller) -> CorrectionPublic:
    """The person this session's answer named is not who the robot saw: its real frames are linked to
    that person as a negative, and no replica names that face (within `ACTIVEFACE_CORRECTION_RADIUS`)
    as that person again. A robot key corrects its own sessions (404 for another's), an operator key
    any live session. 409 `nothing_named` when the answer named nobody, `correction_exists` when the
    session was already corrected."""
    correction = correct_session(
        core, session_id=session_id, key_id=principal.key_id, any_session=principal.role >= Role.operator
    )
    return correction_public(correction, person_name=core.gallery.name_of(correction.person_id))


@router.post(
    "/corrections",
    status_code=status.HTTP_201_CREATED,
    dependencies=_OPERATOR,
    openapi_extra=_BODY.openapi,
    summary="That's not X: mark an image's answer as wrong",
)
async def correct_image_answer(
    frame: Annotated[Frame[CorrectionFields], Depends(_BODY)], core: CoreDep, principal: Caller
) -> CorrectionPublic:
    """Post the image a `/v1/recognize` answer was about again, with `person_id` = the person it was
    wrongly named as (and `face_index`, largest face first, when it shows several): that face is linked
    to the person as a negative. Operator keys only. 409 `correction_exists` for the same bytes and
    person twice."""
    correction = await run_in_threadpool(
        correct_image,
        core,
        data=frame.data,
        media_type=frame.media_type,
        person_id=frame.fields.person_id,
        face_index=frame.fields.face_index,
        key_id=principal.key_id,
    )
    return correction_public(correction, person_name=core.gallery.name_of(correction.person_id))


@router.get("/corrections", dependencies=_OPERATOR, summary="List corrections (oldest first)")
def list_corrections(
    gallery: GalleryDep,
    person_id: str | None = Query(None, max_length=64, description="Only this person's corrections."),
    offset: int = Query(0, ge=0, le=1_000_000_000),
    limit: int = Query(100, ge=1, le=500),
) -> CorrectionsPublic:
    """Every correction (`total`), `limit` of them from `offset`: who made it (`created_by`, the key
    id), when, what it corrected (`origin`, `source`) and how many face embeddings it links."""
    items = gallery.list_corrections(person_id=person_id or None)
    return CorrectionsPublic(
        items=[
            correction_public(c, person_name=gallery.name_of(c.person_id)) for c in items[offset:][:limit]
        ],
        total=len(items),
    )


@router.delete(
    "/corrections/{correction_id}",
    status_code=status.HTTP_204_NO_CONTENT,
    dependencies=_OPERATOR,
    summary="Undo a correction",
)
def delete_correction(correction_id: str, gallery: GalleryDep) -> Response:
    """The linked faces may be named as that person again, on every replica."""
    gallery.delete_correction(correction_id=correction_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)
