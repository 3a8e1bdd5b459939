"""Request and response shapes of the HTTP API (one family per resource)."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, model_validator

from gallery._checks import BIDI_CONTROLS, INVISIBLE
from service.active import (
    MAX_MAX_STEPS,
    MAX_STEP_DEG,
    MIN_STEP_DEG,
    Action,
    Axes,
    Fusion,
    LivenessDecision,
    LivenessMode,
    PolicyName,
    Reason,
    Side,
    Stop,
)
from service.api.frames import Angle, Flag, FormList, FrameFields, Integer, Number, Text
from service.recognition import DEFAULT_CANDIDATES, MAX_CANDIDATES
from service.synthesize import MAX_ABS_DELTA

__all__ = [
    "CandidatePublic",
    "EnrollFields",
    "ErrorBody",
    "ErrorResponse",
    "FacePublic",
    "FaceQualityPublic",
    "FacesPublic",
    "HealthPublic",
    "IdentityPublic",
    "LivenessPublic",
    "NextMoveFields",
    "NextMoveResponse",
    "OperatingPointPublic",
    "PersonCreate",
    "PersonPublic",
    "PersonUpdate",
    "PersonsPublic",
    "PosePublic",
    "QualityShortfallPublic",
    "RecognizeFields",
    "RecognizeResponse",
    "RecognizedFacePublic",
    "SessionPublic",
    "SessionsPublic",
    "SynthesizeFields",
    "SynthesizeResponse",
    "SynthesizedViewPublic",
    "VerifyFields",
    "VerifyReferencePublic",
    "VerifyResponse",
    "ViewFRCPublic",
]


# --- frame request fields (the image itself is read by service.api.frames.FrameBody) -------------------


class EnrollFields(FrameFields):
    """``POST /v1/persons/{id}/faces``: the image, and whether to enrol a face below the quality bar."""

    force: Flag = Field(
        False,
        description="Enrol the face even if it misses the quality bar (else 422 `low_quality`); the sample "
        "is then stored flagged, its shortfalls kept in `quality.shortfalls`.",
    )


#: ``k``: how many candidates an answer lists.
Candidates = Annotated[
    Integer,
    Field(ge=0, le=MAX_CANDIDATES, description=f"Candidates listed per face (default {DEFAULT_CANDIDATES})."),
]


class RecognizeFields(FrameFields):
    k: Candidates = DEFAULT_CANDIDATES


class CorrectionFields(FrameFields):
    """``POST /v1/corrections``: the image a wrong name was given to, and that name's person."""

    person_id: Text = Field(min_length=1, description="The person the face was wrongly named as.")
    face_index: Integer = Field(0, ge=0, description="Which face (largest first, as /v1/recognize lists).")


class VerifyFields(FrameFields):
    person_id: Text | None = Field(
        None, min_length=1, description="Compare with this enrolled person's samples instead."
    )


def _lower(value: Any) -> Any:
    return value.lower() if isinstance(value, str) else value


#: 1 to 16 yaw changes to render; the synthesizer turns a head at most a quarter turn either way.
YawDeltas = Annotated[
    list[Annotated[Number, Field(ge=-MAX_ABS_DELTA, le=MAX_ABS_DELTA)]],
    FormList,
    Field(min_length=1, max_length=16),
]


class SynthesizeFields(FrameFields):
    yaw_deltas: YawDeltas | None = Field(
        None, description="Yaw changes (degrees): a JSON array, or in a form `-15,15`; default [-θ, +θ]."
    )
    face_index: Integer = Field(0, ge=0, description="Which face (largest first).")
    recognize: Flag = Field(False, description="Also recognize each synthesized view.")
    # Case-insensitive, as it always was ("PNG" works).
    format: Annotated[
        Literal["png", "jpeg"], BeforeValidator(lambda v: v.lower() if isinstance(v, str) else v)
    ] = Field("png", description="Encoding of the returned images.")


#: A step θ or θp in degrees (service.active.MIN_STEP_DEG .. MAX_STEP_DEG, as PolicyConfig checks).
Step = Annotated[Number, Field(ge=MIN_STEP_DEG, le=MAX_STEP_DEG)]
#: A share in [0, 1] (an FRC or a confidence).
Share = Annotated[Number, Field(ge=0, le=1)]


def _canonical_axes(value: Any) -> Any:
    # "pitch,yaw" and "yaw, pitch" mean "yaw,pitch"; anything else is left for the enum to refuse.
    if not isinstance(value, str):
        return value
    names = {a.strip() for a in value.split(",") if a.strip()}
    return "yaw,pitch" if names == {"yaw", "pitch"} else ",".join(sorted(names)) or value


#: The observed-move reports, which moved=false requires to be 0 or absent.
_MOVE_REPORTS = ("moved_deg", "moved_pitch_deg")


class NextMoveFields(FrameFields):
    # The rules over several fields (_rules below and the first-frame check), in the document's terms;
    # `false` = absent. Written without not/if/then, which generators can only meet by filtering. That a
    # later frame's settings equal its session's depends on the session, so the document cannot say it.
    model_config = ConfigDict(
        json_schema_extra={
            "allOf": [
                {
                    "anyOf": [
                        {"properties": {"moved": {"const": True}}},
                        {"properties": {name: {"const": 0} for name in _MOVE_REPORTS}},
                    ]
                },
                # A first frame (no session_id) reports no move: nothing was asked yet.
                {
                    "anyOf": [
                        {"required": ["session_id"]},
                        {"properties": dict.fromkeys(_MOVE_REPORTS, False)},
                    ]
                },
            ]
        }
    )

    session_id: Text | None = Field(
        None,
        description="Omit on the first frame: a session is started. Its first frame fixes the session "
        "settings (the fields so described); a later frame omits them or repeats the same values "
        "(another value: 409 session_settings_conflict).",
    )
    seq: Integer | None = Field(
        None,
        ge=1,
        le=2**31,
        description="The n-th frame of a session carries seq=n (first frame 1). A seq already applied "
        "is answered again from the session (header Idempotent-Replay: true) and applies nothing; "
        "one beyond the next answers 409 frame_out_of_order. Omitted: the frame is applied.",
    )
    moved_deg: Angle | None = Field(
        None,
        description="Observed-yaw change actually made since the last frame (not on a first frame: 422).",
    )
    moved: Flag = Field(
        True,
        description="false when the robot could not make the asked move (one axis per answer: the yaw or "
        "the pitch move asked); moved_deg and moved_pitch_deg must then be 0 or absent.",
    )
    theta_deg: Step | None = Field(None, description="Session setting: step θ in degrees.")
    max_steps: Integer | None = Field(
        None, ge=0, le=MAX_MAX_STEPS, description="Session setting: at most this many moves."
    )
    threshold_t: Share | None = Field(None, description="Session setting: FRC that ends the session.")
    policy: PolicyName | None = Field(None, description="Session setting: policy (default from settings).")
    fusion: Fusion | None = Field(
        None, description="Session setting: how the real views' evidence is pooled."
    )
    side: Side | None = Field(None, description="Session setting: how `synthesis` picks its first side.")
    stop: Stop | None = Field(
        None, description="Session setting: settled (stop once named or confidently unknown) | paper."
    )
    unknown_below: Share | None = Field(
        None, description="Session setting: stop as unknown once the best confidence is below this."
    )
    axes: Annotated[Axes, BeforeValidator(_canonical_axes)] | None = Field(
        None,
        description="Session setting: the axes the robot can move: yaw (default: it circles the person) | "
        "yaw,pitch (its camera can also go up/down).",
    )
    pitch_theta_deg: Step | None = Field(
        None, description="Session setting: pitch step θp in degrees (axes=yaw,pitch)."
    )
    moved_pitch_deg: Angle | None = Field(
        None,
        description="Observed-pitch change actually made since the last frame (pose.pitch sign); never on "
        "a first frame (422); ignored on a session started with axes=yaw.",
    )
    liveness: LivenessMode | None = Field(
        None,
        description="Session setting: optional (answers report liveness) | required (a name needs a live "
        "decision: one move of ACTIVEFACE_LIVENESS_MOVE_DEG is asked when the session would otherwise name "
        "someone while undecided); default ACTIVEFACE_LIVENESS.",
    )
    k: Candidates = DEFAULT_CANDIDATES

    @model_validator(mode="after")
    def _rules(self) -> NextMoveFields:
        # One axis per answer: moved=false refers to whichever move was asked, so both reports must be 0.
        for name in _MOVE_REPORTS:
            if not self.moved and getattr(self, name) not in (None, 0.0):
                raise ValueError(
                    f"moved=false means the robot stayed where it was; {name} must then be 0 or absent"
                )
        return self


# --- answers ------------------------------------------------------------------------------------------


class ErrorBody(BaseModel):
    code: str = Field(description="Stable machine-readable error code, e.g. `no_face`.")
    message: str
    detail: dict[str, Any] | list[Any] = Field(default_factory=dict)


class ErrorResponse(BaseModel):
    """The one error shape every 4xx/5xx answer has."""

    error: ErrorBody
    request_id: str


class PosePublic(BaseModel):
    yaw: float = Field(description="Degrees; positive when the nose points towards the image's right side.")
    pitch: float = Field(description="Degrees; positive when the face looks up.")
    roll: float = Field(description="Degrees; positive for a clockwise tilt in the image.")


#: As the gallery checks a name (gallery._checks.check_name): no NUL, no bidirectional control, and a
#: character that is neither whitespace in Python's sense (str.strip; a JSON Schema \s differs:
#: U+001C..U+001F, U+0085) nor invisible.
_WHITESPACE = "".join(f"\\u{ord(c):04x}" for c in map(chr, range(0x3001)) if c.isspace())
_NOT_IN_NAMES = "\\u0000" + "".join(f"\\u{ord(c):04x}" for c in BIDI_CONTROLS)
_NAME_PATTERN = f"^[^{_NOT_IN_NAMES}]*[^{_WHITESPACE}{INVISIBLE}{_NOT_IN_NAMES}][^{_NOT_IN_NAMES}]*$"
#: A person's name: 1..200 characters, not all whitespace, no NUL.
Name = Annotated[str, Field(min_length=1, max_length=200, pattern=_NAME_PATTERN)]


class PersonBase(BaseModel):
    name: Name
    metadata: dict[str, Any] = Field(default_factory=dict)


class PersonCreate(PersonBase):
    # The request tests/service/api/test_openapi.py records the example answer with.
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"name": "person01"}]})


class PersonUpdate(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"metadata": {"badge": 7}}]})
    name: Name | None = None
    metadata: dict[str, Any] | None = None


class PersonPublic(PersonBase):
    id: str
    created_at: datetime
    updated_at: datetime
    face_count: int = Field(description="Enrolled (real) samples.")
    synthetic_face_count: int = Field(
        0, description="Synthetic samples: views rendered from the enrolled images at other poses."
    )


class PersonsPublic(BaseModel):
    items: list[PersonPublic]
    total: int
    offset: int
    limit: int


class RefusedFacePublic(BaseModel):
    person_id: str
    image_digest: str = Field(description="SHA-256 (hex) of the refused photo.")
    code: str = Field(description="Why: the error code an enrolment of this photo answers (e.g. `no_face`).")
    message: str


class GalleryImportReport(BaseModel):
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


class FaceRefPublic(BaseModel):
    person_id: str
    face_id: str


class QualityShortfallPublic(BaseModel):
    measure: Literal[
        "eye_distance_px", "sharpness", "yaw_deg", "pitch_deg", "detector_score", "embedding_norm"
    ] = Field(description="The measure that missed the bar.")
    value: float
    bar: float
    rule: Literal["min", "max_abs"] = Field(
        description="`min`: the value must be at least the bar; `max_abs`: its absolute value at most "
        "the bar."
    )


class FaceQualityPublic(BaseModel):
    """What enrolment measured about the face (`service.quality`); the README's *Enrolment quality*."""

    eye_distance_px: float = Field(description="Distance between the eye landmarks, in image pixels.")
    face_px: float = Field(description="Side √(w·h) of the detector's face box, in image pixels.")
    sharpness: float = Field(
        description="Variance of the Laplacian of the aligned grey face crop over its grey-level variance "
        "(higher is sharper; comparable across face sizes and exposures)."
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


class FacePublic(BaseModel):
    id: str
    person_id: str
    pose: PosePublic
    image_digest: str
    created_at: datetime
    box: list[float] | None = Field(default=None, description="[x, y, w, h] in the enrolled image.")
    score: float | None = None
    synthetic: bool = Field(False, description="A view rendered from the sample `source_face_id`.")
    source_face_id: str | None = None
    view_delta: list[float] | None = Field(
        default=None, description="[yaw, pitch] change (degrees) a synthetic sample was rendered at."
    )
    synthetic_samples: int | None = Field(
        default=None, description="On enrollment: how many synthetic samples were rendered from this one."
    )
    quality: FaceQualityPublic | None = Field(
        default=None,
        description="The enrolment quality report; null for synthetic samples and for samples enrolled "
        "before quality reports existed.",
    )
    same_image_elsewhere: list[FaceRefPublic] | None = Field(
        default=None,
        description="On enrollment, a warning: samples of OTHER persons enrolled from exactly these bytes "
        "(one photo filed under two names is usually a mistake). The enrollment itself succeeded; empty "
        "when there are none.",
    )


class FacesPublic(BaseModel):
    items: list[FacePublic]
    total: int


class IdentityPublic(BaseModel):
    person_id: str
    name: str


class CandidatePublic(BaseModel):
    person_id: str
    name: str
    distance: float = Field(description="L2 distance to this person's nearest enrolled sample.")
    frc: float = Field(description="The paper's 1 - distance / threshold, clamped to [0, 1].")
    confidence: float = Field(description="Calibrated probability that this person is the face's identity.")


class OperatingPointPublic(BaseModel):
    target_far: float = Field(
        description="Share of strangers the service accepts to name (ACTIVEFACE_TARGET_FAR)."
    )
    min_confidence: float = Field(description="A face is named only when its confidence is at least this.")
    session_min_confidence: float | None = Field(
        default=None,
        description="/v1/next-move: an answer pooled over two or more frames is named only when its "
        "confidence is at least this (never below min_confidence; null from an older server).",
    )


class LivenessPublic(BaseModel):
    """Is the session's face a 3D head or a flat photo or screen, from the geometry of the robot's moves."""

    score: float | None = Field(
        description="In [0, 1]: how much the face moved like a 3D head (null while undecided).",
    )
    decision: LivenessDecision = Field(
        description="live (score at the operating point ACTIVEFACE_LIVENESS_THRESHOLD or above) | attack "
        "(below) | undecided (no two frames within 45° of frontal and 25° of reported yaw apart yet)."
    )
    required: bool = Field(
        description="The session was started with liveness=required: it names someone only when live."
    )


class RecognizedFacePublic(BaseModel):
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
        default=None,
        description="Calibrated P(nearest person right); 0 with an empty gallery.",
    )
    candidates: list[CandidatePublic] = Field(
        default_factory=list,
        description="The k nearest persons, nearest first, listed even when identity is null.",
    )


class RecognizeResponse(BaseModel):
    faces: list[RecognizedFacePublic]
    image_size: list[int] = Field(description="[width, height]")
    threshold: float
    operating_point: OperatingPointPublic | None = Field(
        default=None, description="When a face is named (null only from a server older than the calibration)."
    )
    timings_ms: dict[str, float]


class HealthPublic(BaseModel):
    status: str
    checks: dict[str, str] = Field(default_factory=dict)


class SynthesizedViewPublic(BaseModel):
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


class SynthesizeResponse(BaseModel):
    face_index: int
    source_pose: PosePublic
    source_box: list[float]
    views: list[SynthesizedViewPublic]
    timings_ms: dict[str, float]


class ViewFRCPublic(BaseModel):
    yaw_delta: float
    frc: float


class NextMoveResponse(BaseModel):
    session_id: str
    seq: int = Field(description="The number of the frame this answers (1 for a session's first frame).")
    action: Action = Field(
        description="The robot's move: left | right on its own side while it circles the person, up | down "
        "for its camera (axes=yaw,pitch), stay."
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
        default=None,
        # Short: the SDK's generated models copy descriptions onto one line.
        description="Calibrated P(best person right), pooled over the session's real views.",
    )
    candidates: list[CandidatePublic] = Field(
        default_factory=list,
        description="The session's k most likely persons (pooled confidence), even when identity is null.",
    )
    operating_point: OperatingPointPublic | None = None
    distance: float | None
    step: int = Field(description="Moves made so far.")
    reason: Reason = Field(description="Why the policy answered this (stable, machine-readable).")
    policy: str
    real_frc: float | None = Field(description="FRC of this frame's target face (null when no face).")
    synth_frcs: list[ViewFRCPublic] = Field(description="FRCs of the synthesized views behind this decision.")
    synth_unavailable: dict[str, str] = Field(
        default_factory=dict, description="Δ → why it was not rendered."
    )
    face: RecognizedFacePublic | None = Field(description="The session's target face in this frame.")
    faces_in_frame: int
    total_yaw_change_deg: float
    total_pitch_change_deg: float = 0.0
    liveness: LivenessPublic | None = Field(
        default=None,
        description="A 3D head or a flat picture, from the geometry of the session's moves (null from an "
        "older server).",
    )
    timings_ms: dict[str, float]


class SessionPublic(BaseModel):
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


class VerifyReferencePublic(BaseModel):
    """What the probe was compared with: a second image's face, or an enrolled person's nearest sample."""

    kind: str = Field(description="image | person")
    box: list[float] | None = Field(default=None, description="[x, y, w, h] of the reference image's face.")
    person_id: str | None = None
    name: str | None = None
    face_id: str | None = Field(default=None, description="The person's sample nearest the probe.")


class VerifyResponse(BaseModel):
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


class SessionsPublic(BaseModel):
    items: list[SessionPublic]
    total: int = Field(description="Live sessions in all (items holds at most `limit`).")


class CorrectionPublic(BaseModel):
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


class CorrectionsPublic(BaseModel):
    items: list[CorrectionPublic]
    total: int
