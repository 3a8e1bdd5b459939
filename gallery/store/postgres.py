"""The scale-out store: PostgreSQL as the one source of truth for every replica, with a change feed.

Why it is built this way:

* **Durable before returning.** Every write is one transaction, committed with ``synchronous_commit = on``
  (set on every connection, whatever the server or role default), so an acknowledged enrollment survives a
  crash of the database server.
* **A change sequence, written with each change.** Every write also inserts a row into ``changes``
  (``seq bigserial``, ``kind``, ``person_id``, ``face_ids``) and calls ``pg_notify('activeface_gallery',
  '<seq>')`` in the *same* transaction, so a change and its announcement commit or vanish together.
  Replicas follow the sequence (:mod:`gallery.sync`) to keep their in-memory index current.
* **Sequence order is commit order.** A follower reads ``seq > last_seen``; if seq 6 could commit before
  seq 5, a follower reading between the two commits would skip 5 forever. So each write takes
  ``LOCK TABLE changes IN EXCLUSIVE MODE`` as its last step before drawing the seq: writers queue for a
  few milliseconds at commit (gallery writes are rare; ``NOTIFY`` serialises committing notifiers anyway),
  and a commit is visible before its lock is released, so readers never see a later seq without every
  earlier one. ``EXCLUSIVE`` still lets readers (``SELECT``) through.
* **One database clock.** Timestamps come from ``clock_timestamp()`` on the server, not from each
  replica's clock, so ``created_at`` ordering means the same thing whichever replica wrote.
* **A small connection pool.** ``psycopg_pool`` is not a dependency; :class:`_Pool` keeps up to
  ``pool_size`` connections, hands each to one thread at a time (a connection carries transaction state),
  and bounds how many connections every replica opens. A pooled connection found dead when its
  transaction begins (the server restarted) is replaced once, transparently; nothing else is retried.
* **Errors.** Unknown ids raise ``IdentityNotFound`` / ``FaceNotFound``, a taken id ``IdentityExists``.
  A server that cannot be reached, is shutting down, times out or is read-only raises
  ``BackendUnavailable`` (the API answers 503 with Retry-After) whose message names host and database
  only, never the password; the driver error is chained. A connection lost *during* ``COMMIT`` also raises
  ``BackendUnavailable``: the write may or may not have landed, exactly as with any database.

The URL is a libpq URL; ``?schema=NAME`` (not a libpq parameter, removed before connecting) puts every
table in that schema, created if missing. Tables are created by versioned, idempotent migrations under an
advisory lock, so replicas starting together do not race.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import threading
import time
import urllib.parse
import zlib
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
import psycopg
from psycopg import pq, sql
from psycopg.conninfo import conninfo_to_dict, make_conninfo
from psycopg.rows import TupleRow

from common.errors import BackendUnavailable, ServiceError, Unprocessable
from gallery._checks import check_text, copy_metadata, frozen_vector
from gallery.models import FaceBatch, FaceSample, Person, Pose, SyntheticView
from gallery.store._common import (
    batch_of,
    check_batch_size,
    face_not_found,
    new_id,
    person_exists,
    person_not_found,
)

__all__ = [
    "CHANNEL",
    "SCHEMA_VERSION",
    "Change",
    "ChangeBatch",
    "ChangeFeed",
    "ChangeKind",
    "PostgresStore",
]

logger = logging.getLogger(__name__)

Connection = psycopg.Connection[TupleRow]

#: The ``LISTEN``/``NOTIFY`` channel every write announces its change seq on.
CHANNEL = "activeface_gallery"

#: The schema this code writes. ``_MIGRATIONS[v]`` takes a database from version ``v`` to ``v + 1``;
#: add a tuple to migrate, never edit a released one.
SCHEMA_VERSION = 2

ChangeKind = Literal[
    "create_person", "update_person", "delete_person", "add_face", "delete_face",
    "set_fingerprint", "replace_embeddings", "add_synthetic_faces", "delete_synthetic_faces",
]  # fmt: skip

_MIGRATIONS: tuple[tuple[str, ...], ...] = (
    (
        "CREATE TABLE schema_version (version integer NOT NULL)",
        "CREATE TABLE meta (key text PRIMARY KEY, value text NOT NULL)",
        # metadata is json, not jsonb: json keeps exactly the text written and accepts "\u0000",
        # which jsonb refuses; the store never queries inside it.
        """CREATE TABLE persons (
            id text PRIMARY KEY,
            name text NOT NULL,
            metadata json NOT NULL,
            created_at timestamptz NOT NULL,
            updated_at timestamptz NOT NULL
        )""",
        "CREATE INDEX persons_by_created ON persons (created_at, id)",
        # pos: insertion order, the keyset that iter_all_faces pages on.
        """CREATE TABLE faces (
            id text PRIMARY KEY,
            pos bigint GENERATED ALWAYS AS IDENTITY UNIQUE,
            person_id text NOT NULL REFERENCES persons (id) ON DELETE CASCADE,
            embedding bytea NOT NULL,
            yaw double precision NOT NULL,
            pitch double precision NOT NULL,
            roll double precision NOT NULL,
            image_digest text NOT NULL,
            created_at timestamptz NOT NULL
        )""",
        "CREATE INDEX faces_by_person ON faces (person_id, created_at)",
        # Images in their own table, so rebuilding an index never reads megabytes of JPEG.
        """CREATE TABLE face_images (
            face_id text PRIMARY KEY REFERENCES faces (id) ON DELETE CASCADE,
            data bytea NOT NULL
        )""",
        """CREATE TABLE changes (
            seq bigserial PRIMARY KEY,
            kind text NOT NULL,
            person_id text,
            face_ids text[] NOT NULL DEFAULT '{}',
            at timestamptz NOT NULL DEFAULT clock_timestamp()
        )""",
        "INSERT INTO schema_version (version) VALUES (0)",
    ),
    # 1 -> 2: synthetic samples (pose-augmented enrollment), deleted with the real sample they were
    # rendered from by the foreign key's cascade.
    (
        "ALTER TABLE faces ADD COLUMN source_face_id text REFERENCES faces (id) ON DELETE CASCADE",
        "ALTER TABLE faces ADD COLUMN view_yaw_delta double precision",
        "ALTER TABLE faces ADD COLUMN view_pitch_delta double precision",
        "CREATE INDEX faces_by_source ON faces (source_face_id)",
    ),
)

_FINGERPRINT_KEY = "embedder_fingerprint"
# Rows per query of the iter_* methods: big enough to amortise the round trip, small enough that no
# transaction stays open while the caller works on a batch.
_BATCH = 1000

# Defaults for connection parameters the URL does not set. tcp_user_timeout and keepalives make a dead
# network (not just a dead server) fail within seconds instead of the kernel's many minutes.
_CONNECT_DEFAULTS: dict[str, str] = {
    "application_name": "activeface",
    "keepalives": "1",
    "keepalives_idle": "30",
    "keepalives_interval": "10",
    "keepalives_count": "3",
    "tcp_user_timeout": "10000",
}

_PERSON_COLUMNS = (
    "p.id, p.name, p.metadata, p.created_at, p.updated_at, "
    "(SELECT count(*) FROM faces f WHERE f.person_id = p.id AND f.source_face_id IS NULL), "
    "(SELECT count(*) FROM faces f WHERE f.person_id = p.id AND f.source_face_id IS NOT NULL)"
)
_FACE_COLUMNS = (
    "f.id, f.person_id, f.embedding, f.yaw, f.pitch, f.roll, f.image_digest, f.created_at, "
    "EXISTS (SELECT 1 FROM face_images i WHERE i.face_id = f.id), "
    "f.source_face_id, f.view_yaw_delta, f.view_pitch_delta"
)
_INSERT_SYNTHETIC = (
    "INSERT INTO faces (id, person_id, embedding, yaw, pitch, roll, image_digest, created_at, "
    "source_face_id, view_yaw_delta, view_pitch_delta) "
    "VALUES (%s, %s, %s, %s, %s, %s, %s, clock_timestamp(), %s, %s, %s)"
)

_BEGIN_WRITE = "BEGIN"
_BEGIN_READ = "BEGIN READ ONLY"
# Several statements that must agree (a page and its total; a change batch and the rows it names).
_BEGIN_SNAPSHOT = "BEGIN ISOLATION LEVEL REPEATABLE READ READ ONLY"

# Driver errors that mean "the database cannot be used right now" rather than "this module has a bug".
# OperationalError covers lost connections, shutdowns, timeouts (QueryCanceled), disk full, too many
# connections; a read-only server (a standby after failover) refuses writes with an InternalError.
_UNAVAILABLE: tuple[type[Exception], ...] = (psycopg.OperationalError, psycopg.errors.ReadOnlySqlTransaction)


@dataclass(frozen=True, slots=True)
class Change:
    """One row of the change sequence: what a committed write touched (not the new values)."""

    seq: int
    kind: str
    person_id: str | None
    face_ids: tuple[str, ...]
    at: datetime


@dataclass(frozen=True, slots=True)
class ChangeBatch:
    """Changes after some seq, and the *current* state of everything they touched, from one snapshot.

    ``faces`` maps every touched face id to its sample, or ``None`` if it no longer exists; ``names`` maps
    every touched person id to its name, or ``None``. Because the state is read in the same snapshot as the
    changes, applying it is idempotent and order-free: a face added then deleted within the batch is simply
    absent. ``head`` is the highest seq in the table (lower than the follower's position means the database
    was recreated); ``fingerprint`` the embedder fingerprint the store records.
    """

    changes: tuple[Change, ...]
    faces: Mapping[str, FaceSample | None]
    names: Mapping[str, str | None]
    head: int
    fingerprint: str | None

    @property
    def last_seq(self) -> int | None:
        return self.changes[-1].seq if self.changes else None


class PostgresStore:
    """A :class:`~gallery.store.base.GalleryStore` in PostgreSQL, shared by every replica.

    Usage::

        store = PostgresStore("postgresql://activeface@db:5432/activeface?schema=gallery")
        # or open_store(settings.gallery_url)
        gallery = Gallery.open(store=store, embedder_fingerprint=fp)
        sync = GallerySync(gallery=gallery, store=store)   # follow the other replicas' writes
        sync.start()

    Parameters:

    * ``url`` — a libpq URL (``postgresql://user:password@host:port/dbname?sslmode=...``); ``?schema=``
      selects the schema for the tables (default: the server's ``search_path``, normally ``public``).
    * ``schema`` — the same as ``?schema=``, as a keyword (wins over the URL).
    * ``pool_size`` — most connections open at once; a caller waits up to ``pool_timeout`` seconds for a free
      one, then gets ``BackendUnavailable``.
    * ``connect_timeout`` — seconds to establish a connection (libpq rounds up to at least 2).
    * ``statement_timeout`` — seconds any one statement may run before the server cancels it
      (``BackendUnavailable``), so a stuck database cannot hold request threads forever.
    * ``client_timeout`` — seconds a whole transaction may take, measured by this process (default
      ``statement_timeout`` + 0.5 s); past it the connection's socket is shut down and the caller gets
      ``BackendUnavailable`` — the one limit that holds when the server has stopped answering altogether.

    The constructor connects and migrates the schema; it raises ``BackendUnavailable`` if the server is
    unreachable. :meth:`close` closes every connection. ``repr`` shows host, port, database and schema only.
    """

    def __init__(
        self,
        url: str,
        *,
        schema: str | None = None,
        pool_size: int = 10,
        pool_timeout: float = 5.0,
        connect_timeout: float = 5.0,
        statement_timeout: float = 30.0,
        client_timeout: float | None = None,
    ) -> None:
        if pool_size < 1:
            raise ValueError(f"pool_size must be >= 1, got {pool_size}")
        params, url_schema = _parse_url(url)
        self._schema = schema if schema is not None else url_schema
        if self._schema is not None and not self._schema:
            raise ValueError("schema must not be empty")
        params.setdefault("connect_timeout", str(max(2, round(connect_timeout))))
        for key, value in _CONNECT_DEFAULTS.items():
            params.setdefault(key, value)
        # What repr and error messages may show; the password never leaves _conninfo.
        self._where = _describe(params, self._schema)
        self._password = str(params.get("password") or "")
        self._conninfo = make_conninfo("", **params)
        self._statement_timeout_ms = max(1, round(statement_timeout * 1000))
        # Just past the server's own limit, so a merely slow statement is cancelled cleanly by the server
        # first and only a server that stopped answering meets the client's deadline.
        self._client_timeout_s = client_timeout if client_timeout is not None else statement_timeout + 0.5
        self._pool = _Pool(self._connect, size=pool_size, timeout=pool_timeout, owner=self._where)
        try:
            self._lock_key = self._migrate()
        except BaseException:
            self.close()
            raise

    def __enter__(self) -> PostgresStore:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"PostgresStore({self._where})"

    @property
    def schema(self) -> str | None:
        """The schema named in the URL or constructor; ``None`` means the server's default."""
        return self._schema

    def server_settings(self) -> dict[str, Any]:
        """The settings in force on a pooled connection, for health checks and tests."""
        with self._transaction(_BEGIN_READ) as conn:
            row = _one(
                conn,
                "SELECT current_setting('synchronous_commit'), current_setting('TimeZone'), "
                "current_schema(), (SELECT version FROM schema_version)",
            )
        return {"synchronous_commit": row[0], "timezone": row[1], "schema": row[2], "schema_version": row[3]}

    # --- persons ------------------------------------------------------------------------------------------
    def create_person(
        self, *, name: str, metadata: Mapping[str, Any], person_id: str | None = None
    ) -> Person:
        check_text(name, "person name")
        meta = json.dumps(copy_metadata(metadata))
        pid = person_id if person_id is not None else new_id()
        if "\x00" in pid:
            raise Unprocessable("person id must not contain NUL characters")
        with self._transaction(_BEGIN_WRITE) as conn:
            # ON CONFLICT DO NOTHING waits for a concurrent insert of the same id, then reports the clash.
            row = conn.execute(
                "INSERT INTO persons (id, name, metadata, created_at, updated_at) "
                "SELECT %s, %s, %s::json, t.ts, t.ts FROM (SELECT clock_timestamp() AS ts) t "
                "ON CONFLICT (id) DO NOTHING RETURNING id",
                (pid, name, meta),
            ).fetchone()
            if row is None:
                raise person_exists(pid)
            self._record(conn, "create_person", person_id=pid)
            return _fetch_person(conn, pid)

    def get_person(self, *, person_id: str) -> Person:
        with self._transaction(_BEGIN_READ) as conn:
            return _fetch_person(conn, person_id)

    def list_persons(self, *, offset: int = 0, limit: int = 50) -> tuple[list[Person], int]:
        with self._transaction(_BEGIN_SNAPSHOT) as conn:
            total = _one(conn, "SELECT count(*) FROM persons")[0]
            rows = conn.execute(
                f"SELECT {_PERSON_COLUMNS} FROM persons p ORDER BY p.created_at, p.id LIMIT %s OFFSET %s",
                (limit, offset),
            ).fetchall()
        return [_person(row) for row in rows], int(total)

    def iter_all_persons(self) -> Iterator[Person]:
        after: tuple[datetime, str] | None = None
        while True:
            with self._transaction(_BEGIN_READ) as conn:
                if after is None:
                    rows = conn.execute(
                        f"SELECT {_PERSON_COLUMNS} FROM persons p ORDER BY p.created_at, p.id LIMIT %s",
                        (_BATCH,),
                    ).fetchall()
                else:
                    rows = conn.execute(
                        f"SELECT {_PERSON_COLUMNS} FROM persons p WHERE (p.created_at, p.id) > (%s, %s) "
                        "ORDER BY p.created_at, p.id LIMIT %s",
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
        _check_lookup_id(person_id, person_not_found)
        with self._transaction(_BEGIN_WRITE) as conn:
            # COALESCE keeps the stored value for a field the caller left as None.
            row = conn.execute(
                "UPDATE persons SET name = COALESCE(%s::text, name), "
                "metadata = COALESCE(%s::json, metadata), updated_at = clock_timestamp() "
                "WHERE id = %s RETURNING id",
                (name, meta, person_id),
            ).fetchone()
            if row is None:
                raise person_not_found(person_id)
            self._record(conn, "update_person", person_id=person_id)
            return _fetch_person(conn, person_id)

    def delete_person(self, *, person_id: str) -> list[str]:
        _check_lookup_id(person_id, person_not_found)
        with self._transaction(_BEGIN_WRITE) as conn:
            # Lock the person first: an add_face racing this delete holds a key-share lock on the row (its
            # foreign key check), so it either committed before this lock (and is listed below) or waits
            # and then fails with IdentityNotFound. Without the lock, the cascade could delete a face that
            # is missing from the returned ids, leaving it searchable in every replica's index.
            if (
                conn.execute("SELECT 1 FROM persons WHERE id = %s FOR UPDATE", (person_id,)).fetchone()
                is None
            ):
                raise person_not_found(person_id)
            face_ids = [
                r[0]
                for r in conn.execute("SELECT id FROM faces WHERE person_id = %s ORDER BY pos", (person_id,))
            ]
            # Faces and their images go by ON DELETE CASCADE, in this same transaction.
            conn.execute("DELETE FROM persons WHERE id = %s", (person_id,))
            self._record(conn, "delete_person", person_id=person_id, face_ids=face_ids)
            return face_ids

    def count_persons(self) -> int:
        with self._transaction(_BEGIN_READ) as conn:
            return int(_one(conn, "SELECT count(*) FROM persons")[0])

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
        _check_lookup_id(person_id, person_not_found)
        face_id = new_id()
        blob = _blob(embedding)
        with self._transaction(_BEGIN_WRITE) as conn:
            try:
                # The foreign key check is the existence check, atomic with the insert.
                conn.execute(
                    "INSERT INTO faces (id, person_id, embedding, yaw, pitch, roll, image_digest, "
                    "created_at) VALUES (%s, %s, %s, %s, %s, %s, %s, clock_timestamp())",
                    (face_id, person_id, blob, pose.yaw, pose.pitch, pose.roll, image_digest),
                )
            except psycopg.errors.ForeignKeyViolation as exc:
                raise person_not_found(person_id) from exc
            if image_bytes is not None:
                conn.execute(
                    "INSERT INTO face_images (face_id, data) VALUES (%s, %s)", (face_id, bytes(image_bytes))
                )
            self._record(conn, "add_face", person_id=person_id, face_ids=[face_id])
            return _fetch_face(conn, face_id)

    def get_face(self, *, face_id: str) -> FaceSample:
        _check_lookup_id(face_id, face_not_found)
        with self._transaction(_BEGIN_READ) as conn:
            return _fetch_face(conn, face_id)

    def get_face_image(self, *, face_id: str) -> bytes | None:
        _check_lookup_id(face_id, face_not_found)
        with self._transaction(_BEGIN_READ) as conn:
            # One statement: the face's existence and its image come from the same snapshot.
            row = conn.execute(
                "SELECT i.data FROM faces f LEFT JOIN face_images i ON i.face_id = f.id WHERE f.id = %s",
                (face_id,),
            ).fetchone()
        if row is None:
            raise face_not_found(face_id)
        return None if row[0] is None else bytes(row[0])

    def add_synthetic_faces(self, *, source_face_id: str, views: Sequence[SyntheticView]) -> list[FaceSample]:
        _check_lookup_id(source_face_id, face_not_found)
        with self._transaction(_BEGIN_WRITE) as conn:
            # FOR SHARE: a delete of the source waits for this insert (and then cascades to its views).
            if (
                conn.execute("SELECT 1 FROM faces WHERE id = %s FOR SHARE", (source_face_id,)).fetchone()
                is None
            ):
                raise face_not_found(source_face_id)
            source = _fetch_face(conn, source_face_id)
            ids = _insert_synthetic(conn, source, views)
            self._record(conn, "add_synthetic_faces", person_id=source.person_id, face_ids=ids)
            return [_fetch_face(conn, face_id) for face_id in ids]

    def delete_face(self, *, person_id: str, face_id: str) -> list[str]:
        _check_lookup_id(person_id, person_not_found)
        with self._transaction(_BEGIN_WRITE) as conn:
            if conn.execute("SELECT 1 FROM persons WHERE id = %s", (person_id,)).fetchone() is None:
                raise person_not_found(person_id)
            if "\x00" in face_id:
                raise face_not_found(face_id, person_id=person_id)
            # RETURNING does not list the rows the cascade removes, so the views are read first (under
            # the row lock the DELETE takes, no view can be added in between: see add_synthetic_faces).
            if (
                conn.execute(
                    "SELECT 1 FROM faces WHERE id = %s AND person_id = %s FOR UPDATE", (face_id, person_id)
                ).fetchone()
                is None
            ):
                raise face_not_found(face_id, person_id=person_id)
            views = [
                r[0]
                for r in conn.execute(
                    "SELECT id FROM faces WHERE source_face_id = %s ORDER BY pos", (face_id,)
                )
            ]
            conn.execute("DELETE FROM faces WHERE id = %s", (face_id,))
            deleted = [face_id, *views]
            self._record(conn, "delete_face", person_id=person_id, face_ids=deleted)
            return deleted

    def delete_synthetic_faces(self, *, face_ids: Sequence[str]) -> list[str]:
        ids = [face_id for face_id in dict.fromkeys(face_ids) if "\x00" not in face_id]
        with self._transaction(_BEGIN_WRITE) as conn:
            deleted = [
                r[0]
                for r in conn.execute(
                    "WITH gone AS (DELETE FROM faces "
                    "WHERE id = ANY(%s::text[]) AND source_face_id IS NOT NULL RETURNING id, pos) "
                    "SELECT id FROM gone ORDER BY pos",
                    (ids,),
                )
            ]
            if deleted:
                self._record(conn, "delete_synthetic_faces", face_ids=deleted)
            return deleted

    def list_faces(self, *, person_id: str) -> list[FaceSample]:
        _check_lookup_id(person_id, person_not_found)
        with self._transaction(_BEGIN_SNAPSHOT) as conn:
            if conn.execute("SELECT 1 FROM persons WHERE id = %s", (person_id,)).fetchone() is None:
                raise person_not_found(person_id)
            rows = conn.execute(
                f"SELECT {_FACE_COLUMNS} FROM faces f WHERE f.person_id = %s ORDER BY f.created_at, f.id",
                (person_id,),
            ).fetchall()
        return [_face(row) for row in rows]

    def iter_all_faces(self) -> Iterator[FaceSample]:
        # Keyset paging on pos (insertion order): each batch is its own short read, so no transaction
        # spans the caller's work between yields.
        after = 0
        while True:
            with self._transaction(_BEGIN_READ) as conn:
                rows = conn.execute(
                    f"SELECT f.pos, {_FACE_COLUMNS} FROM faces f WHERE f.pos > %s ORDER BY f.pos LIMIT %s",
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
            with self._transaction(_BEGIN_READ) as conn:
                rows = conn.execute(
                    "SELECT pos, id, person_id, embedding, source_face_id IS NOT NULL FROM faces "
                    "WHERE pos > %s ORDER BY pos LIMIT %s",
                    (after, batch_size),
                ).fetchall()
            if rows:
                yield batch_of(rows)
            if len(rows) < batch_size:
                return
            after = rows[-1][0]

    def all_face_ids(self) -> set[str]:
        with self._transaction(_BEGIN_READ) as conn:
            return {row[0] for row in conn.execute("SELECT id FROM faces")}

    def person_names(self) -> dict[str, str]:
        with self._transaction(_BEGIN_READ) as conn:
            return {row[0]: row[1] for row in conn.execute("SELECT id, name FROM persons")}

    def count_faces(self, *, synthetic: bool | None = None) -> int:
        where = {None: "", True: " WHERE source_face_id IS NOT NULL", False: " WHERE source_face_id IS NULL"}
        with self._transaction(_BEGIN_READ) as conn:
            return int(_one(conn, "SELECT count(*) FROM faces" + where[synthetic])[0])

    # --- embedder bookkeeping -----------------------------------------------------------------------------
    def get_fingerprint(self) -> str | None:
        with self._transaction(_BEGIN_READ) as conn:
            return _fingerprint(conn)

    def set_fingerprint(self, *, fingerprint: str) -> None:
        with self._transaction(_BEGIN_WRITE) as conn:
            _set_fingerprint(conn, fingerprint)
            self._record(conn, "set_fingerprint")

    def replace_embeddings(
        self,
        *,
        embeddings: Mapping[str, npt.NDArray[np.float32]],
        fingerprint: str,
        synthetic: Mapping[str, Sequence[SyntheticView]] | None = None,
    ) -> list[str]:
        # Convert before the transaction, so a bad vector leaves the store untouched.
        ids = [face_id for face_id in embeddings if "\x00" not in face_id]
        blobs = [_blob(embeddings[face_id]) for face_id in ids]
        listed = set(ids)
        with self._transaction(_BEGIN_WRITE) as conn:
            # SHARE ROW EXCLUSIVE blocks concurrent inserts and deletes of faces for this transaction, so
            # "every face not listed" means the same set from the DELETE to the COMMIT.
            conn.execute("LOCK TABLE faces IN SHARE ROW EXCLUSIVE MODE")
            dropped = [
                r[0]
                for r in conn.execute(
                    "WITH gone AS (DELETE FROM faces WHERE NOT (id = ANY(%s::text[])) RETURNING id, pos) "
                    "SELECT id FROM gone ORDER BY pos",
                    (ids,),
                )
            ]
            if ids:
                conn.execute(
                    "UPDATE faces SET embedding = v.embedding "
                    "FROM unnest(%s::text[], %s::bytea[]) AS v (id, embedding) WHERE faces.id = v.id",
                    (ids, blobs),
                )
            for source_id, views in (synthetic or {}).items():
                if source_id in listed:
                    row = conn.execute(f"SELECT {_FACE_COLUMNS} FROM faces f WHERE f.id = %s", (source_id,))
                    found = row.fetchone()
                    if found is not None:
                        _insert_synthetic(conn, _face(found), views)
            _set_fingerprint(conn, fingerprint)
            self._record(conn, "replace_embeddings", face_ids=dropped)
            return dropped

    # --- change feed --------------------------------------------------------------------------------------
    def last_change_seq(self) -> int:
        """The highest committed change seq (0 for a new store).

        Read it *before* loading an index from this store, then follow from it: every change after the
        load is then seen, and re-seeing one already loaded is harmless (see :class:`ChangeBatch`).
        """
        with self._transaction(_BEGIN_READ) as conn:
            return int(_one(conn, "SELECT COALESCE(max(seq), 0) FROM changes")[0])

    def open_change_feed(self) -> ChangeFeed:
        """A dedicated connection (not from the pool) already ``LISTEN``-ing on :data:`CHANNEL`.

        ``LISTEN`` is issued before this returns, so a caller that then reads the changes after its last
        seen seq misses nothing: a change committed in between is both notified and read.
        """
        self._pool.check_open()
        conn = self._connect()
        try:
            with self._translated():
                conn.execute(sql.SQL("LISTEN {}").format(sql.Identifier(CHANNEL)))
        except BaseException:
            conn.close()
            raise
        return ChangeFeed(conn, store=self)

    # --- lifecycle ----------------------------------------------------------------------------------------
    def close(self) -> None:
        self._pool.close()

    # --- internals ----------------------------------------------------------------------------------------
    def _connect(self) -> Connection:
        """A new connection with this store's session settings; ``BackendUnavailable`` if unreachable."""
        try:
            conn = psycopg.connect(self._conninfo, autocommit=True)
        except psycopg.OperationalError as exc:
            raise self._unavailable(exc) from exc
        try:
            with self._translated():
                # Autocommit: transactions are exactly the BEGIN ... COMMIT blocks of _transaction.
                # synchronous_commit is forced on: a role or database default of "off" would make an
                # acknowledged write losable. UTC: returned datetimes are UTC whatever the server zone.
                conn.execute(
                    "SELECT set_config('synchronous_commit', 'on', false), "
                    "set_config('TimeZone', 'UTC', false), "
                    "set_config('statement_timeout', %s, false)",
                    (f"{self._statement_timeout_ms}ms",),
                )
                if self._schema is not None:
                    conn.execute(
                        "SELECT set_config('search_path', %s, false)",
                        (sql.Identifier(self._schema).as_string(conn),),
                    )
        except BaseException:
            conn.close()
            raise
        return conn

    @contextmanager
    def _transaction(self, begin: str) -> Iterator[Connection]:
        """One transaction on a pooled connection: committed on success, rolled back on any exception.

        The whole transaction runs under a client-side deadline (:class:`_Watchdog`): the server's
        ``statement_timeout`` cannot fire in a server that stopped answering (SIGSTOP, a hung host,
        a partition where the kernel still acknowledges), and then only the client can end the wait.
        """
        conn, watchdog = self._begin(begin)
        committed = False
        try:
            try:
                with self._translated():
                    yield conn
                    conn.execute("COMMIT")
                committed = True
            except BackendUnavailable as exc:
                if watchdog.fired:
                    raise self._timed_out() from exc
                raise
        finally:
            watchdog.stop()
            if watchdog.fired:
                self._pool.discard(conn)  # its socket is shut down
            else:
                if not committed:
                    _rollback_quietly(conn)
                self._pool.give_back(conn)

    def _begin(self, begin: str) -> tuple[Connection, _Watchdog]:
        # A pooled connection may have died while idle (server restart, failover, idle timeout); that
        # shows at BEGIN, before anything of this transaction was sent, so one retry on a fresh connection
        # is safe. The other idle ones are then probably dead too: drop them instead of failing on each.
        for attempt in (1, 2):
            conn, reused = self._pool.take()
            watchdog = _Watchdog(conn, timeout=self._client_timeout_s)
            try:
                conn.execute(begin)
            except _UNAVAILABLE as exc:
                watchdog.stop()
                self._pool.discard(conn)
                if watchdog.fired:
                    raise self._timed_out() from exc
                if reused and attempt == 1:
                    self._pool.discard_idle()
                    logger.info("a pooled connection to %s was dead; reconnecting", self._where)
                    continue
                raise self._unavailable(exc) from exc
            except BaseException:
                watchdog.stop()
                self._pool.discard(conn)
                raise
            return conn, watchdog
        raise AssertionError("unreachable")

    def _timed_out(self) -> BackendUnavailable:
        return BackendUnavailable(
            f"gallery database {self._where} did not answer within {self._client_timeout_s:g} s",
            detail={"timeout_s": self._client_timeout_s},
        )

    @contextmanager
    def _translated(self) -> Iterator[None]:
        try:
            yield
        except _UNAVAILABLE as exc:
            raise self._unavailable(exc) from exc

    def _unavailable(self, exc: Exception) -> BackendUnavailable:
        reason = _first_line(str(exc)) or type(exc).__name__
        if self._password:  # libpq does not echo passwords; scrub anyway, the message reaches clients
            reason = reason.replace(self._password, "***")
        sqlstate = getattr(exc, "sqlstate", None)
        detail = {"sqlstate": sqlstate} if sqlstate else None
        return BackendUnavailable(f"gallery database {self._where} is unavailable: {reason}", detail=detail)

    def _record(
        self,
        conn: Connection,
        kind: ChangeKind,
        *,
        person_id: str | None = None,
        face_ids: Sequence[str] = (),
    ) -> int:
        """Append to the change sequence and announce it, inside the caller's transaction. Returns seq."""
        # Last step before COMMIT, so the lock (see the module docstring) is held as briefly as possible.
        conn.execute("LOCK TABLE changes IN EXCLUSIVE MODE")
        row = _one(
            conn,
            "WITH c AS (INSERT INTO changes (kind, person_id, face_ids) VALUES (%s, %s, %s::text[]) "
            "RETURNING seq) SELECT seq, pg_notify(%s, seq::text) FROM c",
            (kind, person_id, list(face_ids), CHANNEL),
        )
        return int(row[0])

    def _migrate(self) -> int:
        """Create or upgrade the schema; returns the advisory lock key used. Idempotent, race-free."""
        with self._transaction(_BEGIN_WRITE) as conn:
            schema = (
                self._schema if self._schema is not None else str(_one(conn, "SELECT current_schema()")[0])
            )
            # Per schema, so tests (one schema each) and separate galleries in one database do not queue.
            key = zlib.crc32(f"activeface-gallery:{schema}".encode()) - 2**31
            conn.execute("SELECT pg_advisory_xact_lock(%s)", (key,))
            if self._schema is not None:
                conn.execute(sql.SQL("CREATE SCHEMA IF NOT EXISTS {}").format(sql.Identifier(self._schema)))
            has_table = conn.execute(
                "SELECT 1 FROM pg_tables WHERE schemaname = %s AND tablename = 'schema_version'", (schema,)
            ).fetchone()
            version = int(_one(conn, "SELECT version FROM schema_version")[0]) if has_table else 0
            if version > SCHEMA_VERSION:
                raise BackendUnavailable(
                    f"gallery database {self._where} has schema version {version}, newer than this build "
                    f"supports ({SCHEMA_VERSION}); upgrade ActiveFace or use another database",
                    detail={"schema_version": version, "supported": SCHEMA_VERSION},
                )
            for step in range(version, SCHEMA_VERSION):
                for statement in _MIGRATIONS[step]:
                    conn.execute(statement)
                conn.execute("UPDATE schema_version SET version = %s", (step + 1,))
            if version < SCHEMA_VERSION:
                logger.info("gallery database %s migrated to schema %d", self._where, SCHEMA_VERSION)
            return key


class ChangeFeed:
    """A ``LISTEN``-ing connection reading the change sequence (:meth:`PostgresStore.open_change_feed`).

    Usage (what :class:`gallery.sync.GallerySync` does on its own thread)::

        feed = store.open_change_feed()
        seen = 0
        while running:
            batch = feed.read(after=seen)
            ...apply batch.faces / batch.names...
            seen = batch.last_seq or seen
            feed.wait(timeout=0.5)       # a notification or the poll interval, whichever comes first
        feed.close()

    Not thread-safe: one thread owns a feed. Connection failures raise ``BackendUnavailable``; the feed is
    then unusable and must be closed and reopened.
    """

    def __init__(self, conn: Connection, *, store: PostgresStore) -> None:
        self._conn = conn
        self._store = store
        # The server process behind this connection: what pg_terminate_backend needs (tests, operators).
        self.backend_pid: int = conn.info.backend_pid

    def __enter__(self) -> ChangeFeed:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"ChangeFeed({self._store!r}, backend_pid={self.backend_pid})"

    def wait(self, *, timeout: float) -> bool:
        """Block until a notification arrives (``True``) or ``timeout`` seconds pass (``False``).

        Notifications that arrived while the connection was busy are returned at once (psycopg queues
        them). All pending ones are drained: one read covers them all.
        """
        with self._store._translated():
            got = False
            for _ in self._conn.notifies(timeout=timeout, stop_after=1):
                got = True
            if got:
                for _ in self._conn.notifies(timeout=0):
                    pass
            return got

    def read(self, *, after: int, limit: int = 1000) -> ChangeBatch:
        """Up to ``limit`` changes with ``seq > after``, oldest first, with the state they touched."""
        # Under the store's client deadline too: the follower applies a batch while holding the
        # gallery's write lock, so a read stuck on a stalled server would block every enrollment.
        with self._deadline():
            self._conn.execute(_BEGIN_SNAPSHOT)
            try:
                batch = self._read(after, limit)
                self._conn.execute("COMMIT")
            except BaseException:
                _rollback_quietly(self._conn)
                raise
        return batch

    def head(self) -> int:
        """The highest committed change seq (0 for a new store)."""
        with self._deadline():
            return int(_one(self._conn, "SELECT COALESCE(max(seq), 0) FROM changes")[0])

    @contextmanager
    def _deadline(self) -> Iterator[None]:
        watchdog = _Watchdog(self._conn, timeout=self._store._client_timeout_s)
        try:
            with self._store._translated():
                yield
        except BackendUnavailable as exc:
            if watchdog.fired:
                raise self._store._timed_out() from exc
            raise
        finally:
            watchdog.stop()

    def close(self) -> None:
        """Close the connection (idempotent). Never raises: it runs on error paths."""
        try:
            self._conn.close()
        except Exception:
            logger.debug("closing a gallery change feed failed", exc_info=True)

    def _read(self, after: int, limit: int) -> ChangeBatch:
        conn = self._conn
        head = int(_one(conn, "SELECT COALESCE(max(seq), 0) FROM changes")[0])
        rows = conn.execute(
            "SELECT seq, kind, person_id, face_ids, at FROM changes WHERE seq > %s ORDER BY seq LIMIT %s",
            (after, limit),
        ).fetchall()
        changes = tuple(
            Change(seq=int(seq), kind=kind, person_id=pid, face_ids=tuple(fids or ()), at=at)
            for seq, kind, pid, fids, at in rows
        )
        person_ids = sorted({c.person_id for c in changes if c.person_id is not None})
        face_ids = sorted({f for c in changes for f in c.face_ids})
        names: dict[str, str | None] = dict.fromkeys(person_ids)
        if person_ids:
            for pid, name in conn.execute(
                "SELECT id, name FROM persons WHERE id = ANY(%s::text[])", (person_ids,)
            ):
                names[pid] = name
        faces: dict[str, FaceSample | None] = dict.fromkeys(face_ids)
        if face_ids:
            for row in conn.execute(
                f"SELECT {_FACE_COLUMNS} FROM faces f WHERE f.id = ANY(%s::text[])", (face_ids,)
            ):
                face = _face(row)
                faces[face.id] = face
        return ChangeBatch(
            changes=changes, faces=faces, names=names, head=head, fingerprint=_fingerprint(conn)
        )


class _Watchdog:
    """Shuts down a connection's socket if the transaction using it outlives ``timeout`` seconds.

    Shutting the socket down (not closing it: the fd stays libpq's) wakes the thread blocked in psycopg's
    wait at once with "connection closed", which this store reports as a timeout. One timer thread per
    transaction is cheap next to a database round trip.
    """

    def __init__(self, conn: Connection, *, timeout: float) -> None:
        self._conn = conn
        self._fired = threading.Event()
        self._timer = threading.Timer(timeout, self._fire)
        self._timer.daemon = True
        self._timer.start()

    @property
    def fired(self) -> bool:
        return self._fired.is_set()

    def stop(self) -> None:
        self._timer.cancel()

    def _fire(self) -> None:
        self._fired.set()
        try:
            fd = self._conn.pgconn.socket
            with socket.socket(fileno=os.dup(fd)) as sock:
                sock.shutdown(socket.SHUT_RDWR)
        except (OSError, psycopg.Error):
            pass  # already closed: nothing is waiting on it


class _Pool:
    """At most ``size`` connections, each lent to one thread at a time. Thread-safe.

    Connections are made lazily, outside the lock (connecting takes a round trip or a timeout), and a
    connection returned broken or mid-transaction is closed rather than reused.
    """

    def __init__(self, connect: Callable[[], Connection], *, size: int, timeout: float, owner: str) -> None:
        self._connect = connect
        self._size = size
        self._timeout = timeout
        self._owner = owner
        self._idle: list[Connection] = []
        self._open = 0  # idle + lent + being connected
        self._cond = threading.Condition()
        self._closed = False

    def check_open(self) -> None:
        with self._cond:
            if self._closed:
                raise RuntimeError(f"PostgresStore({self._owner}) is closed")

    def take(self) -> tuple[Connection, bool]:
        """A connection and whether it was reused from the idle list."""
        deadline = time.monotonic() + self._timeout
        with self._cond:
            while True:
                if self._closed:
                    raise RuntimeError(f"PostgresStore({self._owner}) is closed")
                if self._idle:
                    return self._idle.pop(), True
                if self._open < self._size:
                    self._open += 1
                    break
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise BackendUnavailable(
                        f"gallery database {self._owner}: all {self._size} connections are busy; retry later"
                    )
                self._cond.wait(remaining)
        try:
            conn: Connection = self._connect()
        except BaseException:
            with self._cond:
                self._open -= 1
                self._cond.notify()
            raise
        return conn, False

    def give_back(self, conn: Connection) -> None:
        healthy = (
            not conn.closed and not conn.broken and conn.info.transaction_status == pq.TransactionStatus.IDLE
        )
        with self._cond:
            if healthy and not self._closed:
                self._idle.append(conn)
                self._cond.notify()
                return
        self.discard(conn)

    def discard(self, conn: Connection) -> None:
        _close_quietly(conn)
        with self._cond:
            self._open -= 1
            self._cond.notify()

    def discard_idle(self) -> None:
        with self._cond:
            idle, self._idle = self._idle, []
            self._open -= len(idle)
            self._cond.notify_all()
        for conn in idle:
            _close_quietly(conn)

    def close(self) -> None:
        """Close idle connections now and lent ones when they come back. Idempotent."""
        with self._cond:
            self._closed = True
        self.discard_idle()


# --- helpers ------------------------------------------------------------------------------------------------


def _parse_url(url: str) -> tuple[dict[str, Any], str | None]:
    """libpq parameters from ``url`` and the ``schema`` query parameter (ours, not libpq's)."""
    scheme, sep, rest = url.partition("://")
    scheme = scheme.lower()
    # postgresql+psycopg:// (SQLAlchemy style) names the same server; libpq knows only postgresql://.
    if not sep or not (scheme in ("postgres", "postgresql") or scheme.startswith("postgresql+")):
        raise ValueError(f"expected a postgresql:// URL, got scheme {scheme!r}")
    base, _, query = rest.partition("?")
    schema: str | None = None
    kept = []
    for item in query.split("&") if query else []:
        key, _, value = item.partition("=")
        if key == "schema":
            schema = urllib.parse.unquote(value)
        else:
            kept.append(item)
    libpq_url = "postgresql://" + base + ("?" + "&".join(kept) if kept else "")
    try:
        params = dict(conninfo_to_dict(libpq_url))
    except psycopg.ProgrammingError as exc:
        # The message can quote the URL (and so a password): name only what is wrong in general.
        raise ValueError("malformed PostgreSQL URL (check host, port and query parameters)") from exc
    return params, schema


def _describe(params: Mapping[str, Any], schema: str | None) -> str:
    host = params.get("host") or params.get("hostaddr") or "localhost"
    port = params.get("port") or 5432
    dbname = params.get("dbname") or params.get("user") or "?"
    where = f"postgresql://{host}:{port}/{dbname}"
    return f"{where}?schema={schema}" if schema is not None else where


def _first_line(text: str) -> str:
    return text.strip().splitlines()[0].strip() if text.strip() else ""


def _check_lookup_id(value: str, not_found: Callable[[str], ServiceError]) -> None:
    # No stored id contains NUL (the driver cannot even send one), so such an id simply does not exist.
    if "\x00" in value:
        raise not_found(value)


def _one(conn: Connection, query: str, params: Sequence[Any] | None = None) -> tuple[Any, ...]:
    row = conn.execute(query, params).fetchone()
    if row is None:
        raise AssertionError(f"query returned no row: {query}")
    return tuple(row)


def _rollback_quietly(conn: Connection) -> None:
    if conn.closed or conn.broken:
        return
    try:
        if conn.info.transaction_status != pq.TransactionStatus.IDLE:
            conn.execute("ROLLBACK")
    except psycopg.Error:
        # The pool closes a connection it gets back mid-transaction, so nothing of it can persist.
        logger.warning("rollback of a gallery transaction failed", exc_info=True)


def _close_quietly(conn: Connection) -> None:
    try:
        conn.close()
    except Exception:
        logger.debug("closing a gallery database connection failed", exc_info=True)


def _fingerprint(conn: Connection) -> str | None:
    row = conn.execute("SELECT value FROM meta WHERE key = %s", (_FINGERPRINT_KEY,)).fetchone()
    return None if row is None else str(row[0])


def _set_fingerprint(conn: Connection, fingerprint: str) -> None:
    conn.execute(
        "INSERT INTO meta (key, value) VALUES (%s, %s) "
        "ON CONFLICT (key) DO UPDATE SET value = excluded.value",
        (_FINGERPRINT_KEY, fingerprint),
    )


def _insert_synthetic(conn: Connection, source: FaceSample, views: Sequence[SyntheticView]) -> list[str]:
    if source.synthetic:
        raise ValueError(f"face {source.id} is synthetic; views are rendered from real samples only")
    ids = [new_id() for _ in views]
    with conn.cursor() as cur:
        cur.executemany(
            _INSERT_SYNTHETIC,
            [
                (face_id, source.person_id, _blob(v.embedding), v.pose.yaw, v.pose.pitch, v.pose.roll,
                 source.image_digest, source.id, float(v.yaw_delta), float(v.pitch_delta))
                for face_id, v in zip(ids, views, strict=True)
            ],
        )  # fmt: skip
    return ids


def _fetch_person(conn: Connection, person_id: str) -> Person:
    _check_lookup_id(person_id, person_not_found)
    row = conn.execute(f"SELECT {_PERSON_COLUMNS} FROM persons p WHERE p.id = %s", (person_id,)).fetchone()
    if row is None:
        raise person_not_found(person_id)
    return _person(row)


def _fetch_face(conn: Connection, face_id: str) -> FaceSample:
    row = conn.execute(f"SELECT {_FACE_COLUMNS} FROM faces f WHERE f.id = %s", (face_id,)).fetchone()
    if row is None:
        raise face_not_found(face_id)
    return _face(row)


def _blob(vector: npt.NDArray[np.float32]) -> bytes:
    return np.ascontiguousarray(vector, dtype="<f4").tobytes()


def _person(row: Sequence[Any]) -> Person:
    pid, name, metadata, created_at, updated_at, face_count, synthetic_count = row
    return Person(
        id=pid,
        name=name,
        metadata=dict(metadata),  # psycopg parsed the json column into a fresh dict per row
        created_at=created_at,
        updated_at=updated_at,
        face_count=int(face_count),
        synthetic_face_count=int(synthetic_count),
    )


def _face(row: Sequence[Any]) -> FaceSample:
    face_id, person_id, blob, yaw, pitch, roll, digest, created_at, has_image, source, dyaw, dpitch = row
    return FaceSample(
        id=face_id,
        person_id=person_id,
        embedding=frozen_vector(np.frombuffer(bytes(blob), dtype="<f4")),
        pose=Pose(yaw=float(yaw), pitch=float(pitch), roll=float(roll)),
        image_digest=digest,
        created_at=created_at,
        has_image=bool(has_image),
        source_face_id=source,
        view_delta=None if source is None else (float(dyaw), float(dpitch)),
    )
