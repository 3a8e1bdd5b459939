"""The GalleryStore contract, run against every backend (see ``backend`` in ``tests/gallery/conftest.py``)."""

from __future__ import annotations

from datetime import UTC

import numpy as np
import pytest

from common.errors import FaceNotFound, IdentityExists, IdentityNotFound, Unprocessable
from gallery.models import Pose
from gallery.store import GalleryStore
from tests.factories import enroll, face_kwargs, unit_embedding
from tests.gallery.conftest import Backend
from tests.gallery.helpers import run_threads


def test_implements_the_protocol(store: GalleryStore) -> None:
    assert isinstance(store, GalleryStore)


# --- persons ----------------------------------------------------------------------------------------------


def test_create_and_get_person_round_trip(store: GalleryStore) -> None:
    meta = {"badge": 7, "tags": ["qa", "night"], "nested": {"ok": True}}
    created = store.create_person(name="Ada Lovelace", metadata=meta)

    got = store.get_person(person_id=created.id)

    assert got == created
    assert (got.name, got.metadata, got.face_count) == ("Ada Lovelace", meta, 0)
    assert len(got.id) == 32 and int(got.id, 16) >= 0  # uuid4 hex
    assert got.created_at.tzinfo is not None and got.created_at.utcoffset() == UTC.utcoffset(None)
    assert got.updated_at == got.created_at


def test_metadata_is_copied_in_and_out(store: GalleryStore) -> None:
    meta: dict[str, object] = {"tags": ["a"]}
    person = store.create_person(name="Copy", metadata=meta)
    meta["tags"] = ["changed by caller"]
    person.metadata["tags"] = ["changed on the returned record"]

    assert store.get_person(person_id=person.id).metadata == {"tags": ["a"]}


def test_metadata_must_be_json(store: GalleryStore) -> None:
    with pytest.raises(Unprocessable):
        store.create_person(name="Bad", metadata={"when": object()})
    with pytest.raises(Unprocessable):
        store.create_person(name="Bad", metadata={"x": float("nan")})
    assert store.count_persons() == 0


def _deep(levels: int) -> dict:
    value: dict = {}
    for _ in range(levels):
        value = {"k": value}
    return value


@pytest.mark.parametrize(
    "metadata",
    [{"k": "\udc00"}, {"\ud800": 1}, {"deep": _deep(40)}, {"blob": "x" * 70_000}],
    ids=["surrogate-value", "surrogate-key", "too-deep", "too-large"],
)
def test_unanswerable_metadata_is_refused_by_every_store(store: GalleryStore, metadata: dict) -> None:
    # Stored, these made every later read of the person fail while encoding the answer.
    with pytest.raises(Unprocessable):
        store.create_person(name="a", metadata=metadata)
    person = store.create_person(name="a", metadata={})
    with pytest.raises(Unprocessable):
        store.update_person(person_id=person.id, metadata=metadata)
    assert store.count_persons() == 1 and store.get_person(person_id=person.id).metadata == {}


@pytest.mark.parametrize("name", ["a\x00b", "a\udc00"], ids=["nul", "surrogate"])
def test_name_every_store_cannot_hold_alike_is_refused(store: GalleryStore, name: str) -> None:
    # SQLite stored a NUL that PostgreSQL refused: the stores must agree.
    with pytest.raises(Unprocessable):
        store.create_person(name=name, metadata={})
    person = store.create_person(name="a", metadata={})
    with pytest.raises(Unprocessable):
        store.update_person(person_id=person.id, name=name)
    assert store.get_person(person_id=person.id).name == "a"


def test_explicit_person_id_and_duplicate_is_identity_exists(store: GalleryStore) -> None:
    store.create_person(name="Robot-chosen", metadata={}, person_id="visitor-42")

    with pytest.raises(IdentityExists) as err:
        store.create_person(name="Retry", metadata={}, person_id="visitor-42")

    assert err.value.detail == {"person_id": "visitor-42"}
    assert store.get_person(person_id="visitor-42").name == "Robot-chosen"
    assert store.count_persons() == 1


def test_duplicate_names_are_separate_persons(store: GalleryStore) -> None:
    a = store.create_person(name="Sam", metadata={})
    b = store.create_person(name="Sam", metadata={})
    assert a.id != b.id
    assert store.count_persons() == 2


def test_unknown_person_raises_identity_not_found(store: GalleryStore) -> None:
    with pytest.raises(IdentityNotFound) as err:
        store.get_person(person_id="nobody")
    assert err.value.detail == {"person_id": "nobody"}
    with pytest.raises(IdentityNotFound):
        store.update_person(person_id="nobody", name="x")
    with pytest.raises(IdentityNotFound):
        store.delete_person(person_id="nobody")
    with pytest.raises(IdentityNotFound):
        store.list_faces(person_id="nobody")
    with pytest.raises(IdentityNotFound):
        store.add_face(person_id="nobody", **face_kwargs(np.random.default_rng(0)))
    assert store.count_faces() == 0


def test_list_persons_pages_oldest_first(store: GalleryStore) -> None:
    created = [store.create_person(name=f"p{i}", metadata={}) for i in range(7)]

    pages = [store.list_persons(offset=offset, limit=3) for offset in (0, 3, 6, 9)]

    assert [total for _, total in pages] == [7, 7, 7, 7]
    assert [len(items) for items, _ in pages] == [3, 3, 1, 0]
    listed = [p.id for items, _ in pages for p in items]
    expected = [p.id for p in sorted(created, key=lambda p: (p.created_at, p.id))]
    assert listed == expected
    assert store.list_persons(offset=0, limit=0) == ([], 7)


def test_list_persons_filters_by_name_on_every_backend(store: GalleryStore) -> None:
    # The console searches on the server (issue 20, item 9): one page of matches and how many match.
    names = ["Ada Lovelace", "ada byron", "Grace Hopper", "ÅSA Öberg", "100%_real", "1000 real"]
    for name in names:
        store.create_person(name=name, metadata={})

    def found(text: str, **page: int) -> tuple[list[str], int]:
        items, total = store.list_persons(name_contains=text, **page)
        return [p.name for p in items], total

    assert found("ADA") == (["Ada Lovelace", "ada byron"], 2)
    assert found("ada", offset=1, limit=1) == (["ada byron"], 2)
    assert found("åsa") == (["ÅSA Öberg"], 1)  # not only ASCII letters ignore case
    assert found("%_") == (["100%_real"], 1)  # LIKE wildcards are matched literally
    assert found("0%") == (["100%_real"], 1)
    assert found("nobody") == ([], 0)
    assert store.list_persons(name_contains=None, limit=100)[1] == len(names)


def test_list_persons_reports_face_counts(store: GalleryStore, rng: np.random.Generator) -> None:
    two = enroll(store, rng, faces=2)
    none = enroll(store, rng, faces=0)

    items, _ = store.list_persons(offset=0, limit=10)

    assert {p.id: p.face_count for p in items} == {two.person.id: 2, none.person.id: 0}
    assert store.get_person(person_id=two.person.id).face_count == 2


def test_update_person_changes_only_given_fields(store: GalleryStore) -> None:
    person = store.create_person(name="Old", metadata={"a": 1})

    renamed = store.update_person(person_id=person.id, name="New")
    assert (renamed.name, renamed.metadata) == ("New", {"a": 1})
    assert renamed.updated_at >= person.updated_at
    assert renamed.created_at == person.created_at

    remeta = store.update_person(person_id=person.id, metadata={"b": 2})
    assert (remeta.name, remeta.metadata) == ("New", {"b": 2})  # replaced, not merged
    assert store.get_person(person_id=person.id) == remeta


def test_iter_all_persons_yields_everyone(store: GalleryStore) -> None:
    ids = {store.create_person(name=f"p{i}", metadata={}).id for i in range(5)}
    assert {p.id for p in store.iter_all_persons()} == ids


def test_delete_person_cascades_to_faces_and_images(store: GalleryStore, rng: np.random.Generator) -> None:
    doomed = enroll(store, rng, faces=3)
    kept = enroll(store, rng, faces=2)

    deleted = store.delete_person(person_id=doomed.person.id)

    assert sorted(deleted) == sorted(f.id for f in doomed.faces)
    for face in doomed.faces:
        with pytest.raises(FaceNotFound):
            store.get_face(face_id=face.id)
        with pytest.raises(FaceNotFound):
            store.get_face_image(face_id=face.id)
    with pytest.raises(IdentityNotFound):
        store.get_person(person_id=doomed.person.id)
    with pytest.raises(IdentityNotFound):
        store.delete_person(person_id=doomed.person.id)
    assert store.count_persons() == 1
    assert store.count_faces() == 2
    assert {f.id for f in store.iter_all_faces()} == {f.id for f in kept.faces}


# --- faces ------------------------------------------------------------------------------------------------


def test_add_and_get_face_round_trip(store: GalleryStore, rng: np.random.Generator) -> None:
    person = store.create_person(name="Face", metadata={})
    kwargs = face_kwargs(rng)

    face = store.add_face(person_id=person.id, **kwargs)
    got = store.get_face(face_id=face.id)

    assert got == face
    assert got.person_id == person.id
    assert got.embedding.dtype == np.float32 and got.embedding.shape == (128,)
    np.testing.assert_array_equal(got.embedding, kwargs["embedding"])  # float32 stored bit-exact
    assert not got.embedding.flags.writeable
    assert got.pose == kwargs["pose"]
    assert got.image_digest == kwargs["image_digest"]
    assert got.has_image
    assert got.created_at.tzinfo is not None
    assert store.get_face_image(face_id=face.id) == kwargs["image_bytes"]
    assert store.get_person(person_id=person.id).face_count == 1


def test_face_without_image(store: GalleryStore, rng: np.random.Generator) -> None:
    person = store.create_person(name="NoImage", metadata={})
    face = store.add_face(person_id=person.id, **face_kwargs(rng, with_image=False))

    assert not face.has_image
    assert store.get_face_image(face_id=face.id) is None


def test_returned_embedding_cannot_change_the_store(store: GalleryStore, rng: np.random.Generator) -> None:
    person = store.create_person(name="Immutable", metadata={})
    vector = unit_embedding(rng)
    face = store.add_face(person_id=person.id, **face_kwargs(rng, embedding=vector))
    vector[:] = 0.0  # the caller reuses its buffer

    with pytest.raises(ValueError):
        face.embedding[0] = 1.0
    assert np.linalg.norm(store.get_face(face_id=face.id).embedding) == pytest.approx(1.0, abs=1e-6)


def test_list_faces_oldest_first(store: GalleryStore, rng: np.random.Generator) -> None:
    enrolled = enroll(store, rng, faces=4)
    enroll(store, rng, faces=2)

    listed = store.list_faces(person_id=enrolled.person.id)

    assert [f.id for f in listed] == [f.id for f in enrolled.faces]


def test_delete_face(store: GalleryStore, rng: np.random.Generator) -> None:
    enrolled = enroll(store, rng, faces=2)
    gone, kept = enrolled.faces

    store.delete_face(person_id=enrolled.person.id, face_id=gone.id)

    assert [f.id for f in store.list_faces(person_id=enrolled.person.id)] == [kept.id]
    with pytest.raises(FaceNotFound):
        store.get_face(face_id=gone.id)
    with pytest.raises(FaceNotFound):
        store.delete_face(person_id=enrolled.person.id, face_id=gone.id)


def test_delete_face_of_another_person_is_face_not_found(
    store: GalleryStore, rng: np.random.Generator
) -> None:
    owner = enroll(store, rng, faces=1)
    other = enroll(store, rng, faces=0)

    with pytest.raises(FaceNotFound) as err:
        store.delete_face(person_id=other.person.id, face_id=owner.faces[0].id)

    assert err.value.detail == {"face_id": owner.faces[0].id, "person_id": other.person.id}
    assert store.get_face(face_id=owner.faces[0].id).person_id == owner.person.id
    with pytest.raises(IdentityNotFound):
        store.delete_face(person_id="nobody", face_id=owner.faces[0].id)


def test_unknown_face_raises_face_not_found(store: GalleryStore) -> None:
    with pytest.raises(FaceNotFound):
        store.get_face(face_id="missing")
    with pytest.raises(FaceNotFound):
        store.get_face_image(face_id="missing")


def test_iter_all_faces_yields_every_face(store: GalleryStore, rng: np.random.Generator) -> None:
    enrolled = [enroll(store, rng, faces=3) for _ in range(4)]
    expected = {f.id: f.person_id for e in enrolled for f in e.faces}

    assert {f.id: f.person_id for f in store.iter_all_faces()} == expected
    assert store.count_faces() == 12


# --- embedder bookkeeping ---------------------------------------------------------------------------------


def test_fingerprint_starts_unset_and_is_recorded(store: GalleryStore) -> None:
    assert store.get_fingerprint() is None
    store.set_fingerprint(fingerprint="sface-a")
    assert store.get_fingerprint() == "sface-a"
    store.set_fingerprint(fingerprint="sface-b")
    assert store.get_fingerprint() == "sface-b"


def test_replace_embeddings_updates_listed_deletes_the_rest(
    store: GalleryStore, rng: np.random.Generator
) -> None:
    a = enroll(store, rng, faces=2)
    b = enroll(store, rng, faces=1)
    new = {
        a.faces[0].id: unit_embedding(rng),
        b.faces[0].id: unit_embedding(rng),
        "vanished": unit_embedding(rng),
    }

    dropped = store.replace_embeddings(embeddings=new, fingerprint="v2")

    assert dropped == [a.faces[1].id]
    assert store.get_fingerprint() == "v2"
    assert {f.id for f in store.iter_all_faces()} == {a.faces[0].id, b.faces[0].id}
    np.testing.assert_array_equal(store.get_face(face_id=a.faces[0].id).embedding, new[a.faces[0].id])
    with pytest.raises(FaceNotFound):
        store.get_face_image(face_id=a.faces[1].id)
    assert store.get_person(person_id=a.person.id).face_count == 1


# --- lifecycle and concurrency ----------------------------------------------------------------------------


def test_close_is_idempotent_and_refuses_later_use(backend: Backend) -> None:
    store = backend.open()
    store.create_person(name="x", metadata={})
    store.close()
    store.close()
    with pytest.raises(RuntimeError, match="closed"):
        store.count_persons()


def test_concurrent_writers_lose_nothing(store: GalleryStore) -> None:
    threads, per_thread = 8, 10

    def work(worker: int) -> None:
        rng = np.random.default_rng(worker)
        for i in range(per_thread):
            person = store.create_person(name=f"w{worker}-{i}", metadata={"worker": worker})
            store.add_face(person_id=person.id, **face_kwargs(rng))

    run_threads(work, threads)

    assert store.count_persons() == threads * per_thread
    assert store.count_faces() == threads * per_thread
    assert {p.name for p in store.iter_all_persons()} == {
        f"w{w}-{i}" for w in range(threads) for i in range(per_thread)
    }


def test_pose_round_trips_floats(store: GalleryStore, rng: np.random.Generator) -> None:
    person = store.create_person(name="Pose", metadata={})
    pose = Pose(yaw=-33.25, pitch=12.5, roll=0.0)
    face = store.add_face(person_id=person.id, **{**face_kwargs(rng), "pose": pose})
    assert store.get_face(face_id=face.id).pose == pose


def test_bulk_reads_match_the_per_face_reads(store: GalleryStore, rng: np.random.Generator) -> None:
    # The index's bulk load (iter_face_batches), the snapshot reconcile (face_persons) and the names
    # (person_names) must describe exactly what iter_all_faces / iter_all_persons do.
    people = [enroll(store, rng, faces=n) for n in (1, 3, 2)]
    store.delete_face(person_id=people[1].person.id, face_id=people[1].faces[0].id)
    faces = {f.id: f for f in store.iter_all_faces()}

    batches = list(store.iter_face_batches(batch_size=2))

    assert [len(b.face_ids) for b in batches] == [2, 2, 1]
    rows = {
        face_id: (person_id, vector)
        for b in batches
        for face_id, person_id, vector in zip(b.face_ids, b.person_ids, b.vectors, strict=True)
    }
    assert set(rows) == set(faces) == set(store.face_persons())
    assert store.face_persons() == {face_id: person_id for face_id, (person_id, _) in rows.items()}
    for face_id, (person_id, vector) in rows.items():
        assert person_id == faces[face_id].person_id
        np.testing.assert_array_equal(vector, faces[face_id].embedding)
    assert store.person_names() == {p.person.id: p.person.name for p in people}
    with pytest.raises(ValueError):
        next(store.iter_face_batches(batch_size=0))
