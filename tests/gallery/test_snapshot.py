"""A saved index: loaded instead of rebuilt, reconciled with the store by face id, discarded when stale."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gallery.index import FaceIndex
from gallery.index_config import IndexConfig
from gallery.models import FaceBatch
from gallery.service import Gallery
from tests.factories import enroll, near
from tests.gallery.conftest import Backend

pytestmark = pytest.mark.usefixtures("index_kind")

FP = "sface-2021dec:test"


def _best(gallery: Gallery, vector: np.ndarray) -> str | None:
    hits = gallery.search_persons(embeddings=vector[None, :], k=1)[0]
    return hits[0].person_id if hits else None


def test_reopen_loads_the_snapshot_and_catches_up_with_writes_made_without_it(
    backend: Backend, tmp_path: Path, rng: np.random.Generator
) -> None:
    snapshot = tmp_path / "snap"
    gallery = Gallery.open(store=backend.open(), embedder_fingerprint=FP, snapshot=snapshot)
    kept = enroll(gallery, rng, faces=3)
    doomed = enroll(gallery, rng, faces=2)
    gallery.close()  # saves the snapshot (the index changed since open)
    assert (snapshot / "meta.json").is_file()

    # Writes by another process (no snapshot): one person gone, one added.
    other = Gallery.open(store=backend.reopen(), embedder_fingerprint=FP)
    other.delete_person(person_id=doomed.person.id)
    late = enroll(other, rng, faces=2)
    other.close()

    loads: list[tuple[int, int]] = []
    again = Gallery.open(
        store=backend.reopen(),
        embedder_fingerprint=FP,
        snapshot=snapshot,
        progress=lambda n, total: loads.append((n, total)),
    )
    try:
        assert again.indexed_faces == 5
        assert loads[-1] == (5, 5)
        for who in (kept, late):
            probe = near(rng, who.faces[0].embedding, noise=0.3)
            assert _best(again, probe) == who.person.id
        gone = near(rng, doomed.faces[0].embedding, noise=0.05)
        assert _best(again, gone) != doomed.person.id
    finally:
        again.close()


def test_a_snapshot_of_another_embedder_is_ignored(tmp_path: Path, rng: np.random.Generator) -> None:
    index = FaceIndex(dim=128)
    vectors = rng.standard_normal((20, 128)).astype(np.float32)
    index.rebuild_batches(
        batches=[FaceBatch(face_ids=[f"f{i}" for i in range(20)], person_ids=["p"] * 20, vectors=vectors)],
        total=20,
    )
    index.save(tmp_path / "snap", fingerprint="model-a")

    assert FaceIndex.load(tmp_path / "snap", dim=128, fingerprint="model-b") is None
    assert FaceIndex.load(tmp_path / "snap", dim=64, fingerprint="model-a") is None
    loaded = FaceIndex.load(tmp_path / "snap", dim=128, fingerprint="model-a")
    assert loaded is not None and len(loaded) == 20 and loaded.kind == index.kind


def test_removed_faces_stay_removed_through_a_snapshot(tmp_path: Path, rng: np.random.Generator) -> None:
    index = FaceIndex(dim=128)
    vectors = rng.standard_normal((50, 128)).astype(np.float32)
    index.rebuild_batches(
        batches=[FaceBatch([f"f{i}" for i in range(50)], [f"p{i}" for i in range(50)], vectors)], total=50
    )
    index.remove(face_ids=["f3", "f7"])
    index.save(tmp_path / "snap", fingerprint="m")

    loaded = FaceIndex.load(tmp_path / "snap", dim=128, fingerprint="m")

    assert loaded is not None and len(loaded) == 48
    assert "f3" not in loaded and "f7" not in loaded
    hits = loaded.search(queries=vectors[[3, 7, 9]], k=1)
    assert [h[0].face_id for h in hits][2] == "f9"
    assert {h[0].face_id for h in hits[:2]}.isdisjoint({"f3", "f7"})


def test_a_corrupt_snapshot_costs_a_rebuild_not_an_error(tmp_path: Path, rng: np.random.Generator) -> None:
    index = FaceIndex(dim=128)
    index.rebuild_batches(
        batches=[FaceBatch(["f0"], ["p0"], rng.standard_normal((1, 128)).astype(np.float32))], total=1
    )
    index.save(tmp_path / "snap", fingerprint="m")
    (tmp_path / "snap" / "index.faiss").write_bytes(b"not an index")

    assert FaceIndex.load(tmp_path / "snap", dim=128, fingerprint="m") is None


def test_auto_switches_kind_at_the_configured_size(rng: np.random.Generator) -> None:
    config = IndexConfig(kind="auto", approximate_from=30)
    assert config.kind_for(29) == "exact" and config.kind_for(30) == "hnsw"
    index = FaceIndex(dim=128, config=config)
    vectors = rng.standard_normal((30, 128)).astype(np.float32)
    index.rebuild_batches(batches=[FaceBatch([f"f{i}" for i in range(30)], ["p"] * 30, vectors)])
    assert index.kind == "hnsw"
    assert IndexConfig(kind="exact", approximate_from=1).kind_for(10**6) == "exact"


@pytest.mark.parametrize("kind", ["exact", "hnsw"])
def test_synthetic_flags_survive_removal_and_a_snapshot(
    kind: str, tmp_path: Path, rng: np.random.Generator
) -> None:
    # A match on a rendered view is weaker evidence (the recognizer's penalty), so the flag must come
    # back from every path: a bulk build, a removal, and a saved snapshot loaded by the next start.
    vectors = rng.standard_normal((6, 128)).astype(np.float32)
    config = IndexConfig(kind=kind)  # type: ignore[arg-type]
    index = FaceIndex(config=config)
    flags = [False, True, True, False, True, False]
    index.rebuild_batches(
        batches=[FaceBatch([f"f{i}" for i in range(6)], ["p"] * 6, vectors, synthetic=flags)], total=6
    )
    index.remove(face_ids=["f1"])
    index.save(tmp_path / "snap", fingerprint=FP)
    loaded = FaceIndex.load(tmp_path / "snap", dim=128, fingerprint=FP, config=config)
    assert loaded is not None
    kept = [i for i in range(6) if i != 1]
    for restored in (index, loaded):
        nearest = [row[0] for row in restored.search(queries=vectors[kept], k=1)]
        assert [(h.face_id, h.synthetic) for h in nearest] == [(f"f{i}", flags[i]) for i in kept]
