"""The gallery logic of both SQL stores, on the statements of :mod:`gallery.store._sql`.

:class:`RelationalStore` implements every :class:`~gallery.store.base.GalleryStore` method once, as
transactions on a :class:`~gallery.store._sql.Tx`. A backend supplies the transactions (``_reading``,
``_writing``: connection handling, commit, error translation), its :class:`~gallery.store._sql.Dialect`,
how to read its schema version, and, where replicas follow the store, :meth:`RelationalStore._record`.

Why the statements are shaped as they are (and hold on both databases):

* Existence checks and inserts are one statement where the database can say which happened
  (``ON CONFLICT DO NOTHING RETURNING``, ``UPDATE ... RETURNING``, the foreign key of ``faces``), so a
  concurrent writer cannot slip in between a check and a write.
* Where a check must precede a write, the row is locked (``{for_update}``/``{for_share}``, PostgreSQL);
  SQLite needs no row locks because every write transaction there excludes all other writers.
* Deleting the rows a cascade removes is never reported by the delete itself, so the ids are read first,
  under those locks.
"""

from __future__ import annotations

import json
import logging
from abc import abstractmethod
from collections.abc import Callable, Iterator, Sequence
from contextlib import AbstractContextManager
from typing import Any, ClassVar, Literal

import numpy as np
import numpy.typing as npt

from common.errors import BackendUnavailable, CorrectionExists, DuplicateFace, ServiceError
from gallery._checks import check_text, frozen_vector
from gallery.models import Correction, FaceBatch, FaceQuality, FaceSample, Person, Pose, SyntheticView
from gallery.store._common import (
    batch_of,
    check_real_source,
    correction_exists,
    correction_not_found,
    duplicate_face,
    face_not_found,
    new_id,
    person_exists,
    person_not_found,
)
from gallery.store._sql import (
    MIGRATIONS,
    REAL_DIGEST_CONFLICT,
    SCHEMA_VERSION,
    Dialect,
    Tx,
    like_pattern,
    placeholders,
)
from gallery.store.base import GalleryStore, NewCorrection, NewFace, Vectors, Views

__all__ = ["CORRECTION_COLUMNS", "FACE_COLUMNS", "ChangeKind", "RelationalStore", "correction_of", "face_of"]

logger = logging.getLogger(__name__)

#: What a write changed, as the PostgreSQL change sequence records it.
ChangeKind = Literal[
    "create_person", "update_person", "delete_person", "add_face", "delete_face",
    "set_fingerprint", "replace_embeddings", "add_synthetic_faces", "delete_synthetic_faces",
    "add_correction", "delete_correction",
]  # fmt: skip

_FINGERPRINT_KEY = "embedder_fingerprint"
_CORRECTIONS_VERSION_KEY = "corrections_version"
CORRECTION_COLUMNS = (
    "c.id, c.person_id, c.embeddings, c.vector_count, c.origin, c.source, c.created_by, c.created_at"
)
# Rows per query of the iter_* methods: big enough to amortise the round trip, small enough that no
# transaction stays open while the caller works on a batch.
_BATCH = 1000
# Ids per "IN (...)" list: far below SQLite's and PostgreSQL's parameter limits.
_IDS_PER_STATEMENT = 500

# The metadata column is read as text on both databases (PostgreSQL's json would otherwise be parsed by
# the driver), so one decoder serves both.
_PERSON_COLUMNS = (
    "p.id, p.name, CAST(p.metadata AS text), p.created_at, p.updated_at, "
    "(SELECT count(*) FROM faces f WHERE f.person_id = p.id AND f.source_face_id IS NULL), "
    "(SELECT count(*) FROM faces f WHERE f.person_id = p.id AND f.source_face_id IS NOT NULL)"
)
FACE_COLUMNS = (
    "f.id, f.person_id, f.embedding, f.yaw, f.pitch, f.roll, f.image_digest, f.created_at, "
    "EXISTS (SELECT 1 FROM face_images i WHERE i.face_id = f.id), "
    "f.source_face_id, f.view_yaw_delta, f.view_pitch_delta, CAST(f.quality AS text)"
)
_INSERT_FACE = (
    "INSERT INTO faces (id, person_id, embedding, yaw, pitch, roll, image_digest, created_at, "
    "source_face_id, view_yaw_delta, view_pitch_delta, quality) "
    "VALUES (?, ?, ?, ?, ?, ?, ?, {now}, ?, ?, ?, ?::json)"
)
# A real sample: refused by the unique index (not an error: the statement reports it by returning no row)
# when the person already has one of these bytes. DO NOTHING waits for a concurrent insert of the same
# image to commit, then reports the clash, so exactly one of two racing uploads is stored.
_INSERT_REAL_FACE = f"{_INSERT_FACE} ON CONFLICT {REAL_DIGEST_CONFLICT} DO NOTHING RETURNING id"
_REAL_WITH_DIGEST = (
    f"SELECT {FACE_COLUMNS} FROM faces f WHERE f.image_digest = ? AND f.source_face_id IS NULL"
)
_COUNT_FACES = {
    None: "SELECT count(*) FROM faces",
    True: "SELECT count(*) FROM faces WHERE source_face_id IS NOT NULL",
    False: "SELECT count(*) FROM faces WHERE source_face_id IS NULL",
}


class RelationalStore(GalleryStore):
    """A :class:`~gallery.store.base.GalleryStore` in a SQL database; see the module docstring."""

    #: How this backend's database spells the shared statements.
    _dialect: ClassVar[Dialect]
    #: Where the data lives, for error messages (a path, or host and database: never credentials).
    _where: str

    # --- what a backend provides --------------------------------------------------------------------------
    @abstractmethod
    def _reading(self, *, snapshot: bool = False) -> AbstractContextManager[Tx]:
        """A read; ``snapshot``: several statements that must see one state (a page and its total)."""

    @abstractmethod
    def _writing(self) -> AbstractContextManager[Tx]:
        """One write transaction: durable when the block ends, rolled back on any exception."""

    def _record(
        self, tx: Tx, kind: ChangeKind, *, person_id: str | None = None, face_ids: Sequence[str] = ()
    ) -> None:
        """Tell other replicas about this write, inside its transaction. One process (SQLite) has no
        other replica: its index changes with each call, so there is nothing to tell."""

    # --- persons ------------------------------------------------------------------------------------------
    def _create_person(self, person_id: str, name: str, metadata: dict[str, Any]) -> Person:
        if not self._dialect.nul_in_text:
            check_text(person_id, "person id")
        with self._writing() as tx:
            # Both stamps from one clock reading; DO NOTHING waits for a concurrent insert of the same id
            # to commit, then reports the clash.
            inserted = tx.row(
                "INSERT INTO persons (id, name, metadata, created_at, updated_at) "
                "SELECT ?, ?, ?::json, t.ts, t.ts FROM (SELECT {now} AS ts) t WHERE true "
                "ON CONFLICT (id) DO NOTHING RETURNING id",
                (person_id, name, json.dumps(metadata)),
            )
            if inserted is None:
                raise person_exists(person_id)
            self._record(tx, "create_person", person_id=person_id)
            return self._fetch_person(tx, person_id)

    def get_person(self, *, person_id: str) -> Person:
        self._check_lookup(person_id, person_not_found)
        with self._reading() as tx:
            return self._fetch_person(tx, person_id)

    def list_persons(
        self, *, offset: int = 0, limit: int = 50, name_contains: str | None = None
    ) -> tuple[list[Person], int]:
        where = ""
        params: tuple[str, ...] = ()
        if name_contains:
            where = "WHERE {lower}(p.name) LIKE ? ESCAPE '!'"
            params = (f"%{like_pattern(name_contains.lower())}%",)
        with self._reading(snapshot=True) as tx:
            total = tx.value(f"SELECT count(*) FROM persons p {where}", params)
            order = "ORDER BY p.created_at, p.id LIMIT ? OFFSET ?"
            rows = tx.rows(
                f"SELECT {_PERSON_COLUMNS} FROM persons p {where} {order}", (*params, limit, offset)
            )
        return [self._person(row) for row in rows], int(total)

    def iter_all_persons(self) -> Iterator[Person]:
        # Keyset paging on (created_at, id), the listing order: each batch is its own short read.
        page = f"SELECT {_PERSON_COLUMNS} FROM persons p ORDER BY p.created_at, p.id LIMIT ?"
        after_page = (
            f"SELECT {_PERSON_COLUMNS} FROM persons p WHERE (p.created_at, p.id) > (?, ?) "
            "ORDER BY p.created_at, p.id LIMIT ?"
        )
        after: tuple[Any, ...] = ()
        while True:
            with self._reading() as tx:
                rows = tx.rows(after_page if after else page, (*after, _BATCH))
            yield from (self._person(row) for row in rows)
            if len(rows) < _BATCH:
                return
            after = (rows[-1][3], rows[-1][0])

    def _update_person(self, person_id: str, name: str | None, metadata: dict[str, Any] | None) -> Person:
        self._check_lookup(person_id, person_not_found)
        meta = json.dumps(metadata) if metadata is not None else None
        with self._writing() as tx:
            # COALESCE keeps the stored value for a field the caller left as None.
            updated = tx.row(
                "UPDATE persons SET name = COALESCE(?::text, name), "
                "metadata = COALESCE(?::json, metadata), updated_at = {now} WHERE id = ? RETURNING id",
                (name, meta, person_id),
            )
            if updated is None:
                raise person_not_found(person_id)
            self._record(tx, "update_person", person_id=person_id)
            return self._fetch_person(tx, person_id)

    def delete_person(self, *, person_id: str) -> list[str]:
        self._check_lookup(person_id, person_not_found)
        with self._writing() as tx:
            # Lock the person first: an add_face racing this delete holds a key-share lock on the row (its
            # foreign key check), so it either committed before this lock (and is listed below) or waits
            # and then fails with IdentityNotFound. Without the lock, the cascade could delete a face that
            # is missing from the returned ids, leaving it searchable in every replica's index.
            if not tx.exists("SELECT 1 FROM persons WHERE id = ?{for_update}", (person_id,)):
                raise person_not_found(person_id)
            face_ids = tx.column("SELECT id FROM faces WHERE person_id = ? ORDER BY {pos}", (person_id,))
            if tx.exists("SELECT 1 FROM corrections WHERE person_id = ?", (person_id,)):
                _bump_corrections(tx)
            # Faces, their images and the person's corrections go by ON DELETE CASCADE, in this same
            # transaction.
            tx.run("DELETE FROM persons WHERE id = ?", (person_id,))
            self._record(tx, "delete_person", person_id=person_id, face_ids=face_ids)
            return face_ids

    def count_persons(self) -> int:
        with self._reading() as tx:
            return int(tx.value("SELECT count(*) FROM persons"))

    # --- faces --------------------------------------------------------------------------------------------
    def _add_face(self, face: NewFace) -> FaceSample:
        self._check_lookup(face.person_id, person_not_found)
        pose = face.pose
        with self._writing() as tx:
            try:
                # The foreign key check is the existence check, atomic with the insert.
                inserted = tx.row(
                    _INSERT_REAL_FACE,
                    (face.id, face.person_id, _blob(face.embedding), pose.yaw, pose.pitch, pose.roll,
                     face.image_digest, None, None, None, _quality_json(face.quality)),
                )  # fmt: skip
            except self._dialect.foreign_key_violation as exc:
                raise person_not_found(face.person_id) from exc
            if inserted is None:
                # A new statement, so (PostgreSQL, read committed) it sees the sample that won the race.
                kept = tx.row(
                    f"{_REAL_WITH_DIGEST} AND f.person_id = ? ORDER BY f.{{pos}} LIMIT 1",
                    (face.image_digest, face.person_id),
                )
                if kept is None:  # the winner was deleted in between: this upload simply lost
                    raise DuplicateFace(f"person {face.person_id!r} was enrolled with this image meanwhile")
                raise duplicate_face(face_of(kept, self._dialect))
            if face.image_bytes is not None:
                tx.run("INSERT INTO face_images (face_id, data) VALUES (?, ?)", (face.id, face.image_bytes))
            self._record(tx, "add_face", person_id=face.person_id, face_ids=[face.id])
            return self._fetch_face(tx, face.id)

    def get_face(self, *, face_id: str) -> FaceSample:
        self._check_lookup(face_id, face_not_found)
        with self._reading() as tx:
            return self._fetch_face(tx, face_id)

    def faces_with_digest(self, *, image_digest: str) -> list[FaceSample]:
        # The predicate matches the unique index's, so both databases answer from it.
        with self._reading() as tx:
            rows = tx.rows(f"{_REAL_WITH_DIGEST} ORDER BY f.{{pos}}", (image_digest,))
        return [face_of(row, self._dialect) for row in rows]

    def get_face_image(self, *, face_id: str) -> bytes | None:
        self._check_lookup(face_id, face_not_found)
        with self._reading() as tx:
            # One statement: the face's existence and its image come from the same snapshot.
            row = tx.row(
                "SELECT i.data FROM faces f LEFT JOIN face_images i ON i.face_id = f.id WHERE f.id = ?",
                (face_id,),
            )
        if row is None:
            raise face_not_found(face_id)
        return None if row[0] is None else bytes(row[0])

    def add_synthetic_faces(self, *, source_face_id: str, views: Sequence[SyntheticView]) -> list[FaceSample]:
        self._check_lookup(source_face_id, face_not_found)
        with self._writing() as tx:
            # {for_share}: a delete of the source waits for this insert (and then cascades to its views).
            if not tx.exists("SELECT 1 FROM faces WHERE id = ?{for_share}", (source_face_id,)):
                raise face_not_found(source_face_id)
            source = self._fetch_face(tx, source_face_id)
            ids = _insert_views(tx, source, views)
            self._record(tx, "add_synthetic_faces", person_id=source.person_id, face_ids=ids)
            return [self._fetch_face(tx, face_id) for face_id in ids]

    def delete_face(self, *, person_id: str, face_id: str) -> list[str]:
        self._check_lookup(person_id, person_not_found)
        with self._writing() as tx:
            if not tx.exists("SELECT 1 FROM persons WHERE id = ?", (person_id,)):
                raise person_not_found(person_id)
            if not self._storable(face_id):
                raise face_not_found(face_id, person_id=person_id)
            # The views are read first (the cascade does not report them), under the row lock that keeps
            # add_synthetic_faces from adding one in between.
            if not tx.exists(
                "SELECT 1 FROM faces WHERE id = ? AND person_id = ?{for_update}", (face_id, person_id)
            ):
                raise face_not_found(face_id, person_id=person_id)
            views = tx.column("SELECT id FROM faces WHERE source_face_id = ? ORDER BY {pos}", (face_id,))
            tx.run("DELETE FROM faces WHERE id = ?", (face_id,))
            deleted = [face_id, *views]
            self._record(tx, "delete_face", person_id=person_id, face_ids=deleted)
            return deleted

    def delete_synthetic_faces(self, *, face_ids: Sequence[str]) -> list[str]:
        ids = [face_id for face_id in dict.fromkeys(face_ids) if self._storable(face_id)]
        with self._writing() as tx:
            gone: set[str] = set()
            for start in range(0, len(ids), _IDS_PER_STATEMENT):
                chunk = ids[start : start + _IDS_PER_STATEMENT]
                gone.update(
                    tx.column(
                        f"DELETE FROM faces WHERE source_face_id IS NOT NULL "
                        f"AND id IN ({placeholders(len(chunk))}) RETURNING id",
                        chunk,
                    )
                )
            deleted = [face_id for face_id in ids if face_id in gone]
            if deleted:
                self._record(tx, "delete_synthetic_faces", face_ids=deleted)
            return deleted

    def list_faces(self, *, person_id: str) -> list[FaceSample]:
        self._check_lookup(person_id, person_not_found)
        with self._reading(snapshot=True) as tx:
            if not tx.exists("SELECT 1 FROM persons WHERE id = ?", (person_id,)):
                raise person_not_found(person_id)
            rows = tx.rows(
                f"SELECT {FACE_COLUMNS} FROM faces f WHERE f.person_id = ? ORDER BY f.created_at, f.id",
                (person_id,),
            )
        return [face_of(row, self._dialect) for row in rows]

    def iter_all_faces(self) -> Iterator[FaceSample]:
        # Keyset paging on insertion order: each batch is its own short read, so no transaction spans
        # the caller's work between yields.
        query = (
            f"SELECT f.{{pos}}, {FACE_COLUMNS} FROM faces f WHERE f.{{pos}} > ? ORDER BY f.{{pos}} LIMIT ?"
        )
        for rows in self._pages(query, _BATCH):
            yield from (face_of(row[1:], self._dialect) for row in rows)

    def _face_batches(self, batch_size: int) -> Iterator[FaceBatch]:
        query = (
            "SELECT {pos}, id, person_id, embedding, source_face_id IS NOT NULL FROM faces "
            "WHERE {pos} > ? ORDER BY {pos} LIMIT ?"
        )
        for rows in self._pages(query, batch_size):
            yield batch_of(rows)

    def face_persons(self) -> dict[str, str]:
        with self._reading() as tx:
            return {face_id: person_id for face_id, person_id in tx.rows("SELECT id, person_id FROM faces")}

    def person_names(self) -> dict[str, str]:
        with self._reading() as tx:
            return {pid: name for pid, name in tx.rows("SELECT id, name FROM persons")}

    def count_faces(self, *, synthetic: bool | None = None) -> int:
        with self._reading() as tx:
            return int(tx.value(_COUNT_FACES[synthetic]))

    # --- embedder bookkeeping -----------------------------------------------------------------------------
    def get_fingerprint(self) -> str | None:
        with self._reading() as tx:
            return fingerprint_of(tx)

    def set_fingerprint(self, *, fingerprint: str) -> None:
        with self._writing() as tx:
            _set_fingerprint(tx, fingerprint)
            self._record(tx, "set_fingerprint")

    def _replace_embeddings(self, vectors: Vectors, views: Views, fingerprint: str) -> list[str]:
        blobs = {face_id: _blob(vector) for face_id, vector in vectors.items() if self._storable(face_id)}
        with self._writing() as tx:
            if self._dialect.lock_faces is not None:
                # No insert or delete of faces by anyone else from here to COMMIT, so "every face not
                # listed" means the same set throughout.
                tx.run(self._dialect.lock_faces)
            # No ORDER BY: SQLite then reads the ids from the primary key's index, not every row's vector.
            dropped = [f for f in tx.column("SELECT id FROM faces") if f not in blobs]
            # A dropped real face takes its views with it (cascade); deleting one of those again is a no-op.
            tx.run_many("DELETE FROM faces WHERE id = ?", [(face_id,) for face_id in dropped])
            tx.run_many("UPDATE faces SET embedding = ? WHERE id = ?", [(b, f) for f, b in blobs.items()])
            for source_id in (listed for listed in views if listed in blobs):
                row = tx.row(f"SELECT {FACE_COLUMNS} FROM faces f WHERE f.id = ?", (source_id,))
                if row is not None:
                    _insert_views(tx, face_of(row, self._dialect), views[source_id])
            _set_fingerprint(tx, fingerprint)
            if tx.run("DELETE FROM corrections"):
                _bump_corrections(tx)
            self._record(tx, "replace_embeddings", face_ids=dropped)
            return dropped

    # --- corrections --------------------------------------------------------------------------------------
    def _add_correction(self, correction: NewCorrection) -> Correction:
        self._check_lookup(correction.person_id, person_not_found)
        for text in (correction.source, correction.created_by or ""):
            if not self._storable(text):
                raise ValueError("correction text cannot hold NUL in this store")
        with self._writing() as tx:
            try:
                # The unique index is the duplicate check, the foreign key the person's: both atomic.
                inserted = tx.row(
                    "INSERT INTO corrections (id, person_id, embeddings, vector_count, origin, source, "
                    "created_by, created_at) VALUES (?, ?, ?, ?, ?, ?, ?, {now}) "
                    "ON CONFLICT (person_id, origin, source) DO NOTHING RETURNING id",
                    (correction.id, correction.person_id, _blob(correction.embeddings),
                     len(correction.embeddings), correction.origin, correction.source,
                     correction.created_by),
                )  # fmt: skip
            except self._dialect.foreign_key_violation as exc:
                raise person_not_found(correction.person_id) from exc
            if inserted is None:
                kept = tx.row(
                    f"SELECT {CORRECTION_COLUMNS} FROM corrections c "
                    "WHERE c.person_id = ? AND c.origin = ? AND c.source = ?",
                    (correction.person_id, correction.origin, correction.source),
                )
                if kept is None:  # the winner was deleted in between: this one simply lost the race
                    raise CorrectionExists(f"this {correction.origin} was corrected meanwhile")
                raise correction_exists(correction_of(kept, self._dialect))
            _bump_corrections(tx)
            self._record(tx, "add_correction", person_id=correction.person_id)
            row = tx.row(f"SELECT {CORRECTION_COLUMNS} FROM corrections c WHERE c.id = ?", (correction.id,))
            assert row is not None  # inserted in this transaction
            return correction_of(row, self._dialect)

    def list_corrections(self, *, person_id: str | None = None) -> list[Correction]:
        query = f"SELECT {CORRECTION_COLUMNS} FROM corrections c"
        params: tuple[str, ...] = ()
        if person_id is not None:
            if not self._storable(person_id):
                return []
            query += " WHERE c.person_id = ?"
            params = (person_id,)
        with self._reading() as tx:
            rows = tx.rows(f"{query} ORDER BY c.created_at, c.id", params)
        return [correction_of(row, self._dialect) for row in rows]

    def delete_correction(self, *, correction_id: str) -> Correction:
        self._check_lookup(correction_id, correction_not_found)
        with self._writing() as tx:
            row = tx.row(
                f"SELECT {CORRECTION_COLUMNS} FROM corrections c WHERE c.id = ?{{for_update}}",
                (correction_id,),
            )
            if row is None:
                raise correction_not_found(correction_id)
            tx.run("DELETE FROM corrections WHERE id = ?", (correction_id,))
            _bump_corrections(tx)
            gone = correction_of(row, self._dialect)
            self._record(tx, "delete_correction", person_id=gone.person_id)
            return gone

    def corrections_version(self) -> int:
        with self._reading() as tx:
            row = tx.row("SELECT value FROM meta WHERE key = ?", (_CORRECTIONS_VERSION_KEY,))
        return 0 if row is None else int(row[0])

    # --- health -------------------------------------------------------------------------------------------
    def check_writable(self) -> None:
        # An empty write transaction: SQLite's BEGIN IMMEDIATE takes the file's write lock (busy_timeout
        # bounds the wait for another process holding it); PostgreSQL adds the lock a write needs.
        with self._writing():
            pass

    # --- schema -------------------------------------------------------------------------------------------
    def _upgrade(self, tx: Tx, version: int, *, extra: Sequence[tuple[str, ...]] = ()) -> None:
        """Take the schema from ``version`` to :data:`SCHEMA_VERSION` inside the caller's transaction.

        ``extra[v]``, if given, runs with ``MIGRATIONS[v]``: tables only one backend has.
        """
        if version > SCHEMA_VERSION:
            raise BackendUnavailable(
                f"gallery database {self._where} has schema version {version}, newer than this build "
                f"supports ({SCHEMA_VERSION}); upgrade ActiveFace or use another database",
                detail={"schema_version": version, "supported": SCHEMA_VERSION},
            )
        for step in range(version, SCHEMA_VERSION):
            for statement in (*MIGRATIONS[step], *(extra[step] if step < len(extra) else ())):
                tx.run(statement)
            tx.run("UPDATE schema_version SET version = ?", (step + 1,))
        if version < SCHEMA_VERSION:
            logger.info("gallery database %s migrated to schema %d", self._where, SCHEMA_VERSION)

    # --- internals ----------------------------------------------------------------------------------------
    def _pages(self, query: str, size: int) -> Iterator[list[tuple[Any, ...]]]:
        """``query``'s rows ``size`` at a time, keyed on its first column (``... > ? ... LIMIT ?``), each
        page read in a transaction of its own."""
        after = 0
        while True:
            with self._reading() as tx:
                rows = tx.rows(query, (after, size))
            if rows:
                yield rows
            if len(rows) < size:
                return
            after = rows[-1][0]

    def _storable(self, value: str) -> bool:
        """Whether ``value`` could be a stored id: a PostgreSQL store holds none with NUL (the driver
        cannot even send one)."""
        return self._dialect.nul_in_text or "\x00" not in value

    def _check_lookup(self, value: str, not_found: Callable[[str], ServiceError]) -> None:
        # An id no row can have simply does not exist; asking the database would be a driver error.
        if not self._storable(value):
            raise not_found(value)

    def _fetch_person(self, tx: Tx, person_id: str) -> Person:
        row = tx.row(f"SELECT {_PERSON_COLUMNS} FROM persons p WHERE p.id = ?", (person_id,))
        if row is None:
            raise person_not_found(person_id)
        return self._person(row)

    def _fetch_face(self, tx: Tx, face_id: str) -> FaceSample:
        row = tx.row(f"SELECT {FACE_COLUMNS} FROM faces f WHERE f.id = ?", (face_id,))
        if row is None:
            raise face_not_found(face_id)
        return face_of(row, self._dialect)

    def _person(self, row: Sequence[Any]) -> Person:
        pid, name, metadata, created_at, updated_at, face_count, synthetic_count = row
        return Person(
            id=pid,
            name=name,
            metadata=json.loads(metadata),
            created_at=self._dialect.timestamp(created_at),
            updated_at=self._dialect.timestamp(updated_at),
            face_count=int(face_count),
            synthetic_face_count=int(synthetic_count),
        )


def face_of(row: Sequence[Any], dialect: Dialect) -> FaceSample:
    """The sample in a row of :data:`FACE_COLUMNS`."""
    face_id, person_id, blob, yaw, pitch, roll, digest, created_at, has_image, source, dyaw, dpitch, q = row
    return FaceSample(
        id=face_id,
        person_id=person_id,
        embedding=frozen_vector(np.frombuffer(bytes(blob), dtype="<f4")),
        pose=Pose(yaw=float(yaw), pitch=float(pitch), roll=float(roll)),
        image_digest=digest,
        created_at=dialect.timestamp(created_at),
        has_image=bool(has_image),
        source_face_id=source,
        view_delta=None if source is None else (float(dyaw), float(dpitch)),
        quality=None if q is None else FaceQuality.from_json(json.loads(q)),
    )


def correction_of(row: Sequence[Any], dialect: Dialect) -> Correction:
    """The correction in a row of :data:`CORRECTION_COLUMNS`."""
    correction_id, person_id, blob, rows, origin, source, created_by, created_at = row
    embeddings = np.frombuffer(bytes(blob), dtype="<f4").astype(np.float32).reshape(int(rows), -1)
    embeddings.setflags(write=False)
    return Correction(
        id=correction_id,
        person_id=person_id,
        embeddings=embeddings,
        origin=origin,
        source=source,
        created_by=created_by,
        created_at=dialect.timestamp(created_at),
    )


def _bump_corrections(tx: Tx) -> None:
    tx.run(
        "UPDATE meta SET value = CAST(CAST(value AS integer) + 1 AS text) WHERE key = ?",
        (_CORRECTIONS_VERSION_KEY,),
    )


def fingerprint_of(tx: Tx) -> str | None:
    """The embedder fingerprint the store records, or ``None``."""
    row = tx.row("SELECT value FROM meta WHERE key = ?", (_FINGERPRINT_KEY,))
    return None if row is None else str(row[0])


def _set_fingerprint(tx: Tx, fingerprint: str) -> None:
    tx.run(
        "INSERT INTO meta (key, value) VALUES (?, ?) ON CONFLICT (key) DO UPDATE SET value = excluded.value",
        (_FINGERPRINT_KEY, fingerprint),
    )


def _insert_views(tx: Tx, source: FaceSample, views: Sequence[SyntheticView]) -> list[str]:
    check_real_source(source)
    ids = [new_id() for _ in views]
    tx.run_many(
        _INSERT_FACE,
        [
            (face_id, source.person_id, _blob(v.embedding), v.pose.yaw, v.pose.pitch, v.pose.roll,
             source.image_digest, source.id, float(v.yaw_delta), float(v.pitch_delta), None)
            for face_id, v in zip(ids, views, strict=True)
        ],
    )  # fmt: skip
    return ids


def _quality_json(quality: FaceQuality | None) -> str | None:
    return None if quality is None else json.dumps(quality.to_json())


def _blob(vector: npt.NDArray[np.float32]) -> bytes:
    return np.ascontiguousarray(vector, dtype="<f4").tobytes()
