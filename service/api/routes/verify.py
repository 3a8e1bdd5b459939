"""``POST /v1/verify``: 1:1 — is the probe image's face the same person as a second image, or a person?"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends
from starlette.concurrency import run_in_threadpool

from service.api.deps import CoreDep
from service.api.frames import Frame, FrameBody
from service.api.presenters import verify_public
from service.api.schemas import VerifyFields, VerifyResponse
from service.api.security import require_role
from service.auth import Role
from service.verification import verify

router = APIRouter(prefix="/v1", tags=["recognition"], dependencies=[Depends(require_role(Role.robot))])

_BODY = FrameBody(
    VerifyFields,
    images={"image2": "The reference image (or give person_id)."},
    exactly_one=("image2", "person_id"),
)


@router.post(
    "/verify", summary="Verify one face against an image or a person (1:1)", openapi_extra=_BODY.openapi
)
async def verify_faces(
    frame: Annotated[Frame[VerifyFields], Depends(_BODY)], core: CoreDep
) -> VerifyResponse:
    """Send the probe as `image` and **either** a second image (`image2`, or `image2_base64` in JSON)
    **or** `person_id`. The largest face of each image is used; against a person, the nearest of its
    enrolled samples. `same_person` applies the calibrated confidence at the same operating point as
    `/v1/recognize`, so the two agree."""
    second = frame.images.get("image2")  # exactly one of the two (FrameBody checks)
    person_id = frame.fields.person_id
    result = await run_in_threadpool(
        verify,
        core,
        probe=frame.data,
        probe_media_type=frame.media_type,
        reference=second.data if second else None,
        reference_media_type=second.media_type if second else None,
        person_id=person_id,
    )
    return verify_public(result, core.recognizer)
