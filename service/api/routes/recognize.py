"""``POST /v1/recognize``: every face of a frame with identity, distance, FRC, confidence and candidates."""

from __future__ import annotations

import time
from typing import Annotated

from fastapi import APIRouter, Depends
from starlette.concurrency import run_in_threadpool

from service.api.deps import CoreDep, MetricsDep
from service.api.frames import Frame, FrameBody
from service.api.presenters import recognize_public
from service.api.schemas import RecognizeFields, RecognizeResponse
from service.api.security import require_role
from service.auth import Role

router = APIRouter(
    prefix="/v1",
    tags=["recognition"],
    dependencies=[Depends(require_role(Role.robot))],
)

_BODY = FrameBody(RecognizeFields)


@router.post("/recognize", openapi_extra=_BODY.openapi, summary="Recognize every face of a frame (1:N)")
async def recognize(
    frame: Annotated[Frame[RecognizeFields], Depends(_BODY)], core: CoreDep, metrics: MetricsDep
) -> RecognizeResponse:
    """Every face, largest first: box, 5 landmarks, detection score, head pose, the named person (or
    `null` when the calibrated `confidence` is below the operating point), its distance, the paper's
    FRC = 1 − distance / threshold, and the top-`k` `candidates` (present even when `identity` is null)."""
    k = frame.fields.k

    def run() -> RecognizeResponse:
        t0 = time.perf_counter()
        image = core.decode(frame.data, media_type=frame.media_type)
        decode_ms = (time.perf_counter() - t0) * 1e3
        result = core.recognizer.recognize(image.pixels, k=k)
        h, w = image.pixels.shape[:2]
        return recognize_public(
            result,
            core.recognizer,
            image_size=(w, h),
            k=k,
            timings_ms={"decode": decode_ms, **result.timings_ms},
        )

    response = await run_in_threadpool(run)
    metrics.observe_stages(response.timings_ms)
    return response
