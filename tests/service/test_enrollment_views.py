"""Pose-augmented enrollment end to end: synthetic samples appear (marked), are counted, follow deletes,
re-embeds and the offline ``activeface augment``, and survive a restart on SQLite and PostgreSQL."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from gallery.store import open_store
from service.app import create_app
from service.config import Settings
from service.core import Core, build_core
from service.enrollment import augment_gallery, enroll_face
from service.enrollment_views import ViewAugmenter, reembedder, view_renderer
from service.vision.pipeline import VisionPipeline
from tests.conftest import fixture_image
from tests.gallery.conftest import postgres_schema, postgres_url  # noqa: F401 (fixtures)

FRONTAL = "person01146+0+0.jpg"
# The views these tests enroll with (the service's default is off).
VIEWS = {"enrollment_view_yaws": [-30.0, -15.0, 15.0, 30.0], "enrollment_view_pitches": [10.0]}


@pytest.fixture
def views_settings(settings: Settings) -> Settings:
    return settings.model_copy(update=VIEWS)


@pytest.fixture
def views_core(views_settings: Settings, pipeline: VisionPipeline) -> Iterator[Core]:
    built = build_core(views_settings, pipeline=pipeline)
    yield built
    built.close()


@pytest.fixture
def views_client(views_settings: Settings, views_core: Core) -> Iterator[TestClient]:
    with TestClient(create_app(views_settings, core=views_core)) as test_client:
        yield test_client


def _enroll_http(client: TestClient, name: str, image: str) -> tuple[str, dict[str, object]]:
    pid = client.post("/v1/persons", json={"name": name}).json()["id"]
    upload = {"image": (image, fixture_image(image).read_bytes(), "image/jpeg")}
    response = client.post(f"/v1/persons/{pid}/faces", files=upload)
    assert response.status_code == 201, response.text
    return str(pid), response.json()


def test_enrollment_adds_marked_synthetic_samples(views_client: TestClient, views_core: Core) -> None:
    client, core = views_client, views_core
    pid, face = _enroll_http(client, "alice", FRONTAL)
    wanted = len(core.enrollment_views.deltas)
    assert wanted == 5

    assert face["synthetic"] is False and face["synthetic_samples"] == wanted
    person = client.get(f"/v1/persons/{pid}").json()
    assert (person["face_count"], person["synthetic_face_count"]) == (1, wanted)
    # Hidden by default (the list shows what was enrolled), listed and marked on request.
    assert client.get(f"/v1/persons/{pid}/faces").json()["total"] == 1
    listed = client.get(f"/v1/persons/{pid}/faces", params={"include_synthetic": "true"}).json()
    synthetic = [f for f in listed["items"] if f["synthetic"]]
    assert listed["total"] == 1 + wanted and len(synthetic) == wanted
    assert {f["source_face_id"] for f in synthetic} == {face["id"]}
    assert sorted(tuple(f["view_delta"]) for f in synthetic) == sorted(core.enrollment_views.deltas)
    assert all(f["image_digest"] == face["image_digest"] for f in synthetic)
    # A view turned +30° has the source's yaw + 30 as its pose.
    turned = next(f for f in synthetic if f["view_delta"] == [30.0, 0.0])
    assert turned["pose"]["yaw"] == pytest.approx(face["pose"]["yaw"] + 30.0)  # type: ignore[index]
    assert core.gallery.indexed_faces == 1 + wanted

    recognized = client.post(
        "/v1/recognize", files={"image": ("q.jpg", fixture_image("person01144+0-30.jpg").read_bytes())}
    ).json()["faces"][0]
    assert recognized["identity"]["person_id"] == pid

    assert client.delete(f"/v1/persons/{pid}/faces/{face['id']}").status_code == 204
    person = client.get(f"/v1/persons/{pid}").json()
    assert (person["face_count"], person["synthetic_face_count"]) == (0, 0)
    assert core.gallery.indexed_faces == 0


def test_a_face_the_renderer_refuses_enrolls_with_its_real_sample(
    tmp_path: Path, model_cache: Path, pipeline: VisionPipeline
) -> None:
    # A 45° face with views limited to sources within ±30°: the renderer refuses every view.
    settings = Settings(
        data_dir=tmp_path / "d",
        model_cache_dir=model_cache,
        threads=1,
        enrollment_view_max_source_yaw=30.0,
        **VIEWS,  # type: ignore[arg-type]
    )
    core = build_core(settings, pipeline=pipeline)
    try:
        with TestClient(create_app(settings, core=core)) as client:
            pid, face = _enroll_http(client, "bob", "person02143+0-45.jpg")
            assert face["synthetic_samples"] == 0
            person = client.get(f"/v1/persons/{pid}").json()
            assert (person["face_count"], person["synthetic_face_count"]) == (1, 0)
            assert core.gallery.indexed_faces == 1
    finally:
        core.close()


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def durable_settings(request: pytest.FixtureRequest, tmp_path: Path, model_cache: Path) -> Iterator[Settings]:
    url = None
    if request.param == "postgres":
        base: str = request.getfixturevalue("postgres_url")
        url = f"{base}?schema={request.getfixturevalue('postgres_schema')}"
    yield Settings(
        data_dir=tmp_path / "d",
        model_cache_dir=model_cache,
        threads=1,
        gallery_url=url,
        **VIEWS,  # type: ignore[arg-type]
    )


def test_synthetic_samples_survive_a_restart(durable_settings: Settings, pipeline: VisionPipeline) -> None:
    first = build_core(durable_settings, pipeline=pipeline)
    person = first.gallery.create_person(name="carol")
    enrolled = enroll_face(first, person_id=person.id, data=fixture_image("person03146+0+0.jpg").read_bytes())
    ids = {f.id for f in enrolled.synthetic}
    assert len(ids) == len(VIEWS["enrollment_view_yaws"]) + len(VIEWS["enrollment_view_pitches"])
    first.close()

    second = build_core(durable_settings, pipeline=pipeline)
    try:
        assert second.gallery.indexed_faces == 1 + len(ids)
        assert {f.id for f in second.gallery.list_faces(person_id=person.id) if f.synthetic} == ids
        assert second.gallery.get_person(person_id=person.id).synthetic_face_count == len(ids)
        assert second.gallery.fingerprint.endswith(second.enrollment_views.fingerprint)
        second.gallery.delete_face(person_id=person.id, face_id=enrolled.sample.id)
        assert second.gallery.indexed_faces == 0
    finally:
        second.close()


def test_reembed_rebuilds_views_with_the_configured_set(views_core: Core) -> None:
    core = views_core
    person = core.gallery.create_person(name="dave")
    enroll_face(core, person_id=person.id, data=fixture_image(FRONTAL).read_bytes())
    narrower = ViewAugmenter(synthesizer=core.enrollment_views.synthesizer, yaw_deltas=[-20.0, 20.0])

    report = core.gallery.reembed(
        embed=reembedder(core.pipeline, core.settings),
        embedder_fingerprint=core.pipeline.embedder.fingerprint,
        render=view_renderer(core.pipeline, core.settings, narrower),
        renderer_fingerprint=narrower.fingerprint,
    )

    assert (report.reembedded, report.synthetic) == (1, 2)
    deltas = sorted(f.view_delta for f in core.gallery.list_faces(person_id=person.id) if f.view_delta)
    assert deltas == [(-20.0, 0.0), (20.0, 0.0)]
    assert core.gallery.indexed_faces == 3


def test_augment_adds_views_to_an_old_gallery_idempotently(
    tmp_path: Path, model_cache: Path, pipeline: VisionPipeline, capsys: pytest.CaptureFixture[str]
) -> None:
    plain = Settings(data_dir=tmp_path / "d", model_cache_dir=model_cache, threads=1, enrollment_view_yaws=[])
    core = build_core(plain, pipeline=pipeline)
    for name, image in (("erin", FRONTAL), ("frank", "person02146+0+0.jpg")):
        person = core.gallery.create_person(name=name)
        assert not enroll_face(core, person_id=person.id, data=fixture_image(image).read_bytes()).synthetic
    core.close()
    augmented = plain.model_copy(update={"enrollment_view_yaws": [-15.0, 15.0]})
    seen: list[tuple[int, int]] = []

    first = augment_gallery(
        augmented, pipeline=pipeline, progress=lambda done, total: seen.append((done, total))
    )
    again = augment_gallery(augmented, pipeline=pipeline)
    # The view set changes: views no longer configured go, missing ones come.
    changed = augment_gallery(
        augmented.model_copy(update={"enrollment_view_yaws": [15.0, 30.0]}), pipeline=pipeline
    )

    assert (first.samples, first.augmented, first.added, first.removed) == (2, 2, 4, 0)
    assert seen == [(1, 2), (2, 2)]
    assert (again.complete, again.added, again.removed) == (2, 0, 0)
    assert (changed.added, changed.removed) == (2, 2)
    store = open_store(plain.resolved_gallery_url)
    try:
        views = sorted(f.view_delta for f in store.iter_all_faces() if f.view_delta)
        assert views == [(15.0, 0.0)] * 2 + [(30.0, 0.0)] * 2
    finally:
        store.close()


def test_augment_command_prints_progress_and_a_report(
    settings: Settings,
    pipeline: VisionPipeline,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    from clients.cli import main

    core = build_core(settings, pipeline=pipeline)  # the default: no views
    person = core.gallery.create_person(name="gina")
    enroll_face(core, person_id=person.id, data=fixture_image(FRONTAL).read_bytes())
    core.close()
    monkeypatch.setenv("ACTIVEFACE_DATA_DIR", str(settings.data_dir))
    monkeypatch.setenv("ACTIVEFACE_MODEL_CACHE_DIR", str(settings.models_dir))
    monkeypatch.setenv("ACTIVEFACE_ENROLLMENT_VIEW_YAWS", json.dumps([-30, 30]))

    assert main(["augment", "--progress-every", "1"]) == 0
    out, err = capsys.readouterr()
    assert json.loads(out)["added"] == 2 and "augment: 1/1 enrolled samples" in err
    assert main(["augment"]) == 0
    assert json.loads(capsys.readouterr().out)["added"] == 0


def test_views_are_off_by_default(client: TestClient) -> None:
    pid, face = _enroll_http(client, "hana", FRONTAL)
    assert face["synthetic_samples"] == 0
    assert client.get(f"/v1/persons/{pid}").json()["synthetic_face_count"] == 0
