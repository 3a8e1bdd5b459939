"""The gallery as the API uses it: a durable store plus the in-memory index that searches it.

The store is the source of truth. Every write goes to the store first and reaches the index only once the
store has committed it; if the store write fails the index is untouched, and if the process dies in
between, the next :meth:`Gallery.open` rebuilds the index from the store. Writes are serialised by one
lock, so the index applies them in the store's order (an ``add_face`` racing a ``delete_person`` cannot
leave an orphan vector searchable); searches do not take that lock.

Embeddings from different embedders are not comparable, so the store records the fingerprint of the
embedder that produced its vectors and :meth:`Gallery.open` refuses a different one. Changing the
embedder means :func:`reembed_store` (offline, before opening) or :meth:`Gallery.reembed` (live).

Synthetic samples (views rendered from an enrolled image at another pose) also depend on the renderer,
so the recorded fingerprint covers it too (:func:`gallery_fingerprint`). A gallery holding no synthetic
samples is comparable under any renderer, so opening one recorded under the bare embedder fingerprint
(enrolled before synthetic samples existed) or another renderer simply re-marks it.
"""

from __future__ import annotations

import hashlib
import logging
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from common.errors import BackendUnavailable, EmbedderMismatch, FaceNotFound, ServiceError
from gallery._checks import (
    check_digest,
    check_name,
    check_paging,
    check_person_id,
    check_pose,
    check_text,
    copy_metadata,
    unit_rows,
    unit_vector,
)
from gallery.index import FaceIndex, Hit, LoadProgress
from gallery.index_config import IndexConfig
from gallery.models import (
    Correction,
    CorrectionOrigin,
    FaceQuality,
    FaceSample,
    Match,
    Person,
    Pose,
    SyntheticView,
)
from gallery.store._common import duplicate_face, face_not_found
from gallery.store.base import GalleryStore

__all__ = [
    "Gallery",
    "IndexDelta",
    "NegativeLinks",
    "ReembedReport",
    "gallery_fingerprint",
    "reembed_store",
]

logger = logging.getLogger(__name__)

#: Embedding size of SFace, the embedder ActiveFace ships.
DEFAULT_DIM = 128

# Faces added since a snapshot that are read one by one; past this (or a tenth of the gallery) the
# snapshot is dropped and the index rebuilt from the bulk read.
_RECONCILE_ONE_BY_ONE = 10_000

#: What ``reembed`` calls per stored image: the raw uploaded bytes in, one ``(dim,)`` embedding out.
#: It should raise a ``ServiceError`` (``NoFace``, ``InvalidImage``, ...) for an image it cannot embed.
EmbedFn = Callable[[bytes], npt.ArrayLike]

#: What ``reembed`` calls per stored image to rebuild its synthetic samples: the raw uploaded bytes in,
#: the rendered views out (empty when the renderer refuses the face). Raises like :data:`EmbedFn`.
RenderFn = Callable[[bytes], Sequence[SyntheticView]]

# Joins the embedder's and the renderer's fingerprints in the one fingerprint a store records.
_RENDERER_MARK = "+views:"


def gallery_fingerprint(embedder_fingerprint: str, renderer_fingerprint: str | None = None) -> str:
    """The fingerprint a gallery records: the embedder's, plus the renderer's when one makes views."""
    _check_fingerprint(embedder_fingerprint)
    if renderer_fingerprint is None:
        return embedder_fingerprint
    if not renderer_fingerprint.strip() or _RENDERER_MARK in renderer_fingerprint:
        raise ValueError(f"bad renderer fingerprint {renderer_fingerprint!r}")
    return f"{embedder_fingerprint}{_RENDERER_MARK}{renderer_fingerprint}"


def _embedder_part(fingerprint: str) -> str:
    return fingerprint.split(_RENDERER_MARK, 1)[0]


@dataclass(frozen=True, slots=True)
class ReembedReport:
    """What a re-embedding did. Face ids in ``without_image`` and ``unembeddable`` were deleted."""

    previous_fingerprint: str | None
    fingerprint: str
    reembedded: int
    without_image: tuple[str, ...]
    unembeddable: tuple[str, ...]
    persons_without_faces: tuple[str, ...]
    #: Synthetic samples rendered anew (the old ones are always dropped: their vectors are stale).
    synthetic: int = 0


@dataclass(frozen=True, slots=True)
class IndexDelta:
    """What another process changed in the store, as this process's index should now hold it.

    State, not operations: ``faces`` maps each touched face id to its sample as stored now, or ``None`` if
    it no longer exists; ``names`` maps each touched person id to its name, or ``None``. Applying a delta is
    therefore idempotent (re-applying one, or one describing this process's own write, changes nothing).
    ``reload`` asks for a full reload from the store instead (after a re-embedding, or when the follower
    lost track). Built by :mod:`gallery.sync`; applied by :meth:`Gallery.apply_changes`.
    """

    faces: Mapping[str, FaceSample | None] = field(default_factory=dict)
    names: Mapping[str, str | None] = field(default_factory=dict)
    reload: bool = False
    #: Every correction as stored now, when the changes may have altered them; None: unchanged.
    corrections: Sequence[Correction] | None = None


@dataclass(frozen=True, slots=True)
class NegativeLinks:
    """The corrections as scoring reads them: row ``i`` of ``vectors`` (unit, ``(m, dim)``) is a face
    that is *not* person ``person_ids[i]`` (one row per embedding of each correction)."""

    vectors: npt.NDArray[np.float32] = field(repr=False)
    person_ids: npt.NDArray[np.object_] = field(repr=False)

    def __len__(self) -> int:
        return len(self.person_ids)

    @classmethod
    def of(cls, corrections: Sequence[Correction], *, dim: int) -> NegativeLinks:
        owners = [c.person_id for c in corrections for _ in range(len(c.embeddings))]
        vectors = (
            np.concatenate([c.embeddings for c in corrections]).astype(np.float32)
            if corrections
            else np.zeros((0, dim), dtype=np.float32)
        )
        return cls(vectors=vectors, person_ids=np.asarray(owners, dtype=object))


def reembed_store(
    *,
    store: GalleryStore,
    embed: EmbedFn,
    embedder_fingerprint: str,
    dim: int = DEFAULT_DIM,
    render: RenderFn | None = None,
    renderer_fingerprint: str | None = None,
) -> ReembedReport:
    """Recompute every stored face's embedding from its stored image with ``embed``; record the fingerprint.

    Usage (the offline path, when :meth:`Gallery.open` raised ``EmbedderMismatch``)::

        report = reembed_store(store=store, embed=embed, embedder_fingerprint=fp)  # embed: bytes → embedding
        gallery = Gallery.open(store=store, embedder_fingerprint=fp)

    Faces are handled as follows, and the result is applied in one store transaction:

    * stored image → re-embedded;
    * no stored image (enrolled without ``image_bytes``) → **deleted**, listed in ``without_image``;
    * ``embed`` raised a ``ServiceError`` (e.g. the new detector finds no face) → **deleted**, listed in
      ``unembeddable``.

    * synthetic samples → **dropped and rendered again** from their source's image with ``render`` (if
      given; without it they are only dropped). The recorded fingerprint becomes
      ``gallery_fingerprint(embedder_fingerprint, renderer_fingerprint)``.

    Deleting is deliberate: an old-embedder vector kept next to new ones is not comparable and would
    produce wrong matches. Persons are kept even if they lose every face (``persons_without_faces``), so
    they can be re-enrolled under the same id. Any other exception from ``embed`` is a bug: it propagates
    and the store is left exactly as it was. Do not write to the store from elsewhere meanwhile: a face
    added during the run is deleted by the final transaction (it was never re-embedded).
    """
    fingerprint = gallery_fingerprint(embedder_fingerprint, renderer_fingerprint)
    started = time.perf_counter()
    previous = store.get_fingerprint()
    vectors: dict[str, npt.NDArray[np.float32]] = {}
    views: dict[str, list[SyntheticView]] = {}
    without_image: list[str] = []
    unembeddable: list[str] = []
    for face in store.iter_all_faces():
        if face.synthetic:
            continue  # not listed, so replace_embeddings drops it; rendered again below
        try:
            image = store.get_face_image(face_id=face.id)
        except FaceNotFound:
            continue  # deleted since the iteration read it: nothing to re-embed
        if image is None:
            without_image.append(face.id)
            continue
        try:
            vectors[face.id] = unit_vector(embed(image), dim=dim)
        except ServiceError as exc:
            logger.warning("re-embedding face %s of person %s failed: %s", face.id, face.person_id, exc)
            unembeddable.append(face.id)
            continue
        if render is not None:
            views[face.id] = checked_views(render(image), dim=dim)
    store.replace_embeddings(embeddings=vectors, fingerprint=fingerprint, synthetic=views)
    report = ReembedReport(
        previous_fingerprint=previous,
        fingerprint=fingerprint,
        reembedded=len(vectors),
        without_image=tuple(without_image),
        unembeddable=tuple(unembeddable),
        persons_without_faces=tuple(p.id for p in store.iter_all_persons() if p.face_count == 0),
        synthetic=sum(len(v) for v in views.values()),
    )
    logger.info(
        "gallery re-embedded %r -> %r: %d faces re-embedded (%d synthetic views), %d deleted without "
        "image, %d deleted as unembeddable, %d persons left without faces, in %.1f s",
        previous,
        fingerprint,
        report.reembedded,
        report.synthetic,
        len(report.without_image),
        len(report.unembeddable),
        len(report.persons_without_faces),
        time.perf_counter() - started,
    )
    return report


class Gallery:
    """Enrolled persons and their face samples, searchable by embedding. Thread-safe.

    Usage::

        store = open_store(settings.gallery_url)
        gallery = Gallery.open(store=store, embedder_fingerprint=embedder.fingerprint)
        person = gallery.create_person(name="Ada", metadata={"badge": 7})
        gallery.add_face(
            person_id=person.id, embedding=vec, pose=pose, image_digest=sha256_hex, image_bytes=upload
        )
        best = gallery.search_persons(embeddings=probes, k=2)  # per probe: best face of 2 nearest persons
        gallery.close()                                        # also closes the store

    Create it with :meth:`open`, not the constructor. All methods take keyword arguments only. Embeddings
    (enrolled and queried) may be any length; they are scaled to unit length, and every distance is the
    Euclidean distance between unit vectors. Errors: ``IdentityNotFound`` / ``FaceNotFound`` for unknown
    ids, ``IdentityExists`` for a taken ``person_id``, ``Unprocessable`` for a bad name, id or metadata,
    ``BackendUnavailable`` when the store cannot be used, ``ValueError`` for malformed embeddings, poses or
    digests (those come from the pipeline, so a bad one is a bug).
    """

    def __init__(
        self,
        *,
        store: GalleryStore,
        index: FaceIndex,
        fingerprint: str,
        names: Mapping[str, str],
        snapshot: Path | None = None,
    ) -> None:
        """Internal: use :meth:`open`, which checks the fingerprint and loads the index."""
        self._store = store
        self._index = index
        self._fingerprint = fingerprint
        # person id -> name, to fill Match.name without a store read per search hit. Written only under
        # _write_lock; searches read it lock-free (single dict lookups are atomic).
        self._names = dict(names)
        self._write_lock = threading.Lock()
        self._closed = False
        # Where close() saves the index, and the index version that the saved snapshot holds.
        self._snapshot = snapshot
        self._saved_version = -1
        # The corrections ("that's not X") every search is checked against, and the store's corrections
        # version they were read at. Their own lock, not the write lock: a search may reload them, and
        # must not wait behind a long write (a re-embedding).
        self._corrections_lock = threading.Lock()
        self._links = NegativeLinks.of((), dim=index.dim)
        self._corrections_version: int | None = None

    @classmethod
    def open(
        cls,
        *,
        store: GalleryStore,
        embedder_fingerprint: str,
        dim: int = DEFAULT_DIM,
        index_config: IndexConfig | None = None,
        snapshot: Path | None = None,
        progress: LoadProgress | None = None,
        renderer_fingerprint: str | None = None,
    ) -> Gallery:
        """Check that ``store`` was built by this embedder (and renderer), load every face into the index.

        The fingerprint checked and recorded is ``gallery_fingerprint(embedder_fingerprint,
        renderer_fingerprint)``. A new (empty, unmarked) store is marked with it, and so is a store of the
        same embedder without synthetic samples. Raises ``EmbedderMismatch`` if the store records another
        fingerprint — its message says how to re-embed — and then leaves ``store`` open for
        :func:`reembed_store`. On success the gallery owns the store and closes it.

        ``index_config`` chooses the index (exact or HNSW, :class:`~gallery.index_config.IndexConfig`).
        ``snapshot`` is a folder for a saved index: when it holds one made with this fingerprint and
        configuration, it is loaded and reconciled with the store by face id instead of rebuilding (a
        million-face graph takes minutes to build, seconds to load); the index is saved there after a
        rebuild and again by :meth:`close`. ``progress(loaded, total)`` is called while faces load.
        """
        expected = gallery_fingerprint(embedder_fingerprint, renderer_fingerprint)
        started = time.perf_counter()
        stored = store.get_fingerprint()
        if (
            stored is not None
            and stored != expected
            and _embedder_part(stored) == embedder_fingerprint
            and store.count_faces(synthetic=True) == 0
        ):
            logger.info("gallery in %r re-marked %r -> %r (no synthetic samples)", store, stored, expected)
            store.set_fingerprint(fingerprint=expected)
            stored = expected
        if stored is None:
            faces = store.count_faces()
            if faces:
                raise EmbedderMismatch(
                    f"the gallery in {store!r} holds {faces} faces but records no embedder fingerprint, so "
                    "nothing says they are comparable with this embedder. " + _how_to_reembed(expected),
                    detail={"stored_fingerprint": None, "expected_fingerprint": expected},
                )
            store.set_fingerprint(fingerprint=expected)
        elif stored != expected:
            raise EmbedderMismatch(
                f"the gallery in {store!r} was built with embedder {stored!r}, but this service runs "
                f"{expected!r}; embeddings from different models are not comparable. "
                + _how_to_reembed(expected),
                detail={"stored_fingerprint": stored, "expected_fingerprint": expected},
            )
        try:
            index, from_snapshot, saved_version = _open_index(
                store,
                dim=dim,
                fingerprint=expected,
                config=index_config or IndexConfig(),
                snapshot=snapshot,
                progress=progress,
            )
        except ValueError as exc:
            raise EmbedderMismatch(
                f"the gallery in {store!r} holds embeddings that are not valid {dim}-d vectors ({exc}). "
                + _how_to_reembed(expected),
                detail={"stored_fingerprint": stored, "expected_fingerprint": expected},
            ) from exc
        names = store.person_names()
        logger.info(
            "gallery opened from %r: %d persons, %d faces (%s index%s), embedder %r, in %.2f s",
            store,
            len(names),
            len(index),
            index.kind,
            ", from snapshot" if from_snapshot else "",
            expected,
            time.perf_counter() - started,
        )
        gallery = cls(store=store, index=index, fingerprint=expected, names=names, snapshot=snapshot)
        gallery._saved_version = saved_version
        gallery._load_corrections()
        return gallery

    @property
    def fingerprint(self) -> str:
        """The fingerprint recorded for this gallery's vectors (:func:`gallery_fingerprint`)."""
        return self._fingerprint

    @property
    def dim(self) -> int:
        return self._index.dim

    def __enter__(self) -> Gallery:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Gallery(store={self._store!r}, faces={len(self._index)}, embedder={self._fingerprint!r})"

    # --- persons ------------------------------------------------------------------------------------------
    def create_person(
        self, *, name: str, metadata: Mapping[str, Any] | None = None, person_id: str | None = None
    ) -> Person:
        """Enroll a person (no faces yet). ``person_id`` lets a client make retries idempotent."""
        check_name(name)
        if person_id is not None:
            check_person_id(person_id)
        meta = copy_metadata(metadata or {})
        with self._writing():
            person = self._store.create_person(name=name, metadata=meta, person_id=person_id)
            self._names[person.id] = person.name
        return person

    def get_person(self, *, person_id: str) -> Person:
        self._check_open()
        return self._store.get_person(person_id=person_id)

    def list_persons(
        self, *, offset: int = 0, limit: int = 50, name_contains: str | None = None
    ) -> tuple[list[Person], int]:
        """A page of persons, oldest first, and the total count; ``name_contains`` keeps (and counts)
        only the persons whose name contains it, ignoring case."""
        check_paging(offset=offset, limit=limit)
        if name_contains is not None:
            check_text(name_contains, "name search")
        self._check_open()
        return self._store.list_persons(offset=offset, limit=limit, name_contains=name_contains)

    def update_person(
        self, *, person_id: str, name: str | None = None, metadata: Mapping[str, Any] | None = None
    ) -> Person:
        """Change the fields given (not ``None``); ``metadata`` is replaced whole."""
        if name is not None:
            check_name(name)
        meta = copy_metadata(metadata) if metadata is not None else None
        with self._writing():
            person = self._store.update_person(person_id=person_id, name=name, metadata=meta)
            self._names[person.id] = person.name
        return person

    def delete_person(self, *, person_id: str) -> None:
        """Delete the person and all its faces; none of them matches any search that starts afterwards."""
        with self._writing():
            face_ids = self._store.delete_person(person_id=person_id)
            self._index.remove(face_ids=face_ids)
            self._names.pop(person_id, None)
            self._load_corrections()  # the store deleted the person's corrections with it

    def count_persons(self) -> int:
        self._check_open()
        return self._store.count_persons()

    def iter_all_persons(self) -> Iterator[Person]:
        """Every person, oldest first (see :meth:`GalleryStore.iter_all_persons`)."""
        self._check_open()
        return self._store.iter_all_persons()

    def check_writable(self) -> None:
        """``BackendUnavailable`` unless the store could commit a write now (for readiness)."""
        self._check_open()
        self._store.check_writable()

    # --- faces --------------------------------------------------------------------------------------------
    def add_face(
        self,
        *,
        person_id: str,
        embedding: npt.ArrayLike,
        pose: Pose,
        image_digest: str,
        image_bytes: bytes | None = None,
        quality: FaceQuality | None = None,
    ) -> FaceSample:
        """Add one sample to a person; searchable as soon as this returns.

        ``embedding`` is a ``(dim,)`` vector of finite numbers, stored unit length. ``image_digest`` is the
        SHA-256 hex of the uploaded image; ``image_bytes``, if given, must be exactly those bytes and is
        kept so the face can be re-embedded when the embedder changes (faces without it are deleted by a
        re-embedding). ``quality``, if given, is the enrolment's report, stored with the sample.
        ``DuplicateFace`` if the person already has a sample of these bytes (the store checks it
        atomically with the insert).
        """
        check_digest(image_digest)
        checked_pose = check_pose(pose)
        vector = unit_vector(embedding, dim=self.dim)
        if image_bytes is not None and hashlib.sha256(image_bytes).hexdigest() != image_digest:
            raise ValueError("image_digest is not the SHA-256 of image_bytes")
        with self._writing():
            face = self._store.add_face(
                person_id=person_id,
                embedding=vector,
                pose=checked_pose,
                image_digest=image_digest,
                image_bytes=image_bytes,
                quality=quality,
            )
            self._index_committed(face)
        return face

    def get_face(self, *, person_id: str, face_id: str) -> FaceSample:
        """One sample of one person; ``FaceNotFound`` also when the face belongs to someone else."""
        self._check_open()
        self._store.get_person(person_id=person_id)  # IdentityNotFound first, as for delete_face
        face = self._store.get_face(face_id=face_id)
        if face.person_id != person_id:
            raise face_not_found(face_id, person_id=person_id)
        return face

    def faces_with_digest(self, *, image_digest: str) -> list[FaceSample]:
        """Every real sample enrolled from exactly these bytes (SHA-256 hex), of any person, oldest first."""
        self._check_open()
        return self._store.faces_with_digest(image_digest=image_digest)

    def check_new_image(self, *, person_id: str, image_digest: str) -> list[FaceSample]:
        """Before enrolling these bytes for ``person_id``: ``DuplicateFace`` (409, ``existing_face``) if the
        person already has them, else the real samples of *other* persons enrolled from them.

        Only an early answer (before any model runs): :meth:`add_face` refuses the duplicate atomically.
        """
        same = self.faces_with_digest(image_digest=image_digest)
        mine = [face for face in same if face.person_id == person_id]
        if mine:
            raise duplicate_face(mine[0])
        return same

    def get_face_image(self, *, person_id: str, face_id: str) -> bytes:
        """The enrolled image bytes of one sample of one person.

        ``FaceNotFound`` also when the face belongs to someone else, or was stored without its image.
        """
        face = self.get_face(person_id=person_id, face_id=face_id)
        image = self._store.get_face_image(face_id=face.id)
        if image is None:
            raise FaceNotFound(
                f"face {face_id!r} was enrolled without keeping its image",
                detail={"face_id": face_id, "has_image": False},
            )
        return image

    def add_synthetic_faces(self, *, source_face_id: str, views: Sequence[SyntheticView]) -> list[FaceSample]:
        """Add rendered views of a real sample as synthetic samples of its person; searchable on return.

        ``FaceNotFound`` if the source is gone (deleted meanwhile), ``ValueError`` if it is synthetic.
        """
        checked = checked_views(views, dim=self.dim)
        if not checked:
            return []
        with self._writing():
            faces = self._store.add_synthetic_faces(source_face_id=source_face_id, views=checked)
            for face in faces:
                self._index_committed(face)
        return faces

    def delete_face(self, *, person_id: str, face_id: str) -> list[str]:
        """Delete one sample and the synthetic samples rendered from it; none matches any search that
        starts afterwards. Returns the deleted face ids."""
        with self._writing():
            deleted = self._store.delete_face(person_id=person_id, face_id=face_id)
            self._index.remove(face_ids=deleted)
        return deleted

    def delete_synthetic_faces(self, *, face_ids: Sequence[str]) -> list[str]:
        """Delete synthetic samples by id (other ids are ignored); returns the ids deleted."""
        with self._writing():
            deleted = self._store.delete_synthetic_faces(face_ids=face_ids)
            self._index.remove(face_ids=deleted)
        return deleted

    def list_faces(self, *, person_id: str) -> list[FaceSample]:
        """The person's samples, real and synthetic, oldest first."""
        self._check_open()
        return self._store.list_faces(person_id=person_id)

    def iter_all_faces(self) -> Iterator[FaceSample]:
        """Every stored sample, in batches (see :meth:`GalleryStore.iter_all_faces`)."""
        self._check_open()
        return self._store.iter_all_faces()

    def count_faces(self, *, synthetic: bool | None = None) -> int:
        """All samples, or only synthetic (``True``) / real (``False``) ones."""
        self._check_open()
        return self._store.count_faces(synthetic=synthetic)

    @property
    def indexed_faces(self) -> int:
        """Faces searchable right now (the in-memory index; reads no backend, so it works in an outage)."""
        return len(self._index)

    def cohort_sample(self, size: int) -> tuple[npt.NDArray[np.float32], list[str]]:
        """Up to ``size`` random searchable faces and their persons (see :meth:`FaceIndex.cohort_sample`)."""
        return self._index.cohort_sample(size)

    def person_count(self) -> int:
        """Persons with any searchable face (see :meth:`FaceIndex.person_count`)."""
        return self._index.person_count()

    def face_counts(self, person_ids: Sequence[str]) -> list[int]:
        """Searchable faces of each of ``person_ids`` (see :meth:`FaceIndex.face_counts`)."""
        return self._index.face_counts(person_ids)

    def index_kind(self) -> str:
        """Which index answers searches now: ``"exact"`` or ``"hnsw"`` (see :class:`IndexConfig`)."""
        return self._index.kind

    # --- corrections ("that's not X") ---------------------------------------------------------------------
    def add_correction(
        self,
        *,
        person_id: str,
        embeddings: npt.ArrayLike,
        origin: CorrectionOrigin,
        source: str,
        created_by: str | None,
    ) -> Correction:
        """Store that the face(s) behind ``embeddings`` (``(n, dim)``) are not ``person_id``; every
        search that starts afterwards is checked against it (:meth:`negative_links`).
        ``IdentityNotFound``, ``CorrectionExists`` (see :meth:`GalleryStore.add_correction`)."""
        rows = unit_rows(embeddings, dim=self.dim, what="correction embeddings")
        if len(rows) == 0:
            raise ValueError("a correction needs at least one embedding")
        with self._writing():
            correction = self._store.add_correction(
                person_id=person_id, embeddings=rows, origin=origin, source=source, created_by=created_by
            )
            self._load_corrections()
        return correction

    def name_of(self, person_id: str) -> str | None:
        """The person's name as searches report it now (None: unknown or deleted); reads no backend."""
        return self._names.get(person_id)

    def list_corrections(self, *, person_id: str | None = None) -> list[Correction]:
        """Every stored correction (or one person's), oldest first, read from the store."""
        self._check_open()
        return self._store.list_corrections(person_id=person_id)

    def delete_correction(self, *, correction_id: str) -> Correction:
        """Delete one correction (``CorrectionNotFound``); searches that start afterwards ignore it."""
        with self._writing():
            gone = self._store.delete_correction(correction_id=correction_id)
            self._load_corrections()
        return gone

    def negative_links(self) -> NegativeLinks:
        """The corrections every search is checked against. A store that replicas follow through a change
        feed (PostgreSQL) keeps them current through :meth:`apply_changes`; otherwise (SQLite, memory)
        the store's corrections version is read first, so a correction another process made on the same
        file applies here at once. If that read fails, the ones already known still apply."""
        self._check_open()
        if not self._store.followed:
            try:
                if self._store.corrections_version() != self._corrections_version:
                    self._load_corrections()
            except BackendUnavailable as exc:
                logger.warning("corrections could not be re-read (%s); the known ones apply", exc)
        return self._links

    # --- search -------------------------------------------------------------------------------------------
    def search(self, *, embeddings: npt.ArrayLike, k: int = 1) -> list[list[Match]]:
        """For each row of ``embeddings`` (``(n, dim)``), the ``k`` nearest faces, nearest first.

        One person may appear several times; use :meth:`search_persons` for distinct persons.
        """
        self._check_open()
        return self._matches(self._index.search(queries=self._queries(embeddings), k=k))

    def search_persons(self, *, embeddings: npt.ArrayLike, k: int = 1) -> list[list[Match]]:
        """For each row of ``embeddings``, the best face of each of the ``k`` nearest distinct persons.

        ``result[i][0]`` is the recognition answer for probe ``i``; ``result[i][1].distance -
        result[i][0].distance`` is the margin to the runner-up person. Lists are shorter than ``k`` when the
        gallery has fewer persons with faces, and empty when it has none.
        """
        self._check_open()
        return self._matches(self._index.search_persons(queries=self._queries(embeddings), k=k))

    # --- maintenance --------------------------------------------------------------------------------------
    def refresh(self) -> None:
        """Reload the index and names from the store, e.g. after another process wrote to it.

        Searches keep answering from the old content until the new one is swapped in.
        """
        with self._writing():
            self._reload()

    def apply_changes(self, *, read: Callable[[], IndexDelta]) -> IndexDelta:
        """Bring the index in line with writes another process (replica) made to the shared store.

        Usage (what :class:`gallery.sync.GallerySync` does)::

            gallery.apply_changes(read=lambda: delta_from(feed.read(after=seen)))

        ``read`` runs under the write lock, so no local write can commit between reading the store and
        applying what was read: applying a snapshot older than a local delete would resurrect the deleted
        face. Returns what ``read`` returned. If ``read`` raises, nothing is applied.
        """
        with self._writing():
            delta = read()
            if delta.reload:
                self._reload()
                return delta
            if delta.corrections is not None:
                with self._corrections_lock:
                    self._links = NegativeLinks.of(delta.corrections, dim=self.dim)
            # Faces out, names, faces in: searches run without the lock, and a face whose person has no
            # name yet is filtered from results, so this order never shows a half-applied person.
            self._index.remove(face_ids=[face_id for face_id, face in delta.faces.items() if face is None])
            for person_id, name in delta.names.items():
                if name is None:
                    self._names.pop(person_id, None)
                else:
                    self._names[person_id] = name
            # Already indexed: this process wrote it (or an earlier delta carried it).
            self._index.add(
                faces=[f for f in delta.faces.values() if f is not None and f.id not in self._index]
            )
        return delta

    def reembed(
        self,
        *,
        embed: EmbedFn,
        embedder_fingerprint: str,
        render: RenderFn | None = None,
        renderer_fingerprint: str | None = None,
    ) -> ReembedReport:
        """Re-embed the open gallery with a new embedder, rebuilding its synthetic samples with
        ``render`` (see :func:`reembed_store` for what is deleted).

        Writes wait until it finishes; searches keep answering from the old vectors until the index is
        reloaded at the end. Afterwards :attr:`fingerprint` is the report's, and callers must query with
        the new embedder.
        """
        with self._writing():
            report = reembed_store(
                store=self._store,
                embed=embed,
                embedder_fingerprint=embedder_fingerprint,
                dim=self.dim,
                render=render,
                renderer_fingerprint=renderer_fingerprint,
            )
            self._fingerprint = report.fingerprint
            self._reload()
        return report

    def close(self) -> None:
        """Close the store. Idempotent; any later call raises ``RuntimeError``."""
        with self._write_lock:
            if self._closed:
                return
            self._closed = True
            if self._snapshot is not None and self._index.version != self._saved_version:
                try:
                    self._index.save(self._snapshot, fingerprint=self._fingerprint)
                except OSError:
                    # Only the next start's speed depends on it: it reconciles or rebuilds.
                    logger.exception("could not save the index snapshot to %s", self._snapshot)
        self._store.close()

    # --- internals ----------------------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("Gallery is closed")

    def _reload(self) -> None:
        """Replace index and names with the store's content. Write lock held."""
        self._index.rebuild_batches(batches=self._store.iter_face_batches(), total=self._store.count_faces())
        self._names = self._store.person_names()
        self._load_corrections()

    def _load_corrections(self) -> None:
        """Read the corrections and their version from the store, under their lock (so two reloads
        cannot swap in an older read last)."""
        with self._corrections_lock:
            version = self._store.corrections_version()
            self._links = NegativeLinks.of(self._store.list_corrections(), dim=self.dim)
            self._corrections_version = version

    @contextmanager
    def _writing(self) -> Iterator[None]:
        """Hold the write lock; refuse a closed gallery (checked under the lock, so close() cannot race)."""
        with self._write_lock:
            self._check_open()
            yield

    def _index_committed(self, face: FaceSample) -> None:
        try:
            self._index.add(faces=[face])
        except Exception:
            # The store has the face (it is the truth); only this process's index lacks it. Say so loudly:
            # refresh() or a restart repairs it, and the caller still sees the error.
            logger.exception("face %s is stored but could not be indexed; refresh() repairs it", face.id)
            raise

    def _queries(self, embeddings: npt.ArrayLike) -> npt.NDArray[np.float32]:
        return unit_rows(embeddings, dim=self.dim, what="query embeddings")

    def _matches(self, results: list[list[Hit]]) -> list[list[Match]]:
        names = self._names
        out: list[list[Match]] = []
        for hits in results:
            row = []
            for hit in hits:
                name = names.get(hit.person_id)
                if name is None:  # deleted between the index search and now: no longer a valid answer
                    continue
                row.append(
                    Match(
                        person_id=hit.person_id,
                        name=name,
                        face_id=hit.face_id,
                        distance=hit.distance,
                        synthetic=hit.synthetic,
                    )
                )
            out.append(row)
        return out


def _open_index(
    store: GalleryStore,
    *,
    dim: int,
    fingerprint: str,
    config: IndexConfig,
    snapshot: Path | None,
    progress: LoadProgress | None,
) -> tuple[FaceIndex, bool, int]:
    """The index of ``store``'s faces: the snapshot reconciled with the store, or a fresh build.

    Reconciling compares face ids and their persons: ids never change meaning (a face's vector changes
    only with a re-embedding, which changes the fingerprint and so discards the snapshot), so a snapshot
    that names another person for a face is damaged and rebuilt. Faces deleted since the
    snapshot are removed, faces added since are read one by one, unless they are so many that a bulk
    rebuild is cheaper. Returns the index, whether it came from the snapshot, and the index version the
    snapshot on disk matches (so :meth:`Gallery.close` saves again only if something changed since).
    """
    total = store.count_faces()
    index = None
    if snapshot is not None:
        index = FaceIndex.load(snapshot, dim=dim, fingerprint=fingerprint, config=config)
        if index is not None and index.kind != config.kind_for(total):
            logger.info(
                "index snapshot is %s but %d faces call for %s; rebuilding",
                index.kind,
                total,
                config.kind_for(total),
            )
            index = None
    if index is not None:
        loaded_version = index.version
        owners = store.face_persons()
        indexed = index.face_ids()
        added = owners.keys() - indexed
        wrong = index.misattributed(owners)
        if wrong:
            # Face ids never change person, so the snapshot was damaged or made from another gallery: one
            # such face would name the wrong person at full confidence. Rebuild from the store.
            logger.warning(
                "index snapshot %s names the wrong person for %d faces; rebuilding from the store",
                snapshot,
                wrong,
            )
        elif len(added) <= max(_RECONCILE_ONE_BY_ONE, total // 10):
            index.remove(face_ids=indexed - owners.keys())
            faces = []
            for face_id in added:
                try:
                    faces.append(store.get_face(face_id=face_id))
                except FaceNotFound:
                    continue  # deleted since face_persons read it
            index.add(faces=faces)
            logger.info(
                "index snapshot loaded: %d faces, %d removed and %d added since it was saved",
                len(index),
                len(indexed - owners.keys()),
                len(faces),
            )
            if progress is not None:
                progress(len(index), len(index))
            return index, True, loaded_version
        else:
            logger.info("index snapshot is %d faces behind the store; rebuilding", len(added))
    index = FaceIndex(dim=dim, config=config)
    index.rebuild_batches(batches=store.iter_face_batches(), total=total, progress=progress)
    if snapshot is not None:
        try:
            index.save(snapshot, fingerprint=fingerprint)
        except OSError:
            logger.exception("could not save the index snapshot to %s", snapshot)
            return index, False, -1
    return index, False, index.version


def checked_views(views: Sequence[SyntheticView], *, dim: int) -> list[SyntheticView]:
    """``views`` with unit-length embeddings and checked poses (``ValueError`` for a malformed one)."""
    return [
        SyntheticView(
            embedding=unit_vector(v.embedding, dim=dim),
            pose=check_pose(v.pose),
            yaw_delta=float(v.yaw_delta),
            pitch_delta=float(v.pitch_delta),
        )
        for v in views
    ]


def _check_fingerprint(fingerprint: str) -> None:
    if not fingerprint.strip():
        raise ValueError("embedder_fingerprint must be a non-empty string")


def _how_to_reembed(fingerprint: str) -> str:
    embedder, _, renderer = fingerprint.partition(_RENDERER_MARK)
    renderer_arg = f", renderer_fingerprint={renderer!r}, render=..." if renderer else ""
    return (
        "To keep the enrolled persons, re-embed their stored images with the new embedder "
        "(`activeface reembed`, or "
        f"gallery.reembed_store(store=..., embed=..., embedder_fingerprint={embedder!r}{renderer_arg})) "
        "(faces enrolled without a stored image are deleted and must be re-enrolled); "
        "otherwise point the service at a new, empty gallery."
    )
