"""Core results → public schemas (:mod:`service.api.schemas`), each mapping written once.

Routes parse a request, call the core, and hand its result to one function here; nothing else builds a
``*Public`` or ``*Response`` from a core type, so an answer's shape is decided in one place for every
route that returns it (a face of ``/v1/recognize``, ``/v1/verify`` and ``/v1/next-move`` is the same
:func:`recognized_public`).
"""

from __future__ import annotations

import base64
import time
from collections.abc import Mapping, Sequence

import cv2

from common.pose import Pose
from gallery.models import Correction, FaceQuality, FaceSample, Person
from service.active import Candidate, Identity, ViewScore
from service.api.schemas import (
    CandidatePublic,
    CorrectionPublic,
    FacePublic,
    FaceQualityPublic,
    FaceRefPublic,
    FacesPublic,
    GalleryImportReport,
    IdentityPublic,
    LivenessPublic,
    NextMoveResponse,
    OperatingPointPublic,
    PersonPublic,
    PersonsPublic,
    PosePublic,
    RecognizedFacePublic,
    RecognizeResponse,
    RefusedFacePublic,
    SessionPublic,
    SynthesizedViewPublic,
    SynthesizeResponse,
    VerifyReferencePublic,
    VerifyResponse,
    ViewFRCPublic,
)
from service.gallery_transfer import ImportReport
from service.next_move import NextMoveResult, public_decision
from service.recognition import OperatingPoint, RecognitionResult, Recognizer
from service.sessions import SessionRecord
from service.synthesize import SynthesisResult
from service.verification import Verification
from service.vision.pipeline import AnalyzedFace

__all__ = [
    "candidates_public",
    "face_public",
    "faces_public",
    "identity_public",
    "import_report_public",
    "next_move_public",
    "operating_point_public",
    "person_public",
    "persons_public",
    "pose_public",
    "recognize_public",
    "recognized_public",
    "session_public",
    "synthesize_public",
    "verify_public",
]


def pose_public(pose: Pose) -> PosePublic:
    return PosePublic(yaw=pose.yaw, pitch=pose.pitch, roll=pose.roll)


def identity_public(identity: Identity | None) -> IdentityPublic | None:
    return IdentityPublic(person_id=identity.person_id, name=identity.name) if identity else None


def candidates_public(candidates: Sequence[Candidate], k: int) -> list[CandidatePublic]:
    """The first ``k`` candidates (they come nearest first)."""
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


def recognized_public(
    face: AnalyzedFace, score: ViewScore, identity: Identity | None, *, k: int
) -> RecognizedFacePublic:
    """One detected face with its score: ``identity`` is the named person (``None`` = unknown)."""
    det = face.detection
    return RecognizedFacePublic(
        box=[float(v) for v in det.box],
        landmarks=[[float(x), float(y)] for x, y in det.landmarks],
        score=det.score,
        pose=pose_public(face.pose),
        identity=identity_public(identity),
        distance=score.distance,
        frc=score.frc,
        confidence=score.confidence,
        candidates=candidates_public(score.candidates, k),
    )


def recognize_public(
    result: RecognitionResult,
    recognizer: Recognizer,
    *,
    image_size: tuple[int, int],
    k: int,
    timings_ms: Mapping[str, float],
) -> RecognizeResponse:
    """``/v1/recognize``: every face of the frame; ``image_size`` is (width, height)."""
    return RecognizeResponse(
        faces=[recognized_public(f.face, f.score, f.identity, k=k) for f in result.faces],
        image_size=list(image_size),
        threshold=recognizer.threshold,
        operating_point=operating_point_public(recognizer.operating_point),
        timings_ms=dict(timings_ms),
    )


def verify_public(result: Verification, recognizer: Recognizer) -> VerifyResponse:
    """``/v1/verify``: the probe's face carries the reference person as its one candidate."""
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
        operating_point=operating_point_public(recognizer.operating_point),
        threshold=result.threshold,
        face=recognized_public(result.face, score, identity, k=1),
        faces_in_image=result.faces_in_image,
        reference=reference,
        timings_ms=result.timings_ms,
    )


def synthesize_public(result: SynthesisResult, *, fmt: str, recognize: bool) -> SynthesizeResponse:
    """``/v1/synthesize`` as JSON: each view encoded as ``fmt`` (png | jpeg), base64."""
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
                identity=identity_public(identity),
                distance=score.distance if score else None,
                # A view that could not be rendered carries no evidence: FRC 0 when recognition was asked.
                frc=score.frc if score else (0.0 if recognize else None),
                confidence=score.confidence if score else (0.0 if recognize else None),
            )
        )
    return SynthesizeResponse(
        face_index=result.face_index,
        source_pose=pose_public(result.face.pose),
        source_box=[float(v) for v in result.face.detection.box],
        views=views,
        timings_ms=result.timings_ms,
    )


def next_move_public(result: NextMoveResult, recognizer: Recognizer, *, k: int) -> NextMoveResponse:
    """``/v1/next-move``: the decision, the session's answer so far, and this frame's target face."""
    d = result.decision
    face = None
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
        reason=d.reason,
        policy=result.policy,
        real_frc=d.real_frc,
        synth_frcs=[ViewFRCPublic(yaw_delta=delta, frc=frc) for delta, frc in d.synth_frc],
        synth_unavailable={f"{delta:g}": why for delta, why in result.synth_reasons.items()},
        face=face,
        faces_in_frame=result.faces_in_frame,
        total_yaw_change_deg=d.total_yaw_change_deg,
        total_pitch_change_deg=d.total_pitch_change_deg,
        liveness=LivenessPublic(
            score=d.liveness.score, decision=d.liveness.decision, required=d.liveness_required
        ),
        timings_ms=result.timings_ms,
    )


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
        # Sanitised again here: sessions stored before the stored decision was the public one.
        last_decision=public_decision(record.last_decision) if record.last_decision is not None else None,
    )


def person_public(person: Person) -> PersonPublic:
    return PersonPublic(
        id=person.id,
        name=person.name,
        metadata=dict(person.metadata),
        created_at=person.created_at,
        updated_at=person.updated_at,
        face_count=person.face_count,
        synthetic_face_count=person.synthetic_face_count,
    )


def face_public(
    face: FaceSample,
    *,
    box: list[float] | None = None,
    score: float | None = None,
    synthetic_samples: int | None = None,
    same_image_elsewhere: Sequence[FaceSample] | None = None,
) -> FacePublic:
    """A gallery sample; ``box``, ``score``, ``synthetic_samples`` and ``same_image_elsewhere`` only in the
    answer to enrolling it."""
    return FacePublic(
        id=face.id,
        person_id=face.person_id,
        pose=pose_public(face.pose),
        image_digest=face.image_digest,
        created_at=face.created_at,
        box=box,
        score=score,
        synthetic=face.synthetic,
        source_face_id=face.source_face_id,
        view_delta=list(face.view_delta) if face.view_delta is not None else None,
        synthetic_samples=synthetic_samples,
        quality=None if face.quality is None else quality_public(face.quality),
        same_image_elsewhere=None
        if same_image_elsewhere is None
        else [FaceRefPublic(person_id=f.person_id, face_id=f.id) for f in same_image_elsewhere],
    )


def quality_public(quality: FaceQuality) -> FaceQualityPublic:
    # The stored JSON form has the public shape but for `flagged`, which is derived.
    return FaceQualityPublic.model_validate({**quality.to_json(), "flagged": quality.flagged})


def faces_public(faces: Sequence[FaceSample]) -> FacesPublic:
    return FacesPublic(items=[face_public(f) for f in faces], total=len(faces))


def persons_public(persons: Sequence[Person], *, total: int, offset: int, limit: int) -> PersonsPublic:
    """One page of persons: ``total`` counts them all."""
    return PersonsPublic(items=[person_public(p) for p in persons], total=total, offset=offset, limit=limit)


def correction_public(correction: Correction, *, person_name: str | None) -> CorrectionPublic:
    return CorrectionPublic(
        id=correction.id,
        person_id=correction.person_id,
        person_name=person_name,
        origin=correction.origin,
        source=correction.source,
        faces=len(correction.embeddings),
        created_by=correction.created_by,
        created_at=correction.created_at,
    )


def import_report_public(report: ImportReport) -> GalleryImportReport:
    """What a gallery archive import added, skipped and refused."""
    return GalleryImportReport(
        archive_version=report.archive_version,
        archive_embedder=report.archive_embedder,
        reembedded=report.reembedded,
        persons=report.persons,
        persons_created=report.persons_created,
        persons_existing=report.persons_existing,
        faces=report.faces,
        faces_imported=report.faces_imported,
        faces_skipped=report.faces_skipped,
        faces_refused=report.faces_refused,
        refused=[
            RefusedFacePublic(
                person_id=r.person_id, image_digest=r.image_digest, code=r.code, message=r.message
            )
            for r in report.refused
        ],
        seconds=round(report.seconds, 3),
    )
