"""Corrections in every store (issue 22): stored with who and when, unique per answer, listed, deleted,
gone with their person and with a re-embedding, and a version that changes with the set (what a
process that follows no change feed reads)."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import numpy as np
import pytest

from common.errors import CorrectionExists, CorrectionNotFound, IdentityNotFound
from gallery.store import GalleryStore, SqliteStore
from gallery.store._sql import MIGRATIONS, SCHEMA_VERSION
from gallery.store.sqlite import SQLITE
from tests.factories import enroll, unit_embeddings
from tests.gallery.conftest import Backend
from tests.gallery.helpers import run_threads


def test_round_trip_with_author_and_time(store: GalleryStore, rng: np.random.Generator) -> None:
    person = enroll(store, rng, faces=1).person
    vectors = unit_embeddings(rng, 3)
    version = store.corrections_version()
    made = store.add_correction(
        person_id=person.id, embeddings=vectors, origin="session", source="s1", created_by="robot-7"
    )
    assert store.corrections_version() != version
    [listed] = store.list_corrections()
    assert listed == made
    assert (listed.person_id, listed.origin, listed.source, listed.created_by) == (
        person.id, "session", "s1", "robot-7",
    )  # fmt: skip
    assert listed.created_at.tzinfo is not None
    np.testing.assert_array_equal(listed.embeddings, vectors)
    assert not listed.embeddings.flags.writeable
    assert store.list_corrections(person_id="someone-else") == []


def test_unknown_person_and_duplicates_are_refused(store: GalleryStore, rng: np.random.Generator) -> None:
    person = enroll(store, rng, faces=1).person
    vector = unit_embeddings(rng, 1)
    with pytest.raises(IdentityNotFound):
        store.add_correction(
            person_id="nobody", embeddings=vector, origin="image", source="d", created_by=None
        )
    first = store.add_correction(
        person_id=person.id, embeddings=vector, origin="image", source="d", created_by=None
    )
    with pytest.raises(CorrectionExists) as caught:
        store.add_correction(
            person_id=person.id, embeddings=vector, origin="image", source="d", created_by="x"
        )
    assert caught.value.detail["existing_correction"] == first.id
    # The same source under the other origin, or for another person, is another answer.
    store.add_correction(
        person_id=person.id, embeddings=vector, origin="session", source="d", created_by=None
    )
    assert len(store.list_corrections()) == 2
    with pytest.raises(ValueError):
        store.add_correction(
            person_id=person.id, embeddings=vector[0], origin="image", source="e", created_by=None
        )


def test_concurrent_corrections_of_one_answer_store_one(backend: Backend, rng: np.random.Generator) -> None:
    first = backend.open()
    person = enroll(first, rng, faces=1).person
    stores = [first] if backend.name == "memory" else [first, backend.open()]
    vector = unit_embeddings(rng, 1)
    outcomes: list[str] = []

    def correct(i: int) -> None:
        try:
            stores[i % len(stores)].add_correction(
                person_id=person.id, embeddings=vector, origin="session", source="same", created_by=str(i)
            )
            outcomes.append("stored")
        except CorrectionExists:
            outcomes.append("exists")

    run_threads(correct, 6)
    assert sorted(outcomes) == ["exists"] * 5 + ["stored"]
    assert len(first.list_corrections()) == 1


def test_delete_and_cascades(store: GalleryStore, rng: np.random.Generator) -> None:
    a = enroll(store, rng, faces=1).person
    b = enroll(store, rng, faces=1).person
    vector = unit_embeddings(rng, 1)
    ca = store.add_correction(person_id=a.id, embeddings=vector, origin="image", source="1", created_by=None)
    store.add_correction(person_id=b.id, embeddings=vector, origin="image", source="1", created_by=None)
    version = store.corrections_version()
    assert store.delete_correction(correction_id=ca.id).id == ca.id
    assert store.corrections_version() != version
    with pytest.raises(CorrectionNotFound):
        store.delete_correction(correction_id=ca.id)
    version = store.corrections_version()
    store.delete_person(person_id=b.id)
    assert store.list_corrections() == []
    assert store.corrections_version() != version


def test_a_reembedding_drops_the_corrections(store: GalleryStore, rng: np.random.Generator) -> None:
    enrolled = enroll(store, rng, faces=1)
    store.add_correction(
        person_id=enrolled.person.id,
        embeddings=unit_embeddings(rng, 1),
        origin="image",
        source="1",
        created_by=None,
    )
    version = store.corrections_version()
    store.replace_embeddings(embeddings={enrolled.faces[0].id: unit_embeddings(rng, 1)[0]}, fingerprint="new")
    assert store.list_corrections() == []
    assert store.corrections_version() != version


def test_corrections_survive_a_reopen(backend: Backend, rng: np.random.Generator) -> None:
    first = backend.open()
    person = enroll(first, rng, faces=1).person
    made = first.add_correction(
        person_id=person.id, embeddings=unit_embeddings(rng, 2), origin="session", source="s", created_by="k"
    )
    reopened = backend.reopen()
    assert reopened.list_corrections() == [made]
    assert reopened.corrections_version() == first.corrections_version()


def test_a_version_3_sqlite_gallery_migrates(tmp_path: Path) -> None:
    path = tmp_path / "v3.db"
    conn = sqlite3.connect(path, isolation_level=None)
    for statement in (*MIGRATIONS[0], *MIGRATIONS[1], *MIGRATIONS[2]):
        conn.execute(SQLITE.render(statement))
    conn.execute("UPDATE schema_version SET version = 3")
    conn.execute("INSERT INTO persons VALUES ('p1', 'Old', '{}', '2026-01-01T00:00:00.000000+00:00', "
                 "'2026-01-01T00:00:00.000000+00:00')")  # fmt: skip
    conn.close()
    with SqliteStore(path) as store:
        assert store.pragmas()["schema_version"] == SCHEMA_VERSION == 5
        assert store.list_corrections() == [] and store.corrections_version() == 0
        store.add_correction(
            person_id="p1",
            embeddings=np.eye(1, 128, dtype=np.float32),
            origin="image",
            source="x",
            created_by=None,
        )
        assert store.corrections_version() == 1
