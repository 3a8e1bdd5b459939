"""The embedded default store: one SQLite file, durable on every write, safe under a threadpool.

Why these settings:

* ``journal_mode=WAL`` — readers never wait for the writer, so ``GET`` requests keep flowing while robots
  enroll; the mode is recorded in the file and checked on open.
* ``synchronous=FULL`` — every commit is fsynced before the method returns. The API acknowledges an
  enrollment only after the store call returns, so an acknowledged face survives a crash or power loss.
* ``foreign_keys=ON`` — deleting a person cascades to its faces and images in the same transaction, and
  a face naming an unknown person is refused (``add_face``'s existence check). SQLite defaults it to off
  per connection, so every connection sets it.
* One connection per thread (``threading.local``) — a ``sqlite3.Connection`` carries transaction state, so
  sharing one between threadpool workers would interleave their transactions. Writes additionally go
  through one in-process lock and ``BEGIN IMMEDIATE``: SQLite allows one writer anyway, and taking the lock
  first means threads queue in Python instead of spinning on ``SQLITE_BUSY``; ``busy_timeout`` covers
  other processes (a CLI, a backup) holding the file. Because a write transaction excludes every other
  writer, the shared statements need no row locks here.
* Embeddings are little-endian float32 BLOBs; image bytes live in their own table so that rebuilding the
  index (``iter_all_faces``) never pages megabytes of JPEG through the cache.
* Timestamps are fixed-width ISO 8601 text (always microseconds, always ``+00:00``), so text order is time
  order; every connection defines ``activeface_now()`` to produce them, so the shared statements stamp rows
  with ``{now}`` on both databases. They are taken inside the write transaction, so creation order follows
  commit order and paging by ``created_at`` never finds a new person behind a page already read.

The statements and the gallery logic are shared with the PostgreSQL store (:mod:`gallery.store._sql`,
:mod:`gallery.store._relational`); this module holds only the connections and what SQLite spells its own way.

Driver errors that mean "the database cannot be used" (locked past the timeout, I/O error, disk full,
not a database file) become ``BackendUnavailable`` with the driver error chained.
"""

from __future__ import annotations

import logging
import sqlite3
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import datetime
from os import PathLike
from pathlib import Path
from typing import Any

from common.errors import BackendUnavailable
from gallery.store._common import utcnow
from gallery.store._relational import RelationalStore
from gallery.store._sql import SCHEMA_VERSION, Dialect, Tx

__all__ = ["SCHEMA_VERSION", "SQLITE", "SqliteStore"]

logger = logging.getLogger(__name__)

SQLITE = Dialect(
    now="activeface_now()",
    pos="rowid",
    lower="activeface_lower",
    timestamp=datetime.fromisoformat,
    # With foreign_keys on, the only constraint a new face (a fresh random id) can break is its person's.
    foreign_key_violation=sqlite3.IntegrityError,
)


class SqliteStore(RelationalStore):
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

    _dialect = SQLITE

    def __init__(self, path: str | PathLike[str], *, busy_timeout: float = 5.0) -> None:
        if str(path) in ("", ":memory:") or str(path).startswith("file:"):
            raise ValueError(f"SqliteStore needs a file path, got {str(path)!r}; use MemoryStore for tests")
        self._path = Path(path)
        self._where = str(self._path)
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

    def __repr__(self) -> str:
        return f"SqliteStore({str(self._path)!r})"

    def pragmas(self) -> dict[str, Any]:
        """The settings in force on this thread's connection, for health checks and tests."""
        with self._reading() as tx:
            return {
                "journal_mode": tx.value("PRAGMA journal_mode"),
                "synchronous": tx.value("PRAGMA synchronous"),
                "foreign_keys": tx.value("PRAGMA foreign_keys"),
                "schema_version": tx.value("SELECT version FROM schema_version"),
            }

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
                    conn.create_function("activeface_now", 0, _now)
                    conn.create_function("activeface_lower", 1, _lower, deterministic=True)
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
    def _reading(self, *, snapshot: bool = False) -> Iterator[Tx]:
        """Reads; ``snapshot`` wraps them in one transaction for a consistent view, otherwise each
        statement is its own."""
        conn = self._connection()
        with _translated(self._path):
            if not snapshot:
                yield Tx(conn, SQLITE)
                return
            conn.execute("BEGIN")
            try:
                yield Tx(conn, SQLITE)
            finally:
                conn.execute("COMMIT")

    @contextmanager
    def _writing(self) -> Iterator[Tx]:
        """One write transaction: committed (and fsynced) on success, rolled back on any exception."""
        conn = self._connection()
        with self._write_lock, _translated(self._path):
            conn.execute("BEGIN IMMEDIATE")
            try:
                yield Tx(conn, SQLITE)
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
        with self._writing() as tx:
            has_table = tx.exists(
                "SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = 'schema_version'"
            )
            self._upgrade(tx, int(tx.value("SELECT version FROM schema_version")) if has_table else 0)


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


def _lower(text: str | None) -> str | None:
    return text.lower() if text is not None else None


def _now() -> str:
    # Fixed width (always microseconds, always +00:00), so text order is time order in ORDER BY.
    return utcnow().isoformat(timespec="microseconds")
