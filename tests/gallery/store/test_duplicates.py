"""One real sample per (image, person), enforced by every store; the schema migration that adds it.

Issue 25 (4): the same image sent to two replicas at once was stored twice. The check now sits in the
store, atomically with the insert (a unique index on the SQL stores), so any number of concurrent
uploads of one image for one person store exactly one sample; other persons may share the bytes.
"""

from __future__ import annotations

import sqlite3
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import psycopg
import pytest

import gallery.store._relational as relational_module
from common.errors import DuplicateFace
from gallery.models import Pose, SyntheticView
from gallery.store import GalleryStore, SqliteStore
from gallery.store._sql import MIGRATIONS, SCHEMA_VERSION
from gallery.store.sqlite import SQLITE
from tests.factories import face_kwargs, image_bytes, unit_embedding
from tests.gallery.conftest import Backend
from tests.gallery.helpers import run_threads


def test_the_same_image_twice_for_one_person_is_refused(
    store: GalleryStore, rng: np.random.Generator
) -> None:
    person = store.create_person(name="a", metadata={})
    other = store.create_person(name="b", metadata={})
    image = image_bytes(rng)
    first = store.add_face(person_id=person.id, **face_kwargs(rng, image=image))

    with pytest.raises(DuplicateFace) as caught:
        store.add_face(person_id=person.id, **face_kwargs(rng, image=image))

    assert caught.value.detail["existing_face"]["id"] == first.id
    # Another person may be enrolled from the same bytes (the API warns about it).
    shared = store.add_face(person_id=other.id, **face_kwargs(rng, image=image))
    # Synthetic views carry their source's digest, and are no duplicates.
    store.add_synthetic_faces(source_face_id=first.id, views=[_view(rng, 15.0)])
    assert [f.id for f in store.faces_with_digest(image_digest=first.image_digest)] == [first.id, shared.id]
    assert store.faces_with_digest(image_digest="f" * 64) == []
    assert store.count_faces(synthetic=False) == 2


def test_concurrent_identical_uploads_store_one_sample(backend: Backend, rng: np.random.Generator) -> None:
    # Two stores on one database are two replicas (the memory store is one process: one store).
    stores = [backend.open()] + ([backend.open()] if backend.persistent else [])
    person = stores[0].create_person(name="a", metadata={})
    image = image_bytes(rng)
    kwargs = [face_kwargs(rng, image=image) for _ in range(8)]
    stored: list[str] = []
    refused: list[str] = []

    def upload(i: int) -> None:
        try:
            stored.append(stores[i % len(stores)].add_face(person_id=person.id, **kwargs[i]).id)
        except DuplicateFace as exc:
            refused.append(exc.detail["existing_face"]["id"])

    run_threads(upload, 8)

    assert len(stored) == 1 and refused == [stored[0]] * 7
    assert [f.id for f in stores[0].list_faces(person_id=person.id)] == stored


def test_check_writable_on_a_healthy_store(store: GalleryStore) -> None:
    store.check_writable()


def _view(rng: np.random.Generator, delta: float) -> SyntheticView:
    return SyntheticView(
        embedding=unit_embedding(rng), pose=Pose(delta, 0.0, 0.0), yaw_delta=delta, pitch_delta=0.0
    )


# --- the 2 -> 3 migration keeps samples stored twice before it ----------------------------------------------


def _insert_v2_rows(
    execute: Callable[[str, Sequence[Any]], object], rng: np.random.Generator, placeholder: str
) -> None:
    """A person with one image stored three times and one stored once, in a version-2 schema."""
    stamp = "2026-01-01T00:00:00.000000+00:00"
    execute("INSERT INTO persons VALUES ('p1', 'Old', '{}', ?, ?)".replace("?", placeholder), (stamp, stamp))
    for face_id, digest in (("f1", "a" * 64), ("f2", "a" * 64), ("f3", "b" * 64), ("f4", "a" * 64)):
        execute(
            "INSERT INTO faces (id, person_id, embedding, yaw, pitch, roll, image_digest, created_at) "
            "VALUES (?, 'p1', ?, 0, 0, 0, ?, ?)".replace("?", placeholder),
            (face_id, unit_embedding(rng).astype("<f4").tobytes(), digest, stamp),
        )


def _check_migrated(store: GalleryStore, rng: np.random.Generator) -> None:
    # Nothing stored is lost: all four samples are still there, and the oldest copy is the one named.
    assert sorted(f.id for f in store.list_faces(person_id="p1")) == ["f1", "f2", "f3", "f4"]
    assert [f.id for f in store.faces_with_digest(image_digest="a" * 64)] == ["f1", "f2", "f4"]
    with pytest.raises(DuplicateFace) as caught:
        store.add_face(
            person_id="p1", embedding=unit_embedding(rng), pose=Pose(0.0, 0.0, 0.0), image_digest="a" * 64
        )
    assert caught.value.detail["existing_face"]["id"] == "f1"
    with pytest.raises(DuplicateFace):
        store.add_face(
            person_id="p1", embedding=unit_embedding(rng), pose=Pose(0.0, 0.0, 0.0), image_digest="b" * 64
        )
    store.add_face(
        person_id="p1", embedding=unit_embedding(rng), pose=Pose(0.0, 0.0, 0.0), image_digest="c" * 64
    )


def test_a_version_2_sqlite_gallery_with_duplicates_migrates(
    tmp_path: Path, rng: np.random.Generator
) -> None:
    path = tmp_path / "v2.db"
    conn = sqlite3.connect(path, isolation_level=None)
    for statement in (*MIGRATIONS[0], *MIGRATIONS[1]):
        conn.execute(SQLITE.render(statement))
    conn.execute("UPDATE schema_version SET version = 2")
    _insert_v2_rows(conn.execute, rng, "?")
    conn.close()

    with SqliteStore(path) as store:
        assert store.pragmas()["schema_version"] == SCHEMA_VERSION
        _check_migrated(store, rng)


@pytest.fixture
def v2_postgres(
    postgres_url: str, postgres_schema: str, monkeypatch: pytest.MonkeyPatch
) -> Iterator[tuple[str, str]]:
    from gallery.store.postgres import PostgresStore

    # A store of the previous release: the same migrations, stopped at version 2.
    with monkeypatch.context() as patched:
        patched.setattr(relational_module, "SCHEMA_VERSION", 2)
        PostgresStore(postgres_url, schema=postgres_schema).close()
    yield postgres_url, postgres_schema


@pytest.mark.postgres
def test_a_version_2_postgres_gallery_with_duplicates_migrates(
    v2_postgres: tuple[str, str], rng: np.random.Generator
) -> None:
    from gallery.store.postgres import PostgresStore

    url, schema = v2_postgres
    with psycopg.connect(url, autocommit=True) as conn:
        conn.execute("SELECT set_config('search_path', %s, false)", (schema,))
        assert conn.execute("SELECT version FROM schema_version").fetchone() == (2,)
        _insert_v2_rows(conn.execute, rng, "%s")

    with PostgresStore(url, schema=schema) as store:
        assert store.server_settings()["schema_version"] == SCHEMA_VERSION
        _check_migrated(store, rng)
