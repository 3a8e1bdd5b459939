"""FaceIndex against numpy brute force: exact results, Euclidean (not squared) distances, live removal."""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest

from gallery.index import FaceIndex
from gallery.models import FaceSample, Pose
from tests.factories import near, unit_embedding, unit_embeddings
from tests.gallery.helpers import run_threads

pytestmark = pytest.mark.usefixtures("index_kind")

_T0 = datetime(2024, 1, 1, tzinfo=UTC)


def samples(vectors: npt.NDArray[np.float32], persons: list[str], *, prefix: str = "f") -> list[FaceSample]:
    return [
        FaceSample(
            id=f"{prefix}{i}",
            person_id=person,
            embedding=vector,
            pose=Pose(0.0, 0.0, 0.0),
            image_digest="0" * 64,
            created_at=_T0,
        )
        for i, (vector, person) in enumerate(zip(vectors, persons, strict=True))
    ]


def brute_force(
    gallery: npt.NDArray[np.float32], queries: npt.NDArray[np.float32]
) -> npt.NDArray[np.float64]:
    diff = queries[:, None, :].astype(np.float64) - gallery[None, :, :].astype(np.float64)
    return np.asarray(np.sqrt((diff**2).sum(axis=2)), dtype=np.float64)


@pytest.fixture
def loaded(rng: np.random.Generator) -> tuple[FaceIndex, npt.NDArray[np.float32], list[str]]:
    vectors = unit_embeddings(rng, 400)
    persons = [f"p{i % 37}" for i in range(400)]
    index = FaceIndex(dim=128)
    index.add(faces=samples(vectors, persons))
    return index, vectors, persons


def test_search_matches_brute_force(
    loaded: tuple[FaceIndex, npt.NDArray[np.float32], list[str]],
    rng: np.random.Generator,
    index_kind: str,
) -> None:
    index, vectors, _ = loaded
    queries = unit_embeddings(rng, 25)
    truth = brute_force(vectors, queries)

    results = index.search(queries=queries, k=10)

    assert len(results) == 25
    for q, hits in enumerate(results):
        assert len(hits) == 10
        got = np.array([h.distance for h in hits])
        # Each hit's own distance is right (ids map to the right vectors), nearest first.
        np.testing.assert_allclose(got, [truth[q, int(h.face_id[1:])] for h in hits], atol=1e-4)
        assert list(got) == sorted(got)
        if index_kind == "exact":
            # Compare distance lists (robust to near-ties). Random queries among random vectors have
            # no near neighbour, the one case HNSW is measured to miss (docs/results/gallery_scale.md).
            np.testing.assert_allclose(got, np.sort(truth[q])[:10], atol=1e-4)


def test_finds_the_enrolled_face_near_each_query(
    loaded: tuple[FaceIndex, npt.NDArray[np.float32], list[str]], rng: np.random.Generator
) -> None:
    # A probe of an enrolled face (what recognition searches for) is found by either kind.
    index, vectors, persons = loaded
    picked = rng.choice(len(vectors), size=50, replace=False)
    probes = np.stack([near(rng, vectors[i], noise=0.6) for i in picked])

    best = index.search_persons(queries=probes, k=2)

    assert [hits[0].face_id for hits in best] == [f"f{i}" for i in picked]
    assert [hits[0].person_id for hits in best] == [persons[i] for i in picked]


def test_distance_is_euclidean_not_squared() -> None:
    basis = np.eye(128, dtype=np.float32)[:2]
    index = FaceIndex()
    index.add(faces=samples(basis, ["a", "b"]))

    hits = index.search(queries=basis[:1], k=2)[0]

    assert hits[0].face_id == "f0" and hits[0].distance == pytest.approx(0.0, abs=1e-6)
    assert hits[1].face_id == "f1" and hits[1].distance == pytest.approx(np.sqrt(2.0), abs=1e-6)
    # An exact duplicate never yields a negative or NaN distance from float rounding.
    dup = index.search(queries=np.repeat(basis[:1], 30, axis=0), k=1)
    assert all(r[0].distance >= 0.0 for r in dup)


def test_vectors_are_normalised(rng: np.random.Generator) -> None:
    v = unit_embedding(rng)
    index = FaceIndex()
    index.add(faces=samples((5.0 * v)[None, :], ["a"]))

    assert index.search(queries=(0.1 * v)[None, :], k=1)[0][0].distance == pytest.approx(0.0, abs=1e-3)


def test_search_persons_matches_brute_force(
    loaded: tuple[FaceIndex, npt.NDArray[np.float32], list[str]], rng: np.random.Generator
) -> None:
    index, vectors, persons = loaded
    queries = unit_embeddings(rng, 10)
    truth = brute_force(vectors, queries)
    person_of = np.array(persons)

    results = index.search_persons(queries=queries, k=5)

    for q, hits in enumerate(results):
        best = {p: truth[q][person_of == p].min() for p in set(persons)}
        expected = sorted(best.values())[:5]
        assert len({h.person_id for h in hits}) == 5
        np.testing.assert_allclose([h.distance for h in hits], expected, atol=1e-4)
        for h in hits:
            assert h.distance == pytest.approx(best[h.person_id], abs=1e-4)


def test_search_persons_widens_past_a_dominant_person(rng: np.random.Generator) -> None:
    # 100 samples of one person cluster round the query: the first 8*k faces are all theirs, so the
    # index must widen its search to find the runner-up persons.
    probe = unit_embedding(rng)
    crowd = np.stack([near(rng, probe, noise=0.05) for _ in range(100)])
    others = unit_embeddings(rng, 20)
    vectors = np.concatenate([crowd, others])
    persons = ["crowd"] * 100 + [f"o{i}" for i in range(20)]
    index = FaceIndex()
    index.add(faces=samples(vectors, persons))

    hits = index.search_persons(queries=probe[None, :], k=3)[0]

    assert hits[0].person_id == "crowd"
    truth = brute_force(vectors, probe[None, :])[0]
    runner_ups = sorted(truth[100:])[:2]
    np.testing.assert_allclose([h.distance for h in hits[1:]], runner_ups, atol=1e-4)


def test_search_persons_with_fewer_persons_than_k(rng: np.random.Generator) -> None:
    index = FaceIndex()
    index.add(faces=samples(unit_embeddings(rng, 6), ["a", "a", "b", "b", "b", "a"]))

    hits = index.search_persons(queries=unit_embeddings(rng, 1), k=5)[0]

    assert sorted(h.person_id for h in hits) == ["a", "b"]


def test_remove_is_effective_at_once(
    loaded: tuple[FaceIndex, npt.NDArray[np.float32], list[str]],
) -> None:
    index, vectors, _ = loaded

    assert index.search(queries=vectors[7:8], k=1)[0][0].face_id == "f7"
    assert index.remove(face_ids=["f7", "f7", "unknown"]) == 1

    assert "f7" not in index and len(index) == 399
    assert index.search(queries=vectors[7:8], k=1)[0][0].face_id != "f7"
    assert index.remove(face_ids=["f7"]) == 0


def test_add_is_all_or_nothing(rng: np.random.Generator) -> None:
    index = FaceIndex()
    index.add(faces=samples(unit_embeddings(rng, 2), ["a", "b"]))

    with pytest.raises(ValueError, match="already indexed"):
        index.add(faces=samples(unit_embeddings(rng, 3), ["c", "c", "c"]))  # f0, f1 are taken
    with pytest.raises(ValueError):
        index.add(faces=samples(unit_embeddings(rng, 1, dim=64), ["d"], prefix="g"))

    assert len(index) == 2


def test_rebuild_replaces_content_and_keeps_it_on_failure(rng: np.random.Generator) -> None:
    index = FaceIndex()
    index.add(faces=samples(unit_embeddings(rng, 3), ["a", "b", "c"]))
    fresh = samples(unit_embeddings(rng, 5000), ["z"] * 5000, prefix="n")  # > one rebuild batch

    index.rebuild(faces=fresh)

    assert len(index) == 5000 and "f0" not in index and "n4999" in index
    q = fresh[4321].embedding[None, :]
    assert index.search(queries=q, k=1)[0][0].face_id == "n4321"

    def broken() -> Iterator[FaceSample]:
        yield from samples(unit_embeddings(rng, 2), ["x", "y"], prefix="b")
        raise OSError("store went away")

    with pytest.raises(OSError):
        index.rebuild(faces=broken())
    assert len(index) == 5000


def test_empty_index_and_bad_arguments(rng: np.random.Generator) -> None:
    index = FaceIndex()
    assert index.search(queries=unit_embeddings(rng, 2), k=3) == [[], []]
    assert index.search_persons(queries=unit_embeddings(rng, 1), k=3) == [[]]
    index.add(faces=samples(unit_embeddings(rng, 2), ["a", "b"]))
    assert len(index.search(queries=unit_embeddings(rng, 1), k=10)[0]) == 2
    assert index.search(queries=np.zeros((0, 128), np.float32), k=1) == []

    with pytest.raises(ValueError, match="k must be"):
        index.search(queries=unit_embeddings(rng, 1), k=0)
    with pytest.raises(ValueError, match="shape"):
        index.search(queries=unit_embedding(rng), k=1)  # 1-D: must be (n, dim)
    with pytest.raises(ValueError, match="shape"):
        index.search(queries=unit_embeddings(rng, 1, dim=64), k=1)
    with pytest.raises(ValueError, match="NaN"):
        index.search(queries=np.full((1, 128), np.nan), k=1)
    with pytest.raises(ValueError, match="zero vector"):
        index.search(queries=np.zeros((1, 128)), k=1)


def test_concurrent_add_remove_search(rng: np.random.Generator) -> None:
    index = FaceIndex()
    vectors = unit_embeddings(rng, 8 * 50)

    def work(worker: int) -> None:
        mine = samples(vectors[worker * 50 : (worker + 1) * 50], [f"p{worker}"] * 50, prefix=f"w{worker}-")
        for sample in mine:
            index.add(faces=[sample])
            index.search_persons(queries=sample.embedding[None, :], k=2)
        index.remove(face_ids=[s.id for s in mine[:10]])

    run_threads(work, 8)

    assert len(index) == 8 * 40
    hits = index.search(queries=vectors[49:50], k=1)[0]  # w0-49 survived
    assert hits[0].face_id == "w0-49"


def test_face_counts_follow_every_add_remove_rebuild_and_snapshot(
    loaded: tuple[FaceIndex, npt.NDArray[np.float32], list[str]],
    rng: np.random.Generator,
    tmp_path: Path,
) -> None:
    # Kept with each change (the posterior reads them on every search); always what a recount gives.
    index, _, persons = loaded
    live = {f"f{i}": person for i, person in enumerate(persons)}

    def check(index: FaceIndex) -> None:
        truth = Counter(live.values())
        assert index.person_count() == len(truth)
        names = [*sorted(truth), "nobody"]
        assert index.face_counts(names) == [truth[name] for name in names]

    check(index)
    # Every face of p0 and some of p1 go; p0 is then no longer a person a stranger could be taken for.
    gone = [f for f, person in live.items() if person == "p0"] + ["f1", "f38"]
    assert index.remove(face_ids=gone) == len(gone)
    for face_id in gone:
        del live[face_id]
    assert index.face_counts(["p0"]) == [0]
    check(index)
    index.add(faces=samples(unit_embeddings(rng, 3), ["p0", "new", "new"], prefix="g"))
    live.update({"g0": "p0", "g1": "new", "g2": "new"})
    check(index)
    index.save(tmp_path / "snap", fingerprint="m")
    reloaded = FaceIndex.load(tmp_path / "snap", dim=128, fingerprint="m")
    assert reloaded is not None
    check(reloaded)
    vectors = unit_embeddings(rng, 5)
    index.rebuild(faces=samples(vectors, ["a", "a", "b", "c", "c"], prefix="r"))
    live = {"r0": "a", "r1": "a", "r2": "b", "r3": "c", "r4": "c"}
    check(index)
