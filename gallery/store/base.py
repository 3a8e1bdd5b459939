"""The contract every gallery store implements; ``tests/gallery/store/test_contract.py`` checks it.

A store is the durable source of truth for persons, face samples, optional image bytes and the embedder
fingerprint. It does not search: :class:`gallery.index.FaceIndex` holds the vectors in memory, rebuilt from
:meth:`GalleryStore.iter_all_faces`. It validates nothing a caller could get wrong in many ways — that is
:class:`gallery.service.Gallery`'s job — but it enforces what only it can: ids exist, ids are unique, and
every write is durable before the method returns.

Errors: an unknown person raises ``IdentityNotFound``, an unknown face ``FaceNotFound``, a taken person id
``IdentityExists``, a second real sample of one image for one person ``DuplicateFace``; a backend that
cannot be reached or written raises ``BackendUnavailable`` (its driver error chained as ``__cause__``).
Using a store after :meth:`close` raises ``RuntimeError``.
Every method is safe to call from several threads at once. ``repr(store)`` appears in logs and error
messages, so it must never include credentials (a PostgreSQL store shows host and database only).

:class:`GalleryStore` is an abstract base, not a structural protocol, so that the public keyword-only
signatures and the input handling every backend shares (text and metadata checks, copies, new ids) are
written once, here; a backend implements the abstract methods and the ``_``-prefixed hooks they call.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, Self, TypeAlias

import numpy as np
import numpy.typing as npt

from gallery._checks import check_text, copy_metadata, frozen_vector
from gallery.models import (
    CORRECTION_ORIGINS,
    Correction,
    CorrectionOrigin,
    FaceBatch,
    FaceQuality,
    FaceSample,
    Person,
    Pose,
    SyntheticView,
)
from gallery.store._common import check_batch_size, new_id

__all__ = ["GalleryStore", "NewCorrection", "NewFace", "Vectors", "Views"]

#: Face id -> its new vector, as :meth:`GalleryStore.replace_embeddings` passes on: the caller's arrays, which
#: a backend converts (copies or serialises) before it changes anything, so a bad vector changes nothing.
Vectors: TypeAlias = dict[str, npt.NDArray[np.float32]]
#: Real face id -> the views to render from it.
Views: TypeAlias = dict[str, list[SyntheticView]]


@dataclass(frozen=True, slots=True)
class NewFace:
    """A real sample about to be stored: what :meth:`GalleryStore.add_face` hands its backend.

    ``embedding`` is already a private read-only copy; the backend stamps ``created_at``.
    """

    id: str
    person_id: str
    embedding: npt.NDArray[np.float32] = field(compare=False, repr=False)
    pose: Pose
    image_digest: str
    image_bytes: bytes | None = field(default=None, repr=False)
    quality: FaceQuality | None = None


@dataclass(frozen=True, slots=True)
class NewCorrection:
    """A correction about to be stored (:meth:`GalleryStore.add_correction`): ``embeddings`` already a
    private read-only ``(n, dim)`` copy; the backend stamps ``created_at``."""

    id: str
    person_id: str
    embeddings: npt.NDArray[np.float32] = field(compare=False, repr=False)
    origin: CorrectionOrigin
    source: str
    created_by: str | None


class GalleryStore(ABC):
    """Durable storage of the gallery: ``MemoryStore`` (tests), ``SqliteStore`` (default), ``PostgresStore``.

    Usage::

        store = open_store("sqlite:///.activeface/gallery.db")
        person = store.create_person(name="Ada", metadata={"team": "qa"})
        face = store.add_face(
            person_id=person.id, embedding=vec, pose=Pose(0.0, 0.0, 0.0), image_digest=sha, image_bytes=jpeg
        )
        items, total = store.list_persons(offset=0, limit=50)
        store.close()

    Persons are listed oldest first (``created_at``, then ``id``), so offset paging is stable.
    """

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # --- persons ------------------------------------------------------------------------------------------
    def create_person(
        self, *, name: str, metadata: Mapping[str, Any], person_id: str | None = None
    ) -> Person:
        """Insert a person under ``person_id`` (``IdentityExists`` if taken), or a new ``uuid4().hex``."""
        check_text(name, "person name")
        meta = copy_metadata(metadata)
        return self._create_person(person_id if person_id is not None else new_id(), name, meta)

    @abstractmethod
    def get_person(self, *, person_id: str) -> Person:
        """The person with ``face_count`` filled; ``IdentityNotFound`` if absent."""

    @abstractmethod
    def list_persons(
        self, *, offset: int = 0, limit: int = 50, name_contains: str | None = None
    ) -> tuple[list[Person], int]:
        """One page of persons (oldest first) and how many there are; with ``name_contains``, only the
        persons whose name contains it, ignoring case (and the total counts only those)."""

    @abstractmethod
    def iter_all_persons(self) -> Iterator[Person]:
        """Every person, oldest first, without holding a transaction open between items."""

    def update_person(
        self, *, person_id: str, name: str | None = None, metadata: Mapping[str, Any] | None = None
    ) -> Person:
        """Replace the fields that are not ``None`` (``metadata`` is replaced whole, not merged)."""
        if name is not None:
            check_text(name, "person name")
        meta = copy_metadata(metadata) if metadata is not None else None
        return self._update_person(person_id, name, meta)

    @abstractmethod
    def delete_person(self, *, person_id: str) -> list[str]:
        """Delete the person and, atomically, its faces and images; returns the deleted face ids."""

    @abstractmethod
    def count_persons(self) -> int: ...

    # --- faces --------------------------------------------------------------------------------------------
    def add_face(
        self,
        *,
        person_id: str,
        embedding: npt.NDArray[np.float32],
        pose: Pose,
        image_digest: str,
        image_bytes: bytes | None = None,
        quality: FaceQuality | None = None,
    ) -> FaceSample:
        """Store a sample (and its image bytes and quality report, if given) under a new id;
        ``IdentityNotFound`` if no person.

        ``DuplicateFace`` if the person already has a real sample of ``image_digest``: checked by the
        store itself, atomically with the insert, so concurrent uploads of one image (from any number of
        threads or replicas) store it once. The embedding is stored as given (the service has already
        made it unit length).
        """
        face = NewFace(
            id=new_id(),
            person_id=person_id,
            embedding=frozen_vector(embedding),
            pose=Pose(yaw=pose.yaw, pitch=pose.pitch, roll=pose.roll),
            image_digest=image_digest,
            image_bytes=None if image_bytes is None else bytes(image_bytes),
            quality=quality,
        )
        return self._add_face(face)

    @abstractmethod
    def faces_with_digest(self, *, image_digest: str) -> list[FaceSample]:
        """Every real sample enrolled from exactly these bytes (SHA-256 hex), whoever it belongs to,
        oldest first (empty if none)."""

    @abstractmethod
    def get_face(self, *, face_id: str) -> FaceSample:
        """The sample; ``FaceNotFound`` if absent."""

    @abstractmethod
    def get_face_image(self, *, face_id: str) -> bytes | None:
        """The stored image bytes, or ``None`` if stored without them; ``FaceNotFound`` if absent."""

    @abstractmethod
    def add_synthetic_faces(self, *, source_face_id: str, views: Sequence[SyntheticView]) -> list[FaceSample]:
        """Store rendered views of a real sample as synthetic samples of its person, in one transaction.

        Each gets a new id, ``source_face_id``, the source's person and image digest, and no image.
        ``FaceNotFound`` if the source does not exist; ``ValueError`` if it is itself synthetic.
        """

    @abstractmethod
    def delete_face(self, *, person_id: str, face_id: str) -> list[str]:
        """Delete one sample of one person and, atomically, the synthetic samples rendered from it;
        returns every deleted face id (the sample first). ``IdentityNotFound`` if no such person,
        ``FaceNotFound`` if the face does not exist *or belongs to someone else* (one person's URL cannot
        delete another's face)."""

    @abstractmethod
    def delete_synthetic_faces(self, *, face_ids: Sequence[str]) -> list[str]:
        """Delete the listed synthetic samples (ids of real or unknown samples are ignored); returns the
        ids deleted. For bringing a gallery's rendered views in line with a new view set."""

    @abstractmethod
    def list_faces(self, *, person_id: str) -> list[FaceSample]:
        """The person's samples, oldest first; ``IdentityNotFound`` if no such person."""

    @abstractmethod
    def iter_all_faces(self) -> Iterator[FaceSample]:
        """Every sample (for rebuilding the index), in batches, without holding a transaction open while
        the caller works on an item (re-embedding one image can take tens of milliseconds)."""

    def iter_face_batches(self, *, batch_size: int = 10_000) -> Iterator[FaceBatch]:
        """Every face's id, person and vector, ``batch_size`` at a time (the index's bulk load): no per-face
        objects, each batch one short read, in insertion order."""
        check_batch_size(batch_size)
        return self._face_batches(batch_size)

    @abstractmethod
    def face_persons(self) -> dict[str, str]:
        """Every stored face's id and the id of its person (to reconcile a saved index snapshot with the
        store: which faces it lacks or has too many, and whether it names each face's person rightly)."""

    @abstractmethod
    def person_names(self) -> dict[str, str]:
        """Every person's id and name in one read (what search results need), without building
        :class:`Person` objects or counting faces."""

    @abstractmethod
    def count_faces(self, *, synthetic: bool | None = None) -> int:
        """Every sample (``None``), only synthetic ones (``True``) or only real ones (``False``)."""

    # --- embedder bookkeeping -----------------------------------------------------------------------------
    @abstractmethod
    def get_fingerprint(self) -> str | None:
        """The fingerprint of the embedder that produced the stored vectors; ``None`` for a new store."""

    @abstractmethod
    def set_fingerprint(self, *, fingerprint: str) -> None: ...

    def replace_embeddings(
        self,
        *,
        embeddings: Mapping[str, npt.NDArray[np.float32]],
        fingerprint: str,
        synthetic: Mapping[str, Sequence[SyntheticView]] | None = None,
    ) -> list[str]:
        """Atomically: set each listed face's vector, delete every face *not* listed, add the synthetic
        views ``synthetic[source_id]`` of each listed real face, record ``fingerprint``, delete every
        correction (a negative link holds vectors of the old embedder, comparable with nothing now).

        Deleting the unlisted faces is what keeps the gallery comparable: a vector from the old embedder
        left next to new ones would match nothing or, worse, the wrong person. Listed ids that no longer
        exist are ignored (and so are their views). Returns the deleted face ids.
        """
        views = {face_id: list(rendered) for face_id, rendered in (synthetic or {}).items()}
        return self._replace_embeddings(dict(embeddings), views, fingerprint)

    # --- corrections ("that's not X") ---------------------------------------------------------------------
    #: Whether replicas learn of this store's writes from a change feed (PostgreSQL, :mod:`gallery.sync`);
    #: otherwise a gallery asks :meth:`corrections_version` before it uses its cached corrections, so a
    #: second process on the same SQLite file sees a correction made by the first at once.
    followed: ClassVar[bool] = False

    def add_correction(
        self,
        *,
        person_id: str,
        embeddings: npt.NDArray[np.float32],
        origin: CorrectionOrigin,
        source: str,
        created_by: str | None,
    ) -> Correction:
        """Store a negative link of ``embeddings`` (``(n, dim)``, unit rows) and the person.

        ``IdentityNotFound`` if no such person; ``CorrectionExists`` if this person already has a
        correction of this ``(origin, source)`` (checked atomically with the insert).
        """
        if origin not in CORRECTION_ORIGINS:
            raise ValueError(f"origin must be one of {CORRECTION_ORIGINS}, got {origin!r}")
        check_text(source, "correction source")
        if created_by is not None:
            check_text(created_by, "correction author")
        rows = np.array(embeddings, dtype=np.float32, copy=True)
        if rows.ndim != 2 or len(rows) == 0 or not np.all(np.isfinite(rows)):
            raise ValueError("a correction needs a non-empty (n, dim) array of finite embeddings")
        rows.setflags(write=False)
        new = NewCorrection(
            id=new_id(),
            person_id=person_id,
            embeddings=rows,
            origin=origin,
            source=source,
            created_by=created_by,
        )
        return self._add_correction(new)

    @abstractmethod
    def list_corrections(self, *, person_id: str | None = None) -> list[Correction]:
        """Every correction (or one person's), oldest first (``created_at``, then ``id``)."""

    @abstractmethod
    def delete_correction(self, *, correction_id: str) -> Correction:
        """Delete one correction and return it; ``CorrectionNotFound`` if absent."""

    @abstractmethod
    def corrections_version(self) -> int:
        """A number that changes (in this and every other process) whenever the set of corrections does:
        an added or deleted correction, a deleted person that had some, a re-embedding."""

    # --- health -------------------------------------------------------------------------------------------
    @abstractmethod
    def check_writable(self) -> None:
        """Return if a write could commit now, else raise ``BackendUnavailable`` (what readiness reports:
        a store that answers reads but cannot write must not look healthy). Changes nothing."""

    # --- lifecycle ----------------------------------------------------------------------------------------
    @abstractmethod
    def close(self) -> None:
        """Release connections. Idempotent."""

    # --- what the shared methods above hand to the backend ------------------------------------------------
    @abstractmethod
    def _create_person(self, person_id: str, name: str, metadata: dict[str, Any]) -> Person:
        """Insert a checked person (``metadata`` already a private copy)."""

    @abstractmethod
    def _update_person(self, person_id: str, name: str | None, metadata: dict[str, Any] | None) -> Person:
        """Apply a checked update; ``None`` keeps the stored value."""

    @abstractmethod
    def _add_face(self, face: NewFace) -> FaceSample:
        """Insert a sample; ``IdentityNotFound`` if its person does not exist, ``DuplicateFace`` if it
        already has a real sample of this digest."""

    @abstractmethod
    def _face_batches(self, batch_size: int) -> Iterator[FaceBatch]:
        """:meth:`iter_face_batches` with a checked ``batch_size``."""

    @abstractmethod
    def _replace_embeddings(self, vectors: Vectors, views: Views, fingerprint: str) -> list[str]:
        """:meth:`replace_embeddings` on new dicts of its inputs (see :data:`Vectors`); also deletes
        every correction (their vectors came from the old embedder)."""

    @abstractmethod
    def _add_correction(self, correction: NewCorrection) -> Correction:
        """Insert a checked correction; ``IdentityNotFound``, ``CorrectionExists``."""
