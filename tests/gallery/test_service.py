"""Gallery (store + index) on every backend: search, immediate deletes, fingerprints, reopen, re-embedding."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest

from common.errors import (
    BackendUnavailable,
    EmbedderMismatch,
    FaceNotFound,
    IdentityExists,
    IdentityNotFound,
    Unprocessable,
)
from gallery import Gallery, Pose, reembed_store
from gallery.store import GalleryStore, MemoryStore
from tests.factories import (
    NO_FACE_PREFIX,
    FakeEmbedder,
    enroll,
    face_kwargs,
    near,
    unit_embedding,
    unit_embeddings,
)
from tests.gallery.conftest import Backend
from tests.gallery.helpers import run_threads

FP = "sface-2021dec:test"


@pytest.fixture
def gallery(store: GalleryStore) -> Iterator[Gallery]:
    g = Gallery.open(store=store, embedder_fingerprint=FP)
    yield g
    g.close()


# --- opening and fingerprints -----------------------------------------------------------------------------


def test_open_marks_a_new_store(store: GalleryStore) -> None:
    gallery = Gallery.open(store=store, embedder_fingerprint=FP)
    assert store.get_fingerprint() == FP
    assert gallery.fingerprint == FP and gallery.dim == 128
    assert gallery.count_persons() == 0 and gallery.count_faces() == 0


def test_open_refuses_another_embedder(store: GalleryStore, rng: np.random.Generator) -> None:
    enroll(Gallery.open(store=store, embedder_fingerprint=FP), rng, faces=1)

    with pytest.raises(EmbedderMismatch) as err:
        Gallery.open(store=store, embedder_fingerprint="arcface-r100")

    message = str(err.value)
    assert FP in message and "arcface-r100" in message and "reembed_store" in message
    assert err.value.detail == {"stored_fingerprint": FP, "expected_fingerprint": "arcface-r100"}
    assert err.value.status_code == 409 and err.value.code == "embedder_mismatch"
    assert store.count_faces() == 1  # refused, untouched, and still open for re-embedding


def test_open_refuses_faces_without_fingerprint(store: GalleryStore, rng: np.random.Generator) -> None:
    enroll(store, rng, faces=1)  # written straight to the store: no embedder recorded

    with pytest.raises(EmbedderMismatch, match="no embedder fingerprint"):
        Gallery.open(store=store, embedder_fingerprint=FP)


def test_open_refuses_vectors_of_another_size(store: GalleryStore, rng: np.random.Generator) -> None:
    Gallery.open(store=store, embedder_fingerprint=FP)
    enroll(store, rng, faces=1)

    with pytest.raises(EmbedderMismatch, match="512-d"):
        Gallery.open(store=store, embedder_fingerprint=FP, dim=512)


# --- persons ----------------------------------------------------------------------------------------------


def test_person_crud(gallery: Gallery) -> None:
    person = gallery.create_person(name="Ada", metadata={"badge": 7})
    assert gallery.get_person(person_id=person.id) == person

    updated = gallery.update_person(person_id=person.id, name="Ada L.")
    assert updated.name == "Ada L." and updated.metadata == {"badge": 7}

    items, total = gallery.list_persons(offset=0, limit=10)
    assert total == 1 and items == [updated]

    gallery.delete_person(person_id=person.id)
    with pytest.raises(IdentityNotFound):
        gallery.get_person(person_id=person.id)
    assert gallery.list_persons() == ([], 0)


def test_client_values_are_validated(gallery: Gallery) -> None:
    for bad in ("", "   ", "x" * 201):
        with pytest.raises(Unprocessable):
            gallery.create_person(name=bad)
    for bad_id in ("../etc", "a b", "", "x" * 65, "ü"):
        with pytest.raises(Unprocessable):
            gallery.create_person(name="ok", person_id=bad_id)
    with pytest.raises(Unprocessable):
        gallery.create_person(name="ok", metadata={"x": {1, 2}})
    with pytest.raises(Unprocessable):
        gallery.list_persons(offset=-1)
    person = gallery.create_person(name="ok")
    with pytest.raises(Unprocessable):
        gallery.update_person(person_id=person.id, name="")
    assert gallery.count_persons() == 1


def test_client_chosen_id_makes_retries_conflict(gallery: Gallery) -> None:
    gallery.create_person(name="Visitor", person_id="badge-0042")
    with pytest.raises(IdentityExists):
        gallery.create_person(name="Visitor", person_id="badge-0042")
    assert gallery.count_persons() == 1


# --- faces ------------------------------------------------------------------------------------------------


def test_add_face_normalises_and_is_searchable_at_once(gallery: Gallery, rng: np.random.Generator) -> None:
    person = gallery.create_person(name="Grace")
    vector = unit_embedding(rng)

    face = gallery.add_face(person_id=person.id, **face_kwargs(rng, embedding=7.5 * vector))

    assert np.linalg.norm(face.embedding) == pytest.approx(1.0, abs=1e-6)
    [[match]] = gallery.search(embeddings=(2.0 * vector)[None, :], k=1)
    assert (match.person_id, match.name, match.face_id) == (person.id, "Grace", face.id)
    assert match.distance == pytest.approx(0.0, abs=1e-3)
    assert gallery.get_face(person_id=person.id, face_id=face.id) == face
    assert gallery.list_faces(person_id=person.id) == [face]


@pytest.mark.parametrize(
    "change",
    [
        {"embedding": np.ones(64)},
        {"embedding": np.ones((1, 128))},
        {"embedding": np.full(128, np.nan)},
        {"embedding": np.zeros(128)},
        {"image_digest": "not-a-digest"},
        {"image_digest": "0" * 64},  # does not match image_bytes
        {"pose": Pose(yaw=float("inf"), pitch=0.0, roll=0.0)},
    ],
    ids=["dim", "2d", "nan", "zero", "digest-format", "digest-mismatch", "pose-inf"],
)
def test_add_face_rejects_bad_pipeline_values(
    gallery: Gallery, rng: np.random.Generator, change: dict[str, Any]
) -> None:
    person = gallery.create_person(name="Bad")
    with pytest.raises(ValueError):
        gallery.add_face(person_id=person.id, **{**face_kwargs(rng), **change})
    assert gallery.count_faces() == 0
    assert gallery.search(embeddings=unit_embeddings(rng, 1), k=1) == [[]]


def test_add_face_to_unknown_person(gallery: Gallery, rng: np.random.Generator) -> None:
    with pytest.raises(IdentityNotFound):
        gallery.add_face(person_id="nobody", **face_kwargs(rng))
    assert gallery.search(embeddings=unit_embeddings(rng, 1), k=1) == [[]]


def test_get_face_checks_the_owner(gallery: Gallery, rng: np.random.Generator) -> None:
    owner = enroll(gallery, rng, faces=1)
    other = enroll(gallery, rng, faces=0)
    with pytest.raises(FaceNotFound):
        gallery.get_face(person_id=other.person.id, face_id=owner.faces[0].id)
    with pytest.raises(IdentityNotFound):
        gallery.get_face(person_id="nobody", face_id=owner.faces[0].id)


# --- search -----------------------------------------------------------------------------------------------


def test_search_matches_brute_force(gallery: Gallery, rng: np.random.Generator) -> None:
    enrolled = [enroll(gallery, rng, faces=4) for _ in range(15)]
    faces = [(f, e.person) for e in enrolled for f in e.faces]
    matrix = np.stack([f.embedding for f, _ in faces]).astype(np.float64)
    probes = unit_embeddings(rng, 6)

    results = gallery.search(embeddings=probes, k=5)

    for probe, matches in zip(probes, results, strict=True):
        truth = np.linalg.norm(matrix - probe, axis=1)
        np.testing.assert_allclose([m.distance for m in matches], np.sort(truth)[:5], atol=1e-4)
        by_id = {f.id: (d, p) for (f, p), d in zip(faces, truth, strict=True)}
        for m in matches:
            assert m.distance == pytest.approx(by_id[m.face_id][0], abs=1e-4)
            assert (m.person_id, m.name) == (by_id[m.face_id][1].id, by_id[m.face_id][1].name)


def test_search_persons_gives_distinct_persons_and_a_margin(
    gallery: Gallery, rng: np.random.Generator
) -> None:
    alice = gallery.create_person(name="Alice")
    bob = gallery.create_person(name="Bob")
    centre = unit_embedding(rng)
    for _ in range(5):
        gallery.add_face(person_id=alice.id, **face_kwargs(rng, embedding=near(rng, centre, noise=0.1)))
    gallery.add_face(person_id=bob.id, **face_kwargs(rng, embedding=unit_embedding(rng)))

    faces = gallery.search(embeddings=centre[None, :], k=2)[0]
    persons = gallery.search_persons(embeddings=centre[None, :], k=2)[0]

    assert [m.name for m in faces] == ["Alice", "Alice"]
    assert [m.name for m in persons] == ["Alice", "Bob"]
    assert persons[1].distance - persons[0].distance > 0.5


def test_rename_shows_in_matches(gallery: Gallery, rng: np.random.Generator) -> None:
    e = enroll(gallery, rng, faces=1, name="Before")
    gallery.update_person(person_id=e.person.id, name="After")
    assert gallery.search(embeddings=e.faces[0].embedding[None, :], k=1)[0][0].name == "After"


def test_deletes_leave_search_at_once(gallery: Gallery, rng: np.random.Generator) -> None:
    a = enroll(gallery, rng, faces=3)
    b = enroll(gallery, rng, faces=2)
    probe = a.faces[0].embedding[None, :]

    gallery.delete_face(person_id=a.person.id, face_id=a.faces[0].id)
    assert a.faces[0].id not in {m.face_id for m in gallery.search(embeddings=probe, k=10)[0]}

    gallery.delete_person(person_id=a.person.id)
    remaining = gallery.search(embeddings=probe, k=10)[0]
    assert {m.person_id for m in remaining} == {b.person.id}
    assert gallery.count_faces() == 2


def test_search_input_shapes(gallery: Gallery, rng: np.random.Generator) -> None:
    assert gallery.search(embeddings=unit_embeddings(rng, 3), k=2) == [[], [], []]
    enroll(gallery, rng, faces=1)
    assert gallery.search(embeddings=np.zeros((0, 128)), k=1) == []
    with pytest.raises(ValueError):
        gallery.search(embeddings=unit_embedding(rng), k=1)
    with pytest.raises(ValueError):
        gallery.search_persons(embeddings=unit_embeddings(rng, 1), k=0)


# --- durability, concurrency, store-first -----------------------------------------------------------------


def test_everything_survives_reopen(backend: Backend, rng: np.random.Generator) -> None:
    gallery = Gallery.open(store=backend.open(), embedder_fingerprint=FP)
    enrolled = [enroll(gallery, rng, faces=3, metadata={"i": i}) for i in range(5)]
    gallery.delete_face(person_id=enrolled[0].person.id, face_id=enrolled[0].faces[0].id)
    gallery.delete_person(person_id=enrolled[1].person.id)
    gallery.close()

    reopened = Gallery.open(store=backend.reopen(), embedder_fingerprint=FP)

    assert reopened.count_persons() == 4 and reopened.count_faces() == 11
    person = reopened.get_person(person_id=enrolled[2].person.id)
    assert person == dataclasses.replace(enrolled[2].person, face_count=3)
    for e in enrolled[2:]:
        for face in e.faces:
            [[match]] = reopened.search(embeddings=face.embedding[None, :], k=1)
            assert (match.face_id, match.person_id, match.name) == (face.id, e.person.id, e.person.name)
    probe = enrolled[1].faces[0].embedding[None, :]
    assert enrolled[1].person.id not in {m.person_id for m in reopened.search(embeddings=probe, k=20)[0]}
    reopened.close()


def test_eight_threads_enrolling_lose_nothing(backend: Backend) -> None:
    gallery = Gallery.open(store=backend.open(), embedder_fingerprint=FP)
    threads, persons_each, faces_each = 8, 6, 3
    enrolled: dict[int, list[tuple[str, list[str]]]] = {}

    def work(worker: int) -> None:
        rng = np.random.default_rng(1000 + worker)
        mine = []
        for _ in range(persons_each):
            e = enroll(gallery, rng, faces=faces_each)
            # Searching while others write must neither fail nor see half-written state.
            gallery.search_persons(embeddings=e.faces[0].embedding[None, :], k=3)
            mine.append((e.person.id, [f.id for f in e.faces]))
        enrolled[worker] = mine

    run_threads(work, threads)

    def check(g: Gallery) -> None:
        assert g.count_persons() == threads * persons_each
        assert g.count_faces() == threads * persons_each * faces_each
        for mine in enrolled.values():
            for person_id, face_ids in mine:
                assert [f.id for f in g.list_faces(person_id=person_id)] == face_ids
                for face_id in face_ids:
                    face = g.get_face(person_id=person_id, face_id=face_id)
                    assert g.search(embeddings=face.embedding[None, :], k=1)[0][0].face_id == face_id

    check(gallery)
    gallery.close()
    if backend.persistent:
        check(Gallery.open(store=backend.reopen(), embedder_fingerprint=FP))


class FlakyStore(MemoryStore):
    """A MemoryStore whose writes fail on demand, as a full disk or a lost database would."""

    def __init__(self) -> None:
        super().__init__()
        self.fail = False

    def add_face(self, **kwargs: Any) -> Any:
        if self.fail:
            raise BackendUnavailable("disk full")
        return super().add_face(**kwargs)

    def delete_person(self, **kwargs: Any) -> Any:
        if self.fail:
            raise BackendUnavailable("disk full")
        return super().delete_person(**kwargs)


def test_failed_store_write_leaves_index_untouched(rng: np.random.Generator) -> None:
    store = FlakyStore()
    gallery = Gallery.open(store=store, embedder_fingerprint=FP)
    e = enroll(gallery, rng, faces=1)
    store.fail = True
    vector = unit_embedding(rng)

    with pytest.raises(BackendUnavailable):
        gallery.add_face(person_id=e.person.id, **face_kwargs(rng, embedding=vector))
    with pytest.raises(BackendUnavailable):
        gallery.delete_person(person_id=e.person.id)

    assert gallery.search(embeddings=vector[None, :], k=5)[0][0].face_id == e.faces[0].id
    assert len(gallery.search(embeddings=vector[None, :], k=5)[0]) == 1


def test_closed_gallery_refuses_use(store: GalleryStore) -> None:
    gallery = Gallery.open(store=store, embedder_fingerprint=FP)
    gallery.close()
    gallery.close()
    with pytest.raises(RuntimeError, match="closed"):
        gallery.create_person(name="late")
    with pytest.raises(RuntimeError, match="closed"):
        gallery.search(embeddings=np.ones((1, 128)), k=1)
    with pytest.raises(RuntimeError):
        store.count_persons()  # the gallery owned and closed it


# --- re-embedding -----------------------------------------------------------------------------------------


def _mixed_gallery(gallery: Gallery, rng: np.random.Generator) -> dict[str, Any]:
    """Persons whose faces have images, lack images, or have an image the new embedder rejects."""
    full = enroll(gallery, rng, faces=2)
    bare = enroll(gallery, rng, faces=1, with_images=False)
    mixed = gallery.create_person(name="Mixed")
    bad_image = NO_FACE_PREFIX + b"blurry"
    rejected = gallery.add_face(person_id=mixed.id, **face_kwargs(rng, image=bad_image))
    kept = gallery.add_face(person_id=mixed.id, **face_kwargs(rng))
    return {"full": full, "bare": bare, "mixed": mixed, "rejected": rejected, "kept": kept}


def test_reembed_store_then_open(backend: Backend, rng: np.random.Generator) -> None:
    store = backend.open()
    old = Gallery.open(store=store, embedder_fingerprint=FP)
    made = _mixed_gallery(old, rng)
    images = {f.id: store.get_face_image(face_id=f.id) for f in made["full"].faces}
    # "Restart" with a new embedder: a persistent store is reopened; a MemoryStore is simply kept.
    if backend.persistent:
        old.close()
        store = backend.reopen()
    new = FakeEmbedder("sface-2023:test")

    with pytest.raises(EmbedderMismatch):
        Gallery.open(store=store, embedder_fingerprint=new.fingerprint)
    report = reembed_store(store=store, embed=new.embed, embedder_fingerprint=new.fingerprint)

    assert report.previous_fingerprint == FP and report.fingerprint == new.fingerprint
    assert report.reembedded == 3
    assert report.without_image == (made["bare"].faces[0].id,)
    assert report.unembeddable == (made["rejected"].id,)
    assert report.persons_without_faces == (made["bare"].person.id,)

    gallery = Gallery.open(store=store, embedder_fingerprint=new.fingerprint)
    assert gallery.count_persons() == 3 and gallery.count_faces() == 3
    for face in made["full"].faces:
        probe = new.embed(images[face.id] or b"")[None, :]
        [[match]] = gallery.search(embeddings=probe, k=1)
        assert match.face_id == face.id
        assert match.distance == pytest.approx(0.0, abs=1e-3)
        assert gallery.get_face(person_id=face.person_id, face_id=face.id).image_digest == face.image_digest
    gallery.close()


def test_live_reembed(gallery: Gallery, rng: np.random.Generator) -> None:
    made = _mixed_gallery(gallery, rng)
    new = FakeEmbedder("sface-2023:test")

    report = gallery.reembed(embed=new.embed, embedder_fingerprint=new.fingerprint)

    assert gallery.fingerprint == new.fingerprint
    assert report.reembedded == 3 and len(report.without_image) == 1 and len(report.unembeddable) == 1
    # Old-embedder vectors no longer match; the dropped faces are gone from search.
    old_vector = made["full"].faces[0].embedding[None, :]
    assert gallery.search(embeddings=old_vector, k=1)[0][0].distance > 0.5
    searchable = {m.face_id for m in gallery.search(embeddings=unit_embeddings(rng, 1), k=10)[0]}
    assert searchable == {made["full"].faces[0].id, made["full"].faces[1].id, made["kept"].id}


def test_reembed_bug_leaves_store_unchanged(gallery: Gallery, rng: np.random.Generator) -> None:
    enroll(gallery, rng, faces=3)

    def broken(image: bytes) -> npt.NDArray[np.float32]:
        raise RuntimeError("model crashed")

    with pytest.raises(RuntimeError, match="model crashed"):
        gallery.reembed(embed=broken, embedder_fingerprint="v2")
    assert gallery.fingerprint == FP and gallery._store.get_fingerprint() == FP
    assert gallery.count_faces() == 3
