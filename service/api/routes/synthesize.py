"""``POST /v1/synthesize``: the face as the robot would see it after moving Δ around the head."""

from __future__ import annotations

from typing import Annotated

import cv2
from fastapi import APIRouter, Depends, Request, Response
from starlette.concurrency import run_in_threadpool

from common.errors import Unprocessable
from service.api.deps import CoreDep, MetricsDep
from service.api.frames import Frame, FrameBody
from service.api.presenters import synthesize_public
from service.api.schemas import SynthesizeFields, SynthesizeResponse
from service.api.security import require_role
from service.auth import Role
from service.synthesize import synthesize_frame

router = APIRouter(
    prefix="/v1",
    tags=["synthesis"],
    dependencies=[Depends(require_role(Role.robot))],
)

_BODY = FrameBody(SynthesizeFields)


def _quality(accept: str, media_types: tuple[str, ...]) -> float:
    """The highest ``q`` that ``accept`` gives any of ``media_types`` (0 when none is listed)."""
    best = 0.0
    for item in accept.split(","):
        name, *params = (part.strip() for part in item.split(";"))
        if name.lower() not in media_types:
            continue
        q = 1.0
        for param in params:
            key, _, value = param.partition("=")
            if key.strip().lower() == "q":
                try:
                    q = min(1.0, max(0.0, float(value)))  # max(0.0, nan) is 0.0: refused
                except ValueError:
                    q = 0.0
        best = max(best, q)
    return best


def _wants_png(accept: str) -> bool:
    """A PNG only when ``Accept`` names image/png with q > 0 and no lower than JSON (an explicit
    ``image/png;q=0`` refuses it; ``*/*`` or no header keeps JSON, the documented default)."""
    png = _quality(accept, ("image/png",))
    return png > 0.0 and png >= _quality(accept, ("application/json", "application/*", "*/*"))


@router.post(
    "/synthesize",
    openapi_extra=_BODY.openapi,
    # The PNG alternative is not a pydantic type, so the JSON model is declared explicitly.
    response_model=SynthesizeResponse,
    responses={200: {"content": {"image/png": {}}, "description": "JSON, or a PNG with Accept: image/png"}},
    summary="Render the face as seen after moving around the head",
)
async def synthesize(
    frame: Annotated[Frame[SynthesizeFields], Depends(_BODY)],
    request: Request,
    core: CoreDep,
    metrics: MetricsDep,
) -> Response | SynthesizeResponse:
    """Views of one face at each `yaw_deltas` (default ±θ), rendered from a 3D mesh fitted to its
    landmarks; `recognize=true` scores each view; `Accept: image/png` returns one view as a PNG."""
    fields = frame.fields
    theta = core.settings.theta_deg
    deltas = fields.yaw_deltas or [-theta, theta]
    want_png = _wants_png(request.headers.get("accept", ""))
    if want_png and len(deltas) != 1:
        raise Unprocessable("Accept: image/png returns a single view; give exactly one yaw delta")
    result = await run_in_threadpool(
        synthesize_frame,
        core,
        data=frame.data,
        media_type=frame.media_type,
        deltas=deltas,
        face_index=fields.face_index,
        recognize=fields.recognize and not want_png,
    )
    metrics.observe_stages(result.timings_ms)
    if want_png:
        view = result.views[0]
        if not view.ok:
            raise Unprocessable(view.reason or "cannot synthesize", detail={"yaw_delta": deltas[0]})
        return Response(cv2.imencode(".png", view.image)[1].tobytes(), media_type="image/png")
    return await run_in_threadpool(synthesize_public, result, fmt=fields.format, recognize=fields.recognize)
