"""Helpers every store shares, so ids and timestamps look the same whichever backend wrote them."""

from __future__ import annotations

import uuid
from collections.abc import Sequence
from datetime import UTC, datetime
from typing import Any

import numpy as np

from common.errors import (
    CorrectionExists,
    CorrectionNotFound,
    DuplicateFace,
    FaceNotFound,
    IdentityExists,
    IdentityNotFound,
)
from gallery.models import Correction, FaceBatch, FaceSample


def new_id() -> str:
    """A random 32-hex-character id (uuid4): unguessable, so ids in URLs reveal nothing about order."""
    return uuid.uuid4().hex


def utcnow() -> datetime:
    """Timezone-aware UTC now; stored with microseconds so that ordering by creation time is stable."""
    return datetime.now(UTC)


def person_not_found(person_id: str) -> IdentityNotFound:
    return IdentityNotFound(f"no person with id {person_id!r}", detail={"person_id": person_id})


def person_exists(person_id: str) -> IdentityExists:
    return IdentityExists(f"a person with id {person_id!r} already exists", detail={"person_id": person_id})


def face_not_found(face_id: str, *, person_id: str | None = None) -> FaceNotFound:
    if person_id is None:
        return FaceNotFound(f"no face with id {face_id!r}", detail={"face_id": face_id})
    return FaceNotFound(
        f"person {person_id!r} has no face with id {face_id!r}",
        detail={"face_id": face_id, "person_id": person_id},
    )


def correction_not_found(correction_id: str) -> CorrectionNotFound:
    return CorrectionNotFound(
        f"no correction with id {correction_id!r}", detail={"correction_id": correction_id}
    )


def correction_exists(existing: Correction) -> CorrectionExists:
    """The 409 for correcting the same answer twice, naming the correction kept."""
    return CorrectionExists(
        f"this {existing.origin} was already corrected for person {existing.person_id!r} "
        f"(correction {existing.id!r})",
        detail={"existing_correction": existing.id, "person_id": existing.person_id},
    )


def duplicate_face(existing: FaceSample) -> DuplicateFace:
    """The 409 for a second real sample of one person from the same bytes, naming the one kept."""
    return DuplicateFace(
        f"person {existing.person_id!r} already has this image (face {existing.id!r})",
        detail={
            "existing_face": {
                "id": existing.id,
                "person_id": existing.person_id,
                "image_digest": existing.image_digest,
                "created_at": existing.created_at.isoformat(),
            }
        },
    )


def check_real_source(source: FaceSample) -> FaceSample:
    """``source``, or ``ValueError`` if it is itself synthetic: views are rendered from real samples only."""
    if source.synthetic:
        raise ValueError(f"face {source.id} is synthetic; views are rendered from real samples only")
    return source


def check_batch_size(batch_size: int) -> None:
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")


def batch_of(rows: Sequence[Sequence[Any]]) -> FaceBatch:
    """A :class:`FaceBatch` from ``(position, face id, person id, little-endian float32 blob, synthetic)``
    rows."""
    blob = b"".join(bytes(row[3]) for row in rows)
    vectors = np.frombuffer(blob, dtype="<f4").astype(np.float32).reshape(len(rows), -1)
    return FaceBatch(
        face_ids=[row[1] for row in rows],
        person_ids=[row[2] for row in rows],
        vectors=vectors,
        synthetic=[bool(row[4]) for row in rows],
    )
