"""Synthetic samples (pose-augmented enrollment) in every store: linked, counted, cascaded, durable."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import numpy as np
import pytest

import gallery.store.sqlite as sqlite_module
from common.errors import FaceNotFound
from gallery.models import Pose, SyntheticView
from gallery.store import GalleryStore, SqliteStore
from gallery.store._sql import MIGRATIONS
from tests.factories import enroll, unit_embedding
from tests.gallery.conftest import Backend


def views(rng: np.random.Generator, deltas: tuple[float, ...] = (-15.0, 15.0)) -> list[SyntheticView]:
    return [
        SyntheticView(embedding=unit_embedding(rng), pose=Pose(yaw=d, pitch=1.0, roll=0.5), yaw_delta=d)
        for d in deltas
    ]


def test_synthetic_samples_are_linked_and_counted(store: GalleryStore, rng: np.random.Generator) -> None:
    enrolled = enroll(store, rng, faces=2)
    source = enrolled.faces[0]
    rendered = views(rng, (-30.0, -15.0, 15.0))

    added = store.add_synthetic_faces(source_face_id=source.id, views=rendered)

    assert [f.source_face_id for f in added] == [source.id] * 3
    assert all(f.synthetic and not f.has_image for f in added)
    assert [f.view_delta for f in added] == [(-30.0, 0.0), (-15.0, 0.0), (15.0, 0.0)]
    assert {f.person_id for f in added} == {enrolled.person.id}
    assert {f.image_digest for f in added} == {source.image_digest}
    np.testing.assert_array_equal(store.get_face(face_id=added[1].id).embedding, rendered[1].embedding)
    assert store.get_face(face_id=added[0].id).pose == Pose(yaw=-30.0, pitch=1.0, roll=0.5)
    person = store.get_person(person_id=enrolled.person.id)
    assert (person.face_count, person.synthetic_face_count) == (2, 3)
    assert store.list_persons()[0][0].synthetic_face_count == 3
    assert (store.count_faces(), store.count_faces(synthetic=True), store.count_faces(synthetic=False)) == (
        5,
        3,
        2,
    )
    assert {f.id for f in store.iter_all_faces() if f.synthetic} == {f.id for f in added}
    assert not store.get_face(face_id=source.id).synthetic
    assert store.get_face_image(face_id=added[0].id) is None


def test_views_of_a_missing_or_synthetic_source_are_refused(
    store: GalleryStore, rng: np.random.Generator
) -> None:
    enrolled = enroll(store, rng, faces=1)
    added = store.add_synthetic_faces(source_face_id=enrolled.faces[0].id, views=views(rng))

    with pytest.raises(FaceNotFound):
        store.add_synthetic_faces(source_face_id="missing", views=views(rng))
    with pytest.raises(ValueError, match="synthetic"):
        store.add_synthetic_faces(source_face_id=added[0].id, views=views(rng))
    assert store.count_faces(synthetic=True) == 2


def test_deleting_the_source_deletes_its_views(store: GalleryStore, rng: np.random.Generator) -> None:
    enrolled = enroll(store, rng, faces=2)
    gone, kept = enrolled.faces
    gone_views = store.add_synthetic_faces(source_face_id=gone.id, views=views(rng))
    kept_views = store.add_synthetic_faces(source_face_id=kept.id, views=views(rng))

    deleted = store.delete_face(person_id=enrolled.person.id, face_id=gone.id)

    assert deleted[0] == gone.id and set(deleted) == {gone.id, *(f.id for f in gone_views)}
    remaining = {f.id for f in store.list_faces(person_id=enrolled.person.id)}
    assert remaining == {kept.id, *(f.id for f in kept_views)}
    person = store.get_person(person_id=enrolled.person.id)
    assert (person.face_count, person.synthetic_face_count) == (1, 2)

    # A synthetic sample alone can be deleted too; its source stays.
    assert store.delete_face(person_id=enrolled.person.id, face_id=kept_views[0].id) == [kept_views[0].id]
    assert store.get_face(face_id=kept.id).id == kept.id


def test_delete_person_and_delete_synthetic(store: GalleryStore, rng: np.random.Generator) -> None:
    a = enroll(store, rng, faces=1)
    b = enroll(store, rng, faces=1)
    a_views = store.add_synthetic_faces(source_face_id=a.faces[0].id, views=views(rng))
    b_views = store.add_synthetic_faces(source_face_id=b.faces[0].id, views=views(rng))

    assert set(store.delete_person(person_id=a.person.id)) == {a.faces[0].id, *(f.id for f in a_views)}
    # Real ids and unknown ids are ignored by delete_synthetic_faces.
    deleted = store.delete_synthetic_faces(face_ids=[b_views[0].id, b.faces[0].id, "missing"])

    assert deleted == [b_views[0].id]
    assert {f.id for f in store.iter_all_faces()} == {b.faces[0].id, b_views[1].id}


def test_replace_embeddings_rebuilds_views(store: GalleryStore, rng: np.random.Generator) -> None:
    enrolled = enroll(store, rng, faces=2)
    kept, dropped = enrolled.faces
    old = store.add_synthetic_faces(source_face_id=kept.id, views=views(rng))
    store.add_synthetic_faces(source_face_id=dropped.id, views=views(rng))
    fresh = views(rng, (-20.0, 20.0, 40.0))

    gone = store.replace_embeddings(
        embeddings={kept.id: unit_embedding(rng)},
        fingerprint="v2",
        synthetic={kept.id: fresh, dropped.id: views(rng)},  # views of an unlisted face are ignored
    )

    assert set(gone) >= {dropped.id, *(f.id for f in old)}
    now = [f for f in store.iter_all_faces() if f.synthetic]
    assert {f.source_face_id for f in now} == {kept.id}
    assert sorted(f.view_delta[0] for f in now if f.view_delta) == [-20.0, 20.0, 40.0]
    assert store.count_faces() == 4


def test_synthetic_samples_survive_a_restart(backend: Backend, rng: np.random.Generator) -> None:
    store = backend.open()
    enrolled = enroll(store, rng, faces=1)
    added = store.add_synthetic_faces(source_face_id=enrolled.faces[0].id, views=views(rng))
    store.close()

    reopened = backend.reopen()

    again = {f.id: f for f in reopened.iter_all_faces() if f.synthetic}
    assert set(again) == {f.id for f in added}
    assert {f.source_face_id for f in again.values()} == {enrolled.faces[0].id}
    assert reopened.get_person(person_id=enrolled.person.id).synthetic_face_count == 2
    deleted = reopened.delete_face(person_id=enrolled.person.id, face_id=enrolled.faces[0].id)
    assert set(deleted) == {enrolled.faces[0].id, *again}


def test_a_version_1_sqlite_gallery_migrates(tmp_path: Path, rng: np.random.Generator) -> None:
    path = tmp_path / "v1.db"
    conn = sqlite3.connect(path, isolation_level=None)
    for statement in MIGRATIONS[0]:
        conn.execute(sqlite_module.SQLITE.render(statement))
    conn.execute("UPDATE schema_version SET version = 1")
    conn.execute("INSERT INTO persons VALUES ('p1', 'Old', '{}', '2026-01-01T00:00:00.000000+00:00', "
                 "'2026-01-01T00:00:00.000000+00:00')")  # fmt: skip
    conn.execute(
        "INSERT INTO faces VALUES ('f1', 'p1', ?, 1.0, 2.0, 3.0, ?, '2026-01-01T00:00:00.000000+00:00')",
        (unit_embedding(rng).astype("<f4").tobytes(), "0" * 64),
    )
    conn.close()

    with SqliteStore(path) as store:
        assert store.pragmas()["schema_version"] == sqlite_module.SCHEMA_VERSION == 5
        [old] = store.list_faces(person_id="p1")
        assert (old.synthetic, old.view_delta) == (False, None)
        store.add_synthetic_faces(source_face_id="f1", views=views(rng))
        assert store.get_person(person_id="p1").synthetic_face_count == 2
        assert len(store.delete_face(person_id="p1", face_id="f1")) == 3
