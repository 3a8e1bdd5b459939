"""What only the PostgreSQL store promises: session settings, the change sequence and its notifications,
schema versioning, pooled connections that survive a server restart, and errors without secrets.

The contract suite (``test_contract.py``) already runs against this store; these tests need a server and
each gets its own schema (``postgres_schema`` in ``tests/gallery/conftest.py``).
"""

from __future__ import annotations

import contextlib
import threading
import time
import urllib.parse
import uuid
from collections.abc import Iterator

import numpy as np
import psycopg
import pytest
from psycopg import sql

import gallery.store._relational as relational_module
from common.errors import BackendUnavailable, IdentityNotFound, Unprocessable
from gallery.store import open_store
from gallery.store.postgres import CHANNEL, SCHEMA_VERSION, PostgresStore
from tests.factories import enroll, face_kwargs
from tests.gallery.helpers import run_threads

pytestmark = pytest.mark.postgres


def with_query(url: str, **params: str) -> str:
    parts = urllib.parse.urlsplit(url)
    query = urllib.parse.parse_qsl(parts.query) + list(params.items())
    return urllib.parse.urlunsplit(parts._replace(query=urllib.parse.urlencode(query)))


def with_password(url: str, password: str) -> str:
    parts = urllib.parse.urlsplit(url)
    host = parts.netloc.rpartition("@")[2]
    return urllib.parse.urlunsplit(parts._replace(netloc=f"{parts.username or 'postgres'}:{password}@{host}"))


@pytest.fixture
def store(postgres_url: str, postgres_schema: str) -> Iterator[PostgresStore]:
    with PostgresStore(postgres_url, schema=postgres_schema) as s:
        yield s


@pytest.fixture
def admin(postgres_url: str, postgres_schema: str) -> Iterator[psycopg.Connection[tuple[object, ...]]]:
    with psycopg.connect(postgres_url, autocommit=True) as conn:
        conn.execute("SELECT set_config('search_path', %s, false)", (postgres_schema,))
        yield conn


# --- settings and schema ----------------------------------------------------------------------------------


def test_session_settings_hold_on_every_thread(store: PostgresStore, postgres_schema: str) -> None:
    seen = [store.server_settings()]
    worker = threading.Thread(target=lambda: seen.append(store.server_settings()))
    worker.start()
    worker.join()

    expected = {
        "synchronous_commit": "on",
        "timezone": "UTC",
        "schema": postgres_schema,
        "schema_version": SCHEMA_VERSION,
    }
    assert seen == [expected, expected]


def test_replicas_starting_together_migrate_once(postgres_url: str, postgres_schema: str) -> None:
    stores: list[PostgresStore] = []
    lock = threading.Lock()

    def open_one(_: int) -> None:
        s = PostgresStore(postgres_url, schema=postgres_schema)
        with lock:
            stores.append(s)

    run_threads(open_one, 4)
    try:
        assert {s.server_settings()["schema_version"] for s in stores} == {SCHEMA_VERSION}
        stores[0].create_person(name="x", metadata={})
        assert stores[3].count_persons() == 1
    finally:
        for s in stores:
            s.close()


def test_newer_schema_is_refused(
    store: PostgresStore, postgres_url: str, admin: psycopg.Connection[tuple[object, ...]]
) -> None:
    admin.execute("UPDATE schema_version SET version = 99")
    with pytest.raises(BackendUnavailable, match="schema version 99"):
        PostgresStore(postgres_url, schema=store.schema)


# --- the change sequence ----------------------------------------------------------------------------------


def test_each_write_records_a_change_and_notifies_its_seq(
    postgres_url: str, postgres_schema: str, rng: np.random.Generator
) -> None:
    # Other schemas in this database notify on the same channel: keep only this store's notifications
    # (by the sending backend, found by a unique application_name).
    app = f"activeface-test-{uuid.uuid4().hex[:8]}"
    store = PostgresStore(with_query(postgres_url, application_name=app), schema=postgres_schema, pool_size=1)
    with psycopg.connect(postgres_url, autocommit=True) as listener:
        listener.execute(sql.SQL("LISTEN {}").format(sql.Identifier(CHANNEL)))
        e = enroll(store, rng, faces=1)
        store.update_person(person_id=e.person.id, name="Renamed")
        store.delete_face(person_id=e.person.id, face_id=e.faces[0].id)
        store.delete_person(person_id=e.person.id)
        row = listener.execute(
            "SELECT pid FROM pg_stat_activity WHERE application_name = %s", (app,)
        ).fetchone()
        assert row is not None
        payloads: list[str] = []
        for n in listener.notifies(timeout=5):
            if n.pid == row[0]:
                payloads.append(n.payload)
            if len(payloads) == 5:
                break

    feed = store.open_change_feed()
    try:
        batch = feed.read(after=0)
    finally:
        feed.close()
    assert [(c.kind, c.person_id, c.face_ids) for c in batch.changes] == [
        ("create_person", e.person.id, ()),
        ("add_face", e.person.id, (e.faces[0].id,)),
        ("update_person", e.person.id, ()),
        ("delete_face", e.person.id, (e.faces[0].id,)),
        ("delete_person", e.person.id, ()),
    ]
    assert payloads == [str(c.seq) for c in batch.changes]
    assert store.last_change_seq() == batch.changes[-1].seq == batch.head
    # The state the batch carries is the current one: both gone.
    assert batch.faces == {e.faces[0].id: None} and batch.names == {e.person.id: None}
    store.close()


def test_failed_writes_record_nothing(store: PostgresStore, rng: np.random.Generator) -> None:
    store.create_person(name="x", metadata={}, person_id="taken")
    before = store.last_change_seq()

    with pytest.raises(IdentityNotFound):
        store.add_face(person_id="nobody", **face_kwargs(rng))
    with pytest.raises(Exception, match="already exists"):
        store.create_person(name="again", metadata={}, person_id="taken")
    with pytest.raises(IdentityNotFound):
        store.delete_person(person_id="nobody")

    assert store.last_change_seq() == before
    assert store.count_faces() == 0


def test_readers_never_skip_a_seq_while_writers_race(store: PostgresStore, rng: np.random.Generator) -> None:
    # The property the follower depends on: a seq becomes visible only after every lower one, so reading
    # "seq > last seen" while writers commit concurrently never skips one for good.
    person = store.create_person(name="many", metadata={})
    start = store.last_change_seq()
    seen: list[int] = []
    done = threading.Event()

    def follow() -> None:
        feed = store.open_change_feed()
        try:
            position = start
            while True:
                finished = done.is_set()
                batch = feed.read(after=position)
                seen.extend(c.seq for c in batch.changes)
                position = batch.last_seq or position
                if finished and batch.last_seq is None:
                    return
        finally:
            feed.close()

    reader = threading.Thread(target=follow)
    reader.start()

    def write(worker: int) -> None:
        local = np.random.default_rng(worker)
        for _ in range(15):
            store.add_face(person_id=person.id, **face_kwargs(local, with_image=False))

    try:
        run_threads(write, 6)
    finally:
        done.set()
        reader.join(30)

    feed = store.open_change_feed()
    try:
        everything = [c.seq for c in feed.read(after=start, limit=10_000).changes]
    finally:
        feed.close()
    assert len(everything) == 90
    assert seen == everything  # in order, none skipped, none twice


def test_delete_person_racing_add_face_leaves_no_orphan(
    store: PostgresStore, rng: np.random.Generator
) -> None:
    # Either the face was added first (and is in the deleted ids, so indexes drop it), or the add fails.
    for _ in range(10):
        person = store.create_person(name="racy", metadata={})
        added, deleted = race_add_and_delete(store, person.id, rng)
        assert set(added) <= set(deleted)
    assert store.count_faces() == 0


def race_add_and_delete(
    store: PostgresStore, person_id: str, rng: np.random.Generator
) -> tuple[list[str], list[str]]:
    added: list[str] = []
    deleted: list[str] = []

    def work(i: int) -> None:
        if i == 0:
            with contextlib.suppress(IdentityNotFound):
                added.append(store.add_face(person_id=person_id, **face_kwargs(rng)).id)
        else:
            deleted.extend(store.delete_person(person_id=person_id))

    run_threads(work, 2)
    return added, deleted


# --- connections ------------------------------------------------------------------------------------------


def test_dead_pooled_connections_are_replaced(postgres_url: str, postgres_schema: str) -> None:
    app = f"activeface-test-{uuid.uuid4().hex[:8]}"
    with PostgresStore(with_query(postgres_url, application_name=app), schema=postgres_schema) as s:
        s.create_person(name="before", metadata={})
        with psycopg.connect(postgres_url, autocommit=True) as admin:
            killed = admin.execute(
                "SELECT count(pg_terminate_backend(pid)) FROM pg_stat_activity WHERE application_name = %s",
                (app,),
            ).fetchone()
        assert killed is not None and killed[0] >= 1  # as a server restart would
        time.sleep(0.05)

        assert s.count_persons() == 1  # no error: the dead connection was replaced once
        s.create_person(name="after", metadata={})
        assert s.count_persons() == 2


def test_stuck_database_times_out_as_backend_unavailable(
    postgres_url: str, postgres_schema: str, admin: psycopg.Connection[tuple[object, ...]]
) -> None:
    with PostgresStore(postgres_url, schema=postgres_schema, statement_timeout=0.2) as s:
        s.count_persons()
        admin.execute("BEGIN")
        admin.execute("LOCK TABLE persons IN ACCESS EXCLUSIVE MODE")
        try:
            with pytest.raises(BackendUnavailable, match="statement timeout") as err:
                s.count_persons()
            assert err.value.detail == {"sqlstate": "57014"}
        finally:
            admin.execute("ROLLBACK")
        assert s.count_persons() == 0


def test_exhausted_pool_is_backend_unavailable(postgres_url: str, postgres_schema: str) -> None:
    with PostgresStore(postgres_url, schema=postgres_schema, pool_size=1, pool_timeout=0.1) as s:
        with s._transaction("BEGIN READ ONLY"):  # the only connection, held
            errors: list[BaseException] = []
            worker = threading.Thread(target=lambda: _capture(errors, s.count_persons))
            worker.start()
            worker.join(5)
        assert len(errors) == 1 and isinstance(errors[0], BackendUnavailable)
        assert "busy" in str(errors[0])
        assert s.count_persons() == 0  # free again


def _capture(errors: list[BaseException], call: object) -> None:
    try:
        call()  # type: ignore[operator]
    except BaseException as exc:
        errors.append(exc)


def test_unreachable_server_is_backend_unavailable_without_the_password() -> None:
    # Loopback port 1: nothing listens, so the connection is refused at once.
    with pytest.raises(BackendUnavailable) as err:
        PostgresStore("postgresql://activeface:hunter2@127.0.0.1:1/gallery", connect_timeout=2)

    assert "hunter2" not in str(err.value)
    assert "postgresql://127.0.0.1:1/gallery" in str(err.value)
    assert isinstance(err.value.__cause__, psycopg.OperationalError)


def test_repr_names_host_and_database_only(postgres_url: str, postgres_schema: str) -> None:
    # The test server trusts loopback, so a password in the URL is accepted and ignored.
    with PostgresStore(with_password(postgres_url, "hunter2"), schema=postgres_schema) as s:
        text = repr(s)
    assert (
        "hunter2" not in text and postgres_schema in text and text.startswith("PostgresStore(postgresql://")
    )


def test_closed_store_refuses_use(store: PostgresStore) -> None:
    store.close()
    store.close()
    with pytest.raises(RuntimeError, match="closed"):
        store.open_change_feed()


# --- input the driver cannot carry ------------------------------------------------------------------------


def test_nul_characters(store: PostgresStore, rng: np.random.Generator) -> None:
    with pytest.raises(Unprocessable):
        store.create_person(name="a\x00b", metadata={})
    person = store.create_person(name="ok", metadata={"nul": "a\x00b"})  # JSON escapes it
    assert store.get_person(person_id=person.id).metadata == {"nul": "a\x00b"}
    with pytest.raises(IdentityNotFound):
        store.get_person(person_id="a\x00b")
    with pytest.raises(IdentityNotFound):
        store.add_face(person_id="a\x00b", **face_kwargs(rng))


def test_iteration_pages_through_batches(
    store: PostgresStore, rng: np.random.Generator, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(relational_module, "_BATCH", 2)
    enrolled = [enroll(store, rng, faces=1) for _ in range(5)]

    assert [p.id for p in store.iter_all_persons()] == [e.person.id for e in enrolled]
    assert [f.id for f in store.iter_all_faces()] == [e.faces[0].id for e in enrolled]


# --- URLs -------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("scheme", ["postgresql", "postgres", "postgresql+psycopg"])
def test_open_store_urls(postgres_url: str, postgres_schema: str, scheme: str) -> None:
    url = with_query(postgres_url, schema=postgres_schema).replace("postgresql", scheme, 1)
    s = open_store(url)
    try:
        assert isinstance(s, PostgresStore) and s.schema == postgres_schema
        assert s.server_settings()["schema"] == postgres_schema
    finally:
        s.close()


def test_malformed_url_does_not_echo_the_password() -> None:
    with pytest.raises(ValueError) as err:
        PostgresStore("postgresql://u:hunter2@127.0.0.1:5432/db?no_such_option=1")
    assert "hunter2" not in str(err.value)


# --- server-side bounds (issue 25.1) --------------------------------------------------------------------


def test_server_side_bounds_hold_on_every_connection(postgres_url: str, postgres_schema: str) -> None:
    with PostgresStore(
        postgres_url, schema=postgres_schema, lock_timeout=1.5, idle_in_transaction_timeout=4
    ) as s:
        assert s.server_bounds() == {
            "statement_timeout": "30s",
            "lock_timeout": "1500ms",
            "idle_in_transaction_session_timeout": "4s",
            "tcp_keepalives_idle": "30",
            "tcp_keepalives_interval": "10",
            "tcp_keepalives_count": "3",
            "tcp_user_timeout": "10000",
        }


def test_a_session_frozen_holding_the_changes_lock_is_ended_by_the_server(
    postgres_url: str, postgres_schema: str
) -> None:
    """A replica cut off right after ``LOCK TABLE changes`` never sends ROLLBACK. Other writers fail fast
    (lock_timeout) instead of hanging, readiness's write probe says so, and the server ends the frozen
    session after idle_in_transaction_timeout, so writes succeed again within seconds."""
    bounds = {"lock_timeout": 0.5, "idle_in_transaction_timeout": 1.5}
    frozen_store = PostgresStore(postgres_url, schema=postgres_schema, **bounds)
    other = PostgresStore(postgres_url, schema=postgres_schema, **bounds)
    try:
        # A connection configured like the store's, left idle inside a write holding the lock: from the
        # server's side exactly what a partitioned replica leaves behind.
        frozen = frozen_store._connect()
        frozen.execute("BEGIN")
        frozen.execute("LOCK TABLE changes IN EXCLUSIVE MODE")
        frozen_at = time.monotonic()

        started = time.monotonic()
        with pytest.raises(BackendUnavailable) as caught:
            other.create_person(name="blocked", metadata={})
        assert time.monotonic() - started < 1.2  # lock_timeout, not statement_timeout (30 s)
        assert caught.value.detail == {"sqlstate": "55P03"}
        with pytest.raises(BackendUnavailable):
            other.check_writable()

        while True:
            try:
                other.create_person(name="after", metadata={})
                break
            except BackendUnavailable:
                assert time.monotonic() - frozen_at < 5.0, "writes still blocked"
        assert time.monotonic() - frozen_at < 1.5 + 1.0
        other.check_writable()
        assert [p.name for p in other.iter_all_persons()] == ["after"]
        with pytest.raises(psycopg.errors.IdleInTransactionSessionTimeout):  # the server ended it
            frozen.execute("SELECT 1")
        frozen.close()
    finally:
        frozen_store.close()
        other.close()


def test_prune_changes_keeps_the_newest_and_records_the_horizon(
    store: PostgresStore, admin: psycopg.Connection[tuple[object, ...]], rng: np.random.Generator
) -> None:
    enroll(store, rng, faces=3)  # create_person + 3 add_face
    head = store.last_change_seq()
    admin.execute("UPDATE changes SET at = at - interval '2 hours' WHERE seq < %s", (head - 1,))

    assert store.prune_changes(older_than_s=3600) == head - 2
    with store.open_change_feed() as feed:
        batch = feed.read(after=0)
    assert [c.seq for c in batch.changes] == [head - 1, head]
    assert batch.pruned_through == head - 2
    # Pruning everything still leaves the newest row: the head never goes back.
    assert store.prune_changes(older_than_s=0) == 1
    assert store.last_change_seq() == head
    with store.open_change_feed() as feed:
        assert feed.read(after=0).pruned_through == head - 1


def test_a_transaction_paused_past_the_idle_bound_is_backend_unavailable(
    postgres_url: str, postgres_schema: str
) -> None:
    # A replica paused by its VM (SIGSTOP) mid-write resumes to find its session ended: a 503, not a 500.
    with PostgresStore(postgres_url, schema=postgres_schema, idle_in_transaction_timeout=0.3) as s:
        with pytest.raises(BackendUnavailable), s._writing() as tx:
            tx.run("SELECT 1")
            time.sleep(0.8)
            tx.run("SELECT 1")
        assert s.create_person(name="later", metadata={}).name == "later"
