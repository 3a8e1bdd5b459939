"""Records the gallery stores and returns: persons, their face samples, and search matches.

All three are frozen: a value read from a store is a snapshot, and changing it means calling the store
(``update_person``), never mutating the object. Embeddings are read-only ``float32`` arrays for the same
reason. Equality of a :class:`FaceSample` ignores the vector (``numpy`` arrays have no single truth value);
compare ids instead.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from datetime import datetime
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from common.pose import Pose

__all__ = [
    "CORRECTION_ORIGINS",
    "NAME_MAX_LENGTH",
    "PERSON_ID_PATTERN",
    "QUALITY_MEASURES",
    "Correction",
    "CorrectionOrigin",
    "FaceBatch",
    "FaceQuality",
    "FaceSample",
    "Match",
    "Person",
    "Pose",
    "QualityShortfall",
    "SyntheticView",
]

#: Person ids appear in URLs (``/v1/persons/{id}``), so they are restricted to URL-safe characters.
#: Generated ids are 32 hex characters (``uuid4().hex``); clients may choose their own to make
#: enrollment idempotent (a retried POST then gets 409 instead of creating a second person).
PERSON_ID_PATTERN = r"^[A-Za-z0-9_-]{1,64}$"
NAME_MAX_LENGTH = 200


@dataclass(frozen=True, slots=True)
class Person:
    """An enrolled identity. ``face_count`` is how many samples the store holds for it when read.

    ``updated_at`` changes when ``name`` or ``metadata`` change, not when faces are added or removed.
    Names need not be unique (two people may share a name); ``id`` is. ``face_count`` counts the real
    (enrolled) samples only; ``synthetic_face_count`` the views rendered from them (:class:`FaceSample`).
    """

    id: str
    name: str
    # hash=False: a dict is unhashable, and the id already identifies the person.
    metadata: dict[str, Any] = field(hash=False)
    created_at: datetime
    updated_at: datetime
    face_count: int = 0
    synthetic_face_count: int = 0


#: The measures of a :class:`FaceQuality` report, in the order it lists them.
QUALITY_MEASURES = (
    "eye_distance_px",
    "face_px",
    "sharpness",
    "yaw_deg",
    "pitch_deg",
    "detector_score",
    "embedding_norm",
)


@dataclass(frozen=True, slots=True)
class QualityShortfall:
    """One measure of a :class:`FaceQuality` report on the wrong side of the enrolment bar.

    ``rule`` says how ``value`` is held against ``bar``: ``"min"`` needs ``value >= bar``, ``"max_abs"``
    needs ``|value| <= bar``.
    """

    measure: str
    value: float
    bar: float
    rule: Literal["min", "max_abs"]


@dataclass(frozen=True, slots=True)
class FaceQuality:
    """What enrolment measured about a sample's face (``service.quality`` measures it).

    Sizes are in pixels of the uploaded image: ``eye_distance_px`` between the eye landmarks,
    ``face_px`` the detector box's side √(w·h). ``sharpness`` is the variance of the Laplacian of the
    aligned grey crop over the crop's own grey-level variance (the crop has one size whatever the face's,
    and the ratio ignores contrast and exposure). ``yaw_deg``/``pitch_deg`` the estimated head pose,
    ``detector_score`` the detector's, ``embedding_norm`` the recognizer's face-quality estimate (the
    embedding's length before normalisation, by the embedder that enrolled the sample: a re-embedding
    keeps the report as measured). ``shortfalls`` lists the measures that missed the bar in
    force when the sample was stored (it was enrolled anyway, with ``force``): empty = not flagged.
    """

    eye_distance_px: float
    face_px: float
    sharpness: float
    yaw_deg: float
    pitch_deg: float
    detector_score: float
    embedding_norm: float
    shortfalls: tuple[QualityShortfall, ...] = ()

    @property
    def flagged(self) -> bool:
        return bool(self.shortfalls)

    def measures(self) -> dict[str, float]:
        """Every measure by name (:data:`QUALITY_MEASURES`)."""
        return {name: float(getattr(self, name)) for name in QUALITY_MEASURES}

    def to_json(self) -> dict[str, Any]:
        """The report as stored (a JSON object); :meth:`from_json` reads it back."""
        return {
            **self.measures(),
            "shortfalls": [
                {"measure": s.measure, "value": s.value, "bar": s.bar, "rule": s.rule}
                for s in self.shortfalls
            ],
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> FaceQuality:
        return cls(
            eye_distance_px=float(data["eye_distance_px"]),
            face_px=float(data["face_px"]),
            sharpness=float(data["sharpness"]),
            yaw_deg=float(data["yaw_deg"]),
            pitch_deg=float(data["pitch_deg"]),
            detector_score=float(data["detector_score"]),
            embedding_norm=float(data["embedding_norm"]),
            shortfalls=tuple(
                QualityShortfall(
                    measure=str(s["measure"]), value=float(s["value"]), bar=float(s["bar"]), rule=s["rule"]
                )
                for s in data.get("shortfalls", ())
            ),
        )


@dataclass(frozen=True, slots=True)
class FaceSample:
    """One enrolled face: a unit-length ``float32`` embedding of shape ``(dim,)`` and where it came from.

    ``image_digest`` is the SHA-256 (hex) of the uploaded image bytes; ``has_image`` says whether the store
    kept those bytes, which is what makes the sample re-embeddable when the embedder changes.

    A *synthetic* sample is the embedding of a view rendered from a real sample's image at a changed pose
    (pose-augmented enrollment): ``source_face_id`` names that real sample, ``view_delta`` the
    ``(yaw, pitch)`` change in degrees it was rendered at, ``pose`` the rendered pose and
    ``image_digest`` the source image's. The store deletes it with its source and keeps no image for it
    (re-embedding renders it again from the source's image). Real samples have ``source_face_id=None``.

    ``quality`` is the report measured at enrolment (:class:`FaceQuality`); ``None`` for synthetic
    samples, for samples stored before reports existed (schema 4) and for callers that store embeddings
    without measuring (the evaluation's in-process galleries).
    """

    id: str
    person_id: str
    # compare=False: ndarray == ndarray is elementwise, which would break dataclass equality.
    embedding: npt.NDArray[np.float32] = field(compare=False, hash=False, repr=False)
    pose: Pose
    image_digest: str
    created_at: datetime
    has_image: bool = False
    source_face_id: str | None = None
    view_delta: tuple[float, float] | None = None
    quality: FaceQuality | None = None

    @property
    def synthetic(self) -> bool:
        return self.source_face_id is not None


@dataclass(frozen=True, slots=True)
class SyntheticView:
    """A rendered view to store as a synthetic sample of a real one (see :class:`FaceSample`).

    ``yaw_delta``/``pitch_delta`` are the pose change it was rendered at; ``pose`` the resulting pose.
    """

    embedding: npt.NDArray[np.float32] = field(compare=False, hash=False, repr=False)
    pose: Pose
    yaw_delta: float
    pitch_delta: float = 0.0


@dataclass(frozen=True, slots=True)
class FaceBatch:
    """Many faces as the index needs them, read in bulk (``GalleryStore.iter_face_batches``).

    Row ``i`` is face ``face_ids[i]`` of person ``person_ids[i]`` with embedding ``vectors[i]``
    (``(n, dim)`` float32); ``synthetic[i]`` says it is a rendered view (empty: every face is real). No
    pose, digest or dates: building one object per face would cost more time and memory than the
    vectors themselves at a million faces.
    """

    face_ids: list[str]
    person_ids: list[str]
    vectors: npt.NDArray[np.float32] = field(repr=False)
    synthetic: list[bool] = field(default_factory=list)


#: What a correction was made from: a session's answer (``source`` = the session id) or an image posted
#: again with the name it was wrongly given (``source`` = the image's SHA-256 hex).
CorrectionOrigin = Literal["session", "image"]
CORRECTION_ORIGINS: tuple[CorrectionOrigin, ...] = ("session", "image")


@dataclass(frozen=True, slots=True)
class Correction:
    """A negative link ("that's not X"): the face behind ``embeddings`` is *not* person ``person_id``.

    ``embeddings`` is ``(n, dim)`` unit float32: the real frames a session's wrong answer was decided on,
    or the one face of a posted image. ``(person_id, origin, source)`` is unique, so the same answer is
    corrected once. ``created_by`` is the API key id that said it (``None``: an open service). The store
    deletes it with its person, and drops every correction when the gallery is re-embedded (its vectors
    came from the old embedder).
    """

    id: str
    person_id: str
    embeddings: npt.NDArray[np.float32] = field(compare=False, hash=False, repr=False)
    origin: CorrectionOrigin
    source: str
    created_by: str | None
    created_at: datetime


@dataclass(frozen=True, slots=True)
class Match:
    """A search result: the enrolled face nearest a query, and its person.

    ``distance`` is the Euclidean distance between unit vectors, in ``[0, 2]``
    (``0`` identical, ``sqrt(2)`` orthogonal); it relates to cosine similarity as ``d² = 2 - 2·cos``.
    ``synthetic`` says the face is a rendered view, not an enrolled image: more gallery samples mean more
    chances to match a stranger, so a confidence model may weigh such a match as weaker evidence.
    """

    person_id: str
    name: str
    face_id: str
    distance: float
    synthetic: bool = False
