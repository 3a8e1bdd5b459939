"""The gallery with synthetic samples: searchable and marked, deleted with their source, rebuilt by a
re-embedding, and the recorded fingerprint covering the renderer."""

from __future__ import annotations

import numpy as np
import pytest

from common.errors import EmbedderMismatch
from gallery.models import Pose, SyntheticView
from gallery.service import Gallery, gallery_fingerprint, reembed_store
from gallery.store import GalleryStore
from tests.factories import FakeEmbedder, enroll, near, unit_embedding
from tests.gallery.conftest import Backend

FP = "sface-test-128"
RENDERER = "mesh-warp-r1"


def view(embedding: np.ndarray, yaw: float) -> SyntheticView:
    return SyntheticView(embedding=embedding, pose=Pose(yaw=yaw, pitch=0.0, roll=0.0), yaw_delta=yaw)


def test_synthetic_match_is_marked(store: GalleryStore, rng: np.random.Generator) -> None:
    gallery = Gallery.open(store=store, embedder_fingerprint=FP, renderer_fingerprint=RENDERER)
    enrolled = enroll(gallery, rng, faces=1)
    turned = unit_embedding(rng)
    [synthetic] = gallery.add_synthetic_faces(
        source_face_id=enrolled.faces[0].id, views=[view(3 * turned, 30)]
    )

    [[best]] = gallery.search(embeddings=near(rng, turned)[np.newaxis], k=1)
    [[real]] = gallery.search(embeddings=enrolled.faces[0].embedding[np.newaxis], k=1)
    [[person]] = gallery.search_persons(embeddings=near(rng, turned)[np.newaxis], k=1)

    assert (best.face_id, best.synthetic) == (synthetic.id, True)
    assert (real.face_id, real.synthetic) == (enrolled.faces[0].id, False)
    assert person.synthetic and person.person_id == enrolled.person.id
    np.testing.assert_allclose(np.linalg.norm(synthetic.embedding), 1.0, rtol=1e-6)  # stored unit length
    assert gallery.count_faces(synthetic=True) == 1 and gallery.indexed_faces == 2


def test_deleting_the_source_removes_its_views_from_search(
    store: GalleryStore, rng: np.random.Generator
) -> None:
    gallery = Gallery.open(store=store, embedder_fingerprint=FP, renderer_fingerprint=RENDERER)
    enrolled = enroll(gallery, rng, faces=1)
    turned = unit_embedding(rng)
    gallery.add_synthetic_faces(source_face_id=enrolled.faces[0].id, views=[view(turned, 15)])

    deleted = gallery.delete_face(person_id=enrolled.person.id, face_id=enrolled.faces[0].id)

    assert len(deleted) == 2 and gallery.indexed_faces == 0
    assert gallery.search(embeddings=turned[np.newaxis], k=1) == [[]]


def test_fingerprint_covers_the_renderer(backend: Backend, rng: np.random.Generator) -> None:
    # A gallery enrolled before synthetic samples existed (bare embedder fingerprint) opens and is re-marked.
    legacy = Gallery.open(store=backend.open(), embedder_fingerprint=FP)
    enrolled = enroll(legacy, rng, faces=1)
    legacy.close()
    store = backend.reopen()
    gallery = Gallery.open(store=store, embedder_fingerprint=FP, renderer_fingerprint=RENDERER)
    assert gallery.fingerprint == gallery_fingerprint(FP, RENDERER) == f"{FP}+views:{RENDERER}"
    assert store.get_fingerprint() == gallery.fingerprint
    gallery.add_synthetic_faces(source_face_id=enrolled.faces[0].id, views=[view(unit_embedding(rng), 15)])
    gallery.close()

    # With synthetic samples stored, another renderer (or none) is refused: the views would not match.
    for other in ("mesh-warp-r2", None):
        with pytest.raises(EmbedderMismatch):
            Gallery.open(store=backend.reopen(), embedder_fingerprint=FP, renderer_fingerprint=other)
    with pytest.raises(EmbedderMismatch):
        Gallery.open(store=backend.reopen(), embedder_fingerprint="arcface", renderer_fingerprint=RENDERER)
    same = Gallery.open(store=backend.reopen(), embedder_fingerprint=FP, renderer_fingerprint=RENDERER)
    assert same.count_faces(synthetic=True) == 1


def test_reembed_renders_the_views_again(store: GalleryStore, rng: np.random.Generator) -> None:
    gallery = Gallery.open(store=store, embedder_fingerprint=FP, renderer_fingerprint=RENDERER)
    enrolled = enroll(gallery, rng, faces=2)
    enroll(gallery, rng, faces=1, with_images=False)
    old = [
        f
        for face in enrolled.faces
        for f in gallery.add_synthetic_faces(source_face_id=face.id, views=[view(unit_embedding(rng), 15)])
    ]
    embedder = FakeEmbedder("fake-v2")
    rendered: list[bytes] = []

    def render(image: bytes) -> list[SyntheticView]:
        rendered.append(image)
        base = np.asarray(embedder.embed(image))
        return [view(np.roll(base, 1), -20.0), view(np.roll(base, 2), 20.0)]

    report = gallery.reembed(
        embed=embedder.embed, embedder_fingerprint="fake-v2", render=render, renderer_fingerprint="r9"
    )

    assert (report.reembedded, report.synthetic, len(report.without_image)) == (2, 4, 1)
    assert len(rendered) == 2  # from the real samples' images only
    assert gallery.fingerprint == store.get_fingerprint() == "fake-v2+views:r9"
    now = [f for f in store.iter_all_faces() if f.synthetic]
    assert not {f.id for f in now} & {f.id for f in old}
    assert sorted(f.view_delta for f in now if f.view_delta) == [(-20.0, 0.0)] * 2 + [(20.0, 0.0)] * 2
    assert {f.source_face_id for f in now} == {f.id for f in enrolled.faces}
    assert gallery.indexed_faces == 6
    person = gallery.get_person(person_id=enrolled.person.id)
    assert (person.face_count, person.synthetic_face_count) == (2, 4)


def test_reembed_without_renderer_drops_views(store: GalleryStore, rng: np.random.Generator) -> None:
    gallery = Gallery.open(store=store, embedder_fingerprint=FP, renderer_fingerprint=RENDERER)
    enrolled = enroll(gallery, rng, faces=1)
    gallery.add_synthetic_faces(source_face_id=enrolled.faces[0].id, views=[view(unit_embedding(rng), 15)])

    report = reembed_store(store=store, embed=FakeEmbedder().embed, embedder_fingerprint="fake-v2")

    assert (report.reembedded, report.synthetic, report.without_image) == (1, 0, ())
    assert store.count_faces(synthetic=True) == 0 and store.get_fingerprint() == "fake-v2"


def test_recognizer_counts_a_synthetic_match_as_weaker(rng: np.random.Generator) -> None:
    from gallery.store import MemoryStore
    from service.calibration import FaceContext, load_model
    from service.recognition import Recognizer

    gallery = Gallery.open(store=MemoryStore(), embedder_fingerprint=FP, renderer_fingerprint=RENDERER)
    query = unit_embedding(rng)
    real = enroll(gallery, rng, faces=1)  # a photo of person A at distance ~0.30 from the query
    gallery.add_face(person_id=real.person.id, **_kwargs(rng, near(rng, query, noise=0.3)))
    other = enroll(gallery, rng, faces=1)  # person B only has a rendered view, a bit nearer (~0.25)
    gallery.add_synthetic_faces(
        source_face_id=other.faces[0].id, views=[view(near(rng, query, noise=0.25), 30)]
    )
    ctx = FaceContext(yaw=30.0, pitch=0.0, det_score=0.9, face_size=100.0)

    def best(penalty: float) -> tuple[str | None, float]:
        recognizer = Recognizer(
            pipeline=None,  # type: ignore[arg-type]  # score() needs no model run
            gallery=gallery,
            threshold=1.128,
            model=load_model(None),
            target_far=0.01,
            synthetic_penalty=penalty,
        )
        [score] = recognizer.score(query[np.newaxis], [ctx])
        assert score.best is not None
        return score.best.identity.person_id, score.best.distance

    plain_id, plain_distance = best(0.0)
    weighed_id, weighed_distance = best(0.2)

    assert plain_id == other.person.id
    assert weighed_id == real.person.id and weighed_distance == pytest.approx(
        float(np.linalg.norm(gallery.list_faces(person_id=real.person.id)[1].embedding - query)), abs=1e-5
    )
    assert plain_distance < weighed_distance


def _kwargs(rng: np.random.Generator, embedding: np.ndarray) -> dict[str, object]:
    from tests.factories import face_kwargs

    return face_kwargs(rng, embedding=embedding)
