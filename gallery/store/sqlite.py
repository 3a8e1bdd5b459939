"""The embedded default store: one SQLite file, durable on every write, safe under a threadpool.

Why these settings:

* ``journal_mode=WAL`` — readers never wait for the writer, so ``GET`` requests keep flowing while robots
  enroll; the mode is recorded in the file and checked on open.
* ``synchronous=FULL`` — every commit is fsynced before the method returns. The API acknowledges an
  enrollment only after the store call returns, so an acknowledged face survives a crash or power loss.
* ``foreign_keys=ON`` — deleting a person cascades to its faces and images in the same transaction.
  SQLite defaults it to off per connection, so every connection sets it.
* One connection per thread (``threading.local``) — a ``sqlite3.Connection`` carries transaction state, so
  sharing one between threadpool workers would interleave their transactions. Writes additionally go
  through one in-process lock and ``BEGIN IMMEDIATE``: SQLite allows one writer anyway, and taking the lock
  first means threads queue in Python instead of spinning on ``SQLITE_BUSY``; ``busy_timeout`` covers
  other processes (a CLI, a backup) holding the file.
* Embeddings are little-endian float32 BLOBs; image bytes live in their own table so that rebuilding the
  index (``iter_all_faces``) never pages megabytes of JPEG through the cache.

Driver errors that mean "the database cannot be used" (locked past the timeout, I/O error, disk full,
not a database file) become ``BackendUnavailable`` with the driver error chained.
"""

from __future__ import annotations

import json
import logging
import sqlite3
import threading
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from datetime import datetime
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from common.errors import BackendUnavailable
from gallery._checks import check_text, copy_metadata, frozen_vector
from gallery.models import FaceBatch, FaceSample, Person, Pose, SyntheticView
from gallery.store._common import (
    batch_of,
    check_batch_size,
    face_not_found,
    new_id,
    person_exists,
    person_not_found,
    utcnow,
)

__all__ = ["SCHEMA_VERSION", "SqliteStore"]

logger = logging.getLogger(__name__)

#: The schema this code writes. ``_MIGRATIONS[v]`` takes a database from version ``v`` to ``v + 1``;
#: add a tuple to migrate, never edit a released one.
SCHEMA_VERSION = 2

_MIGRATIONS: tuple[tuple[str, ...], ...] = (
    (
        "CREATE TABLE schema_version (version INTEGER NOT NULL)",
        "CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)",
        """CREATE TABLE persons (
            id TEXT PRIMARY KEY,
            name TEXT NOT NULL,
            metadata TEXT NOT NULL,
            created_at TEXT NOT NULL,
            updated_at TEXT NOT NULL
        )""",
        "CREATE INDEX persons_by_created ON persons (created_at, id)",
        """CREATE TABLE faces (
            id TEXT PRIMARY KEY,
            person_id TEXT NOT NULL REFERENCES persons (id) ON DELETE CASCADE,
            embedding BLOB NOT NULL,
            yaw REAL NOT NULL,
            pitch REAL NOT NULL,
            roll REAL NOT NULL,
            image_digest TEXT NOT NULL,
            created_at TEXT NOT NULL
        )""",
        "CREATE INDEX faces_by_person ON faces (person_id, created_at)",
        """CREATE TABLE face_images (
            face_id TEXT PRIMARY KEY REFERENCES faces (id) ON DELETE CASCADE,
            data BLOB NOT NULL
        )""",
        "INSERT INTO schema_version (version) VALUES (0)",
    ),
    # 1 -> 2: synthetic samples (pose-augmented enrollment), deleted with the real sample they were
    # rendered from by the foreign key's cascade.
    (
        "ALTER TABLE faces ADD COLUMN source_face_id TEXT REFERENCES faces (id) ON DELETE CASCADE",
        "ALTER TABLE faces ADD COLUMN view_yaw_delta REAL",
        "ALTER TABLE faces ADD COLUMN view_pitch_delta REAL",
        "CREATE INDEX faces_by_source ON faces (source_face_id)",
    ),
)

_FINGERPRINT_KEY = "embedder_fingerprint"
# Rows fetched per query by the iter_* methods: big enough to amortise the query, small enough that no
# read transaction stays open while the caller processes a batch.
_BATCH = 1000

_PERSON_COLUMNS = (
    "p.id, p.name, p.metadata, p.created_at, p.updated_at, "
    "(SELECT COUNT(*) FROM faces f WHERE f.person_id = p.id AND f.source_face_id IS NULL), "
    "(SELECT COUNT(*) FROM faces f WHERE f.person_id = p.id AND f.source_face_id IS NOT NULL)"
)
_FACE_COLUMNS = (
    "f.id, f.person_id, f.embedding, f.yaw, f.pitch, f.roll, f.image_digest, f.created_at, "
    "EXISTS (SELECT 1 FROM face_images i WHERE i.face_id = f.id), "
    "f.source_face_id, f.view_yaw_delta, f.view_pitch_delta"
)
_INSERT_SYNTHETIC = (
    "INSERT INTO faces (id, person_id, embedding, yaw, pitch, roll, image_digest, created_at, "
    "source_face_id, view_yaw_delta, view_pitch_delta) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)"
)


class SqliteStore:
    """A :class:`~gallery.store.base.GalleryStore` in one SQLite file (created, with its folder, if absent).

    Usage::

        with SqliteStore(".activeface/gallery.db") as store:      # or open_store("sqlite:///...")
            gallery = Gallery.open(store=store, embedder_fingerprint=fp)
            ...

    Parameters:

    * ``path`` — the database file. ``:memory:`` is refused: each thread would get its own empty
      database; use :class:`~gallery.store.memory.MemoryStore` instead.
    * ``busy_timeout`` — seconds to wait for another *process* holding the write lock before
      ``BackendUnavailable``.

    Connections are opened lazily, one per calling thread, and all closed by :meth:`close`.
    """

    def __init__(self, path: str | PathLike[str], *, busy_timeout: float = 5.0) -> None:
        if str(path) in ("", ":memory:") or str(path).startswith("file:"):
            raise ValueError(f"SqliteStore needs a file path, got {str(path)!r}; use MemoryStore for tests")
        self._path = Path(path)
        self._busy_timeout = busy_timeout
        self._local = threading.local()
        self._connections: list[sqlite3.Connection] = []
        self._registry_lock = threading.Lock()
        self._write_lock = threading.Lock()
        self._closed = False
        try:
            self._path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise BackendUnavailable(f"cannot create the gallery folder {self._path.parent}: {exc}") from exc
        try:
            self._migrate()
        except BaseException:
            self.close()
            raise

    @property
    def path(self) -> Path:
        return self._path

    def __enter__(self) -> SqliteStore:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"SqliteStore({str(self._path)!r})"

    def pragmas(self) -> dict[str, Any]:
        """The settings in force on this thread's connection, for health checks and tests."""
        with self._read() as conn:
            return {
                "journal_mode": conn.execute("PRAGMA journal_mode").fetchone()[0],
                "synchronous": conn.execute("PRAGMA synchronous").fetchone()[0],
                "foreign_keys": conn.execute("PRAGMA foreign_keys").fetchone()[0],
                "schema_version": conn.execute("SELECT version FROM schema_version").fetchone()[0],
            }

    # --- persons ------------------------------------------------------------------------------------------
    def create_person(
        self, *, name: str, metadata: Mapping[str, Any], person_id: str | None = None
    ) -> Person:
        check_text(name, "person name")
        meta = json.dumps(copy_metadata(metadata))
        pid = person_id if person_id is not None else new_id()
        with self._write() as conn:
            # Stamped under the write lock, so creation times follow commit order and paging by
            # created_at never finds a newly committed person behind a page already read.
            stamp = _iso(utcnow())
            # Checked inside the IMMEDIATE transaction, so no other writer can take the id in between.
            if _exists(conn, "persons", pid):
                raise person_exists(pid)
            conn.execute(
                "INSERT INTO persons (id, name, metadata, created_at, updated_at) VALUES (?, ?, ?, ?, ?)",
                (pid, name, meta, stamp, stamp),
            )
            return self._fetch_person(conn, pid)

    def get_person(self, *, person_id: str) -> Person:
        with self._read() as conn:
            return self._fetch_person(conn, person_id)

    def list_persons(self, *, offset: int = 0, limit: int = 50) -> tuple[list[Person], int]:
        # One read transaction: the page and the total come from the same snapshot.
        with self._read(snapshot=True) as conn:
            total = conn.execute("SELECT COUNT(*) FROM persons").fetchone()[0]
            rows = conn.execute(
                f"SELECT {_PERSON_COLUMNS} FROM persons p ORDER BY p.created_at, p.id LIMIT ? OFFSET ?",
                (limit, offset),
            ).fetchall()
        return [_person(row) for row in rows], int(total)

    def iter_all_persons(self) -> Iterator[Person]:
        after: tuple[str, str] = ("", "")
        while True:
            with self._read() as conn:
                rows = conn.execute(
                    f"SELECT {_PERSON_COLUMNS} FROM persons p WHERE (p.created_at, p.id) > (?, ?) "
                    "ORDER BY p.created_at, p.id LIMIT ?",
                    (*after, _BATCH),
                ).fetchall()
            yield from (_person(row) for row in rows)
            if len(rows) < _BATCH:
                return
            after = (rows[-1][3], rows[-1][0])

    def update_person(
        self, *, person_id: str, name: str | None = None, metadata: Mapping[str, Any] | None = None
    ) -> Person:
        if name is not None:
            check_text(name, "person name")
        meta = json.dumps(copy_metadata(metadata)) if metadata is not None else None
        with self._write() as conn:
            if not _exists(conn, "persons", person_id):
                raise person_not_found(person_id)
            # COALESCE keeps the stored value for a field the caller left as None.
            conn.execute(
                "UPDATE persons SET name = COALESCE(?, name), metadata = COALESCE(?, metadata), "
                "updated_at = ? WHERE id = ?",
                (name, meta, _iso(utcnow()), person_id),
            )
            return self._fetch_person(conn, person_id)

    def delete_person(self, *, person_id: str) -> list[str]:
        with self._write() as conn:
            if not _exists(conn, "persons", person_id):
                raise person_not_found(person_id)
            face_ids = [r[0] for r in conn.execute("SELECT id FROM faces WHERE person_id = ?", (person_id,))]
            # Faces and their images go by ON DELETE CASCADE, in this same transaction.
            conn.execute("DELETE FROM persons WHERE id = ?", (person_id,))
            return face_ids

    def count_persons(self) -> int:
        with self._read() as conn:
            return int(conn.execute("SELECT COUNT(*) FROM persons").fetchone()[0])

    # --- faces --------------------------------------------------------------------------------------------
    def add_face(
        self,
        *,
        person_id: str,
        embedding: npt.NDArray[np.float32],
        pose: Pose,
        image_digest: str,
        image_bytes: bytes | None = None,
    ) -> FaceSample:
        face_id = new_id()
        blob = _blob(embedding)
        with self._write() as conn:
            if not _exists(conn, "persons", person_id):
                raise person_not_found(person_id)
            conn.execute(
                "INSERT INTO faces (id, person_id, embedding, yaw, pitch, roll, image_digest, created_at) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                (face_id, person_id, blob, pose.yaw, pose.pitch, pose.roll, image_digest, _iso(utcnow())),
            )
            if image_bytes is not None:
                conn.execute(
                    "INSERT INTO face_images (face_id, data) VALUES (?, ?)", (face_id, bytes(image_bytes))
                )
            return self._fetch_face(conn, face_id)

    def get_face(self, *, face_id: str) -> FaceSample:
        with self._read() as conn:
            return self._fetch_face(conn, face_id)

    def get_face_image(self, *, face_id: str) -> bytes | None:
        with self._read(snapshot=True) as conn:
            if not _exists(conn, "faces", face_id):
                raise face_not_found(face_id)
            row = conn.execute("SELECT data FROM face_images WHERE face_id = ?", (face_id,)).fetchone()
        return None if row is None else bytes(row[0])

    def add_synthetic_faces(self, *, source_face_id: str, views: Sequence[SyntheticView]) -> list[FaceSample]:
        with self._write() as conn:
            ids = _insert_synthetic(conn, self._fetch_face(conn, source_face_id), views)
            return [self._fetch_face(conn, face_id) for face_id in ids]

    def delete_face(self, *, person_id: str, face_id: str) -> list[str]:
        with self._write() as conn:
            if not _exists(conn, "persons", person_id):
                raise person_not_found(person_id)
            # Read before deleting: the cascade removes the synthetic views without reporting them.
            views = [r[0] for r in conn.execute("SELECT id FROM faces WHERE source_face_id = ?", (face_id,))]
            deleted = conn.execute(
                "DELETE FROM faces WHERE id = ? AND person_id = ?", (face_id, person_id)
            ).rowcount
            if deleted == 0:
                raise face_not_found(face_id, person_id=person_id)
            return [face_id, *views]

    def delete_synthetic_faces(self, *, face_ids: Sequence[str]) -> list[str]:
        with self._write() as conn:
            deleted = []
            for face_id in dict.fromkeys(face_ids):
                if conn.execute(
                    "DELETE FROM faces WHERE id = ? AND source_face_id IS NOT NULL", (face_id,)
                ).rowcount:
                    deleted.append(face_id)
            return deleted

    def list_faces(self, *, person_id: str) -> list[FaceSample]:
        with self._read(snapshot=True) as conn:
            if not _exists(conn, "persons", person_id):
                raise person_not_found(person_id)
            rows = conn.execute(
                f"SELECT {_FACE_COLUMNS} FROM faces f WHERE f.person_id = ? ORDER BY f.created_at, f.id",
                (person_id,),
            ).fetchall()
        return [_face(row) for row in rows]

    def iter_all_faces(self) -> Iterator[FaceSample]:
        # Keyset paging on rowid (insertion order): each batch is its own short read, so no transaction
        # spans the caller's work between yields.
        after = 0
        while True:
            with self._read() as conn:
                rows = conn.execute(
                    f"SELECT f.rowid, {_FACE_COLUMNS} FROM faces f "
                    "WHERE f.rowid > ? ORDER BY f.rowid LIMIT ?",
                    (after, _BATCH),
                ).fetchall()
            yield from (_face(row[1:]) for row in rows)
            if len(rows) < _BATCH:
                return
            after = rows[-1][0]

    def iter_face_batches(self, *, batch_size: int = 10_000) -> Iterator[FaceBatch]:
        check_batch_size(batch_size)
        after = 0
        while True:
            with self._read() as conn:
                rows = conn.execute(
                    "SELECT rowid, id, person_id, embedding, source_face_id IS NOT NULL FROM faces "
                    "WHERE rowid > ? ORDER BY rowid LIMIT ?",
                    (after, batch_size),
                ).fetchall()
            if rows:
                yield batch_of(rows)
            if len(rows) < batch_size:
                return
            after = rows[-1][0]

    def all_face_ids(self) -> set[str]:
        with self._read() as conn:
            return {row[0] for row in conn.execute("SELECT id FROM faces")}

    def person_names(self) -> dict[str, str]:
        with self._read() as conn:
            return dict(conn.execute("SELECT id, name FROM persons").fetchall())

    def count_faces(self, *, synthetic: bool | None = None) -> int:
        where = {None: "", True: " WHERE source_face_id IS NOT NULL", False: " WHERE source_face_id IS NULL"}
        with self._read() as conn:
            return int(conn.execute("SELECT COUNT(*) FROM faces" + where[synthetic]).fetchone()[0])

    # --- embedder bookkeeping -----------------------------------------------------------------------------
    def get_fingerprint(self) -> str | None:
        with self._read() as conn:
            row = conn.execute("SELECT value FROM meta WHERE key = ?", (_FINGERPRINT_KEY,)).fetchone()
        return None if row is None else str(row[0])

    def set_fingerprint(self, *, fingerprint: str) -> None:
        with self._write() as conn:
            _set_fingerprint(conn, fingerprint)

    def replace_embeddings(
        self,
        *,
        embeddings: Mapping[str, npt.NDArray[np.float32]],
        fingerprint: str,
        synthetic: Mapping[str, Sequence[SyntheticView]] | None = None,
    ) -> list[str]:
        blobs = {face_id: _blob(vector) for face_id, vector in embeddings.items()}
        with self._write() as conn:
            existing = [r[0] for r in conn.execute("SELECT id FROM faces")]
            dropped = [face_id for face_id in existing if face_id not in blobs]
            conn.executemany("DELETE FROM faces WHERE id = ?", ((face_id,) for face_id in dropped))
            conn.executemany(
                "UPDATE faces SET embedding = ? WHERE id = ?", ((b, face_id) for face_id, b in blobs.items())
            )
            for source_id, views in (synthetic or {}).items():
                if source_id in blobs and _exists(conn, "faces", source_id):
                    _insert_synthetic(conn, self._fetch_face(conn, source_id), views)
            _set_fingerprint(conn, fingerprint)
            return dropped

    # --- lifecycle ----------------------------------------------------------------------------------------
    def close(self) -> None:
        with self._registry_lock:
            self._closed = True
            connections, self._connections = self._connections, []
        for conn in connections:
            try:
                conn.close()
            except sqlite3.Error:  # closing must not fail shutdown; the data is already committed
                logger.warning("closing a gallery database connection failed", exc_info=True)

    # --- internals ----------------------------------------------------------------------------------------
    def _connection(self) -> sqlite3.Connection:
        conn: sqlite3.Connection | None = getattr(self._local, "conn", None)
        with self._registry_lock:
            if self._closed:
                raise RuntimeError(f"{self!r} is closed")
            if conn is not None:
                return conn
            with _translated(self._path):
                # isolation_level=None: no implicit BEGIN; transactions are exactly the ones opened below.
                # check_same_thread=False only so close() may close every thread's connection.
                conn = sqlite3.connect(
                    self._path, timeout=self._busy_timeout, isolation_level=None, check_same_thread=False
                )
                try:
                    conn.execute("PRAGMA foreign_keys = ON")
                    conn.execute("PRAGMA synchronous = FULL")
                    conn.execute(f"PRAGMA busy_timeout = {int(self._busy_timeout * 1000)}")
                    mode = conn.execute("PRAGMA journal_mode = WAL").fetchone()[0]
                except BaseException:
                    conn.close()
                    raise
            if str(mode).lower() != "wal":
                # Some filesystems (network mounts) cannot do WAL; still durable, but readers block writers.
                logger.warning("gallery database %s runs in journal_mode=%s, not WAL", self._path, mode)
            self._connections.append(conn)
            self._local.conn = conn
            return conn

    @contextmanager
    def _read(self, *, snapshot: bool = False) -> Iterator[sqlite3.Connection]:
        """A connection for reads; ``snapshot`` wraps them in one transaction for a consistent view."""
        conn = self._connection()
        with _translated(self._path):
            if not snapshot:
                yield conn
                return
            conn.execute("BEGIN")
            try:
                yield conn
            finally:
                conn.execute("COMMIT")

    @contextmanager
    def _write(self) -> Iterator[sqlite3.Connection]:
        """One write transaction: committed (and fsynced) on success, rolled back on any exception."""
        conn = self._connection()
        with self._write_lock, _translated(self._path):
            conn.execute("BEGIN IMMEDIATE")
            try:
                yield conn
                conn.execute("COMMIT")
            except BaseException:
                # COMMIT itself can fail (disk full); either way nothing of this transaction may persist.
                if conn.in_transaction:
                    try:
                        conn.execute("ROLLBACK")
                    except sqlite3.Error:
                        logger.exception("rollback of a gallery transaction failed")
                raise

    def _migrate(self) -> None:
        with self._write() as conn:
            has_table = conn.execute(
                "SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = 'schema_version'"
            ).fetchone()
            version = conn.execute("SELECT version FROM schema_version").fetchone()[0] if has_table else 0
            if version > SCHEMA_VERSION:
                raise BackendUnavailable(
                    f"gallery database {self._path} has schema version {version}, newer than this build "
                    f"supports ({SCHEMA_VERSION}); upgrade ActiveFace or use another database",
                    detail={"schema_version": version, "supported": SCHEMA_VERSION},
                )
            for step in range(version, SCHEMA_VERSION):
                for statement in _MIGRATIONS[step]:
                    conn.execute(statement)
                conn.execute("UPDATE schema_version SET version = ?", (step + 1,))
            if version < SCHEMA_VERSION:
                logger.info("gallery database %s migrated to schema %d", self._path, SCHEMA_VERSION)

    def _fetch_person(self, conn: sqlite3.Connection, person_id: str) -> Person:
        row = conn.execute(f"SELECT {_PERSON_COLUMNS} FROM persons p WHERE p.id = ?", (person_id,)).fetchone()
        if row is None:
            raise person_not_found(person_id)
        return _person(row)

    def _fetch_face(self, conn: sqlite3.Connection, face_id: str) -> FaceSample:
        row = conn.execute(f"SELECT {_FACE_COLUMNS} FROM faces f WHERE f.id = ?", (face_id,)).fetchone()
        if row is None:
            raise face_not_found(face_id)
        return _face(row)


@contextmanager
def _translated(path: Path) -> Iterator[None]:
    """Turn "the database cannot be used" driver errors into BackendUnavailable; let bugs through."""
    try:
        yield
    except sqlite3.OperationalError as exc:
        raise BackendUnavailable(f"gallery database {path} is unavailable: {exc}") from exc
    except sqlite3.DatabaseError as exc:
        # The bare DatabaseError is what SQLite raises for a corrupt or non-database file. Its subclasses
        # (IntegrityError, ProgrammingError, ...) mean this module has a bug and must stay visible.
        if type(exc) is not sqlite3.DatabaseError:
            raise
        raise BackendUnavailable(f"gallery database {path} is unreadable: {exc}") from exc


def _exists(conn: sqlite3.Connection, table: str, row_id: str) -> bool:
    # table is always one of our literal names, never caller input.
    return conn.execute(f"SELECT 1 FROM {table} WHERE id = ?", (row_id,)).fetchone() is not None


def _insert_synthetic(
    conn: sqlite3.Connection, source: FaceSample, views: Sequence[SyntheticView]
) -> list[str]:
    if source.synthetic:
        raise ValueError(f"face {source.id} is synthetic; views are rendered from real samples only")
    ids = [new_id() for _ in views]
    stamp = _iso(utcnow())
    conn.executemany(
        _INSERT_SYNTHETIC,
        (
            (face_id, source.person_id, _blob(v.embedding), v.pose.yaw, v.pose.pitch, v.pose.roll,
             source.image_digest, stamp, source.id, float(v.yaw_delta), float(v.pitch_delta))
            for face_id, v in zip(ids, views, strict=True)
        ),
    )  # fmt: skip
    return ids


def _set_fingerprint(conn: sqlite3.Connection, fingerprint: str) -> None:
    conn.execute(
        "INSERT INTO meta (key, value) VALUES (?, ?) ON CONFLICT (key) DO UPDATE SET value = excluded.value",
        (_FINGERPRINT_KEY, fingerprint),
    )


def _iso(moment: datetime) -> str:
    # Fixed width (always microseconds, always +00:00), so text order is time order in ORDER BY.
    return moment.isoformat(timespec="microseconds")


def _blob(vector: npt.NDArray[np.float32]) -> bytes:
    return np.ascontiguousarray(vector, dtype="<f4").tobytes()


def _person(row: tuple[Any, ...]) -> Person:
    pid, name, metadata, created_at, updated_at, face_count, synthetic_count = row
    return Person(
        id=pid,
        name=name,
        metadata=json.loads(metadata),
        created_at=datetime.fromisoformat(created_at),
        updated_at=datetime.fromisoformat(updated_at),
        face_count=int(face_count),
        synthetic_face_count=int(synthetic_count),
    )


def _face(row: tuple[Any, ...]) -> FaceSample:
    face_id, person_id, blob, yaw, pitch, roll, digest, created_at, has_image, source, dyaw, dpitch = row
    return FaceSample(
        id=face_id,
        person_id=person_id,
        embedding=frozen_vector(np.frombuffer(blob, dtype="<f4")),
        pose=Pose(yaw=float(yaw), pitch=float(pitch), roll=float(roll)),
        image_digest=digest,
        created_at=datetime.fromisoformat(created_at),
        has_image=bool(has_image),
        source_face_id=source,
        view_delta=None if source is None else (float(dyaw), float(dpitch)),
    )
