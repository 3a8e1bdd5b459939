"""A damaged or edited index snapshot costs a rebuild from the store: never a failed start, a 500 or a
silent wrong answer (issue 20, items 2 and 3)."""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from pathlib import Path

import faiss
import numpy as np
import pytest

from gallery.index import _digest
from gallery.service import Gallery
from gallery.store import SqliteStore
from tests.factories import Enrolled, enroll, near

pytestmark = pytest.mark.usefixtures("index_kind")

FP = "sface-2021dec:test"
Damage = Callable[[Path], None]


def _meta(text: str) -> Damage:
    return lambda snap: (snap / "meta.json").write_text(text, encoding="utf-8")


def _float_synthetic(snap: Path) -> None:
    np.save(snap / "synthetic.npy", np.array([0.5]))


def _of_kind(raw: faiss.Index, dim: int) -> faiss.Index:
    """An empty faiss index of ``raw``'s kind over ``dim``-d vectors."""
    if isinstance(raw, faiss.IndexHNSWFlat):
        return faiss.IndexHNSWFlat(dim, 16)
    return faiss.IndexIDMap2(faiss.IndexFlatL2(dim))


def _other_dimension(snap: Path) -> None:
    faiss.write_index(_of_kind(faiss.read_index(str(snap / "index.faiss")), 64), str(snap / "index.faiss"))


def _two_of_twelve_vectors(snap: Path) -> None:
    raw = faiss.read_index(str(snap / "index.faiss"))
    kept = _of_kind(raw, raw.d)
    vectors = np.stack([raw.reconstruct(label) for label in (0, 1)])
    if isinstance(kept, faiss.IndexHNSWFlat):
        kept.add(vectors)
    else:
        kept.add_with_ids(vectors, np.arange(2, dtype=np.int64))
    faiss.write_index(kept, str(snap / "index.faiss"))


def _swapped_persons(snap: Path) -> None:
    persons = np.load(snap / "persons.npy")
    other = int(np.flatnonzero(persons != persons[0])[0])
    persons[[0, other]] = persons[[other, 0]]
    np.save(snap / "persons.npy", persons)


def _redigested(damage: Damage) -> Damage:
    """``damage``, then the digest rewritten to match: a snapshot consistent in itself but wrong."""

    def apply(snap: Path) -> None:
        damage(snap)
        meta = json.loads((snap / "meta.json").read_text(encoding="utf-8"))
        meta["digest"] = _digest(snap)
        (snap / "meta.json").write_text(json.dumps(meta), encoding="utf-8")

    return apply


DAMAGES = {
    "meta-list": _meta("[]"),
    "meta-null": _meta("null"),
    "meta-string": _meta('"x"'),
    "meta-truncated": _meta('{"format": 3, "dim": 1'),
    "synthetic-float": _float_synthetic,
    "other-dimension": _other_dimension,
    "two-of-twelve-vectors": _two_of_twelve_vectors,
    "swapped-person-ids": _swapped_persons,
    "synthetic-float-redigested": _redigested(_float_synthetic),
    "other-dimension-redigested": _redigested(_other_dimension),
    "two-of-twelve-vectors-redigested": _redigested(_two_of_twelve_vectors),
    "swapped-person-ids-redigested": _redigested(_swapped_persons),
}


@pytest.mark.parametrize("damage", DAMAGES.values(), ids=DAMAGES.keys())
def test_a_damaged_snapshot_is_rebuilt_from_the_store(
    damage: Damage, tmp_path: Path, rng: np.random.Generator, caplog: pytest.LogCaptureFixture
) -> None:
    snap = tmp_path / "index"
    first = Gallery.open(store=SqliteStore(tmp_path / "g.db"), embedder_fingerprint=FP, snapshot=snap)
    people: list[Enrolled] = [enroll(first, rng, faces=6) for _ in range(2)]
    first.close()  # saves the snapshot
    damage(snap)

    with caplog.at_level(logging.INFO, logger="gallery"):
        again = Gallery.open(store=SqliteStore(tmp_path / "g.db"), embedder_fingerprint=FP, snapshot=snap)
    try:
        assert "rebuilding" in caplog.text and str(snap) in caplog.text
        assert again.indexed_faces == 12
        for who in people:
            for face in who.faces:
                hits = again.search_persons(embeddings=near(rng, face.embedding)[None, :], k=1)[0]
                assert [h.person_id for h in hits] == [who.person.id]
    finally:
        again.close()

    # The rebuild saved a good snapshot again: the next start loads it.
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="gallery"):
        Gallery.open(store=SqliteStore(tmp_path / "g.db"), embedder_fingerprint=FP, snapshot=snap).close()
    assert "index snapshot loaded" in caplog.text
