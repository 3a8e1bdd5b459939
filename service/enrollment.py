"""Enrollment: one uploaded image → exactly one face → a stored, indexed sample."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from common.errors import NoFace, TooManyFaces
from gallery.models import FaceSample
from service.config import Settings
from service.core import Core
from service.vision.image import decode_image
from service.vision.pipeline import AnalyzedFace, VisionPipeline
from service.vision.types import Detection

__all__ = ["EnrolledFace", "enroll_face", "reembedder", "single_face"]


@dataclass(frozen=True, slots=True)
class EnrolledFace:
    sample: FaceSample
    detection: Detection


def single_face(pipeline: VisionPipeline, pixels: np.ndarray) -> AnalyzedFace:
    """The one face of an enrollment image; the rule every enrollment (and re-embedding) applies.

    Raises:
        NoFace / TooManyFaces: the image does not show exactly one face (422, with the count).
    """
    faces = pipeline.analyze(pixels).faces
    if not faces:
        raise NoFace(
            "no face was found in the enrollment image; exactly one is required", detail={"faces_found": 0}
        )
    if len(faces) > 1:
        raise TooManyFaces(
            f"{len(faces)} faces were found in the enrollment image; exactly one is required",
            detail={"faces_found": len(faces)},
        )
    return faces[0]


def reembedder(pipeline: VisionPipeline, settings: Settings) -> Callable[[bytes], np.ndarray]:
    """``bytes → embedding`` for :func:`gallery.service.reembed_store`, with enrollment's rules."""

    def embed(data: bytes) -> np.ndarray:
        image = decode_image(data, max_bytes=settings.max_upload_bytes, max_pixels=settings.max_image_pixels)
        return single_face(pipeline, image.pixels).embedding

    return embed


def enroll_face(core: Core, *, person_id: str, data: bytes, media_type: str | None = None) -> EnrolledFace:
    """Decode, require exactly one face, embed it and store it under ``person_id``.

    Raises:
        IdentityNotFound: unknown person (checked before any model runs).
        InvalidImage / UnsupportedMediaType / PayloadTooLarge: unusable bytes.
        NoFace / TooManyFaces: the image does not show exactly one face (422, with the count).
    """
    core.gallery.get_person(person_id=person_id)
    image = core.decode(data, media_type=media_type)
    face = single_face(core.pipeline, image.pixels)
    sample = core.gallery.add_face(
        person_id=person_id,
        embedding=face.embedding,
        pose=face.pose,
        image_digest=image.sha256,
        image_bytes=data if core.settings.store_face_images else None,
    )
    return EnrolledFace(sample=sample, detection=face.detection)
