"""1:1 verification: is the face of a probe image the same person as a reference image or an enrolled person?

The answer uses the recognizer's own rule, so ``/v1/verify`` and ``/v1/recognize`` agree: the distance
between unit embeddings gives the paper's FRC = 1 − distance / threshold, and the calibrated confidence
model (:mod:`service.calibration`) turns the distance and the probe face's pose, detector score and size
into the probability that the two are the same person; ``same_person`` needs FRC > 0 and that probability
at the recognizer's operating point (the target false-accept rate). With no runner-up person in a 1:1
comparison, the margin feature takes its capped value, as for a gallery of one person.
Each image contributes its largest face (the first the pipeline returns). Nothing here imports FastAPI.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from common.errors import NoEnrolledFace, NoFace
from service.active import frc_from_distance
from service.core import Core
from service.recognition import face_context
from service.vision.pipeline import AnalyzedFace

__all__ = ["Verification", "verify"]


@dataclass(frozen=True, slots=True)
class Verification:
    """The probe's face, what it was compared with, and the verdict."""

    face: AnalyzedFace
    faces_in_image: int
    same_person: bool
    distance: float
    frc: float
    confidence: float
    threshold: float
    # Set when compared with an image:
    reference_face: AnalyzedFace | None
    # Set when compared with an enrolled person: the nearest of its samples.
    person_id: str | None
    person_name: str | None
    face_id: str | None
    timings_ms: dict[str, float]


def _largest_face(core: Core, data: bytes, media_type: str | None, *, which: str) -> tuple[AnalyzedFace, int]:
    image = core.decode(data, media_type=media_type)
    faces = core.pipeline.analyze(image.pixels).faces
    if not faces:
        raise NoFace(f"no face was found in the {which} image", detail={"image": which, "faces_found": 0})
    return faces[0], len(faces)


def verify(
    core: Core,
    *,
    probe: bytes,
    probe_media_type: str | None = None,
    reference: bytes | None = None,
    reference_media_type: str | None = None,
    person_id: str | None = None,
) -> Verification:
    """Compare the probe's largest face with ``reference``'s largest face, or with ``person_id``'s samples.

    Exactly one of ``reference`` and ``person_id`` must be given (the route checks it).

    Raises:
        IdentityNotFound: unknown ``person_id`` (checked before any model runs).
        NoFace: an image without a face (422).
        NoEnrolledFace: the person has no enrolled sample to compare with (409: the state, not the
            request, is what is missing).
        InvalidImage / UnsupportedMediaType / PayloadTooLarge: as :func:`service.vision.image.decode_image`.
    """
    if (reference is None) == (person_id is None):
        raise ValueError("give exactly one of reference and person_id")
    threshold = core.recognizer.threshold
    t0 = time.perf_counter()
    person = core.gallery.get_person(person_id=person_id) if person_id is not None else None
    face, count = _largest_face(core, probe, probe_media_type, which="probe")
    reference_face = None
    face_id = None
    if reference is not None:
        reference_face, _ = _largest_face(core, reference, reference_media_type, which="reference")
        distance = float(np.linalg.norm(face.embedding - reference_face.embedding))
    else:
        assert person is not None
        samples = core.gallery.list_faces(person_id=person.id)
        if not samples:
            raise NoEnrolledFace(
                f"person {person.id!r} has no enrolled face to compare with; enrol one first",
                detail={"person_id": person.id, "faces_enrolled": 0},
            )
        distances = [float(np.linalg.norm(face.embedding - s.embedding)) for s in samples]
        best = int(np.argmin(distances))
        distance, face_id = distances[best], samples[best].id
    frc = frc_from_distance(distance, threshold)
    confidence = core.recognizer.model.confidences([distance], face_context(face), enrolled=1)[0]
    return Verification(
        face=face,
        faces_in_image=count,
        same_person=frc > 0.0 and confidence >= core.recognizer.operating_point.min_confidence,
        distance=distance,
        frc=frc,
        confidence=confidence,
        threshold=threshold,
        reference_face=reference_face,
        person_id=person.id if person else None,
        person_name=person.name if person else None,
        face_id=face_id,
        timings_ms={"total": (time.perf_counter() - t0) * 1e3},
    )
