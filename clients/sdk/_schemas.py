"""Request and response models of the ActiveFace API, generated from the server's OpenAPI.

Do not edit: regenerate with ``python -m tests.clients.sdk_codegen --write`` (a test
fails when this file and the server's OpenAPI disagree). Unknown fields in an answer are ignored, so an
older SDK keeps working against a newer server that adds fields.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal, TypeAlias

from pydantic import BaseModel, ConfigDict, Field

__all__ = [
    "CandidatePublic",
    "CorrectionPublic",
    "CorrectionsPublic",
    "ErrorBody",
    "ErrorResponse",
    "FacePublic",
    "FaceQualityPublic",
    "FaceRefPublic",
    "FacesPublic",
    "GalleryImportReport",
    "HealthPublic",
    "IdentityPublic",
    "LivenessPublic",
    "NextMoveResponse",
    "OperatingPointPublic",
    "PersonCreate",
    "PersonPublic",
    "PersonUpdate",
    "PersonsPublic",
    "PosePublic",
    "QualityShortfallPublic",
    "Reason",
    "RecognizeResponse",
    "RecognizedFacePublic",
    "RefusedFacePublic",
    "RootPublic",
    "SessionPublic",
    "SessionsPublic",
    "SynthesizeResponse",
    "SynthesizedViewPublic",
    "VerifyReferencePublic",
    "VerifyResponse",
    "ViewFRCPublic",
]


class _Model(BaseModel):
    model_config = ConfigDict(extra="ignore", frozen=True)


Reason: TypeAlias = Literal[
    "synth_better",
    "random_move",
    "jump",
    "pose_step",
    "pitch_step",
    "learned_move",
    "try_other_side",
    "try_other_axis",
    "no_face_retry",
    "liveness_move",
    "real_best",
    "confident",
    "settled_unknown",
    "max_steps",
    "synth_not_better",
    "cannot_move",
    "no_face",
    "no_pose",
    "near_frontal",
    "jumped",
    "static",
    "learned_stay",
    "synth_best",
    "liveness_checked",
]
"""Why the policy answered what it did (stable, machine-readable)."""


class CandidatePublic(_Model):
    person_id: str
    name: str
    distance: float = Field(description="L2 distance to this person's nearest enrolled sample.")
    frc: float = Field(description="The paper's 1 - distance / threshold, clamped to [0, 1].")
    confidence: float = Field(description="Calibrated probability that this person is the face's identity.")


class CorrectionPublic(_Model):
    """A correction ("that's not X"): the face(s) it holds are never named as ``person_id`` again."""

    id: str
    person_id: str = Field(description="The person the face was wrongly named as.")
    person_name: str | None = Field(description="That person's name now (null: being deleted).")
    origin: Literal["session", "image"] = Field(
        description="What was corrected: a session's answer, or an image posted again."
    )
    source: str = Field(description="The session id, or the image's SHA-256 (hex).")
    faces: int = Field(description="Face embeddings linked: the session's real frames, or 1 for an image.")
    created_by: str | None = Field(description="The API key id that made it (null: an open service).")
    created_at: datetime


class CorrectionsPublic(_Model):
    items: list[CorrectionPublic]
    total: int


class ErrorBody(_Model):
    code: str = Field(description="Stable machine-readable error code, e.g. `no_face`.")
    message: str
    detail: dict[str, Any] | list[Any] | None = None


class ErrorResponse(_Model):
    """The one error shape every 4xx/5xx answer has."""

    error: ErrorBody
    request_id: str


class FacePublic(_Model):
    id: str
    person_id: str
    pose: PosePublic
    image_digest: str
    created_at: datetime
    box: list[float] | None = Field(default=None, description="[x, y, w, h] in the enrolled image.")
    score: float | None = None
    synthetic: bool = Field(default=False, description="A view rendered from the sample `source_face_id`.")
    source_face_id: str | None = None
    view_delta: list[float] | None = Field(
        default=None, description="[yaw, pitch] change (degrees) a synthetic sample was rendered at."
    )
    synthetic_samples: int | None = Field(
        default=None, description="On enrollment: how many synthetic samples were rendered from this one."
    )
    quality: FaceQualityPublic | None = Field(
        default=None,
        description="The enrolment quality report; null for synthetic samples and for samples enrolled before quality reports existed.",
    )
    same_image_elsewhere: list[FaceRefPublic] | None = Field(
        default=None,
        description="On enrollment, a warning: samples of OTHER persons enrolled from exactly these bytes (one photo filed under two names is usually a mistake). The enrollment itself succeeded; empty when there are none.",
    )


class FaceQualityPublic(_Model):
    """What enrolment measured about the face (`service.quality`); the README's *Enrolment quality*."""

    eye_distance_px: float = Field(description="Distance between the eye landmarks, in image pixels.")
    face_px: float = Field(description="Side √(w·h) of the detector's face box, in image pixels.")
    sharpness: float = Field(
        description="Variance of the Laplacian of the aligned grey face crop over its grey-level variance (higher is sharper; comparable across face sizes and exposures)."
    )
    yaw_deg: float
    pitch_deg: float
    detector_score: float
    embedding_norm: float = Field(
        description="The recognizer's face-quality estimate: the embedding's length before normalisation."
    )
    flagged: bool = Field(description="Enrolled with `force=true` although it missed the bar.")
    shortfalls: list[QualityShortfallPublic] = Field(
        description="The measures that missed the bar in force at enrolment (empty unless flagged)."
    )


class FaceRefPublic(_Model):
    person_id: str
    face_id: str


class FacesPublic(_Model):
    items: list[FacePublic]
    total: int


class GalleryImportReport(_Model):
    """What `POST /v1/gallery/import` added. Counts are of real samples (the archive holds no others)."""

    archive_version: int
    archive_embedder: str = Field(description="The embedder fingerprint the archive's embeddings came from.")
    reembedded: bool = Field(
        description="The archive came from another embedder: every photo was enrolled with this service's."
    )
    persons: int = Field(description="Persons in the archive.")
    persons_created: int
    persons_existing: int = Field(
        description="Already here under the same id: only their missing samples added."
    )
    faces: int = Field(description="Samples in the archive.")
    faces_imported: int
    faces_skipped: int = Field(description="Already a sample of that person (same image digest).")
    faces_refused: int = Field(description="Photos this service's models refused on re-embedding.")
    refused: list[RefusedFacePublic] = Field(description="The refused photos (the first 1,000).")
    seconds: float


class HealthPublic(_Model):
    status: str
    checks: dict[str, str] | None = None


class IdentityPublic(_Model):
    person_id: str
    name: str


class LivenessPublic(_Model):
    """Is the session's face a 3D head or a flat photo or screen, from the geometry of the robot's moves."""

    score: float | None = Field(
        description="In [0, 1]: how much the face moved like a 3D head (null while undecided)."
    )
    decision: Literal["live", "attack", "undecided"] = Field(
        description="live (score at the operating point ACTIVEFACE_LIVENESS_THRESHOLD or above) | attack (below) | undecided (no two frames within 45° of frontal and 25° of reported yaw apart yet)."
    )
    required: bool = Field(
        description="The session was started with liveness=required: it names someone only when live."
    )


class NextMoveResponse(_Model):
    session_id: str
    seq: int = Field(description="The number of the frame this answers (1 for a session's first frame).")
    action: Literal["stay", "left", "right", "up", "down"] = Field(
        description="The robot's move: left | right on its own side while it circles the person, up | down for its camera (axes=yaw,pitch), stay."
    )
    yaw_change_deg: float = Field(
        description="Signed change of the observed face yaw the move should cause (pose.yaw convention)."
    )
    pitch_change_deg: float = Field(
        default=0.0,
        description="Signed observed-pitch change the move should cause (pose.pitch sign; up < 0 < down).",
    )
    done: bool
    identity: IdentityPublic | None = Field(
        description="The person the session names (from REAL frames only); null while, or when, unknown."
    )
    frc: float = Field(description="The paper's FRC of the answer's best real view.")
    confidence: float | None = Field(
        default=None, description="Calibrated P(best person right), pooled over the session's real views."
    )
    candidates: list[CandidatePublic] | None = Field(
        default=None,
        description="The session's k most likely persons (pooled confidence), even when identity is null.",
    )
    operating_point: OperatingPointPublic | None = None
    distance: float | None
    step: int = Field(description="Moves made so far.")
    reason: Reason = Field(description="Why the policy answered this (stable, machine-readable).")
    policy: str
    real_frc: float | None = Field(description="FRC of this frame's target face (null when no face).")
    synth_frcs: list[ViewFRCPublic] = Field(description="FRCs of the synthesized views behind this decision.")
    synth_unavailable: dict[str, str] | None = Field(default=None, description="Δ → why it was not rendered.")
    face: RecognizedFacePublic | None = Field(description="The session's target face in this frame.")
    faces_in_frame: int
    total_yaw_change_deg: float
    total_pitch_change_deg: float = 0.0
    liveness: LivenessPublic | None = Field(
        default=None,
        description="A 3D head or a flat picture, from the geometry of the session's moves (null from an older server).",
    )
    timings_ms: dict[str, float]


class OperatingPointPublic(_Model):
    target_far: float = Field(
        description="Share of strangers the service accepts to name (ACTIVEFACE_TARGET_FAR)."
    )
    min_confidence: float = Field(description="A face is named only when its confidence is at least this.")
    session_min_confidence: float | None = Field(
        default=None,
        description="/v1/next-move: an answer pooled over two or more frames is named only when its confidence is at least this (never below min_confidence; null from an older server).",
    )


class PersonCreate(_Model):
    name: str = Field(
        min_length=1,
        max_length=200,
        pattern="^[^\\u0000\\u061c\\u200e\\u200f\\u202a\\u202b\\u202c\\u202d\\u202e\\u2066\\u2067\\u2068\\u2069]*[^\\u0009\\u000a\\u000b\\u000c\\u000d\\u001c\\u001d\\u001e\\u001f\\u0020\\u0085\\u00a0\\u1680\\u2000\\u2001\\u2002\\u2003\\u2004\\u2005\\u2006\\u2007\\u2008\\u2009\\u200a\\u2028\\u2029\\u202f\\u205f\\u3000\x00-\x1f\x7f-\x9f\xad͏\u061cᅟᅠ឴឵᠋-᠏\u200b-\u200f\u202a-\u202e\u2060-\u206fㅤ︀-️\ufeffﾠ\\u0000\\u061c\\u200e\\u200f\\u202a\\u202b\\u202c\\u202d\\u202e\\u2066\\u2067\\u2068\\u2069][^\\u0000\\u061c\\u200e\\u200f\\u202a\\u202b\\u202c\\u202d\\u202e\\u2066\\u2067\\u2068\\u2069]*$",
    )
    metadata: dict[str, Any] | None = None


class PersonPublic(_Model):
    name: str
    metadata: dict[str, Any] | None = None
    id: str
    created_at: datetime
    updated_at: datetime
    face_count: int = Field(description="Enrolled (real) samples.")
    synthetic_face_count: int = Field(
        default=0, description="Synthetic samples: views rendered from the enrolled images at other poses."
    )


class PersonUpdate(_Model):
    name: str | None = Field(
        default=None,
        min_length=1,
        max_length=200,
        pattern="^[^\\u0000\\u061c\\u200e\\u200f\\u202a\\u202b\\u202c\\u202d\\u202e\\u2066\\u2067\\u2068\\u2069]*[^\\u0009\\u000a\\u000b\\u000c\\u000d\\u001c\\u001d\\u001e\\u001f\\u0020\\u0085\\u00a0\\u1680\\u2000\\u2001\\u2002\\u2003\\u2004\\u2005\\u2006\\u2007\\u2008\\u2009\\u200a\\u2028\\u2029\\u202f\\u205f\\u3000\x00-\x1f\x7f-\x9f\xad͏\u061cᅟᅠ឴឵᠋-᠏\u200b-\u200f\u202a-\u202e\u2060-\u206fㅤ︀-️\ufeffﾠ\\u0000\\u061c\\u200e\\u200f\\u202a\\u202b\\u202c\\u202d\\u202e\\u2066\\u2067\\u2068\\u2069][^\\u0000\\u061c\\u200e\\u200f\\u202a\\u202b\\u202c\\u202d\\u202e\\u2066\\u2067\\u2068\\u2069]*$",
    )
    metadata: dict[str, Any] | None = None


class PersonsPublic(_Model):
    items: list[PersonPublic]
    total: int
    offset: int
    limit: int


class PosePublic(_Model):
    yaw: float = Field(description="Degrees; positive when the nose points towards the image's right side.")
    pitch: float = Field(description="Degrees; positive when the face looks up.")
    roll: float = Field(description="Degrees; positive for a clockwise tilt in the image.")


class QualityShortfallPublic(_Model):
    measure: Literal[
        "eye_distance_px", "sharpness", "yaw_deg", "pitch_deg", "detector_score", "embedding_norm"
    ] = Field(description="The measure that missed the bar.")
    value: float
    bar: float
    rule: Literal["min", "max_abs"] = Field(
        description="`min`: the value must be at least the bar; `max_abs`: its absolute value at most the bar."
    )


class RecognizeResponse(_Model):
    faces: list[RecognizedFacePublic]
    image_size: list[int] = Field(description="[width, height]")
    threshold: float
    operating_point: OperatingPointPublic | None = Field(
        default=None, description="When a face is named (null only from a server older than the calibration)."
    )
    timings_ms: dict[str, float]


class RecognizedFacePublic(_Model):
    box: list[float] = Field(description="[x, y, w, h] in pixels.")
    landmarks: list[list[float]] = Field(description="5 × [x, y]: eyes, nose tip, mouth corners.")
    score: float = Field(description="Detection score.")
    pose: PosePublic
    identity: IdentityPublic | None = Field(
        description="The named person; null when the confidence is below the operating point (unknown)."
    )
    distance: float | None = Field(description="L2 distance to the nearest enrolled sample (unit vectors).")
    frc: float = Field(description="1 - distance / threshold, clamped to [0, 1] (the paper's number).")
    confidence: float | None = Field(
        default=None, description="Calibrated P(nearest person right); 0 with an empty gallery."
    )
    candidates: list[CandidatePublic] | None = Field(
        default=None, description="The k nearest persons, nearest first, listed even when identity is null."
    )


class RefusedFacePublic(_Model):
    person_id: str
    image_digest: str = Field(description="SHA-256 (hex) of the refused photo.")
    code: str = Field(description="Why: the error code an enrolment of this photo answers (e.g. `no_face`).")
    message: str


class RootPublic(_Model):
    service: str
    version: str
    console: str
    docs: str
    redoc: str
    openapi: str


class SessionPublic(_Model):
    session_id: str
    policy: str
    config: dict[str, Any]
    done: bool
    step: int
    frames: int
    version: int
    seq: int = Field(description="Frames applied so far (the seq of the last one).")
    expires_in_s: float
    last_decision: dict[str, Any] | None


class SessionsPublic(_Model):
    items: list[SessionPublic]
    total: int = Field(description="Live sessions in all (items holds at most `limit`).")


class SynthesizeResponse(_Model):
    face_index: int
    source_pose: PosePublic
    source_box: list[float]
    views: list[SynthesizedViewPublic]
    timings_ms: dict[str, float]


class SynthesizedViewPublic(_Model):
    yaw_delta: float = Field(description="Requested change of observed yaw, degrees (pose.yaw convention).")
    ok: bool
    reason: str | None = Field(description="Why the view could not be synthesized, when ok is false.")
    landmarks: list[list[float]] = Field(description="5 × [x, y] of the rendered face.")
    image_base64: str | None = Field(description="The synthesized frame, base64 of the chosen format.")
    media_type: str
    identity: IdentityPublic | None = None
    distance: float | None = None
    frc: float | None = Field(default=None, description="Present when recognize=true.")
    confidence: float | None = Field(
        default=None, description="Calibrated probability that the nearest person is right (recognize=true)."
    )


class VerifyReferencePublic(_Model):
    """What the probe was compared with: a second image's face, or an enrolled person's nearest sample."""

    kind: str = Field(description="image | person")
    box: list[float] | None = Field(default=None, description="[x, y, w, h] of the reference image's face.")
    person_id: str | None = None
    name: str | None = None
    face_id: str | None = Field(default=None, description="The person's sample nearest the probe.")


class VerifyResponse(_Model):
    same_person: bool = Field(
        description="frc > 0 and confidence at the operating point (as /v1/recognize names a person)."
    )
    distance: float = Field(description="L2 distance between the unit embeddings.")
    frc: float = Field(description="1 - distance / threshold, clamped to [0, 1], as in /v1/recognize.")
    confidence: float = Field(description="Calibrated probability that the two are the same person.")
    operating_point: OperatingPointPublic
    threshold: float
    face: RecognizedFacePublic = Field(description="The probe's largest face (identity: the reference's).")
    faces_in_image: int = Field(description="Faces found in the probe; the largest is compared.")
    reference: VerifyReferencePublic
    timings_ms: dict[str, float]


class ViewFRCPublic(_Model):
    yaw_delta: float
    frc: float


CandidatePublic.model_rebuild()
CorrectionPublic.model_rebuild()
CorrectionsPublic.model_rebuild()
ErrorBody.model_rebuild()
ErrorResponse.model_rebuild()
FacePublic.model_rebuild()
FaceQualityPublic.model_rebuild()
FaceRefPublic.model_rebuild()
FacesPublic.model_rebuild()
GalleryImportReport.model_rebuild()
HealthPublic.model_rebuild()
IdentityPublic.model_rebuild()
LivenessPublic.model_rebuild()
NextMoveResponse.model_rebuild()
OperatingPointPublic.model_rebuild()
PersonCreate.model_rebuild()
PersonPublic.model_rebuild()
PersonUpdate.model_rebuild()
PersonsPublic.model_rebuild()
PosePublic.model_rebuild()
QualityShortfallPublic.model_rebuild()
RecognizeResponse.model_rebuild()
RecognizedFacePublic.model_rebuild()
RefusedFacePublic.model_rebuild()
RootPublic.model_rebuild()
SessionPublic.model_rebuild()
SessionsPublic.model_rebuild()
SynthesizeResponse.model_rebuild()
SynthesizedViewPublic.model_rebuild()
VerifyReferencePublic.model_rebuild()
VerifyResponse.model_rebuild()
ViewFRCPublic.model_rebuild()
