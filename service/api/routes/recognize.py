"""``POST /v1/recognize``: every face of a frame with identity, distance, FRC, confidence and candidates."""

from __future__ import annotations

import time
from collections.abc import Sequence

from fastapi import APIRouter, Depends, Request
from starlette.concurrency import run_in_threadpool

from common.errors import Unprocessable
from service.active import Candidate, Identity, ViewScore
from service.api.deps import CoreDep, MetricsDep
from service.api.frames import frame_openapi, int_field, read_frame
from service.api.schemas import (
    CandidatePublic,
    IdentityPublic,
    OperatingPointPublic,
    PosePublic,
    RecognizedFacePublic,
    RecognizeResponse,
)
from service.api.security import require_role
from service.auth import Role
from service.recognition import DEFAULT_CANDIDATES, MAX_CANDIDATES, OperatingPoint
from service.vision.pipeline import AnalyzedFace

router = APIRouter(
    prefix="/v1",
    tags=["recognition"],
    dependencies=[Depends(require_role(Role.robot))],
)

K_FIELD = {
    "k": {
        "type": "integer",
        "minimum": 0,
        "maximum": MAX_CANDIDATES,
        "description": f"Candidates listed per face (default {DEFAULT_CANDIDATES}).",
    }
}


def candidates_field(fields: dict[str, object]) -> int:
    """The request's ``k`` (0..MAX_CANDIDATES), 422 otherwise."""
    k = int_field(fields, "k", default=DEFAULT_CANDIDATES)
    if k is None or not 0 <= k <= MAX_CANDIDATES:
        raise Unprocessable(f"k must be an integer in 0..{MAX_CANDIDATES}", detail={"k": k})
    return k


def candidates_public(candidates: Sequence[Candidate], k: int) -> list[CandidatePublic]:
    return [
        CandidatePublic(
            person_id=c.person_id, name=c.name, distance=c.distance, frc=c.frc, confidence=c.confidence
        )
        for c in candidates[:k]
    ]


def operating_point_public(point: OperatingPoint) -> OperatingPointPublic:
    return OperatingPointPublic(
        target_far=point.target_far,
        min_confidence=point.min_confidence,
        session_min_confidence=point.session_min_confidence,
    )


def identity_public(identity: Identity | None) -> IdentityPublic | None:
    return IdentityPublic(person_id=identity.person_id, name=identity.name) if identity else None


def recognized_public(
    face: AnalyzedFace, score: ViewScore, identity: Identity | None, *, k: int
) -> RecognizedFacePublic:
    det, pose = face.detection, face.pose
    return RecognizedFacePublic(
        box=[float(v) for v in det.box],
        landmarks=[[float(x), float(y)] for x, y in det.landmarks],
        score=det.score,
        pose=PosePublic(yaw=pose.yaw, pitch=pose.pitch, roll=pose.roll),
        identity=identity_public(identity),
        distance=score.distance,
        frc=score.frc,
        confidence=score.confidence,
        candidates=candidates_public(score.candidates, k),
    )


@router.post(
    "/recognize", openapi_extra=frame_openapi(K_FIELD), summary="Recognize every face of a frame (1:N)"
)
async def recognize(request: Request, core: CoreDep, metrics: MetricsDep) -> RecognizeResponse:
    """Every face, largest first: box, 5 landmarks, detection score, head pose, the named person (or
    `null` when the calibrated `confidence` is below the operating point), its distance, the paper's
    FRC = 1 − distance / threshold, and the top-`k` `candidates` (present even when `identity` is null)."""
    settings = core.settings
    frame = await read_frame(request, max_bytes=settings.max_upload_bytes)
    k = candidates_field(frame.fields)

    def run() -> RecognizeResponse:
        t0 = time.perf_counter()
        image = core.decode(frame.data, media_type=frame.media_type)
        decode_ms = (time.perf_counter() - t0) * 1e3
        result = core.recognizer.recognize(image.pixels, k=k)
        h, w = image.pixels.shape[:2]
        return RecognizeResponse(
            faces=[recognized_public(f.face, f.score, f.identity, k=k) for f in result.faces],
            image_size=[w, h],
            threshold=core.recognizer.threshold,
            operating_point=operating_point_public(core.recognizer.operating_point),
            timings_ms={"decode": decode_ms, **result.timings_ms},
        )

    response = await run_in_threadpool(run)
    metrics.observe_stages(response.timings_ms)
    return response
