"""``POST /v1/verify``: 1:1 — is the probe image's face the same person as a second image, or a person?"""

from __future__ import annotations

from fastapi import APIRouter, Depends, Request
from starlette.concurrency import run_in_threadpool

from common.errors import Unprocessable
from service.active import Identity, ViewScore
from service.api.deps import CoreDep
from service.api.frames import frame_openapi, read_extra_image, read_frame, str_field
from service.api.routes.recognize import operating_point_public, recognized_public
from service.api.schemas import VerifyReferencePublic, VerifyResponse
from service.api.security import require_role
from service.auth import Role
from service.core import Core
from service.verification import Verification, verify

router = APIRouter(prefix="/v1", tags=["recognition"], dependencies=[Depends(require_role(Role.robot))])

_FIELDS = {
    "image2": {
        "type": "string",
        "format": "binary",
        "description": "The reference image (or give person_id).",
    },
    "person_id": {"type": "string", "description": "Compare with this enrolled person's samples instead."},
}
_JSON_FIELDS = {
    "image2_base64": {"type": "string", "description": "The reference image, base64 (or give person_id)."},
    "person_id": _FIELDS["person_id"],
}


def _openapi() -> dict[str, object]:
    spec = frame_openapi(_FIELDS)
    json_schema = frame_openapi(_JSON_FIELDS)["requestBody"]["content"]["application/json"]
    spec["requestBody"]["content"]["application/json"] = json_schema
    return spec


def _public(result: Verification, core: Core) -> VerifyResponse:
    identity = (
        Identity(person_id=result.person_id, name=result.person_name or "")
        if result.person_id is not None and result.same_person
        else None
    )
    # The probe face against the reference person: one candidate (none for an image reference).
    score = (
        ViewScore.from_distances(
            [(result.person_id, result.person_name or "", result.distance)],
            threshold=result.threshold,
            confidences=[result.confidence],
        )
        if result.person_id is not None
        else ViewScore()
    )
    if result.reference_face is not None:
        reference = VerifyReferencePublic(
            kind="image", box=[float(v) for v in result.reference_face.detection.box]
        )
    else:
        reference = VerifyReferencePublic(
            kind="person", person_id=result.person_id, name=result.person_name, face_id=result.face_id
        )
    return VerifyResponse(
        same_person=result.same_person,
        distance=result.distance,
        frc=result.frc,
        confidence=result.confidence,
        operating_point=operating_point_public(core.recognizer.operating_point),
        threshold=result.threshold,
        face=recognized_public(result.face, score, identity, k=1),
        faces_in_image=result.faces_in_image,
        reference=reference,
        timings_ms=result.timings_ms,
    )


@router.post(
    "/verify", summary="Verify one face against an image or a person (1:1)", openapi_extra=_openapi()
)
async def verify_faces(request: Request, core: CoreDep) -> VerifyResponse:
    """Send the probe as `image` and **either** a second image (`image2`, or `image2_base64` in JSON)
    **or** `person_id`. The largest face of each image is used; against a person, the nearest of its
    enrolled samples. `same_person` applies the calibrated confidence at the same operating point as
    `/v1/recognize`, so the two agree."""
    max_bytes = core.settings.max_upload_bytes
    frame = await read_frame(request, max_bytes=max_bytes)
    second = await read_extra_image(request, frame, "image2", max_bytes=max_bytes)
    person_id = str_field(frame.fields, "person_id")
    if (second is None) == (person_id is None):
        raise Unprocessable(
            "give exactly one reference: a second image ('image2') or 'person_id'",
            detail={"image2": second is not None, "person_id": person_id is not None},
        )
    result = await run_in_threadpool(
        verify,
        core,
        probe=frame.data,
        probe_media_type=frame.media_type,
        reference=second.data if second else None,
        reference_media_type=second.media_type if second else None,
        person_id=person_id,
    )
    return _public(result, core)
