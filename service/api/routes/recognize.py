"""``POST /v1/recognize``: every face of a frame with identity, distance and FRC."""

from __future__ import annotations

import time

from fastapi import APIRouter, Depends, Request
from starlette.concurrency import run_in_threadpool

from service.api.deps import CoreDep, MetricsDep
from service.api.frames import FRAME_OPENAPI, read_frame
from service.api.schemas import IdentityPublic, PosePublic, RecognizedFacePublic, RecognizeResponse
from service.api.security import require_role
from service.auth import Role
from service.recognition import Score
from service.vision.pipeline import AnalyzedFace

router = APIRouter(
    prefix="/v1",
    tags=["recognition"],
    dependencies=[Depends(require_role(Role.robot))],
)


def recognized_public(face: AnalyzedFace, score: Score) -> RecognizedFacePublic:
    det, pose = face.detection, face.pose
    return RecognizedFacePublic(
        box=[float(v) for v in det.box],
        landmarks=[[float(x), float(y)] for x, y in det.landmarks],
        score=det.score,
        pose=PosePublic(yaw=pose.yaw, pitch=pose.pitch, roll=pose.roll),
        identity=(
            IdentityPublic(person_id=score.identity.person_id, name=score.identity.name)
            if score.identity
            else None
        ),
        distance=score.distance,
        frc=score.frc,
    )


@router.post("/recognize", openapi_extra=FRAME_OPENAPI, summary="Recognize every face of a frame (1:N)")
async def recognize(request: Request, core: CoreDep, metrics: MetricsDep) -> RecognizeResponse:
    """Every face, largest first: box, 5 landmarks, detection score, head pose, the nearest enrolled
    person within the threshold (or `null`), its distance and FRC = 1 − distance / threshold."""
    settings = core.settings
    frame = await read_frame(request, max_bytes=settings.max_upload_bytes)

    def run() -> RecognizeResponse:
        t0 = time.perf_counter()
        image = core.decode(frame.data, media_type=frame.media_type)
        decode_ms = (time.perf_counter() - t0) * 1e3
        result = core.recognizer.recognize(image.pixels)
        h, w = image.pixels.shape[:2]
        return RecognizeResponse(
            faces=[recognized_public(f.face, f.score) for f in result.faces],
            image_size=[w, h],
            threshold=core.recognizer.threshold,
            timings_ms={"decode": decode_ms, **result.timings_ms},
        )

    response = await run_in_threadpool(run)
    metrics.observe_stages(response.timings_ms)
    return response
