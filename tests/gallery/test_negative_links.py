"""The recognizer reads corrections (issue 22): a person with a corrected face within the radius of a query
is not its candidate, and the posterior renormalises; just outside the radius nothing changes. Two
galleries over one store (two processes on one SQLite file) see each other's corrections at once."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gallery.service import Gallery
from gallery.store import MemoryStore, SqliteStore
from service.calibration import FaceContext, load_model
from service.recognition import Recognizer
from tests.factories import enroll, near, unit_embedding

CTX = FaceContext(yaw=0.0, pitch=0.0, det_score=0.9, face_size=100.0)
RADIUS = 0.5


def _at_cosine(rng: np.random.Generator, query: np.ndarray, cosine: float) -> np.ndarray:
    """A unit vector at exactly ``cosine`` similarity to ``query``."""
    other = rng.standard_normal(query.shape)
    other -= (other @ query) * query
    other /= np.linalg.norm(other)
    return np.asarray(cosine * query + np.sqrt(1 - cosine * cosine) * other, dtype=np.float32)


def _recognizer(gallery: Gallery) -> Recognizer:
    return Recognizer(
        pipeline=None,  # type: ignore[arg-type]  # score() needs no model run
        gallery=gallery,
        threshold=1.128,
        model=load_model(None),
        target_far=0.01,
        correction_radius=RADIUS,
    )


def test_a_correction_within_the_radius_removes_the_person(rng: np.random.Generator) -> None:
    gallery = Gallery.open(store=MemoryStore(), embedder_fingerprint="fake")
    query = unit_embedding(rng)
    x = enroll(gallery, rng, faces=0).person
    gallery.add_face(person_id=x.id, **_face(rng, near(rng, query, noise=0.2)))
    y = enroll(gallery, rng, faces=0).person
    gallery.add_face(person_id=y.id, **_face(rng, near(rng, query, noise=0.6)))
    recognizer = _recognizer(gallery)
    [before] = recognizer.score(query[None, :], [CTX])
    assert before.best is not None and before.best.identity.person_id == x.id

    outside = gallery.add_correction(
        person_id=x.id, embeddings=_at_cosine(rng, query, RADIUS - 0.01)[None, :], origin="image",
        source="outside", created_by=None,
    )  # fmt: skip
    [unchanged] = recognizer.score(query[None, :], [CTX])
    assert [c.confidence for c in unchanged.candidates] == [c.confidence for c in before.candidates]

    gallery.add_correction(
        person_id=x.id, embeddings=_at_cosine(rng, query, RADIUS + 0.01)[None, :], origin="image",
        source="inside", created_by=None,
    )  # fmt: skip
    [after] = recognizer.score(query[None, :], [CTX])
    assert [c.identity.person_id for c in after.candidates] == [y.id]
    # Renormalised over Y and nobody: Y's share grows, and nothing here is named X.
    assert after.candidates[0].confidence >= before.candidates[1].confidence
    answer = recognizer.named(after)
    assert answer is None or answer.person_id == y.id

    gallery.delete_correction(correction_id=outside.id)
    assert len(gallery.negative_links()) == 1
    gallery.delete_person(person_id=x.id)
    assert len(gallery.negative_links()) == 0


@pytest.mark.parametrize("kind", ["memory", "sqlite"])
def test_another_gallery_on_the_same_store_sees_a_correction_at_once(
    kind: str, tmp_path: Path, rng: np.random.Generator
) -> None:
    stores = (
        [MemoryStore()] * 2
        if kind == "memory"
        else [SqliteStore(tmp_path / "g.db"), SqliteStore(tmp_path / "g.db")]
    )
    a, b = (Gallery.open(store=s, embedder_fingerprint="fake") for s in stores)
    person = enroll(a, rng, faces=1).person
    assert len(b.negative_links()) == 0
    made = a.add_correction(
        person_id=person.id,
        embeddings=unit_embedding(rng)[None, :],
        origin="image",
        source="s",
        created_by="k",
    )
    links = b.negative_links()
    assert len(links) == 1 and links.person_ids.tolist() == [person.id]
    a.delete_correction(correction_id=made.id)
    assert len(b.negative_links()) == 0


def _face(rng: np.random.Generator, embedding: np.ndarray) -> dict[str, object]:
    from tests.factories import face_kwargs

    return face_kwargs(rng, embedding=embedding)
