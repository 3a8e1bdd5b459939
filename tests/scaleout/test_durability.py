"""kill -9 during a burst of enrollments, restart: every acknowledged enrollment is there, none torn.

Two trials per backend here; ``python -m bench.scaleout --only durability`` runs 20. A kill -9 of the server
process shows that a 2xx is sent only after the commit and that no transaction is half applied; it does
not cut power, so it says nothing about fsync (that is the stores' ``synchronous`` settings).
"""

from __future__ import annotations

import hashlib
import sqlite3
import types
from pathlib import Path

import numpy as np
import pytest

from evaluation.datasets import Dataset
from gallery.models import Pose
from gallery.store.sqlite import SqliteStore
from tests.scaleout import scenarios as sc


def _assert_durable(result: sc.DurabilityResult) -> None:
    assert result.acknowledged > 0  # the burst really ran before the kill
    assert result.lost == 0
    assert result.present == result.acknowledged
    assert result.persons_lost == 0
    assert result.half_written == 0
    assert result.integrity_errors == ()
    assert result.index_mismatch == 0


def test_sqlite_kill_9_during_enrollment_burst(
    tmp_path: Path, scaleout_models: Path, fixture_dataset: Dataset
) -> None:
    result = sc.durability(
        backend="sqlite", run_dir=tmp_path, models_dir=scaleout_models, dataset=fixture_dataset, trials=2
    )
    _assert_durable(result)


@pytest.mark.postgres
def test_postgres_kill_9_during_enrollment_burst(
    tmp_path: Path, scaleout_models: Path, fixture_dataset: Dataset, needs_postgres: str
) -> None:
    result = sc.durability(
        backend="postgres",
        run_dir=tmp_path,
        models_dir=scaleout_models,
        dataset=fixture_dataset,
        trials=2,
        postgres_url=needs_postgres,
    )
    _assert_durable(result)


def test_the_check_sees_lost_and_torn_writes(tmp_path: Path) -> None:
    """The checker is not vacuous: an acknowledged face that is missing counts as lost, and a face whose
    stored image does not match its digest counts as half-written."""
    (tmp_path / "r").mkdir()
    store = SqliteStore(tmp_path / "r" / "gallery.db")
    image = b"jpeg bytes"
    digest = hashlib.sha256(image).hexdigest()
    person = store.create_person(name="p", metadata={})
    vector = np.ones(128, np.float32) / np.sqrt(128)
    good = store.add_face(
        person_id=person.id, embedding=vector, pose=Pose(0, 0, 0), image_digest=digest, image_bytes=image
    )
    # Another image: one person keeps one sample per image.
    torn_image = b"other jpeg bytes"
    torn_digest = hashlib.sha256(torn_image).hexdigest()
    torn = store.add_face(
        person_id=person.id,
        embedding=vector,
        pose=Pose(0, 0, 0),
        image_digest=torn_digest,
        image_bytes=torn_image,
    )
    store.close()
    with sqlite3.connect(tmp_path / "r" / "gallery.db") as conn:
        conn.execute("UPDATE face_images SET data = ? WHERE face_id = ?", (b"torn bytes", torn.id))
    replica = types.SimpleNamespace(data_dir=tmp_path / "r")
    acked = {
        good.id: (person.id, digest),
        torn.id: (person.id, torn_digest),
        "never-stored": (person.id, digest),
    }
    sent = {person.id: {digest, torn_digest}}

    result = sc._check_store("sqlite", replica, None, acked, {person.id}, sent, set())  # type: ignore[arg-type]

    assert (result.acknowledged, result.present, result.lost) == (3, 2, 1)
    assert result.half_written == 1
