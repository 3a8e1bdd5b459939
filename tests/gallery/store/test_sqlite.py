"""What only the SQLite store promises: durability settings, schema versioning, error translation."""

from __future__ import annotations

import sqlite3
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import numpy as np
import pytest

import gallery.store._relational as relational_module
import gallery.store.sqlite as sqlite_module
from common.errors import BackendUnavailable
from gallery.store import SqliteStore
from tests.factories import enroll, face_kwargs


def test_connection_settings_hold_on_every_thread(tmp_path: Path) -> None:
    with SqliteStore(tmp_path / "g.db") as store:
        seen: list[dict[str, object]] = [store.pragmas()]
        worker = threading.Thread(target=lambda: seen.append(store.pragmas()))
        worker.start()
        worker.join()

    expected = {
        "journal_mode": "wal",
        "synchronous": 2,
        "foreign_keys": 1,
        "schema_version": sqlite_module.SCHEMA_VERSION,
    }
    assert seen == [expected, expected]  # synchronous 2 == FULL


def test_creates_missing_folders(tmp_path: Path) -> None:
    with SqliteStore(tmp_path / "a" / "b" / "g.db") as store:
        assert store.count_persons() == 0
    assert (tmp_path / "a" / "b" / "g.db").is_file()


def test_refuses_in_memory_database() -> None:
    with pytest.raises(ValueError, match="MemoryStore"):
        SqliteStore(":memory:")


def test_acknowledged_writes_survive_a_crash(tmp_path: Path) -> None:
    # The child commits, then dies without closing anything (no atexit, no WAL checkpoint).
    db = tmp_path / "g.db"
    child = textwrap.dedent(
        """
        import os, sys
        import numpy as np
        from gallery.models import Pose
        from gallery.store.sqlite import SqliteStore
        store = SqliteStore(sys.argv[1])
        person = store.create_person(name="crash", metadata={"k": 1})
        store.add_face(person_id=person.id, embedding=np.full(128, 128 ** -0.5, np.float32),
                       pose=Pose(1.0, 2.0, 3.0), image_digest="a" * 64, image_bytes=b"jpeg")
        print(person.id, flush=True)
        os._exit(1)
        """
    )
    out = subprocess.run(
        [sys.executable, "-c", child, str(db)], capture_output=True, text=True, timeout=60, check=False
    )
    assert out.returncode == 1, out.stderr
    person_id = out.stdout.strip()

    with SqliteStore(db) as store:
        assert store.get_person(person_id=person_id).face_count == 1
        [face] = store.list_faces(person_id=person_id)
        assert store.get_face_image(face_id=face.id) == b"jpeg"


def test_writes_are_visible_to_another_connection_at_once(tmp_path: Path, rng: np.random.Generator) -> None:
    with SqliteStore(tmp_path / "g.db") as writer, SqliteStore(tmp_path / "g.db") as reader:
        e = enroll(writer, rng, faces=2)
        assert reader.get_person(person_id=e.person.id).face_count == 2
        writer.delete_person(person_id=e.person.id)
        assert reader.count_faces() == 0


def test_iteration_pages_through_batches(
    tmp_path: Path, rng: np.random.Generator, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(relational_module, "_BATCH", 2)
    with SqliteStore(tmp_path / "g.db") as store:
        enrolled = [enroll(store, rng, faces=1) for _ in range(5)]

        persons = [p.id for p in store.iter_all_persons()]
        faces = [f.id for f in store.iter_all_faces()]

    assert persons == [e.person.id for e in enrolled]  # oldest first, each exactly once
    assert faces == [e.faces[0].id for e in enrolled]


def test_newer_schema_is_refused(tmp_path: Path) -> None:
    db = tmp_path / "g.db"
    SqliteStore(db).close()
    with sqlite3.connect(db) as conn:
        conn.execute("UPDATE schema_version SET version = 99")

    with pytest.raises(BackendUnavailable, match="schema version 99"):
        SqliteStore(db)


def test_not_a_database_is_backend_unavailable(tmp_path: Path) -> None:
    db = tmp_path / "g.db"
    db.write_bytes(b"this is not sqlite" * 100)

    with pytest.raises(BackendUnavailable) as err:
        SqliteStore(db)
    assert isinstance(err.value.__cause__, sqlite3.DatabaseError)


def test_locked_database_is_backend_unavailable(tmp_path: Path, rng: np.random.Generator) -> None:
    db = tmp_path / "g.db"
    with SqliteStore(db, busy_timeout=0.1) as store:
        person = store.create_person(name="x", metadata={})
        other = sqlite3.connect(db, isolation_level=None)
        other.execute("BEGIN IMMEDIATE")  # another process holds the write lock
        try:
            with pytest.raises(BackendUnavailable, match="locked") as err:
                store.add_face(person_id=person.id, **face_kwargs(rng))
            assert isinstance(err.value.__cause__, sqlite3.OperationalError)
            assert store.get_person(person_id=person.id).face_count == 0  # WAL: reads still work
        finally:
            other.execute("ROLLBACK")
            other.close()
        store.add_face(person_id=person.id, **face_kwargs(rng))  # and writing resumes
        assert store.count_faces() == 1
