"""Enrolment quality reports are stored with their sample on every store, and older galleries migrate."""

from __future__ import annotations

import sqlite3
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import psycopg
import pytest

import gallery.store._relational as relational_module
from gallery.models import FaceQuality, Pose, QualityShortfall, SyntheticView
from gallery.store import GalleryStore, SqliteStore
from gallery.store._sql import MIGRATIONS, SCHEMA_VERSION
from gallery.store.sqlite import SQLITE
from tests.factories import face_kwargs, unit_embedding
from tests.gallery.conftest import Backend

_FLAGGED = FaceQuality(
    eye_distance_px=9.5,
    face_px=31.0,
    sharpness=0.0123,
    yaw_deg=-61.25,
    pitch_deg=4.5,
    detector_score=0.71,
    embedding_norm=17.75,
    shortfalls=(QualityShortfall(measure="eye_distance_px", value=9.5, bar=12.0, rule="min"),),
)


def test_a_quality_report_round_trips_with_its_sample(backend: Backend, rng: np.random.Generator) -> None:
    store = backend.open()
    person = store.create_person(name="q", metadata={})
    face = store.add_face(person_id=person.id, quality=_FLAGGED, **face_kwargs(rng))
    plain = store.add_face(person_id=person.id, **face_kwargs(rng))

    assert face.quality == _FLAGGED and face.quality.flagged
    assert plain.quality is None
    for reader in (store, backend.open()) if backend.persistent else (store,):
        assert reader.get_face(face_id=face.id).quality == _FLAGGED
        listed = {f.id: f.quality for f in reader.list_faces(person_id=person.id)}
        assert listed == {face.id: _FLAGGED, plain.id: None}
        assert {f.id: f.quality for f in reader.iter_all_faces()} == listed


def test_synthetic_samples_have_no_report(store: GalleryStore, rng: np.random.Generator) -> None:
    person = store.create_person(name="q", metadata={})
    face = store.add_face(person_id=person.id, quality=_FLAGGED, **face_kwargs(rng))
    view = SyntheticView(embedding=unit_embedding(rng), pose=Pose(15.0, 0.0, 0.0), yaw_delta=15.0)
    [synthetic] = store.add_synthetic_faces(source_face_id=face.id, views=[view])
    assert synthetic.quality is None


def test_a_report_without_shortfalls_is_not_flagged() -> None:
    report = FaceQuality(
        eye_distance_px=40.0,
        face_px=110.0,
        sharpness=0.2,
        yaw_deg=0.0,
        pitch_deg=0.0,
        detector_score=0.9,
        embedding_norm=25.0,
    )
    assert not report.flagged
    assert FaceQuality.from_json(report.to_json()) == report
    assert FaceQuality.from_json(_FLAGGED.to_json()) == _FLAGGED


# --- the 3 -> 4 migration: samples stored before reports existed read as "no report" ----------------------


def _insert_v3_face(
    conn: sqlite3.Connection | psycopg.Connection, rng: np.random.Generator, mark: str
) -> None:
    stamp = "2026-01-01T00:00:00.000000+00:00"
    conn.execute(f"INSERT INTO persons VALUES ('p1', 'Old', '{{}}', {mark}, {mark})", (stamp, stamp))
    conn.execute(
        "INSERT INTO faces (id, person_id, embedding, yaw, pitch, roll, image_digest, created_at) "
        f"VALUES ('f1', 'p1', {mark}, 0, 0, 0, {mark}, {mark})",
        (unit_embedding(rng).astype("<f4").tobytes(), "a" * 64, stamp),
    )


def _check_migrated(store: GalleryStore, rng: np.random.Generator) -> None:
    [old] = store.list_faces(person_id="p1")
    assert old.id == "f1" and old.quality is None
    new = store.add_face(person_id="p1", quality=_FLAGGED, **face_kwargs(rng))
    assert store.get_face(face_id=new.id).quality == _FLAGGED


def test_a_version_3_sqlite_gallery_migrates(tmp_path: Path, rng: np.random.Generator) -> None:
    path = tmp_path / "v3.db"
    conn = sqlite3.connect(path, isolation_level=None)
    for statement in (*MIGRATIONS[0], *MIGRATIONS[1], *MIGRATIONS[2]):
        conn.execute(SQLITE.render(statement))
    conn.execute("UPDATE schema_version SET version = 3")
    _insert_v3_face(conn, rng, "?")
    conn.close()

    with SqliteStore(path) as store:
        assert store.pragmas()["schema_version"] == SCHEMA_VERSION == 5
        _check_migrated(store, rng)


@pytest.fixture
def v3_postgres(
    postgres_url: str, postgres_schema: str, monkeypatch: pytest.MonkeyPatch
) -> Iterator[tuple[str, str]]:
    from gallery.store.postgres import PostgresStore

    # A store of the previous release: the same migrations, stopped at version 3.
    with monkeypatch.context() as patched:
        patched.setattr(relational_module, "SCHEMA_VERSION", 3)
        PostgresStore(postgres_url, schema=postgres_schema).close()
    yield postgres_url, postgres_schema


@pytest.mark.postgres
def test_a_version_3_postgres_gallery_migrates(
    v3_postgres: tuple[str, str], rng: np.random.Generator
) -> None:
    from gallery.store.postgres import PostgresStore

    url, schema = v3_postgres
    with psycopg.connect(url, autocommit=True) as conn:
        conn.execute("SELECT set_config('search_path', %s, false)", (schema,))
        assert conn.execute("SELECT version FROM schema_version").fetchone() == (3,)
        _insert_v3_face(conn, rng, "%s")

    with PostgresStore(url, schema=schema) as store:
        assert store.server_settings()["schema_version"] == SCHEMA_VERSION
        _check_migrated(store, rng)
