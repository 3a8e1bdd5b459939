"""An in-process store: the reference implementation of the contract, used by tests. Nothing is durable."""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, replace
from datetime import datetime
from typing import Any, TypeVar

import numpy as np

from common.errors import ServiceError
from gallery._checks import copy_metadata, frozen_vector
from gallery.models import Correction, FaceBatch, FaceSample, Person, Pose, SyntheticView
from gallery.store._common import (
    check_real_source,
    correction_exists,
    correction_not_found,
    duplicate_face,
    face_not_found,
    new_id,
    person_exists,
    person_not_found,
    utcnow,
)
from gallery.store.base import GalleryStore, NewCorrection, NewFace, Vectors, Views

__all__ = ["MemoryStore"]

_T = TypeVar("_T")


@dataclass(slots=True)
class _PersonRow:
    id: str
    name: str
    metadata: dict[str, Any]
    created_at: datetime
    updated_at: datetime


class MemoryStore(GalleryStore):
    """A :class:`~gallery.store.base.GalleryStore` kept in dictionaries behind one lock.

    Usage::

        store = MemoryStore()                    # or open_store("memory://")
        gallery = Gallery.open(store=store, embedder_fingerprint="sface-2021dec")

    It copies everything going in and out (metadata through JSON, vectors into read-only arrays), so it
    behaves like a real store: a caller mutating a dict it passed or received changes nothing stored.
    """

    def __init__(self) -> None:
        # One RLock for everything: the store is for tests and small demos, simplicity beats concurrency.
        self._lock = threading.RLock()
        self._persons: dict[str, _PersonRow] = {}
        self._faces: dict[str, FaceSample] = {}
        self._images: dict[str, bytes] = {}
        self._fingerprint: str | None = None
        self._corrections: dict[str, Correction] = {}
        self._corrections_version = 0
        self._closed = False

    def __repr__(self) -> str:
        return f"MemoryStore(persons={len(self._persons)}, faces={len(self._faces)})"

    # --- persons ------------------------------------------------------------------------------------------
    def _create_person(self, person_id: str, name: str, metadata: dict[str, Any]) -> Person:
        with self._lock:
            self._check_open()
            if person_id in self._persons:
                raise person_exists(person_id)
            now = utcnow()
            row = _PersonRow(id=person_id, name=name, metadata=metadata, created_at=now, updated_at=now)
            self._persons[person_id] = row
            return self._person(row)

    def get_person(self, *, person_id: str) -> Person:
        with self._lock:
            return self._person(self._row(person_id))

    def list_persons(
        self, *, offset: int = 0, limit: int = 50, name_contains: str | None = None
    ) -> tuple[list[Person], int]:
        with self._lock:
            self._check_open()
            rows = self._ordered_rows()
            if name_contains:
                wanted = name_contains.lower()
                rows = [r for r in rows if wanted in r.name.lower()]
            return [self._person(r) for r in rows[offset : offset + limit]], len(rows)

    def iter_all_persons(self) -> Iterator[Person]:
        with self._lock:
            self._check_open()
            snapshot = [self._person(r) for r in self._ordered_rows()]
        # Yield outside the lock: the caller may call back into the store between items.
        yield from snapshot

    def _update_person(self, person_id: str, name: str | None, metadata: dict[str, Any] | None) -> Person:
        with self._lock:
            row = self._row(person_id)
            if name is not None:
                row.name = name
            if metadata is not None:
                row.metadata = metadata
            row.updated_at = utcnow()
            return self._person(row)

    def delete_person(self, *, person_id: str) -> list[str]:
        with self._lock:
            self._row(person_id)
            face_ids = [f.id for f in self._faces_of(person_id)]
            for face_id in face_ids:
                del self._faces[face_id]
                self._images.pop(face_id, None)
            del self._persons[person_id]
            gone = [c.id for c in self._corrections.values() if c.person_id == person_id]
            for correction_id in gone:
                del self._corrections[correction_id]
            if gone:
                self._corrections_version += 1
            return face_ids

    def count_persons(self) -> int:
        with self._lock:
            self._check_open()
            return len(self._persons)

    # --- faces --------------------------------------------------------------------------------------------
    def _add_face(self, face: NewFace) -> FaceSample:
        with self._lock:
            self._row(face.person_id)
            existing = self._real_with_digest(face.image_digest, person_id=face.person_id)
            if existing:
                raise duplicate_face(existing[0])
            has_image = face.image_bytes is not None
            # Positional, in FaceSample's field order (id, person, vector, pose, digest, created_at, ...).
            sample = FaceSample(
                face.id,
                face.person_id,
                face.embedding,
                face.pose,
                face.image_digest,
                utcnow(),
                has_image,
                quality=face.quality,
            )
            self._faces[sample.id] = sample
            if face.image_bytes is not None:
                self._images[sample.id] = face.image_bytes
            return sample

    def get_face(self, *, face_id: str) -> FaceSample:
        with self._lock:
            return self._face(face_id)

    def check_writable(self) -> None:
        with self._lock:
            self._check_open()

    def faces_with_digest(self, *, image_digest: str) -> list[FaceSample]:
        with self._lock:
            self._check_open()
            return self._real_with_digest(image_digest)

    def _real_with_digest(self, image_digest: str, *, person_id: str | None = None) -> list[FaceSample]:
        # Insertion order is age order (dicts keep it).
        return [
            f
            for f in self._faces.values()
            if f.image_digest == image_digest and not f.synthetic and person_id in (None, f.person_id)
        ]

    def get_face_image(self, *, face_id: str) -> bytes | None:
        with self._lock:
            self._face(face_id)
            return self._images.get(face_id)

    def add_synthetic_faces(self, *, source_face_id: str, views: Sequence[SyntheticView]) -> list[FaceSample]:
        with self._lock:
            source = self._face(source_face_id)
            added = [_synthetic(source, view) for view in views]
            self._faces.update((face.id, face) for face in added)
            return added

    def delete_face(self, *, person_id: str, face_id: str) -> list[str]:
        with self._lock:
            self._row(person_id)
            face = self._faces.get(face_id)
            if face is None or face.person_id != person_id:
                raise face_not_found(face_id, person_id=person_id)
            deleted = [face_id, *(f.id for f in self._faces.values() if f.source_face_id == face_id)]
            for gone in deleted:
                del self._faces[gone]
                self._images.pop(gone, None)
            return deleted

    def delete_synthetic_faces(self, *, face_ids: Sequence[str]) -> list[str]:
        with self._lock:
            self._check_open()
            deleted = [
                face_id
                for face_id in dict.fromkeys(face_ids)
                if face_id in self._faces and self._faces[face_id].synthetic
            ]
            for face_id in deleted:
                del self._faces[face_id]
            return deleted

    def list_faces(self, *, person_id: str) -> list[FaceSample]:
        with self._lock:
            self._row(person_id)
            return self._faces_of(person_id)

    def iter_all_faces(self) -> Iterator[FaceSample]:
        with self._lock:
            self._check_open()
            snapshot = list(self._faces.values())
        yield from snapshot

    def _face_batches(self, batch_size: int) -> Iterator[FaceBatch]:
        faces = list(self.iter_all_faces())
        for start in range(0, len(faces), batch_size):
            chunk = faces[start : start + batch_size]
            yield FaceBatch(
                face_ids=[f.id for f in chunk],
                person_ids=[f.person_id for f in chunk],
                vectors=np.stack([f.embedding for f in chunk]),
                synthetic=[f.synthetic for f in chunk],
            )

    def face_persons(self) -> dict[str, str]:
        with self._lock:
            self._check_open()
            return {face_id: face.person_id for face_id, face in self._faces.items()}

    def person_names(self) -> dict[str, str]:
        return {p.id: p.name for p in self.iter_all_persons()}

    def count_faces(self, *, synthetic: bool | None = None) -> int:
        with self._lock:
            self._check_open()
            return sum(1 for f in self._faces.values() if synthetic is None or f.synthetic == synthetic)

    # --- embedder bookkeeping -----------------------------------------------------------------------------
    def get_fingerprint(self) -> str | None:
        with self._lock:
            self._check_open()
            return self._fingerprint

    def set_fingerprint(self, *, fingerprint: str) -> None:
        with self._lock:
            self._check_open()
            self._fingerprint = fingerprint

    def _replace_embeddings(self, vectors: Vectors, views: Views, fingerprint: str) -> list[str]:
        # Copy the vectors before touching any state, so a bad input leaves the store unchanged.
        vectors = {face_id: frozen_vector(vector) for face_id, vector in vectors.items()}
        with self._lock:
            self._check_open()
            dropped = [face_id for face_id in self._faces if face_id not in vectors]
            for face_id in dropped:
                del self._faces[face_id]
                self._images.pop(face_id, None)
            for face_id, vector in vectors.items():
                if face_id in self._faces:
                    self._faces[face_id] = replace(self._faces[face_id], embedding=vector)
            for source_id, rendered in views.items():
                source = self._faces.get(source_id)
                if source is not None and source_id in vectors and not source.synthetic:
                    self._faces.update((f.id, f) for f in (_synthetic(source, v) for v in rendered))
            self._fingerprint = fingerprint
            if self._corrections:
                self._corrections.clear()
                self._corrections_version += 1
            return dropped

    # --- corrections --------------------------------------------------------------------------------------
    def _add_correction(self, correction: NewCorrection) -> Correction:
        with self._lock:
            self._row(correction.person_id)
            for existing in self._corrections.values():
                if (existing.person_id, existing.origin, existing.source) == (
                    correction.person_id,
                    correction.origin,
                    correction.source,
                ):
                    raise correction_exists(existing)
            stored = Correction(
                id=correction.id,
                person_id=correction.person_id,
                embeddings=correction.embeddings,
                origin=correction.origin,
                source=correction.source,
                created_by=correction.created_by,
                created_at=utcnow(),
            )
            self._corrections[stored.id] = stored
            self._corrections_version += 1
            return stored

    def list_corrections(self, *, person_id: str | None = None) -> list[Correction]:
        with self._lock:
            self._check_open()
            found = [c for c in self._corrections.values() if person_id in (None, c.person_id)]
            return sorted(found, key=lambda c: (c.created_at, c.id))

    def delete_correction(self, *, correction_id: str) -> Correction:
        with self._lock:
            gone = self._get(self._corrections, correction_id, correction_not_found)
            del self._corrections[correction_id]
            self._corrections_version += 1
            return gone

    def corrections_version(self) -> int:
        with self._lock:
            self._check_open()
            return self._corrections_version

    # --- lifecycle ----------------------------------------------------------------------------------------
    def close(self) -> None:
        with self._lock:
            self._closed = True

    # --- internals (callers hold the lock) ----------------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("MemoryStore is closed")

    def _row(self, person_id: str) -> _PersonRow:
        return self._get(self._persons, person_id, person_not_found)

    def _face(self, face_id: str) -> FaceSample:
        return self._get(self._faces, face_id, face_not_found)

    def _get(self, table: dict[str, _T], key: str, not_found: Callable[[str], ServiceError]) -> _T:
        self._check_open()
        found = table.get(key)
        if found is None:
            raise not_found(key)
        return found

    def _ordered_rows(self) -> list[_PersonRow]:
        return sorted(self._persons.values(), key=lambda r: (r.created_at, r.id))

    def _faces_of(self, person_id: str) -> list[FaceSample]:
        faces = [f for f in self._faces.values() if f.person_id == person_id]
        return sorted(faces, key=lambda f: (f.created_at, f.id))

    def _person(self, row: _PersonRow) -> Person:
        return Person(
            id=row.id,
            name=row.name,
            metadata=copy_metadata(row.metadata),
            created_at=row.created_at,
            updated_at=row.updated_at,
            face_count=sum(1 for f in self._faces.values() if f.person_id == row.id and not f.synthetic),
            synthetic_face_count=sum(
                1 for f in self._faces.values() if f.person_id == row.id and f.synthetic
            ),
        )


def _synthetic(source: FaceSample, view: SyntheticView) -> FaceSample:
    """A synthetic sample of ``source`` (caller holds the lock)."""
    check_real_source(source)
    return FaceSample(
        id=new_id(),
        person_id=source.person_id,
        embedding=frozen_vector(view.embedding),
        pose=Pose(yaw=view.pose.yaw, pitch=view.pose.pitch, roll=view.pose.roll),
        image_digest=source.image_digest,
        created_at=utcnow(),
        has_image=False,
        source_face_id=source.id,
        view_delta=(float(view.yaw_delta), float(view.pitch_delta)),
    )
