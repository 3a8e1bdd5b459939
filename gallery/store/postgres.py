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
* **psycopg's own pool** (``psycopg_pool.ConnectionPool``): up to ``pool_size`` connections, each lent to
  one thread at a time (a connection carries transaction state), opened and replaced in the background,
  closed after ``max_idle``/``max_lifetime``, and a wait for a free one bounded by ``pool_timeout``. A pooled
  connection found dead when its transaction begins (the server restarted) is replaced once,
  transparently, and the pool checks the idle rest; nothing else is retried. No per-lend health check:
  it would cost a round trip per transaction and could itself hang on a stalled server. While the server
  refuses connections, callers get ``BackendUnavailable`` at once from a direct attempt instead of
  waiting out ``pool_timeout`` for the pool's background reconnection (:meth:`PostgresStore._probe`).
* **Client-side deadlines.** The server's ``statement_timeout`` cannot fire in a server that stopped
  answering (SIGSTOP, a hung host, a partition where the kernel still acknowledges), so every transaction
  also runs under :class:`_Watchdog`, which shuts the connection's socket down at ``client_timeout``.
* **Server-side bounds.** A client that vanishes mid-transaction (a partition, a replica stopped or paused
  by its VM) never sends ROLLBACK, and the client-side deadline only closes the *local* socket: the server
  would keep the session ``idle in transaction`` with its locks (the ``changes`` lock blocks every
  replica's writes) for as long as the partition lasts. So every connection sets, on the server,
  ``idle_in_transaction_session_timeout`` (the server ends a session idle that long inside a
  transaction, releasing its locks), ``lock_timeout`` (a write waiting that long for a lock fails with
  ``BackendUnavailable`` instead of queueing until ``statement_timeout``) and TCP keepalives plus
  ``tcp_user_timeout`` (the server notices a dead peer in about 1 min even when idle or sending). The
  defaults come from measured write latencies (``python -m bench.pg_write_bounds``, see the README): every
  write transaction took at most 74 ms, even with 8 writers on 2 replicas queueing for the lock, so
  :data:`DEFAULT_LOCK_TIMEOUT_S` (2 s) and :data:`DEFAULT_IDLE_IN_TRANSACTION_S` (3 s) leave a margin of
  25-40x while bounding a frozen replica's hold on the lock to seconds.
* **Readiness can ask "can I write?"**: :meth:`PostgresStore.check_writable` takes, and at once releases, the
  lock a write needs on ``changes``, under the same ``lock_timeout``.
* **The change sequence is pruned** (:meth:`PostgresStore.prune_changes`): rows older than a retention
  are deleted (the newest always stays, so the head never goes back) and the highest pruned seq is
  recorded; a follower whose position is below it cannot read what it missed and reloads instead.
* **Errors.** Unknown ids raise ``IdentityNotFound`` / ``FaceNotFound``, a taken id ``IdentityExists``.
  A server that cannot be reached, is shutting down, times out or is read-only raises
  ``BackendUnavailable`` (the API answers 503 with Retry-After) whose message names host and database
  only, never the password; the driver error is chained. A connection lost *during* ``COMMIT`` also raises
  ``BackendUnavailable``: the write may or may not have landed, exactly as with any database.

The statements and the gallery logic are shared with the SQLite store (:mod:`gallery.store._sql`,
:mod:`gallery.store._relational`); this module holds the connections, the change sequence and its feed.

The URL is a libpq URL; ``?schema=NAME`` (not a libpq parameter, removed before connecting) puts every
table in that schema, created if missing. Tables are created by versioned, idempotent migrations under an
advisory lock, so replicas starting together do not race.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import urllib.parse
import zlib
from collections.abc import Iterator, Mapping, Sequence
from contextlib import AbstractContextManager, contextmanager
from dataclasses import dataclass
from datetime import datetime
from typing import Any

import psycopg
from psycopg import pq, sql
from psycopg.conninfo import conninfo_to_dict, make_conninfo
from psycopg.rows import TupleRow
from psycopg_pool import ConnectionPool, PoolClosed, PoolTimeout

from common.errors import BackendUnavailable
from gallery.models import Correction, FaceSample
from gallery.store._relational import (
    CORRECTION_COLUMNS,
    FACE_COLUMNS,
    ChangeKind,
    RelationalStore,
    correction_of,
    face_of,
    fingerprint_of,
)
from gallery.store._sql import SCHEMA_VERSION, Dialect, Tx

__all__ = [
    "CHANNEL",
    "DEFAULT_IDLE_IN_TRANSACTION_S",
    "DEFAULT_LOCK_TIMEOUT_S",
    "POSTGRES",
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


def _as_datetime(value: datetime) -> datetime:
    # psycopg already returns aware datetimes (the session's TimeZone is UTC).
    return value


POSTGRES = Dialect(
    timestamp=_as_datetime,
    foreign_key_violation=psycopg.errors.ForeignKeyViolation,
    now="clock_timestamp()",
    pos="pos",
    placeholder="%s",
    casts=True,
    nul_in_text=False,
    for_update=" FOR UPDATE",
    for_share=" FOR SHARE",
    # SHARE ROW EXCLUSIVE blocks concurrent inserts and deletes of faces, not reads.
    lock_faces="LOCK TABLE faces IN SHARE ROW EXCLUSIVE MODE",
    ddl=(
        ("json", "json"),
        ("timestamp", "timestamptz"),
        ("blob", "bytea"),
        ("real", "double precision"),
        ("position_column", "\n            pos bigint GENERATED ALWAYS AS IDENTITY UNIQUE,"),
    ),
)

#: Tables only this store has, created with ``MIGRATIONS[0]``: the change sequence.
_CHANGES_MIGRATIONS: tuple[tuple[str, ...], ...] = (
    (
        """CREATE TABLE changes (
            seq bigserial PRIMARY KEY,
            kind text NOT NULL,
            person_id text,
            face_ids text[] NOT NULL DEFAULT '{{}}',
            at timestamptz NOT NULL DEFAULT clock_timestamp()
        )""",
    ),
)
_HEAD = "SELECT COALESCE(max(seq), 0) FROM changes"
# Changes after which a follower reads the corrections again (a deleted person takes its own along).
_CORRECTION_KINDS = frozenset({"add_correction", "delete_correction", "delete_person"})
# Where the highest pruned seq is recorded (meta table): a follower behind it must reload.
_PRUNED_KEY = "changes_pruned_through"

#: Longest a write waits for a lock (the ``changes`` lock, a person's row) before ``BackendUnavailable``.
DEFAULT_LOCK_TIMEOUT_S = 2.0
#: Longest the server keeps a session idle inside a transaction before ending it (and its locks).
DEFAULT_IDLE_IN_TRANSACTION_S = 3.0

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
# The same on the server's side of every connection (session settings, so no server configuration is
# needed): a silent client is dropped after 30 + 3 x 10 s idle, or 10 s of unacknowledged sending.
_SERVER_TCP: tuple[tuple[str, str], ...] = (
    ("tcp_keepalives_idle", "30"),
    ("tcp_keepalives_interval", "10"),
    ("tcp_keepalives_count", "3"),
    ("tcp_user_timeout", "10000"),
)

_BEGIN_WRITE = "BEGIN"
_BEGIN_READ = "BEGIN READ ONLY"
# Several statements that must agree (a page and its total; a change batch and the rows it names).
_BEGIN_SNAPSHOT = "BEGIN ISOLATION LEVEL REPEATABLE READ READ ONLY"

# Driver errors that mean "the database cannot be used right now" rather than "this module has a bug".
# OperationalError covers lost connections, shutdowns, timeouts (QueryCanceled), disk full, too many
# connections; a read-only server (a standby after failover) refuses writes with an InternalError. A
# process paused past idle_in_transaction_session_timeout finds its session ended by the server (25P03).
_UNAVAILABLE: tuple[type[Exception], ...] = (
    psycopg.OperationalError,
    psycopg.errors.ReadOnlySqlTransaction,
    psycopg.errors.IdleInTransactionSessionTimeout,
)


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
    was recreated); ``fingerprint`` the embedder fingerprint the store records; ``pruned_through`` the
    highest seq :meth:`PostgresStore.prune_changes` deleted (a follower whose position is below it has
    missed changes it can no longer read, and must reload).
    """

    changes: tuple[Change, ...]
    faces: Mapping[str, FaceSample | None]
    names: Mapping[str, str | None]
    head: int
    fingerprint: str | None
    pruned_through: int = 0
    #: Every correction as stored now, read when a change may have altered the set (a correction added
    #: or deleted, a person deleted); None when none did. Corrections are few, so the whole set is read.
    corrections: tuple[Correction, ...] | None = None

    @property
    def last_seq(self) -> int | None:
        return self.changes[-1].seq if self.changes else None


class PostgresStore(RelationalStore):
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
    * ``lock_timeout`` — seconds a statement may wait for a lock (server-side) before
      ``BackendUnavailable``.
    * ``idle_in_transaction_timeout`` — seconds the server lets a session sit idle inside a transaction
      before ending it, so a client cut off mid-transaction releases its locks.

    The constructor connects and migrates the schema; it raises ``BackendUnavailable`` if the server is
    unreachable. :meth:`close` closes every connection. ``repr`` shows host, port, database and schema only.
    """

    _dialect = POSTGRES
    # Replicas learn of corrections from the change feed (ChangeBatch.corrections), not per search.
    followed = True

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
        lock_timeout: float = DEFAULT_LOCK_TIMEOUT_S,
        idle_in_transaction_timeout: float = DEFAULT_IDLE_IN_TRANSACTION_S,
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
        self._lock_timeout_ms = max(1, round(lock_timeout * 1000))
        self._idle_in_tx_ms = max(1, round(idle_in_transaction_timeout * 1000))
        # Just past the server's own limit, so a merely slow statement is cancelled cleanly by the server
        # first and only a server that stopped answering meets the client's deadline.
        self._client_timeout_s = client_timeout if client_timeout is not None else statement_timeout + 0.5
        self._pool_size = pool_size
        self._pool_timeout = pool_timeout
        self._unreachable = False  # see _probe
        self._pool: ConnectionPool[Connection] = ConnectionPool(
            self._conninfo,
            # Autocommit: transactions are exactly the BEGIN ... COMMIT blocks of _transaction.
            kwargs={"autocommit": True},
            configure=self._configure,
            min_size=1,
            max_size=pool_size,
            timeout=pool_timeout,
            name=self._where,
            open=False,
        )
        # The first connection is made here, not by the pool's background workers: an unreachable server
        # then fails the constructor at once with libpq's reason, not with a pool timeout.
        conn = self._connect()
        try:
            self._migrate(conn)
        finally:
            _close_quietly(conn)
        self._pool.open()

    def __repr__(self) -> str:
        return f"PostgresStore({self._where})"

    @property
    def schema(self) -> str | None:
        """The schema named in the URL or constructor; ``None`` means the server's default."""
        return self._schema

    def server_settings(self) -> dict[str, Any]:
        """The settings in force on a pooled connection, for health checks and tests."""
        with self._transaction(_BEGIN_READ) as tx:
            row = tx.row(
                "SELECT current_setting('synchronous_commit'), current_setting('TimeZone'), "
                "current_schema(), (SELECT version FROM schema_version)"
            )
        assert row is not None  # a SELECT without FROM returns one row
        return {"synchronous_commit": row[0], "timezone": row[1], "schema": row[2], "schema_version": row[3]}

    def server_bounds(self) -> dict[str, str]:
        """The server-side bounds in force on a pooled connection (see the module docstring)."""
        names = (
            "statement_timeout",
            "lock_timeout",
            "idle_in_transaction_session_timeout",
            *(name for name, _ in _SERVER_TCP),
        )
        with self._transaction(_BEGIN_READ) as tx:
            return {name: str(tx.value("SELECT current_setting(?)", (name,))) for name in names}

    def check_writable(self) -> None:
        """``BackendUnavailable`` unless a write could commit now: takes the lock every write takes on
        ``changes`` (ROW EXCLUSIVE, what its insert needs; it conflicts with a committing writer's
        EXCLUSIVE lock, and with nothing else) and releases it at once. Fails after ``lock_timeout`` when
        another session holds the lock (a replica frozen mid-transaction), at once on a read-only server."""
        with self._writing() as tx:
            tx.run("LOCK TABLE changes IN ROW EXCLUSIVE MODE")

    def prune_changes(self, *, older_than_s: float) -> int:
        """Delete change rows older than ``older_than_s`` seconds (by the server's clock), always keeping the
        newest, and record the highest seq deleted; returns how many were deleted.

        A follower whose position is below that record has missed changes it can no longer read, and
        reloads (:attr:`ChangeBatch.pruned_through`). Safe to run from every replica at once.
        """
        with self._writing() as tx:
            row = tx.row(
                "WITH gone AS (DELETE FROM changes WHERE at < clock_timestamp() - ? * interval '1 second' "
                "AND seq < (SELECT max(seq) FROM changes) RETURNING seq) "
                "SELECT count(*), max(seq) FROM gone",
                (float(older_than_s),),
            )
            assert row is not None  # an aggregate returns one row
            count, through = int(row[0]), row[1]
            if through is not None:
                # GREATEST: a concurrent prune by another replica may have recorded a higher seq already.
                tx.run(
                    "INSERT INTO meta (key, value) VALUES (?, ?) ON CONFLICT (key) DO UPDATE "
                    "SET value = GREATEST(meta.value::bigint, excluded.value::bigint)::text",
                    (_PRUNED_KEY, str(int(through))),
                )
            return count

    # --- change feed --------------------------------------------------------------------------------------
    def last_change_seq(self) -> int:
        """The highest committed change seq (0 for a new store).

        Read it *before* loading an index from this store, then follow from it: every change after the
        load is then seen, and re-seeing one already loaded is harmless (see :class:`ChangeBatch`).
        """
        with self._transaction(_BEGIN_READ) as tx:
            return int(tx.value(_HEAD))

    def open_change_feed(self) -> ChangeFeed:
        """A dedicated connection (not from the pool) already ``LISTEN``-ing on :data:`CHANNEL`.

        ``LISTEN`` is issued before this returns, so a caller that then reads the changes after its last
        seen seq misses nothing: a change committed in between is both notified and read.
        """
        self._check_open()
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
        """Close idle connections now and lent ones when they come back. Idempotent."""
        self._pool.close()

    # --- internals ----------------------------------------------------------------------------------------
    def _connect(self) -> Connection:
        """A new connection outside the pool, configured like the pool's; ``BackendUnavailable`` if the
        server is unreachable."""
        try:
            conn = psycopg.connect(self._conninfo, autocommit=True)
        except psycopg.OperationalError as exc:
            raise self._unavailable(exc) from exc
        try:
            with self._translated():
                self._configure(conn)
        except BaseException:
            conn.close()
            raise
        return conn

    def _configure(self, conn: Connection) -> None:
        """Session settings of every connection (the pool calls this on each one it opens)."""
        # synchronous_commit is forced on: a role or database default of "off" would make an acknowledged
        # write losable. UTC: returned datetimes are UTC whatever the server zone.
        server = (
            ("statement_timeout", f"{self._statement_timeout_ms}ms"),
            ("lock_timeout", f"{self._lock_timeout_ms}ms"),
            ("idle_in_transaction_session_timeout", f"{self._idle_in_tx_ms}ms"),
            *_SERVER_TCP,
        )
        conn.execute(
            "SELECT set_config('synchronous_commit', 'on', false), set_config('TimeZone', 'UTC', false)"
            + "".join(", set_config(%s, %s, false)" for _ in server),
            [item for pair in server for item in pair],
        )
        if self._schema is not None:
            conn.execute(
                "SELECT set_config('search_path', %s, false)", (sql.Identifier(self._schema).as_string(conn),)
            )

    def _check_open(self) -> None:
        if self._pool.closed:
            raise RuntimeError(f"{self!r} is closed")

    def _reading(self, *, snapshot: bool = False) -> AbstractContextManager[Tx]:
        return self._transaction(_BEGIN_SNAPSHOT if snapshot else _BEGIN_READ)

    def _writing(self) -> AbstractContextManager[Tx]:
        return self._transaction(_BEGIN_WRITE)

    @contextmanager
    def _transaction(self, begin: str) -> Iterator[Tx]:
        """One transaction on a pooled connection: committed on success, rolled back on any exception,
        all of it under the client deadline."""
        conn = self._begin(begin)
        try:
            with self._deadline(conn), _committed(conn) as tx:
                yield tx
        finally:
            # A connection the watchdog shut down, or one left mid-transaction, is closed and replaced
            # by the pool rather than lent again.
            self._pool.putconn(conn)

    def _begin(self, begin: str) -> Connection:
        """A pooled connection with ``begin`` sent.

        A pooled connection may have died while idle (server restart, failover, idle timeout); that shows
        at BEGIN, before anything of this transaction was sent, so one retry on another connection is safe.
        The other idle ones are then probably dead too: the pool checks them before the retry, once a direct
        connection has shown that the server is back (see :meth:`_probe`).
        """
        for attempt in (1, 2):
            conn = self._take()
            watchdog = _Watchdog(conn, timeout=self._client_timeout_s)
            try:
                conn.execute(begin)
            except _UNAVAILABLE as exc:
                watchdog.stop()
                self._pool.putconn(conn)
                if watchdog.fired:
                    raise self._timed_out() from exc
                if attempt == 1:
                    logger.info("a pooled connection to %s was dead; reconnecting", self._where)
                    self._probe()  # a server that is down answers now, not after pool_timeout
                    self._pool.check()
                    continue
                raise self._unavailable(exc) from exc
            except BaseException:
                watchdog.stop()
                self._pool.putconn(conn)
                raise
            watchdog.stop()
            return conn
        raise AssertionError("unreachable")

    def _take(self) -> Connection:
        self._check_open()
        if self._unreachable:
            self._probe()
        try:
            return self._pool.getconn()
        except PoolClosed as exc:
            raise RuntimeError(f"{self!r} is closed") from exc
        except PoolTimeout as exc:
            raise BackendUnavailable(
                f"gallery database {self._where} is unavailable: no connection free within "
                f"{self._pool_timeout:g} s (all {self._pool_size} busy, or none could be opened); "
                "retry later",
                detail={"timeout_s": self._pool_timeout},
            ) from exc

    def _probe(self) -> None:
        """One direct connection attempt, for when the server seems gone: ``BackendUnavailable`` with
        libpq's reason if it is.

        The pool would only wait out ``pool_timeout`` while it reconnects in the background, so once a
        probe failed every caller probes first (a refused connection fails at once) until one succeeds.
        The flag is one bool written by whichever thread probed last: a stale read costs one wait or
        one extra probe, never a wrong answer.
        """
        try:
            conn = self._connect()
        except BackendUnavailable:
            self._unreachable = True
            raise
        self._unreachable = False
        _close_quietly(conn)

    @contextmanager
    def _deadline(self, conn: Connection) -> Iterator[None]:
        """Driver errors as ``BackendUnavailable``, and the client deadline on whatever runs inside."""
        watchdog = _Watchdog(conn, timeout=self._client_timeout_s)
        try:
            with self._translated():
                yield
        except BackendUnavailable as exc:
            if watchdog.fired:
                raise self._timed_out() from exc
            raise
        finally:
            watchdog.stop()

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
        self, tx: Tx, kind: ChangeKind, *, person_id: str | None = None, face_ids: Sequence[str] = ()
    ) -> None:
        """Append to the change sequence and announce it, inside the caller's transaction."""
        # Last step before COMMIT, so the lock (see the module docstring) is held as briefly as possible.
        tx.run("LOCK TABLE changes IN EXCLUSIVE MODE")
        tx.value(
            "WITH c AS (INSERT INTO changes (kind, person_id, face_ids) VALUES (?, ?, ?::text[]) "
            "RETURNING seq) SELECT seq, pg_notify(?, seq::text) FROM c",
            (kind, person_id, list(face_ids), CHANNEL),
        )

    def _migrate(self, conn: Connection) -> None:
        """Create or upgrade the schema on ``conn``. Idempotent, and race-free between replicas."""
        with self._deadline(conn), _committed(conn, begin=_BEGIN_WRITE) as tx:
            schema = self._schema if self._schema is not None else str(tx.value("SELECT current_schema()"))
            # Per schema, so tests (one schema each) and separate galleries in one database do not queue.
            key = zlib.crc32(f"activeface-gallery:{schema}".encode()) - 2**31
            # Waiting for another replica's migration (an index build over every face) is no stuck lock:
            # only statement_timeout bounds it.
            tx.run("SET LOCAL lock_timeout = 0")
            tx.run("SELECT pg_advisory_xact_lock(?)", (key,))
            if self._schema is not None:
                conn.execute(sql.SQL("CREATE SCHEMA IF NOT EXISTS {}").format(sql.Identifier(self._schema)))
            has_table = tx.exists(
                "SELECT 1 FROM pg_tables WHERE schemaname = ? AND tablename = 'schema_version'", (schema,)
            )
            version = int(tx.value("SELECT version FROM schema_version")) if has_table else 0
            self._upgrade(tx, version, extra=_CHANGES_MIGRATIONS)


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
        with self._store._deadline(self._conn), _committed(self._conn, begin=_BEGIN_SNAPSHOT) as tx:
            return _read_changes(tx, after, limit)

    def head(self) -> int:
        """The highest committed change seq (0 for a new store)."""
        with self._store._deadline(self._conn):
            return int(Tx(self._conn, POSTGRES).value(_HEAD))

    def close(self) -> None:
        """Close the connection (idempotent). Never raises: it runs on error paths."""
        try:
            self._conn.close()
        except Exception:
            logger.debug("closing a gallery change feed failed", exc_info=True)


def _read_changes(tx: Tx, after: int, limit: int) -> ChangeBatch:
    head = int(tx.value(_HEAD))
    rows = tx.rows(
        "SELECT seq, kind, person_id, face_ids, at FROM changes WHERE seq > ? ORDER BY seq LIMIT ?",
        (after, limit),
    )
    changes = tuple(
        Change(seq=int(seq), kind=kind, person_id=pid, face_ids=tuple(fids or ()), at=at)
        for seq, kind, pid, fids, at in rows
    )
    person_ids = sorted({c.person_id for c in changes if c.person_id is not None})
    face_ids = sorted({f for c in changes for f in c.face_ids})
    names: dict[str, str | None] = dict.fromkeys(person_ids)
    if person_ids:
        names.update(tx.rows("SELECT id, name FROM persons WHERE id = ANY(?::text[])", (person_ids,)))
    faces: dict[str, FaceSample | None] = dict.fromkeys(face_ids)
    if face_ids:
        for row in tx.rows(f"SELECT {FACE_COLUMNS} FROM faces f WHERE f.id = ANY(?::text[])", (face_ids,)):
            face = face_of(row, POSTGRES)
            faces[face.id] = face
    pruned = tx.row("SELECT value FROM meta WHERE key = ?", (_PRUNED_KEY,))
    corrections = None
    if any(c.kind in _CORRECTION_KINDS for c in changes):
        corrections = tuple(
            correction_of(row, POSTGRES)
            for row in tx.rows(f"SELECT {CORRECTION_COLUMNS} FROM corrections c ORDER BY c.created_at, c.id")
        )
    return ChangeBatch(
        corrections=corrections,
        changes=changes,
        faces=faces,
        names=names,
        head=head,
        fingerprint=fingerprint_of(tx),
        pruned_through=int(pruned[0]) if pruned is not None else 0,
    )


@contextmanager
def _committed(conn: Connection, *, begin: str | None = None) -> Iterator[Tx]:
    """The block as one transaction on ``conn`` (opened with ``begin``, or already open): committed if it
    ends normally, rolled back if it raises."""
    if begin is not None:
        conn.execute(begin)
    try:
        yield Tx(conn, POSTGRES)
        conn.execute("COMMIT")
    except BaseException:
        _rollback_quietly(conn)
        raise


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
