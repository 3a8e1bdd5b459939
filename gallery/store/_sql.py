"""The SQL both relational stores run, written once, and the small dialect shim that adapts it.

Statements are written in one house style and rendered per :class:`Dialect`:

* ``?`` marks a parameter; PostgreSQL's driver wants ``%s``, so :meth:`Dialect.render` rewrites it there
  (and doubles any literal ``%``).
* ``?::json``, ``?::text[]``: casts PostgreSQL needs to type a parameter; SQLite has no such casts and
  its rendering drops them.
* ``{now}``, ``{pos}``, ``{for_update}``, ``{for_share}``, ``{lower}`` and the column types in
  :data:`MIGRATIONS` are filled from the dialect: where the clock is, which column is insertion order,
  which row locks exist, which function lower-cases any letter (SQLite's ``lower`` knows only ASCII).

What differs beyond that (connections, pragmas, the PostgreSQL change sequence) stays in ``sqlite.py`` and
``postgres.py``; the logic that runs these statements is :class:`gallery.store._relational.RelationalStore`.
"""

from __future__ import annotations

import functools
import re
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import closing
from dataclasses import dataclass
from datetime import datetime
from typing import Any, Protocol

__all__ = [
    "MIGRATIONS",
    "REAL_DIGEST_CONFLICT",
    "SCHEMA_VERSION",
    "Connection",
    "Cursor",
    "Dialect",
    "Tx",
    "like_pattern",
    "placeholders",
]

#: The schema this code writes. ``MIGRATIONS[v]`` takes a database from version ``v`` to ``v + 1``;
#: add a tuple to migrate, never change what a released one renders to.
SCHEMA_VERSION = 5

MIGRATIONS: tuple[tuple[str, ...], ...] = (
    (
        "CREATE TABLE schema_version (version integer NOT NULL)",
        "CREATE TABLE meta (key text PRIMARY KEY, value text NOT NULL)",
        # PostgreSQL keeps metadata as json, not jsonb: json keeps exactly the text written and accepts
        # "\u0000", which jsonb refuses; the store never queries inside it.
        """CREATE TABLE persons (
            id text PRIMARY KEY,
            name text NOT NULL,
            metadata {json} NOT NULL,
            created_at {timestamp} NOT NULL,
            updated_at {timestamp} NOT NULL
        )""",
        "CREATE INDEX persons_by_created ON persons (created_at, id)",
        # {position_column}: PostgreSQL's insertion order, the keyset the iter_* methods page on (SQLite
        # has its rowid for that).
        """CREATE TABLE faces (
            id text PRIMARY KEY,{position_column}
            person_id text NOT NULL REFERENCES persons (id) ON DELETE CASCADE,
            embedding {blob} NOT NULL,
            yaw {real} NOT NULL,
            pitch {real} NOT NULL,
            roll {real} NOT NULL,
            image_digest text NOT NULL,
            created_at {timestamp} NOT NULL
        )""",
        "CREATE INDEX faces_by_person ON faces (person_id, created_at)",
        # Images in their own table, so rebuilding an index never pages megabytes of JPEG.
        """CREATE TABLE face_images (
            face_id text PRIMARY KEY REFERENCES faces (id) ON DELETE CASCADE,
            data {blob} NOT NULL
        )""",
        "INSERT INTO schema_version (version) VALUES (0)",
    ),
    # 1 -> 2: synthetic samples (pose-augmented enrollment), deleted with the real sample they were
    # rendered from by the foreign key's cascade.
    (
        "ALTER TABLE faces ADD COLUMN source_face_id text REFERENCES faces (id) ON DELETE CASCADE",
        "ALTER TABLE faces ADD COLUMN view_yaw_delta {real}",
        "ALTER TABLE faces ADD COLUMN view_pitch_delta {real}",
        "CREATE INDEX faces_by_source ON faces (source_face_id)",
    ),
    # 2 -> 3: one real sample per (image, person), enforced by the database, so two replicas (or two
    # threads) enrolling the same bytes at once store it once. Samples stored twice before this existed
    # are kept, not deleted: the oldest keeps digest_rank 0 and each later copy gets the next rank, which
    # keeps the index unique. A new real sample is always rank 0, so it clashes with the oldest copy.
    # Digest first: the same index finds every person enrolled from given bytes.
    (
        "ALTER TABLE faces ADD COLUMN digest_rank integer NOT NULL DEFAULT 0",
        """UPDATE faces SET digest_rank = (
            SELECT count(*) FROM faces g WHERE g.person_id = faces.person_id
            AND g.image_digest = faces.image_digest AND g.source_face_id IS NULL AND g.{pos} < faces.{pos}
        ) WHERE source_face_id IS NULL AND EXISTS (
            SELECT 1 FROM faces g WHERE g.person_id = faces.person_id
            AND g.image_digest = faces.image_digest AND g.source_face_id IS NULL AND g.{pos} < faces.{pos}
        )""",
        "CREATE UNIQUE INDEX faces_real_digest ON faces (image_digest, person_id, digest_rank) "
        "WHERE source_face_id IS NULL",
    ),
    # 3 -> 4: each real sample's enrolment quality report (gallery.models.FaceQuality as JSON). Samples
    # stored before keep NULL: their images may be gone, so no report is invented for them.
    ("ALTER TABLE faces ADD COLUMN quality {json}",),
    # 4 -> 5: corrections ("that's not X", issue 22): negative links between face embeddings and a
    # person, deleted with the person by the cascade. One per (person, origin, source), enforced here so
    # two replicas correcting the same answer at once store it once. The version row in meta changes
    # with every change to the set, for processes that follow no change feed (SQLite).
    (
        """CREATE TABLE corrections (
            id text PRIMARY KEY,
            person_id text NOT NULL REFERENCES persons (id) ON DELETE CASCADE,
            embeddings {blob} NOT NULL,
            vector_count integer NOT NULL,
            origin text NOT NULL,
            source text NOT NULL,
            created_by text,
            created_at {timestamp} NOT NULL
        )""",
        "CREATE UNIQUE INDEX corrections_by_source ON corrections (person_id, origin, source)",
        "INSERT INTO meta (key, value) VALUES ('corrections_version', '0')",
    ),
)

#: The conflict target naming :data:`MIGRATIONS`' unique index of real samples (``ON CONFLICT`` needs the
#: index's columns and its predicate, on both databases).
REAL_DIGEST_CONFLICT = "(image_digest, person_id, digest_rank) WHERE source_face_id IS NULL"

_CAST = re.compile(r"::[a-z]+(\[\])?")


@dataclass(frozen=True, slots=True)
class Dialect:
    """What one database spells differently; see the module docstring for how statements use it.

    The defaults are the plain spelling SQLite takes as written: ``?`` markers, no casts, no row locks,
    untyped text for JSON and timestamps.
    """

    #: The SQL expression every stored timestamp comes from.
    now: str
    #: The column that orders faces by insertion.
    pos: str
    #: Turns a stored timestamp as the driver returns it into an aware ``datetime``.
    timestamp: Callable[[Any], datetime]
    #: What the driver raises when an insert names a person that does not exist.
    foreign_key_violation: type[Exception]
    #: The driver's parameter marker (``%s`` for psycopg).
    placeholder: str = "?"
    #: Whether ``?::type`` casts are kept (PostgreSQL needs them to type some parameters).
    casts: bool = False
    #: Whether text may hold NUL (PostgreSQL text cannot, so no stored id there has one).
    nul_in_text: bool = True
    #: The SQL function that lower-cases text as Python's ``str.lower`` does (the name search).
    lower: str = "lower"
    #: Row locks (none where a write transaction excludes every other writer anyway).
    for_update: str = ""
    for_share: str = ""
    #: The statement that keeps other writers off ``faces`` while every unlisted face is deleted, if the
    #: write transaction does not already exclude them.
    lock_faces: str | None = None
    #: Column types of the migrations, and the extra column of ``faces``.
    ddl: tuple[tuple[str, str], ...] = (
        ("json", "TEXT"),
        ("timestamp", "TEXT"),
        ("blob", "BLOB"),
        ("real", "REAL"),
        ("position_column", ""),
    )

    @functools.lru_cache(maxsize=512)  # noqa: B019 - dialects are module constants; the cache is bounded
    def render(self, template: str) -> str:
        """``template`` as this database's driver expects it."""
        text = template if self.casts else _CAST.sub("", template)
        text = text.format(
            now=self.now,
            pos=self.pos,
            for_update=self.for_update,
            for_share=self.for_share,
            lower=self.lower,
            **dict(self.ddl),
        )
        if self.placeholder != "?":
            text = text.replace("%", "%%").replace("?", self.placeholder)
        return text


class Cursor(Protocol):
    """What the stores use of a DB-API cursor (``sqlite3.Cursor``, ``psycopg.Cursor``)."""

    @property
    def rowcount(self) -> int: ...

    def fetchall(self) -> list[Any]: ...

    def executemany(self, query: str, params_seq: Iterable[Sequence[Any]], /) -> object: ...

    def close(self) -> None: ...

    def __iter__(self) -> Iterator[Any]: ...


class Connection(Protocol):
    """What the stores use of a DB-API connection (``sqlite3.Connection``, ``psycopg.Connection``)."""

    def execute(self, query: str, params: Sequence[Any], /) -> Cursor: ...

    def cursor(self) -> Cursor: ...


class Tx:
    """One transaction's connection, taking statements in the house style of this module.

    Rows are always fetched whole: SQLite applies an ``INSERT ... RETURNING`` fully only once its rows are
    read, and every statement here returns few rows.
    """

    __slots__ = ("_conn", "_dialect")

    def __init__(self, conn: Connection, dialect: Dialect) -> None:
        self._conn = conn
        self._dialect = dialect

    def rows(self, template: str, params: Sequence[Any] = ()) -> list[tuple[Any, ...]]:
        # Both drivers return rows as tuples already.
        rows: list[tuple[Any, ...]] = self._conn.execute(self._dialect.render(template), params).fetchall()
        return rows

    def row(self, template: str, params: Sequence[Any] = ()) -> tuple[Any, ...] | None:
        """The first row, or ``None``."""
        rows = self.rows(template, params)
        return rows[0] if rows else None

    def value(self, template: str, params: Sequence[Any] = ()) -> Any:
        """The first column of the one row a query must return (a count, a seq)."""
        row = self.row(template, params)
        if row is None:
            raise AssertionError(f"query returned no row: {template}")
        return row[0]

    def column(self, template: str, params: Sequence[Any] = ()) -> list[Any]:
        return [row[0] for row in self.rows(template, params)]

    def exists(self, template: str, params: Sequence[Any] = ()) -> bool:
        return self.row(template, params) is not None

    def run(self, template: str, params: Sequence[Any] = ()) -> int:
        """Execute a statement that returns no rows; the number of rows it changed."""
        with closing(self._conn.execute(self._dialect.render(template), params)) as cursor:
            return cursor.rowcount

    def run_many(self, template: str, params_seq: Iterable[Sequence[Any]]) -> None:
        with closing(self._conn.cursor()) as cursor:
            cursor.executemany(self._dialect.render(template), params_seq)


def placeholders(count: int) -> str:
    """``?, ?, ...`` for an ``IN (...)`` list of ``count`` values."""
    return ", ".join("?" * count)


def like_pattern(text: str) -> str:
    """``text`` matched literally by ``LIKE ? ESCAPE '!'``: its ``%``, ``_`` and ``!`` escaped."""
    return text.replace("!", "!!").replace("%", "!%").replace("_", "!_")
