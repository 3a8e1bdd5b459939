"""Replicas in step: two Galleries on one PostgreSQL schema, each followed by a GallerySync.

What is promised: a write acknowledged by one replica is searchable (or gone) on the other within one
second, whether the notification arrives or not; the follower catches up after losing its connection;
and with the database unreachable, search keeps answering while writes raise ``BackendUnavailable``.
``Gallery.apply_changes`` itself is tested first, without a database.
"""

from __future__ import annotations

import contextlib
import logging
import socket
import threading
import time
import urllib.parse
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import pytest

from common.errors import BackendUnavailable
from gallery import Gallery
from gallery.service import IndexDelta
from gallery.store import MemoryStore
from gallery.store.postgres import ChangeFeed, PostgresStore
from gallery.sync import GallerySync
from tests.factories import FakeEmbedder, enroll, face_kwargs, unit_embedding

pytestmark = pytest.mark.usefixtures("index_kind")

FP = "sface-2021dec:test"
# Generous enough for a loaded CI machine, far below the 1 s promise when the notification is lost.
WITHIN_S = 1.0


# --- Gallery.apply_changes (no database) ------------------------------------------------------------------


def test_apply_changes_adds_removes_and_names_idempotently(rng: np.random.Generator) -> None:
    # Two galleries over one MemoryStore stand in for two replicas over one database.
    store = MemoryStore()
    writer = Gallery.open(store=store, embedder_fingerprint=FP)
    reader = Gallery.open(store=store, embedder_fingerprint=FP)
    e = enroll(writer, rng, faces=2)
    probe = e.faces[0].embedding[None, :]
    assert reader.search(embeddings=probe) == [[]]  # not followed yet

    delta = IndexDelta(faces={f.id: f for f in e.faces}, names={e.person.id: e.person.name})
    for _ in range(2):  # twice: the second application changes nothing
        assert reader.apply_changes(read=lambda: delta) is delta
        [[match]] = reader.search(embeddings=probe)
        assert (match.face_id, match.name) == (e.faces[0].id, e.person.name)

    writer.delete_face(person_id=e.person.id, face_id=e.faces[0].id)
    reader.apply_changes(read=lambda: IndexDelta(faces={e.faces[0].id: None}))
    assert [m.face_id for m in reader.search(embeddings=probe, k=5)[0]] == [e.faces[1].id]

    reader.apply_changes(read=lambda: IndexDelta(names={e.person.id: None}))
    assert reader.search(embeddings=probe, k=5) == [[]]  # a person without a name matches nothing


def test_apply_changes_reload_and_failed_read(rng: np.random.Generator) -> None:
    store = MemoryStore()
    writer = Gallery.open(store=store, embedder_fingerprint=FP)
    reader = Gallery.open(store=store, embedder_fingerprint=FP)
    e = enroll(writer, rng, faces=1)

    def broken() -> IndexDelta:
        raise BackendUnavailable("down")

    with pytest.raises(BackendUnavailable):
        reader.apply_changes(read=broken)
    reader.apply_changes(read=lambda: IndexDelta(reload=True))

    [[match]] = reader.search(embeddings=e.faces[0].embedding[None, :])
    assert match.person_id == e.person.id


# --- replicas over PostgreSQL -----------------------------------------------------------------------------


@dataclass
class Replica:
    """One service replica: its gallery (own store, own index) and the follower feeding the index."""

    gallery: Gallery
    store: PostgresStore
    follower: GallerySync


@pytest.fixture
def replicas(postgres_url: str, postgres_schema: str) -> Iterator[Callable[..., Replica]]:
    """Start replicas on one schema: ``replicas(url=None, **sync_options)``; all stopped afterwards."""
    started: list[Replica] = []

    def start(url: str | None = None, **options: object) -> Replica:
        store = PostgresStore(url or postgres_url, schema=postgres_schema, connect_timeout=2)
        since = store.last_change_seq()
        gallery = Gallery.open(store=store, embedder_fingerprint=FP)
        kwargs: dict[str, object] = {"poll_interval_s": 0.5, "backoff_initial_s": 0.05, "backoff_max_s": 0.2}
        kwargs.update(options)
        sync = GallerySync(gallery=gallery, store=store, since=since, **kwargs)  # type: ignore[arg-type]
        sync.start()
        replica = Replica(gallery=gallery, store=store, follower=sync)
        started.append(replica)
        assert eventually(lambda: sync.status.connected), "the follower did not connect"
        return replica

    yield start
    for replica in started:
        replica.follower.stop()
        replica.gallery.close()


def eventually(check: Callable[[], bool], *, timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if check():
            return True
        time.sleep(0.005)
    return check()


def seconds_until(check: Callable[[], bool], *, timeout: float = 5.0) -> float:
    """How long until ``check()`` holds; fails the test if it never does within ``timeout``."""
    started = time.monotonic()
    assert eventually(check, timeout=timeout), f"condition not reached within {timeout} s"
    return time.monotonic() - started


def finds(replica: Replica, vector: npt.NDArray[np.float32], face_id: str) -> bool:
    hits = replica.gallery.search(embeddings=vector[None, :], k=1)[0]
    return bool(hits) and hits[0].face_id == face_id and hits[0].distance < 1e-3


@pytest.mark.postgres
def test_enrollment_on_a_is_searchable_on_b_and_delete_on_b_leaves_a(
    replicas: Callable[..., Replica], rng: np.random.Generator
) -> None:
    a, b = replicas(), replicas()
    vector = unit_embedding(rng)

    person = a.gallery.create_person(name="Ada")
    face = a.gallery.add_face(person_id=person.id, **face_kwargs(rng, embedding=vector))
    assert finds(a, vector, face.id)  # the writer's own index: at once
    assert seconds_until(lambda: finds(b, vector, face.id)) < WITHIN_S
    assert b.gallery.search(embeddings=vector[None, :])[0][0].name == "Ada"

    b.gallery.delete_face(person_id=person.id, face_id=face.id)
    assert not finds(b, vector, face.id)
    assert seconds_until(lambda: not finds(a, vector, face.id)) < WITHIN_S


@pytest.mark.postgres
def test_synthetic_samples_follow_their_source_across_replicas(
    replicas: Callable[..., Replica], rng: np.random.Generator
) -> None:
    from gallery.models import Pose, SyntheticView

    a, b = replicas(), replicas()
    e = enroll(a.gallery, rng, faces=1)
    turned = unit_embedding(rng)
    [view] = a.gallery.add_synthetic_faces(
        source_face_id=e.faces[0].id,
        views=[SyntheticView(embedding=turned, pose=Pose(yaw=30.0, pitch=0.0, roll=0.0), yaw_delta=30.0)],
    )
    assert seconds_until(lambda: finds(b, turned, view.id)) < WITHIN_S
    assert b.gallery.search(embeddings=turned[None, :])[0][0].synthetic

    b.gallery.delete_face(person_id=e.person.id, face_id=e.faces[0].id)  # the source: its view goes too
    assert seconds_until(lambda: a.gallery.search(embeddings=turned[None, :], k=5) == [[]]) < WITHIN_S


@pytest.mark.postgres
def test_rename_and_delete_person_propagate(
    replicas: Callable[..., Replica], rng: np.random.Generator
) -> None:
    a, b = replicas(), replicas()
    e = enroll(a.gallery, rng, faces=3, name="Old")
    probe = e.faces[1].embedding

    assert seconds_until(lambda: finds(b, probe, e.faces[1].id)) < WITHIN_S
    a.gallery.update_person(person_id=e.person.id, name="New")
    assert seconds_until(lambda: b.gallery.search(embeddings=probe[None, :])[0][0].name == "New") < WITHIN_S

    b.gallery.delete_person(person_id=e.person.id)
    assert seconds_until(lambda: a.gallery.search(embeddings=probe[None, :], k=5) == [[]]) < WITHIN_S


@pytest.mark.postgres
def test_own_writes_come_back_as_no_ops(
    replicas: Callable[..., Replica], rng: np.random.Generator, caplog: pytest.LogCaptureFixture
) -> None:
    a = replicas()
    e = enroll(a.gallery, rng, faces=4)
    seq = a.store.last_change_seq()

    assert a.follower.wait_for(seq, timeout=WITHIN_S)
    assert len(a.gallery.search(embeddings=e.faces[0].embedding[None, :], k=10)[0]) == 4
    # set_fingerprint + create_person + 4 add_face: all read back, none changing anything.
    assert a.follower.status.applied == seq == 6
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]


@pytest.mark.postgres
def test_without_since_the_first_catch_up_reloads(
    postgres_url: str, postgres_schema: str, rng: np.random.Generator
) -> None:
    writer = Gallery.open(store=PostgresStore(postgres_url, schema=postgres_schema), embedder_fingerprint=FP)
    reader_store = PostgresStore(postgres_url, schema=postgres_schema)
    reader = Gallery.open(store=reader_store, embedder_fingerprint=FP)
    e = enroll(writer, rng, faces=1)  # after the reader loaded, before it follows
    sync = GallerySync(gallery=reader, store=reader_store)
    try:
        sync.start()
        assert sync.wait_for(reader_store.last_change_seq(), timeout=5)
        assert sync.status.reloads == 1
        assert reader.search(embeddings=e.faces[0].embedding[None, :])[0][0].face_id == e.faces[0].id
    finally:
        sync.stop()
        reader.close()
        writer.close()


@pytest.mark.postgres
def test_catch_up_after_the_listen_connection_is_killed(
    replicas: Callable[..., Replica], postgres_url: str, rng: np.random.Generator
) -> None:
    import psycopg

    a, b = replicas(), replicas(backoff_initial_s=0.3, backoff_max_s=0.3)
    pid = b.follower.status.listener_pid
    assert pid is not None

    with psycopg.connect(postgres_url, autocommit=True) as admin:
        assert admin.execute("SELECT pg_terminate_backend(%s)", (pid,)).fetchone() == (True,)
    # Written while B is disconnected (it waits 0.15-0.3 s before reconnecting): the notifications
    # are lost, and only the catch-up on reconnect can bring these faces to B.
    vectors = [unit_embedding(rng) for _ in range(3)]
    person = a.gallery.create_person(name="While away")
    faces = [a.gallery.add_face(person_id=person.id, **face_kwargs(rng, embedding=v)) for v in vectors]

    assert seconds_until(lambda: all(finds(b, v, f.id) for v, f in zip(vectors, faces, strict=True))) < 2.0
    assert eventually(lambda: b.follower.status.connected)  # published just after the catch-up
    status = b.follower.status
    assert status.reconnects >= 1 and status.listener_pid not in (None, pid)


@pytest.mark.postgres
def test_poll_finds_changes_when_notifications_never_arrive(
    replicas: Callable[..., Replica], rng: np.random.Generator, monkeypatch: pytest.MonkeyPatch
) -> None:
    def deaf_wait(self: ChangeFeed, *, timeout: float) -> bool:
        time.sleep(timeout)
        return False

    monkeypatch.setattr(ChangeFeed, "wait", deaf_wait)
    a, b = replicas(), replicas()
    vector = unit_embedding(rng)
    person = a.gallery.create_person(name="Polled")
    face = a.gallery.add_face(person_id=person.id, **face_kwargs(rng, embedding=vector))

    assert seconds_until(lambda: finds(b, vector, face.id)) < WITHIN_S


@pytest.mark.postgres
def test_database_down_search_works_writes_fail_then_catch_up(
    replicas: Callable[..., Replica], postgres_url: str, rng: np.random.Generator
) -> None:
    proxy = TcpProxy.to(postgres_url)
    try:
        a = replicas()
        b = replicas(url=proxy.url(postgres_url))  # B reaches the database only through the proxy
        before = unit_embedding(rng)
        person = a.gallery.create_person(name="Kept")
        kept = a.gallery.add_face(person_id=person.id, **face_kwargs(rng, embedding=before))
        assert seconds_until(lambda: finds(b, before, kept.id)) < WITHIN_S

        proxy.stop()  # the database is gone, as far as B can tell
        assert finds(b, before, kept.id)  # recognition answers from memory
        with pytest.raises(BackendUnavailable, match="unavailable"):
            b.gallery.add_face(person_id=person.id, **face_kwargs(rng))
        with pytest.raises(BackendUnavailable):
            b.gallery.create_person(name="Refused")
        assert eventually(lambda: not b.follower.status.connected)
        after = unit_embedding(rng)
        added = a.gallery.add_face(person_id=person.id, **face_kwargs(rng, embedding=after))
        time.sleep(0.3)
        assert not finds(b, after, added.id)
        assert finds(b, before, kept.id)

        proxy.start()
        assert seconds_until(lambda: finds(b, after, added.id)) < 2.0
        b.gallery.add_face(person_id=person.id, **face_kwargs(rng))  # writes work again
        assert eventually(lambda: b.follower.status.last_error is None)
    finally:
        proxy.stop()


@pytest.mark.postgres
def test_recreated_sequence_and_reembedding_reload(
    replicas: Callable[..., Replica],
    postgres_url: str,
    postgres_schema: str,
    rng: np.random.Generator,
    caplog: pytest.LogCaptureFixture,
) -> None:
    import psycopg
    from psycopg import sql

    a, b = replicas(), replicas()
    enroll(a.gallery, rng, faces=2)
    assert b.follower.wait_for(a.store.last_change_seq(), timeout=WITHIN_S)

    # The change history restarts (a restore): B notices the sequence went back and reloads.
    with psycopg.connect(postgres_url, autocommit=True) as admin:
        admin.execute(sql.SQL("TRUNCATE {}.changes RESTART IDENTITY").format(sql.Identifier(postgres_schema)))
    e = enroll(a.gallery, rng, faces=1)
    assert seconds_until(lambda: finds(b, e.faces[0].embedding, e.faces[0].id)) < 2.0
    # Status is published when a catch-up finishes, a moment after the index changed.
    assert eventually(lambda: b.follower.status.reloads >= 1)

    # A re-embeds: B reloads every vector and says loudly that its own embedder is now the wrong one.
    new = FakeEmbedder()
    a.gallery.reembed(embed=new.embed, embedder_fingerprint=new.fingerprint)
    [face] = a.gallery.list_faces(person_id=e.person.id)
    assert seconds_until(lambda: finds(b, face.embedding, face.id)) < 2.0
    assert eventually(lambda: any("now records embedder" in r.getMessage() for r in caplog.records))


# --- a TCP proxy that can play "the database went away" ---------------------------------------------------


class TcpProxy:
    """Forwards a loopback port to the PostgreSQL server; ``stop()`` drops every connection, as a dead
    server would, and ``start()`` accepts again on the same port."""

    def __init__(self, target: tuple[str, int]) -> None:
        self._target = target
        self._listener: socket.socket | None = None
        self._sockets: list[socket.socket] = []
        self._lock = threading.Lock()
        probe = socket.socket()
        probe.bind(("127.0.0.1", 0))
        self.port = int(probe.getsockname()[1])
        probe.close()
        self.start()

    @classmethod
    def to(cls, url: str) -> TcpProxy:
        parts = urllib.parse.urlsplit(url)
        return cls((parts.hostname or "127.0.0.1", parts.port or 5432))

    def url(self, url: str) -> str:
        parts = urllib.parse.urlsplit(url)
        auth = parts.netloc.rpartition("@")[0]
        return urllib.parse.urlunsplit(parts._replace(netloc=f"{auth}@127.0.0.1:{self.port}"))

    def start(self) -> None:
        listener = socket.socket()
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        listener.bind(("127.0.0.1", self.port))
        listener.listen()
        self._listener = listener
        threading.Thread(target=self._accept, args=(listener,), daemon=True).start()

    def stop(self) -> None:
        with self._lock:
            listener, self._listener = self._listener, None
            sockets, self._sockets = self._sockets, []
        for s in [listener, *sockets]:
            if s is None:
                continue
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
            s.close()

    def _accept(self, listener: socket.socket) -> None:
        while True:
            try:
                client, _ = listener.accept()
            except OSError:
                return
            try:
                upstream = socket.create_connection(self._target, timeout=2)
            except OSError:
                client.close()
                continue
            upstream.settimeout(None)
            with self._lock:
                self._sockets += [client, upstream]
            for src, dst in ((client, upstream), (upstream, client)):
                threading.Thread(target=_pump, args=(src, dst), daemon=True).start()


def _pump(src: socket.socket, dst: socket.socket) -> None:
    try:
        while data := src.recv(65536):
            dst.sendall(data)
    except OSError:
        pass
    finally:
        for s in (src, dst):
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)


# --- pruning and health (issue 25.5, 25.6) ----------------------------------------------------------------


@pytest.mark.postgres
def test_followers_prune_the_change_sequence(
    replicas: Callable[..., Replica], rng: np.random.Generator
) -> None:
    a = replicas(changes_retention_s=0.0, prune_interval_s=0.05)
    for _ in range(5):
        enroll(a.gallery, rng, faces=1)
    head = a.store.last_change_seq()

    with a.store.open_change_feed() as feed:
        assert eventually(lambda: len(feed.read(after=0).changes) == 1)
        assert feed.read(after=0).changes[0].seq == head  # the newest stays
    assert a.follower.status.pruned >= head - 1
    assert a.follower.status.reloads == 0  # it had read everything it pruned


@pytest.mark.postgres
def test_a_follower_back_after_its_changes_were_pruned_reloads(
    replicas: Callable[..., Replica], postgres_url: str, postgres_schema: str, rng: np.random.Generator
) -> None:
    a = replicas(changes_retention_s=None)
    away_store = PostgresStore(postgres_url, schema=postgres_schema)
    away = Gallery.open(store=away_store, embedder_fingerprint=FP)
    position = away_store.last_change_seq()
    # While it is away (paused longer than the retention), others write and prune what it never read.
    e = enroll(a.gallery, rng, faces=2)
    a.gallery.delete_face(person_id=e.person.id, face_id=e.faces[1].id)
    assert a.store.prune_changes(older_than_s=0) > 0

    back = GallerySync(gallery=away, store=away_store, since=position, poll_interval_s=0.1)
    try:
        back.start()
        assert back.wait_for(a.store.last_change_seq(), timeout=5)
        assert back.status.reloads == 1
        hits = away.search(embeddings=np.stack([f.embedding for f in e.faces]), k=1)
        assert hits[0][0].face_id == e.faces[0].id
        assert not hits[1] or hits[1][0].face_id != e.faces[1].id  # the deleted face stays deleted
    finally:
        back.stop()
        away.close()


@pytest.mark.postgres
def test_a_dead_follower_is_not_alive(
    replicas: Callable[..., Replica], caplog: pytest.LogCaptureFixture
) -> None:
    b = replicas()
    assert b.follower.alive
    b.gallery.close()  # a shutdown-order mistake: the thread ends (RuntimeError) instead of following
    assert eventually(lambda: not b.follower.alive)
    assert b.follower.status.running is False and b.follower.status.last_error
