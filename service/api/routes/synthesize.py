"""``POST /v1/synthesize``: the face as the robot would see it after moving Δ around the head."""

from __future__ import annotations

import base64

import cv2
from fastapi import APIRouter, Depends, Request, Response
from starlette.concurrency import run_in_threadpool

from common.errors import Unprocessable
from service.api.deps import CoreDep, MetricsDep
from service.api.errors import ERROR_RESPONSES
from service.api.frames import bool_field, float_list_field, frame_openapi, int_field, read_frame, str_field
from service.api.schemas import IdentityPublic, PosePublic, SynthesizedViewPublic, SynthesizeResponse
from service.api.security import require_role
from service.auth import Role
from service.synthesize import SynthesisResult, synthesize_frame

router = APIRouter(
    prefix="/v1",
    tags=["synthesis"],
    responses=ERROR_RESPONSES,
    dependencies=[Depends(require_role(Role.robot))],
)

_FIELDS = {
    "yaw_deltas": {
        "type": "string",
        "description": "Comma list or JSON array of yaw changes; default [-θ, +θ].",
    },
    "face_index": {"type": "integer", "description": "Which face (largest first); default 0."},
    "recognize": {"type": "boolean", "description": "Also recognize each synthesized view."},
    "format": {"type": "string", "enum": ["png", "jpeg"], "description": "Encoding of the returned images."},
}


def _public(result: SynthesisResult, *, fmt: str, recognize: bool) -> SynthesizeResponse:
    ext, media = (".png", "image/png") if fmt == "png" else (".jpg", "image/jpeg")
    views = []
    for view, score, identity in zip(result.views, result.scores, result.identities, strict=True):
        encoded = base64.b64encode(cv2.imencode(ext, view.image)[1].tobytes()).decode() if view.ok else None
        views.append(
            SynthesizedViewPublic(
                yaw_delta=view.yaw_delta,
                ok=view.ok,
                reason=view.reason,
                landmarks=[[float(x), float(y)] for x, y in view.landmarks],
                image_base64=encoded,
                media_type=media,
                identity=IdentityPublic(person_id=identity.person_id, name=identity.name)
                if identity
                else None,
                distance=score.distance if score else None,
                # A view that could not be rendered carries no evidence: FRC 0 when recognition was asked.
                frc=score.frc if score else (0.0 if recognize else None),
                confidence=score.confidence if score else (0.0 if recognize else None),
            )
        )
    pose = result.face.pose
    return SynthesizeResponse(
        face_index=result.face_index,
        source_pose=PosePublic(yaw=pose.yaw, pitch=pose.pitch, roll=pose.roll),
        source_box=[float(v) for v in result.face.detection.box],
        views=views,
        timings_ms=result.timings_ms,
    )


@router.post(
    "/synthesize",
    openapi_extra=frame_openapi(_FIELDS),
    # The PNG alternative is not a pydantic type, so the JSON model is declared explicitly.
    response_model=SynthesizeResponse,
    responses={200: {"content": {"image/png": {}}, "description": "JSON, or a PNG with Accept: image/png"}},
)
async def synthesize(request: Request, core: CoreDep, metrics: MetricsDep) -> Response | SynthesizeResponse:
    settings = core.settings
    frame = await read_frame(request, max_bytes=settings.max_upload_bytes)
    deltas = float_list_field(frame.fields, "yaw_deltas") or [-settings.theta_deg, settings.theta_deg]
    recognize = bool_field(frame.fields, "recognize")
    fmt = (str_field(frame.fields, "format") or "png").lower()
    if fmt not in ("png", "jpeg"):
        raise Unprocessable("format must be png or jpeg")
    want_png = "image/png" in request.headers.get("accept", "")
    if want_png and len(deltas) != 1:
        raise Unprocessable("Accept: image/png returns a single view; give exactly one yaw delta")
    result = await run_in_threadpool(
        synthesize_frame,
        core,
        data=frame.data,
        media_type=frame.media_type,
        deltas=deltas,
        face_index=int_field(frame.fields, "face_index", default=0) or 0,
        recognize=recognize and not want_png,
    )
    metrics.observe_stages(result.timings_ms)
    if want_png:
        view = result.views[0]
        if not view.ok:
            raise Unprocessable(view.reason or "cannot synthesize", detail={"yaw_delta": deltas[0]})
        return Response(cv2.imencode(".png", view.image)[1].tobytes(), media_type="image/png")
    return await run_in_threadpool(_public, result, fmt=fmt, recognize=recognize)
